"""Run the conformance suite and write its table, check × (ArduCopter SITL, `sitl run`), to docs/conformance.md.

    MAVLINK20=1 .venv/bin/python -m tests.conformance.table [-o docs/conformance.md]

The table is what one run measured: each cell is the check's outcome on that vehicle (pass; fail; "deliberate"
for a listed difference of ours that failed as expected, with its reason below; "no longer differs" for a listed
one that passed, which fails the run). The file is written whole or not at all (infra.files.replacing).
"""

from __future__ import annotations

import argparse
import ast
import datetime
import os
import sys
import time

import pytest

from infra.files import replacing
from tests.conformance.differences import DELIBERATE
from tests.logpaths import REPO

HERE = REPO / "tests" / "conformance"
MODULES = ("test_connect.py", "test_flight.py")
VEHICLES = ("arducopter", "ours")


class Collect:
    """A pytest plugin keeping each (check, vehicle) outcome."""

    def __init__(self):
        self.outcome: dict[tuple[str, str], str] = {}
        self.order: list[str] = []

    def pytest_runtest_logreport(self, report):
        name, _, param = report.nodeid.split("::")[-1].partition("[")
        check, vehicle = name[5:], param.rstrip("]")
        if check not in self.order:
            self.order.append(check)
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            if hasattr(report, "wasxfail"):
                res = "deliberate" if report.outcome == "skipped" else "no longer differs"
            elif "XPASS(strict)" in str(report.longrepr or ""):
                res = "no longer differs (XPASS)"
            elif report.outcome == "skipped":
                res = "skipped"
            else:
                res = {"passed": "pass", "failed": "FAIL"}[report.outcome]
            self.outcome.setdefault((check, vehicle), res)
        elif report.when == "teardown" and report.outcome == "failed":
            self.outcome[(check, vehicle)] = "FAIL (teardown)"


def docstrings() -> dict[str, str]:
    """Each check's first docstring sentence, from the modules' source."""
    out = {}
    for mod in MODULES:
        tree = ast.parse((HERE / mod).read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                doc = " ".join((ast.get_docstring(node) or "").split())
                first = doc.split(". ")[0].rstrip(".")
                out[node.name[5:]] = first if len(first) <= 170 else first[:167].rsplit(" ", 1)[0] + " ..."
    return out


def render(col: Collect, wall_s: float) -> str:
    docs = docstrings()
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# Conformance: our vehicle against ArduCopter SITL",
        "",
        "One client-side suite (`tests/conformance/`: pymavlink, and MAVSDK 4.1 where it adds coverage) runs against",
        "real ArduCopter SITL (ArduPilot's firmware, `sitl ardupilot`, the oracle: a check that fails there is a",
        "wrong check) and against `sitl run`. Where ours differs on purpose, `tests/conformance/differences.py`",
        "says why; those checks are expected to fail on ours (xfail strict: once one passes it must leave the list).",
        "",
        f"*Measured by `python -m tests.conformance.table` on {when}, {wall_s:.0f} s wall for both vehicles; "
        "regenerate with the same command.*",
        "",
        "| check | what it asserts | ArduCopter SITL | `sitl run` |",
        "|---|---|---|---|",
    ]
    for check in col.order:
        cells = [col.outcome.get((check, v), "not run") for v in VEHICLES]
        lines.append(f"| `{check}` | {docs.get(check, '')} | {cells[0]} | {cells[1]} |")
    listed = [c for c in col.order if c in DELIBERATE]
    if listed:
        lines += ["", "## Deliberate differences of `sitl run`", ""]
        lines += [f"- `{c}`: {DELIBERATE[c]}" for c in listed]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-o", "--out", default=str(REPO / "docs" / "conformance.md"))
    a = ap.parse_args(argv)
    os.environ.setdefault("MAVLINK20", "1")
    col = Collect()
    t0 = time.monotonic()
    rc = pytest.main(["-q", "-p", "no:cacheprovider", *[str(HERE / m) for m in MODULES]], plugins=[col])
    wall = time.monotonic() - t0
    if not col.outcome:
        sys.stderr.write(f"conformance table: no check ran (pytest exit {rc}); {a.out} left as it was\n")
        return 2
    with replacing(a.out) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(render(col, wall))
    sys.stderr.write(f"conformance table: {a.out} written (pytest exit {int(rc)})\n")
    return int(rc)


if __name__ == "__main__":
    sys.exit(main())
