"""Small runnable examples, each with a ``run(...)`` function (smoke-tested in tests/test_examples.py)."""
