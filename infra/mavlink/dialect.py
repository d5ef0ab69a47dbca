"""The ``hybrid_uav`` MAVLink dialect: ardupilotmega plus ``HYBRID_BATTERY_SETPOINT``.

:func:`load` generates the Python module from ``hybrid_uav.xml`` with pymavlink's mavgen the first time it is needed
and caches it under ``$XDG_CACHE_HOME/hybrid-uav/dialects/<hash>/`` (the hash covers the XML and the pymavlink
version, so an edited XML or a new pymavlink regenerates it). Generation writes to a temporary folder and renames it
into place, so concurrent first uses never see a half-written module. Nothing happens at import.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import pathlib
import shutil
import sys
import tempfile
from types import ModuleType

XML_PATH = pathlib.Path(__file__).with_name("hybrid_uav.xml")
MODULE_NAME = "hybrid_uav"
#: The battery setpoint as stock ArduPilot firmware can carry it: a NAMED_VALUE_FLOAT of this name (W; NaN =
#: passive), read by ``ardupilot/scripts/hybrid_battery_setpoint.lua``; HYBRID_BATTERY_SETPOINT needs this dialect.
BATTERY_SETPOINT_NAME = "HBS_SETP"
#: The generator power the DC-DC holds (W at the bus; NaN = none: the battery setpoint rules), NAMED_VALUE_FLOAT of
#: this name: the converter then sets the battery's power at its own rate so that the generator delivers it
#: (sitl.plant.Command.gen_power_setpoint_w); read by the same script and by our vehicle.
GENERATOR_SETPOINT_NAME = "HBS_GEN"
_loaded: ModuleType | None = None


def _cache_root() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "hybrid-uav" / "dialects"


def _key() -> str:
    import pymavlink

    h = hashlib.sha256(XML_PATH.read_bytes())
    h.update(str(getattr(pymavlink, "__version__", "")).encode())
    h.update(str(pathlib.Path(pymavlink.__file__).parent).encode())
    return h.hexdigest()[:16]


def generate(dest_dir: pathlib.Path) -> pathlib.Path:
    """Generate ``hybrid_uav.py`` into ``dest_dir`` (created atomically); return the module path."""
    import pymavlink
    from pymavlink.generator import mavgen

    dest_dir = pathlib.Path(dest_dir)
    target = dest_dir / f"{MODULE_NAME}.py"
    if target.exists():
        return target
    dest_dir.parent.mkdir(parents=True, exist_ok=True)
    work = pathlib.Path(tempfile.mkdtemp(prefix=".gen-", dir=dest_dir.parent))
    try:
        # mavgen resolves <include> relative to the XML, so the XML sits next to pymavlink's own definitions.
        defs = pathlib.Path(pymavlink.__file__).parent / "dialects" / "v20"
        xml_dir = work / "xml"
        xml_dir.mkdir()
        for xml in defs.glob("*.xml"):
            shutil.copy(xml, xml_dir / xml.name)
        shutil.copy(XML_PATH, xml_dir / XML_PATH.name)
        out_dir = work / "out"
        out_dir.mkdir()
        opts = mavgen.Opts(str(out_dir / MODULE_NAME), wire_protocol="2.0", language="Python3", validate=False)
        with contextlib.redirect_stdout(io.StringIO()):  # mavgen narrates every file it parses
            ok = mavgen.mavgen(opts, [str(xml_dir / XML_PATH.name)])
        if not ok or not (out_dir / f"{MODULE_NAME}.py").exists():
            raise RuntimeError("mavgen failed on hybrid_uav.xml")
        try:
            os.rename(out_dir, dest_dir)
        except OSError:
            if not target.exists():  # someone else won the race only if the module is there
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return target


def load() -> ModuleType:
    """Return the generated ``hybrid_uav`` dialect module (generating it on first use)."""
    global _loaded
    if _loaded is not None:
        return _loaded
    os.environ.setdefault("MAVLINK20", "1")
    path = generate(_cache_root() / _key())
    spec = importlib.util.spec_from_file_location(f"hybrid_uav_dialect_{MODULE_NAME}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    _loaded = module
    return module
