"""`make test`'s two phases (tests/conftest.py): every load-tolerant entry names a test that exists and starts
processes. A renamed test would otherwise drop back into the second phase, or a new in-process one be listed for
nothing, without anything saying so."""

from __future__ import annotations

import ast
import pathlib

from tests import conftest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _tests_in(path: pathlib.Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.name.startswith("test_")}


def test_every_load_tolerant_entry_is_a_process_test_that_exists():
    for entry in sorted(conftest.LOAD_TOLERANT) + list(conftest.LOAD_TOLERANT_FIRST):
        rel, _, name = entry.partition("::")
        path = ROOT / rel
        assert path.is_file(), entry
        assert rel in conftest.PROCESS_FILES or rel.startswith(conftest.PROCESS_DIRS), entry
        tests = _tests_in(path)
        assert tests, entry
        if name:
            assert name in tests, entry


def test_the_ones_started_first_are_load_tolerant():
    for entry in conftest.LOAD_TOLERANT_FIRST:
        assert entry in conftest.LOAD_TOLERANT or entry.partition("::")[0] in conftest.LOAD_TOLERANT, entry
