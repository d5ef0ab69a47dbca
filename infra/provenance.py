"""Which code made an output: a digest of the project's sources, so a resumable run (fleets of logs, evaluation
sweeps) redoes whatever other code produced, whatever the version number says."""

from __future__ import annotations

import glob
import hashlib
import os

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_BUILD: dict[tuple, str] = {}


def tool_build(*packages: str) -> str:
    """A 16-hex-digit digest of the ``.py`` sources under ``packages`` (folders relative to the repository, e.g.
    ``"logtools"`` or ``"sitl/model"``), computed once per process and set of packages."""
    if not packages:
        raise ValueError("tool_build needs at least one package")
    if packages not in _BUILD:
        h = hashlib.sha256()
        for pkg in packages:
            for p in sorted(glob.glob(os.path.join(_REPO, pkg, "**", "*.py"), recursive=True)):
                h.update(os.path.relpath(p, _REPO).encode())
                with open(p, "rb") as f:
                    h.update(f.read())
        _BUILD[packages] = h.hexdigest()[:16]
    return _BUILD[packages]
