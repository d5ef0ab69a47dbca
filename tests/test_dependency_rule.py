"""DESIGN.md's dependency rule: importing the model pulls in no I/O stack."""

import subprocess
import sys

from tests.logpaths import REPO

FORBIDDEN = ["pymavlink", "mavsdk", "rerun", "pandas", "dask", "pyarrow", "matplotlib"]


def test_sitl_model_imports_no_io_stack():
    code = ("import sys, sitl.model, sitl.model.airframe, sitl.model.constants; "
            f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"sitl.model imported {out.stdout.strip()}"


def test_sitl_dataflash_writer_is_numpy_only():
    code = (f"import sys, sitl.dataflash; bad = [m for m in {FORBIDDEN!r} if m in sys.modules]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "", out.stdout + out.stderr
