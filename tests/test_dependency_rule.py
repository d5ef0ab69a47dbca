"""docs/design.md's dependency rules: the allowed-imports table, no cycles, no private names across modules, and
importing the model pulls in no I/O stack. The checker itself is tested on copies of the tree with a planted fault."""

import pathlib
import shutil
import subprocess
import sys

import pytest

from tests.importrules import PACKAGES, check, read_table
from tests.logpaths import REPO

FORBIDDEN = ["pymavlink", "mavsdk", "rerun", "pandas", "dask", "pyarrow", "matplotlib"]
TABLE = read_table((REPO / "docs" / "design.md").read_text(encoding="utf-8"))


def test_every_import_follows_the_table():
    problems = check(REPO, TABLE)
    assert problems == [], "\n".join(problems)


def _copy_tree(tmp_path: pathlib.Path) -> pathlib.Path:
    root = tmp_path / "tree"
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, root / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.xml"))
    return root


def _plant(path: pathlib.Path, code: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + "\n\n" + code + "\n", encoding="utf-8")


def test_the_checker_finds_a_forbidden_deferred_import(tmp_path):
    root = _copy_tree(tmp_path)
    assert check(root, TABLE) == []                      # the copy is clean, so what follows is the planted edge
    # sitl.cli is imported by nobody, so the planted edge makes no cycle: it is the one problem
    _plant(root / "sitl" / "cli.py", "def _leak():\n    from companion import loop  # noqa")
    problems = check(root, TABLE)
    assert len(problems) == 1 and "sitl.cli imports companion.loop, not allowed by row 'sitl.cli'" in problems[0], \
        problems


def test_the_checker_finds_the_model_importing_the_companion(tmp_path):
    root = _copy_tree(tmp_path)
    _plant(root / "sitl" / "model" / "airframe.py", "def _leak():\n    from companion import loop  # noqa")
    problems = check(root, TABLE)
    # the companion uses the model, so the edge also closes a cycle; the table's refusal is what is asserted here
    assert any("sitl.model.airframe imports companion.loop, not allowed by row 'sitl.model'" in p for p in problems), \
        problems


def test_the_checker_finds_the_companion_reaching_into_the_vehicle(tmp_path):
    root = _copy_tree(tmp_path)
    _plant(root / "companion" / "link.py", "import sitl.mavlink_vehicle  # noqa")
    problems = check(root, TABLE)
    assert any("companion.link imports sitl.mavlink_vehicle" in p for p in problems), problems


def test_the_checker_finds_a_cycle_and_a_private_name(tmp_path):
    root = _copy_tree(tmp_path)
    # infra.files -> infra.errors is not in its row either; the cycle is what is asserted here
    _plant(root / "infra" / "errors.py", "def _f():\n    import infra.files  # noqa")
    _plant(root / "infra" / "files.py", "def _g():\n    from infra.errors import _hidden  # noqa")
    problems = check(root, TABLE)
    assert any(p.startswith("import cycle: infra.errors -> infra.files") for p in problems), problems
    assert any("imports the private name _hidden of infra.errors" in p for p in problems), problems


def test_the_checker_finds_a_module_placed_nowhere(tmp_path):
    root = _copy_tree(tmp_path)
    (root / "logtools" / "stray.py").write_text("x = 1\n", encoding="utf-8")
    problems = check(root, TABLE)
    assert problems == ["logtools/stray.py: module logtools.stray has no row in the imports table of docs/design.md"]


@pytest.mark.parametrize("modules", ["sitl.model, sitl.model.airframe, sitl.model.constants",
                                     "infra.dataflash, infra.mavlink.frames, infra.mavlink.commands"])
def test_the_model_and_the_byte_tables_import_no_io_stack(modules):
    code = (f"import sys, {modules}; "
            f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"{modules} imported {out.stdout.strip()}"


def test_sitl_dataflash_writer_is_numpy_only():
    code = (f"import sys, sitl.flightlog.writer; bad = [m for m in {FORBIDDEN!r} if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "", out.stdout + out.stderr
