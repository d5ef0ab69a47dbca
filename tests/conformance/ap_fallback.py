"""TEMPORARY stand-in for sitl.ardupilot.ArduPilotSITL (the lead's launcher) while it is not committed: starts the
real binary with --serial0 udpclient:127.0.0.1:PORT and the generator's serial device. It binds 0.0.0.0, so it is
only run inside its own network namespace (`unshare -n`) during development. Removed once sitl.ardupilot lands."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import tempfile

HOME = "-35.363261,149.165230,584,353"


class ArduPilotSITL:
    def __init__(self, binary, out, generator="loweheiser", mission=None, speedup=5.0, workdir=None, params=None,
                 params_files=(), instance=0):
        self.binary = pathlib.Path(binary)
        self.out = out
        self.generator = generator
        self.speedup = speedup
        self.params = dict(params or {})
        self.proc = None
        self.work = pathlib.Path(workdir or tempfile.mkdtemp(prefix="conf_ap_", dir="/tmp"))

    def start(self):
        pdir = self.binary.parent / "params"
        files = [pdir / n for n in ("copter.parm", "copter-hexa.parm", "common.parm")]
        serial = []
        if self.generator == "loweheiser":
            files.append(pdir / "hybrid_loweheiser.parm")
            serial = ["--serial5", "sim:loweheiser"]
        extra = self.work / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in self.params.items()))
        files.append(extra)
        host_port = self.out.split(":", 1)[1]
        cmd = [str(self.binary), "--model", "hexa", "--speedup", str(self.speedup), "-I0", "-w", "--home", HOME,
               "--defaults", ",".join(map(str, files)), "--serial0", f"udpclient:{host_port}", *serial]
        self.log = open(self.work / "firmware.out", "w")
        self.proc = subprocess.Popen(cmd, cwd=self.work, stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self.log.close()
        logs = sorted((self.work / "logs").glob("*.BIN"))
        return logs[-1] if logs else None
