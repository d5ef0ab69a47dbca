"""MAVLink 2 signing on the simulated vehicle, as ArduPilot with a key set, over real UDP on 127.0.0.1.

The vehicle runs in a thread (real time x 5) with three outs, one per client: ``good`` has the key, ``nokey`` signs
nothing, ``wrong`` signs with another key and impersonates ``good`` (same system, component and link id, timestamps an
hour ahead, so a checker that records the timestamp before the signature would lock ``good`` out). Every wait is
bounded; the vehicle thread has a wall-clock timeout.
"""

from __future__ import annotations

import hashlib
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from infra.mavlink import dialect  # noqa: E402
from sitl.cli import main  # noqa: E402
from infra.mavlink.signing import load_signing_key, signing_timestamp_now  # noqa: E402
from sitl.mavlink_vehicle import Clock, MavlinkVehicle  # noqa: E402
from sitl.vehicle import Vehicle  # noqa: E402
from tests.logpaths import REPO  # noqa: E402
from tests.sitl import fake_plant  # noqa: E402

KEY = hashlib.sha256(b"hybrid-uav test key").digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()
GCS = (255, 190)
LINK_ID = 3
M = mavutil.mavlink
MODE_GUIDED = 4
NO_ACK_WAIT_S = 1.0


from tests.net import free_port  # noqa: E402


def signature_ok(frame: bytes, key: bytes) -> bool:
    """Check a signed MAVLink 2 frame independently of pymavlink: sha256(key + frame[:-6])[:6] == frame[-6:]."""
    return hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def wait(conn, mtype, cond=lambda m: True, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type=mtype, blocking=True, timeout=min(0.1, max(end - time.monotonic(), 0.01)))
        if m is not None and cond(m):
            return m
    return None


def drain(conn) -> None:
    """Read what is waiting: a client left unread for a second has a full socket buffer, and the kernel would drop
    the very reply we are about to wait for."""
    end = time.monotonic() + 1.0
    while conn.recv_msg() is not None and time.monotonic() < end:
        pass


class SignedSim:
    def __init__(self, key=KEY, speed=5.0):
        self.names = ("good", "nokey", "wrong")
        self.ports = {n: free_port() for n in self.names}
        self.c = {n: mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.ports[n]}", source_system=GCS[0],
                                                source_component=GCS[1]) for n in self.names}
        self.c["good"].setup_signing(KEY, sign_outgoing=True, link_id=LINK_ID)
        self.vehicle = Vehicle(fake_plant.Plant())
        self.ep = MavlinkVehicle(self.vehicle, [("127.0.0.1", self.ports[n]) for n in self.names], Clock(speed=speed),
                                 signing_key=key)
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            self.ep.run(wall_timeout_s=20.0)
        except BaseException as exc:  # noqa: BLE001 - re-raised in __exit__
            self.error = exc

    def __enter__(self):
        self.ep.open()
        self.thread.start()
        for n in self.names:  # udpin learns where to reply from the first datagram
            assert self.c[n].wait_heartbeat(timeout=5) is not None, f"{n}: no heartbeat from the vehicle"
        # only now: the wrong key would make the heartbeat above unreadable
        self.c["wrong"].setup_signing(WRONG_KEY, sign_outgoing=True, link_id=LINK_ID,
                                      allow_unsigned_callback=lambda mav, msg_id: True,
                                      initial_timestamp=signing_timestamp_now() + 3600 * 100_000)
        return self

    def __exit__(self, *exc):
        self.ep.stop()
        self.thread.join(5)
        self.ep.close()
        for conn in self.c.values():
            conn.close()
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error

    def command(self, who, cmd, *params, timeout=3.0, **kw):
        p = list(params) + [0.0] * (7 - len(params))
        drain(self.c[who])
        self.c[who].mav.command_long_send(1, 1, cmd, 0, *p, **kw)
        return wait(self.c[who], "COMMAND_ACK", lambda m: m.command == cmd, timeout)

    def rejected(self):
        return {k: self.ep.counters.get(k, 0) for k in ("unsigned", "bad_signature", "bad_timestamp")}


# --------------------------------------------------------------------------------------------------- (a)
def test_client_with_the_key_reads_signed_heartbeat_and_commands_the_vehicle():
    with SignedSim() as sim:
        good = sim.c["good"]
        hb = wait(good, "HEARTBEAT")
        assert hb is not None and hb._signed and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert good.mav.signing.goodsig_count > 0
        ack = sim.command("good", M.MAV_CMD_DO_SET_MODE, 1, MODE_GUIDED)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and ack._signed
        ack = sim.command("good", M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        hb = wait(good, "HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb is not None and hb.custom_mode == MODE_GUIDED
        # SET_MODE (the message) works too, and is acked with command = 11
        drain(good)
        good.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5)  # LOITER
        ack = wait(good, "COMMAND_ACK", lambda m: m.command == 11)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and sim.vehicle.mode == "LOITER"
        assert sim.rejected() == {"unsigned": 0, "bad_signature": 0, "bad_timestamp": 0}
        assert good.mav.signing.badsig_count == 0


# --------------------------------------------------------------------------------------------------- (b)
def test_unsigned_client_is_ignored_but_radio_status_passes():
    with SignedSim() as sim:
        nokey = sim.c["nokey"]
        mode0 = sim.vehicle.mode
        nokey.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_GUIDED)
        nokey.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MODE_GUIDED, 0, 0, 0, 0, 0)
        nokey.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        nokey.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0,
                                    force_mavlink1=True)  # MAVLink 1 cannot be signed at all
        assert wait(nokey, "COMMAND_ACK", timeout=NO_ACK_WAIT_S) is None
        assert sim.vehicle.mode == mode0 and not sim.vehicle.armed
        assert sim.rejected()["unsigned"] == 4
        hb = wait(sim.c["good"], "HEARTBEAT")
        assert hb is not None and hb.custom_mode == sim.vehicle.mode_number and not hb.base_mode & 128
        # RADIO_STATUS is the one message ArduPilot takes unsigned: it gets through (and is ignored as unhandled)
        ignored = sim.ep.counters.get("ignored", 0)
        nokey.mav.radio_status_send(200, 190, 90, 10, 20, 0, 0)
        end = time.monotonic() + 2
        while sim.ep.counters.get("ignored", 0) == ignored and time.monotonic() < end:
            time.sleep(0.02)
        assert sim.ep.counters.get("ignored", 0) == ignored + 1
        assert sim.rejected()["unsigned"] == 4
        # and the vehicle still obeys the client with the key
        ack = sim.command("good", M.MAV_CMD_DO_SET_MODE, 1, MODE_GUIDED)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


# --------------------------------------------------------------------------------------------------- (c)
def test_wrong_key_impersonator_is_ignored_and_cannot_lock_out_the_real_client():
    with SignedSim() as sim:
        wrong = sim.c["wrong"]
        wrong.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_GUIDED)
        wrong.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MODE_GUIDED, 0, 0, 0, 0, 0)
        wrong.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert wait(wrong, "COMMAND_ACK", timeout=NO_ACK_WAIT_S) is None
        assert sim.vehicle.mode == "STABILIZE" and not sim.vehicle.armed
        assert sim.rejected() == {"unsigned": 0, "bad_signature": 3, "bad_timestamp": 0}
        # Same (link id, system, component) stream, timestamps an hour ahead: had the forgeries' timestamps been
        # recorded, every genuine packet now would look like a replay.
        ack = sim.command("good", M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and sim.vehicle.armed


def test_replayed_signed_packet_is_dropped():
    with SignedSim() as sim:
        enc = dialect.load().MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        enc.signing.secret_key, enc.signing.sign_outgoing = KEY, True
        enc.signing.link_id, enc.signing.timestamp = 7, signing_timestamp_now()
        frame = enc.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MODE_GUIDED, 0, 0, 0, 0, 0).pack(enc)
        assert frame[2] & 1 and signature_ok(frame, KEY)
        vehicle_addr = sim.ep.links[0].sock.getsockname()  # the "good" out: its acks go to the good client
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            drain(sim.c["good"])
            raw.sendto(frame, vehicle_addr)
            ack = wait(sim.c["good"], "COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            sim.command("good", M.MAV_CMD_DO_SET_MODE, 1, 5)  # LOITER, so a replay acted on would show
            assert sim.vehicle.mode == "LOITER"
            drain(sim.c["good"])
            raw.sendto(frame, vehicle_addr)
            assert wait(sim.c["good"], "COMMAND_ACK", timeout=NO_ACK_WAIT_S) is None
        assert sim.vehicle.mode == "LOITER"
        assert sim.rejected() == {"unsigned": 0, "bad_signature": 0, "bad_timestamp": 1}


# --------------------------------------------------------------------------------------------------- (d)
def test_every_outgoing_packet_is_signed_and_verifies_with_the_key():
    with SignedSim() as sim:
        frames = []
        end = time.monotonic() + 3
        while len(frames) < 60 and time.monotonic() < end:
            m = sim.c["nokey"].recv_msg()   # no key here: pymavlink does not filter, we check each one ourselves
            if m is None:
                time.sleep(0.01)
                continue
            frames.append((m.get_type(), bytes(m.get_msgbuf())))
        assert len(frames) >= 60
        types = {t for t, _ in frames}
        assert {"HEARTBEAT", "ATTITUDE", "GENERATOR_STATUS"} <= types, types
        stamps = []
        for t, f in frames:
            assert f[0] == 0xFD and f[2] & M.MAVLINK_IFLAG_SIGNED, t
            assert signature_ok(f, KEY), t
            assert not signature_ok(f, WRONG_KEY), t
            assert f[-13] == 0  # link id
            stamps.append(int.from_bytes(f[-12:-6], "little"))
        assert all(b > a for a, b in zip(stamps, stamps[1:]))  # strictly increasing: never a replay
        assert abs(stamps[-1] - signing_timestamp_now()) < 60 * 100_000  # about wall-clock time
        # pymavlink with the key agrees; with a wrong key it refuses
        mod = dialect.load()
        for key, want in ((KEY, True), (WRONG_KEY, False)):
            p = mod.MAVLink(None)
            p.robust_parsing = True
            p.signing.secret_key = key
            got = [p.parse_char(f) for _, f in frames[:10]]
            assert all((m.get_type() != "BAD_DATA") == want for m in got), key


def test_without_a_key_nothing_changes():
    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS[0], source_component=GCS[1])
    ep = MavlinkVehicle(Vehicle(fake_plant.Plant()), [("127.0.0.1", port)], Clock(speed=5.0))
    th = threading.Thread(target=ep.run, kwargs={"wall_timeout_s": 10.0}, daemon=True)
    try:
        th.start()
        hb = gcs.wait_heartbeat(timeout=5)
        assert hb is not None and not bytes(hb.get_msgbuf())[2] & 1 and ep.signing is None
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MODE_GUIDED, 0, 0, 0, 0, 0)
        ack = wait(gcs, "COMMAND_ACK")
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert "unsigned" not in ep.counters
    finally:
        ep.stop()
        th.join(5)
        ep.close()
        gcs.close()
    assert not th.is_alive()


# --------------------------------------------------------------------------------------------------- (e)
def test_key_file_formats(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexf = tmp_path / "hex.key"
    hexf.write_text("  " + KEY.hex().upper() + "\n")
    assert load_signing_key(raw) == KEY and load_signing_key(hexf) == KEY
    # a raw key that happens to contain newlines / spaces is still 32 raw bytes
    odd = b"\n" * 16 + b" " * 15 + b"x"
    (tmp_path / "odd.key").write_bytes(odd)
    assert load_signing_key(tmp_path / "odd.key") == odd
    with pytest.raises(ValueError):
        MavlinkVehicle(Vehicle(fake_plant.Plant()), [], signing_key=b"short")
    with pytest.raises(ValueError):
        MavlinkVehicle(Vehicle(fake_plant.Plant()), [], signing_key=bytes(32))


def test_bad_key_file_exits_2_with_one_line(tmp_path, capsys):
    bad = {
        "short.key": b"abc",
        "long.key": KEY + b"!",
        "nonhex.key": b"g" * 64 + b"\n",
        "hex63.key": KEY.hex()[:63].encode(),
        "zero.key": b"00" * 32,
        "empty.key": b"",
    }
    paths = []
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
        paths.append(tmp_path / name)
    paths += [tmp_path / "missing.key", tmp_path]
    for p in paths:
        assert main(["run", "--signing-key", str(p), "--speed", "max", "--duration", "1",
                     "--out", f"udp:127.0.0.1:{free_port()}"]) == 2, p
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("sitl: --signing-key ") and str(p) in err, err
    # and as a process: exit 2, one line, no traceback
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--signing-key", str(tmp_path / "short.key")],
                         cwd=REPO, capture_output=True, text=True, timeout=20)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    assert "short.key" in out.stderr and "32 raw bytes or 64 hex digits" in out.stderr


def test_cli_with_a_key_signs_and_reports_rejections(tmp_path):
    keyf = tmp_path / "k.hex"
    keyf.write_text(KEY.hex() + "\n")
    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS[0], source_component=GCS[1])
    gcs.setup_signing(KEY, sign_outgoing=True)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--plant", "tests.sitl.fake_plant:Plant",
                                 "--signing-key", str(keyf), "--speed", "10", "--duration", "35",
                                 "--out", f"udp:127.0.0.1:{port}", "--wall-timeout", "8"],
                                cwd=REPO, stderr=subprocess.PIPE, text=True)
        try:
            hb = gcs.wait_heartbeat(timeout=8)
            assert hb is not None and hb._signed
            drain(gcs)
            gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, MODE_GUIDED, 0, 0, 0, 0, 0)
            ack = wait(gcs, "COMMAND_ACK")
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and ack._signed
            gcs.disable_signing()
            gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            assert wait(gcs, "COMMAND_ACK", timeout=NO_ACK_WAIT_S) is None
            _, err = proc.communicate(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        assert proc.returncode == 0, err
        assert "mode GUIDED" in err and "'unsigned': 1" in err, err
    finally:
        gcs.close()
