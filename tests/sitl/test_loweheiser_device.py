"""sitl.loweheiser: our plant's generator as a Loweheiser unit on a serial port (issue 16, the generator part).

Without the firmware: the test plays ArduPilot's driver on the other end of a pseudo-terminal with the MAVLink codec
(LOWEHEISER_GOV_EFI carries the plant's numbers at 5 Hz of plant time; MAV_CMD_LOWEHEISER_SET_STATE is acknowledged
and changes the plant's engine; the same frames give the same bytes).

With the firmware (real ArduCopter SITL on its own physics, ``tests/arducopter.py``): ArduPilot's own
AP_Generator_Loweheiser finds our device, reports our numbers in GENERATOR_STATUS, passes the aux-function 85
commands of a client to our engine, and logs LOEG, EFI and the generator battery monitors (17, 18) with them.
On our plant (the JSON backend, lockstep), with the device attached to the physics server's frames: the driver
holds the engine's state while the vehicle is armed, and a stop asked for in flight reaches it at the disarm.
"""

from __future__ import annotations

import math
import os
import select
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from sitl.loweheiser import (COMPONENT_ID, COOLANT_C, EFI_SUPPLY_V, GOV_EFI_PERIOD_S, SYSTEM_ID,  # noqa: E402
                             LoweheiserDevice, PlantGenset, open_pty)
from sitl.plant import Command, Plant  # noqa: E402

SET_STATE = 10151
DT_S = 0.05                    # the frame period the tests step the plant with (s of plant time)


class Driver:
    """The autopilot's end of the terminal: the MAVLink codec over the slave fd (system 1, component 1)."""

    def __init__(self, path):
        import tty

        from infra.mavlink import dialect
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.mod = dialect.load()
        self.mav = self.mod.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True

    def read(self) -> list:
        out = []
        while True:
            try:
                data = os.read(self.fd, 4096)
            except (BlockingIOError, OSError):
                return out
            out += [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def set_state(self, p2, p3, p4=0.0, p5=0, target=(SYSTEM_ID, COMPONENT_ID)):
        msg = self.mav.command_long_encode(target[0], target[1], SET_STATE, 0, 1, p2, p3, p4, p5, 0, 0)
        os.write(self.fd, msg.pack(self.mav))

    def close(self):
        os.close(self.fd)


@pytest.fixture
def rig():
    master, path = open_pty()
    drv = Driver(path)
    plant = Plant(seed=1)
    cmd = Command(np.zeros(3))                   # hover thrust on the ground: the rotors draw hover power
    dev = LoweheiserDevice(master, PlantGenset(plant, cmd))
    yield plant, cmd, dev, drv
    drv.close()
    os.close(master)


def run(plant, cmd, dev, seconds):
    for _ in range(int(round(seconds / DT_S))):
        plant.step(cmd, DT_S)
        dev.on_frame(plant.t)


def test_gov_efi_carries_the_plant_truth_at_5_hz_of_plant_time(rig):
    plant, cmd, dev, drv = rig
    run(plant, cmd, dev, 20.0)                   # the engine takes the hover load (generating)
    drv.read()
    start = plant.t
    truths = []
    for _ in range(40):                          # 2.0 s of plant time
        plant.step(cmd, DT_S)
        dev.on_frame(plant.t)
        truths.append(plant.state)
    got = drv.read()
    efi = [m for m in got if m.get_type() == "LOWEHEISER_GOV_EFI"]
    hb = [m for m in got if m.get_type() == "HEARTBEAT"]
    # 2.0 s / 0.2 s = 10 messages, 2 heartbeats (1 s), whatever the wall clock did meanwhile
    assert len(efi) == round(2.0 / GOV_EFI_PERIOD_S) and len(hb) == 2
    assert all(m.get_srcSystem() == SYSTEM_ID and m.get_srcComponent() == COMPONENT_ID for m in efi + hb)
    # each message is the plant's truth of the frame it was sent in (float32 on the wire: 1e-6 relative)
    for m, rec in zip(efi, dev.sent[-10:]):
        s = next(s for s in truths if abs(s.time_s - rec["time_s"]) < 1e-9)
        assert m.efi_rpm == pytest.approx(s.engine_rpm, rel=1e-6)
        assert m.volt_batt == pytest.approx(s.bus_voltage_v, rel=1e-6)
        assert m.curr_gen == pytest.approx(s.gen_current_a, rel=1e-6)
        assert m.curr_batt == pytest.approx(s.batt_current_a, rel=1e-6, abs=1e-6)
        assert m.curr_rot == pytest.approx(s.load_power_w / s.bus_voltage_v, rel=1e-6)
        assert m.efi_fuel_flow == pytest.approx(s.fuel_flow_l_h, rel=1e-6)
        assert m.fuel_level == pytest.approx(s.fuel_l, rel=1e-6)
        assert m.efi_fuel_consumed == pytest.approx(s.fuel_used_l, rel=1e-6)
        assert m.throttle == pytest.approx(s.throttle_pct, rel=1e-6) and m.efi_tps == m.throttle
        assert m.efi_clt == COOLANT_C and m.efi_batt == EFI_SUPPLY_V and m.efi_index == 1
        assert math.isnan(m.efi_pw) and math.isnan(m.rectifier_temp)
    # generating: the hover load (> 1 kW) comes mostly from the generator, at a bus voltage of tens of volts
    last = efi[-1]
    assert last.curr_gen > 20.0 and 30.0 < last.volt_batt < 60.0 and last.efi_rpm > 6000.0
    assert last.efi_fuel_flow > 0.3
    assert plant.t - start == pytest.approx(2.0)


def test_same_frames_same_bytes():
    outs = []
    for _ in range(2):
        master, path = open_pty()
        drv = Driver(path)
        plant = Plant(seed=3)
        cmd = Command(np.zeros(3))
        dev = LoweheiserDevice(master, PlantGenset(plant, cmd))
        buf = b""
        for _ in range(60):
            plant.step(cmd, DT_S)
            dev.on_frame(plant.t)
            try:
                buf += os.read(drv.fd, 65536)
            except BlockingIOError:
                pass
        outs.append(buf)
        drv.close()
        os.close(master)
    assert len(outs[0]) > 1000 and outs[0] == outs[1]


def test_set_state_commands_reach_the_engine_and_are_acknowledged(rig):
    plant, cmd, dev, drv = rig
    run(plant, cmd, dev, 2.0)
    assert plant.state.engine_on and dev.last_command is None and cmd.engine == "run"
    # EFI off: the engine stops, the EFI fields go NaN, the speed coasts down to 0
    drv.set_state(0, 0)
    run(plant, cmd, dev, 0.1)
    acks = [m for m in drv.read() if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result, a.target_system, a.target_component) for a in acks] == [(SET_STATE, 0, 1, 1)]
    assert cmd.engine == "stop" and not plant.state.engine_on
    run(plant, cmd, dev, 20.0)
    efi = [m for m in drv.read() if m.get_type() == "LOWEHEISER_GOV_EFI"]
    assert efi[-1].efi_rpm == 0.0 and efi[-1].curr_gen == 0.0
    assert all(math.isnan(getattr(efi[-1], f)) for f in ("efi_clt", "efi_fuel_flow", "efi_batt", "efi_tps"))
    assert efi[-1].curr_batt > 20.0                       # the battery carries the whole load
    fuel_stopped = plant.state.fuel_used_l
    # EFI on, manual throttle with the starter (the driver's start): the plant restarts and idles
    drv.set_state(1, 0, 25.0, 1)
    run(plant, cmd, dev, 3.0)
    assert cmd.engine == "idle" and plant.state.engine_on
    assert plant.state.engine_rpm == pytest.approx(plant.params.engine.idle_rpm, abs=50.0)
    assert plant.state.fuel_used_l > fuel_stopped          # the restart's fuel and the idle
    # governed: the plant's speed schedule takes the hover load
    drv.set_state(1, 1)
    run(plant, cmd, dev, 20.0)
    assert cmd.engine == "run" and plant.state.engine_rpm > plant.params.engine.idle_rpm + 1000.0
    assert plant.state.gen_current_a > 20.0
    # manual throttle above idle: a speed of throttle % of the rated speed (the simulated unit's 0..100 % → 0..8000)
    assert dev.rated_rpm == plant.params.engine.rated_rpm and dev.idle_rpm == plant.params.engine.idle_rpm
    drv.set_state(1, 0, 80.0, 0)
    run(plant, cmd, dev, 6.0)
    want = 0.8 * plant.params.engine.rated_rpm
    assert cmd.engine == "run" and cmd.governor_rpm == pytest.approx(want)
    assert plant.state.engine_rpm == pytest.approx(want, abs=50.0)
    drv.set_state(1, 1)
    run(plant, cmd, dev, 0.1)
    assert cmd.engine == "run" and cmd.governor_rpm is None
    assert [c.engine for c in dev.received] == ["stop", "idle", "run", "run", "run"]
    assert dev.received[1].starter and dev.received[1].throttle_pct == 25.0
    drv.read()
    # a state that is neither 0 nor 1 is denied and changes nothing; a command for another unit is not answered
    drv.set_state(2, 0)
    drv.set_state(0, 0, target=(SYSTEM_ID, COMPONENT_ID + 1))
    run(plant, cmd, dev, 0.2)
    acks = [m for m in drv.read() if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(SET_STATE, 2)]
    assert cmd.engine == "run" and dev.counters.commands_denied == 1 and dev.counters.not_for_us == 1


def test_device_rides_the_json_physics_frames():
    """Attached to the JSON physics server (its frames the clock), the device sends from the frame's state and its
    commands reach the server's engine mode."""
    from sitl.json_physics import JSONPhysics

    master, path = open_pty()
    drv = Driver(path)
    try:
        physics = JSONPhysics(seed=0)
        dev = LoweheiserDevice(master, physics)
        physics.attach(dev)
        states = {}

        class Recorder:
            def on_frame(self, t_s, state):
                states[round(t_s, 9)] = state
        physics.attach(Recorder())
        pwm = [1000] * 16                              # motors off: on the ground, avionics load only
        for k in range(400):                           # 1 s at 400 frames/s
            physics.frame(pwm, 400, k)
        efi = [m for m in drv.read() if m.get_type() == "LOWEHEISER_GOV_EFI"]
        assert len(efi) == 5                           # 1 s / 0.2 s, on the frames' clock
        for m, rec in zip(efi, dev.sent):
            s = states[round(rec["time_s"], 9)]                # the frame it was sent in
            assert m.volt_batt == pytest.approx(s.bus_voltage_v, rel=1e-6)
            assert m.efi_rpm == pytest.approx(s.engine_rpm, rel=1e-6)
            assert m.curr_batt == pytest.approx(s.batt_current_a, rel=1e-6, abs=1e-6)
        assert [round(r["time_s"], 6) for r in dev.sent] == [0.0025, 0.2025, 0.4025, 0.6025, 0.8025]
        drv.set_state(0, 0)
        for k in range(400, 440):
            physics.frame(pwm, 400, k)
        assert physics.engine_mode == "stop" and dev.last_command.engine == "stop"
    finally:
        drv.close()
        os.close(master)


def test_device_opens_a_path_and_sends_nothing_without_a_state(tmp_path):
    master, path = open_pty()
    drv_end = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        dev = LoweheiserDevice(path)               # the constructor opens nothing
        assert dev.fd is None
        dev.on_frame(0.0)                          # no source, no state: a heartbeat only
        assert dev.fd is not None and dev.counters.heartbeats_sent == 1 and dev.counters.gov_efi_sent == 0
        dev.close()
        assert dev.fd is None
    finally:
        os.close(drv_end)
        os.close(master)


# ------------------------------------------------------------------------------------------- real firmware
SPEEDUP = 5
WALL_LIMIT_S = 55.0


class Client:
    """A ground station on UDP 127.0.0.1 (pymavlink): heartbeats, asks for SYSTEM_TIME and GENERATOR_STATUS, sends
    MAV_CMD_DO_AUX_FUNCTION, and keeps the firmware's clock (SYSTEM_TIME.time_boot_ms)."""

    def __init__(self, port):
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.fw_t = None
        self.texts: list[str] = []
        self.status: list = []
        self.acks: list = []
        self.armed = False
        self._hb = 0.0

    def pump(self, wait_s=0.01):
        now = time.monotonic()
        if now - self._hb > 0.5:
            self._hb = now
            self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            for msg_id, us in ((2, 50_000), (373, 200_000)):      # SYSTEM_TIME 20 Hz, GENERATOR_STATUS 5 Hz
                self.conn.mav.command_long_send(1, 1, 511, 0, msg_id, us, 0, 0, 0, 0, 0)
        select.select([self.conn.port], [], [], wait_s)
        while True:
            m = self.conn.recv_msg()
            if m is None:
                return
            t = m.get_type()
            if t == "SYSTEM_TIME":
                self.fw_t = m.time_boot_ms / 1000.0
            elif t == "STATUSTEXT":
                self.texts.append(m.text)
            elif t == "GENERATOR_STATUS":
                self.status.append((self.fw_t, m))
            elif t == "COMMAND_ACK" and m.command == 218:
                self.acks.append(m.result)
            elif t == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                self.armed = bool(m.base_mode & 128)           # MAV_MODE_FLAG_SAFETY_ARMED

    def aux(self, position):
        self.conn.mav.command_long_send(1, 1, 218, 0, 85, position, 0, 0, 0, 0, 0)


def test_arducopter_drives_our_generator_and_logs_our_numbers(tmp_path):
    from pymavlink import DFReader

    from sitl.ardupilot import PARAMS_DIR, ArduPilotSITL
    from tests.arducopter import arducopter_binary, kill_firmware
    from tests.net import free_port

    binary = arducopter_binary()
    master, slave = open_pty()
    plant = Plant(seed=2)
    cmd = Command(np.zeros(3))
    dev = LoweheiserDevice(master, PlantGenset(plant, cmd))
    port = free_port()
    client = Client(port)
    wd = tmp_path / "fw"
    # builtin physics: the firmware flies ArduPilot's hexa; our plant is paced on the firmware's clock as a client
    # sees it (SYSTEM_TIME, 20 Hz), so it lags the firmware by ~0.05-0.1 s (not lockstep: that is the JSON server's)
    sitl = ArduPilotSITL(binary, out=f"udp:127.0.0.1:{port}", generator="loweheiser", speedup=SPEEDUP, workdir=wd,
                         params_files=[PARAMS_DIR / "plant_loweheiser.parm"],
                         serial_devices={5: f"uart:{slave}:115200"})
    assert sitl.serial_devices[5].startswith("uart:")             # ours replaced sim:loweheiser
    wall_end = time.monotonic() + WALL_LIMIT_S
    engine_at: dict[str, tuple] = {}
    cranks = []                       # plant times at which a crank began (each one burns the restart's lump)

    def advance_until(cond, what):
        while not cond():
            assert time.monotonic() < wall_end, f"wall limit waiting for {what}"
            assert sitl.running(), f"the firmware exited waiting for {what}"
            client.pump()
            if client.fw_t is not None:
                while plant.t + DT_S <= client.fw_t:
                    cranking = plant.crank_left_s > 0.0
                    plant.step(cmd, DT_S)
                    if plant.crank_left_s > 0.0 and not cranking:
                        cranks.append(plant.t)
                    dev.on_frame(plant.t)

    def advance_for(seconds, what):
        t_end = (client.fw_t or 0.0) + seconds
        advance_until(lambda: client.fw_t is not None and client.fw_t >= t_end, what)

    try:
        sitl.start()
        advance_until(lambda: client.fw_t is not None, "the firmware's clock")
        # the driver finds us and sends its boot state (STOP: the pilot has asked for nothing yet)
        advance_until(lambda: dev.last_command is not None, "the driver's first command")
        assert dev.last_command.engine == "stop"
        # stopped to a standstill (it coasts ~15 s), so that the driver's start below runs its starter
        advance_until(lambda: plant.state.engine_rpm == 0.0, "the engine to stop")
        advance_until(lambda: "LH: Found Loweheiser Generator" in client.texts, "LH: Found")
        # run (aux 85 high): the driver starts the engine (idle + starter), then governs it
        client.aux(2)
        advance_until(lambda: cmd.engine == "run" and plant.state.gen_current_a > 20.0, "generating")
        engine_at["run"] = (plant.t, plant.state.engine_rpm)
        advance_for(6.0, "GENERATOR_STATUS while generating")
        client.aux(1)                                                # idle
        advance_until(lambda: cmd.engine == "idle", "idle")
        advance_for(8.0, "the idle speed")
        engine_at["idle"] = (plant.t, plant.state.engine_rpm)
        client.aux(0)                                                # stop
        advance_until(lambda: cmd.engine == "stop" and not plant.state.engine_on, "the stop")
        advance_for(1.0, "the log")
        fuel_used_l, restarts = plant.state.fuel_used_l, len(cranks)
    finally:
        log = sitl.stop()
        kill_firmware(wd)
        os.close(master)
    assert client.acks[:3] == [0, 0, 0]                              # the three aux commands accepted
    # the engine modes the driver asked for, repeats dropped: its boot STOP; the start (idle with the starter for 5 s,
    # AP_Generator_Loweheiser::command_generator), then governed; idle; stop
    modes = [c.engine for k, c in enumerate(dev.received) if k == 0 or dev.received[k - 1].engine != c.engine]
    assert modes == ["stop", "idle", "run", "idle", "stop"]
    # the driver ran its starter for the restart (the plant's own restart model stands for it)
    assert any(c.starter and c.engine == "idle" for c in dev.received)
    assert "LH: running starter motor" in client.texts
    assert restarts == 1, cranks                                    # one start from a standstill, one lump
    assert engine_at["run"][1] > plant.params.engine.idle_rpm + 1000.0
    assert engine_at["idle"][1] == pytest.approx(plant.params.engine.idle_rpm, abs=50.0)
    assert dev.counters.commands_denied == 0 and dev.counters.commands > 50

    # GENERATOR_STATUS: our numbers, those of the GOV_EFI we sent (float32 on both wires). The currents come from the
    # driver's last packet; speed and bus voltage from its last update (10 Hz), which may still be the packet before
    # (AP_Generator_Loweheiser: send_generator_status uses packet.* and _rpm/_voltage); the speed is an integer there
    index = {(rec["curr_gen"], rec["curr_batt"]): i for i, rec in enumerate(dev.sent)}
    generating = [m for _, m in client.status if m.load_current > 20.0]
    assert len(generating) >= 10
    for m in generating:
        i = index.get((m.load_current, m.battery_current))
        assert i is not None, f"GENERATOR_STATUS {m} matches no GOV_EFI we sent"
        cands = dev.sent[max(0, i - 1):i + 1]
        assert any(m.bus_voltage == c["volt_batt"] and abs(m.generator_speed - c["efi_rpm"]) <= 1.0 for c in cands), m
        assert m.power_generated == pytest.approx(dev.sent[i]["curr_rot"] * m.bus_voltage, rel=1e-5)

    # the DataFlash log: LOEG and EFI with our values, BAT[1] (monitor 17) and BAT[2] (monitor 18)
    assert log is not None
    rows: dict[str, list] = {}
    r = DFReader.DFReader_binary(str(log))
    while True:
        m = r.recv_match(type=["LOEG", "EFI", "BAT", "MSG"])
        if m is None:
            break
        key = m.get_type() + (str(m.Inst) if m.get_type() == "BAT" else "")
        rows.setdefault(key, []).append(m)
    assert any("LH: Found Loweheiser Generator" in m.Message for m in rows["MSG"])
    sent = {(rec["efi_rpm"], rec["volt_batt"]): rec for rec in dev.sent}
    loeg_on = [m for m in rows["LOEG"] if not math.isnan(m.FF) and m.CG > 20.0]
    assert len(loeg_on) >= 20
    for m in loeg_on:
        rec = sent.get((m.RPM, m.VB))
        assert rec is not None, f"LOEG {m} matches no GOV_EFI we sent"
        assert (m.CG, m.CB, m.FF, m.FC, m.Th, m.CHT) == (rec["curr_gen"], rec["curr_batt"], rec["efi_fuel_flow"],
                                                         rec["efi_fuel_consumed"], rec["throttle"], rec["efi_clt"])
    rpms = {rec["efi_rpm"] for rec in dev.sent}
    efi_run = [m for m in rows["EFI"] if m.Rpm > plant.params.engine.idle_rpm + 1000]
    assert efi_run and all(any(abs(m.Rpm - x) <= 1.0 for x in rpms) for m in efi_run[::25])   # EFI.Rpm integer
    # (healthy at 0 V / 0 A before the driver has seen a packet: AP_Generator_Loweheiser::healthy; those left out)
    bat1 = [m for m in rows["BAT1"] if m.H == 1 and m.Volt > 0.0]
    assert bat1 and all((m.Volt, m.Curr) in {(rec["volt_batt"], rec["curr_batt"]) for rec in dev.sent}
                        for m in bat1[::10])
    # BAT[2]: the fuel burnt as the driver integrates our fuel flow (mL of BATT3_CAPACITY 4000), against our plant's
    # own count over the same packets (LOEG.FC, first to last while the EFI was on) less the restart's lump of fuel
    # (EngineParams.restart_fuel_j / LHV, burnt at once: no flow carries it): within 0.3 mL + 3 % (the driver
    # holds each 5 Hz sample over the interval before it)
    bat2 = [m for m in rows["BAT2"] if m.H == 1]
    fc = [m.FC for m in rows["LOEG"] if not math.isnan(m.FC)]
    p = plant.params
    lump_l = restarts * p.engine.restart_fuel_j / p.fuel.lhv_j_kg / p.fuel.density_kg_l
    burnt_ml = bat2[-1].CurrTot
    want_ml = (fc[-1] - fc[0] - lump_l) * 1000.0
    assert want_ml > 1.0
    # once (in make test, 2026-12-25) 2.73 against 3.27 mL, where 8 runs on a loaded machine since were within
    # 0.04 mL: what the next miss needs to be understood goes with it
    loeg_t = [m.TimeUS * 1e-6 for m in rows["LOEG"]]
    why = dict(fc_first_ml=fc[0] * 1e3, fc_last_ml=fc[-1] * 1e3, cranks_at_s=cranks, loeg=len(loeg_t),
               loeg_with_fc=len(fc), largest_loeg_gaps_s=sorted(np.diff(loeg_t))[-3:],
               packets_sent=len(dev.sent), bat2_first_ml=bat2[0].CurrTot if bat2 else None)
    assert burnt_ml == pytest.approx(want_ml, abs=0.3 + 0.03 * want_ml), why
    assert fc[-1] <= fuel_used_l
    assert bat2[-1].RemPct == math.floor(100.0 * (1.0 - burnt_ml / 4000.0))


def test_lockstep_on_our_plant_the_driver_holds_the_engine_while_armed(tmp_path):
    """ArduCopter on our plant (the JSON backend, lockstep: the frames are both clocks) with our device on SERIAL5:
    the driver's commands reach the server's engine, and, as AP_Generator_Loweheiser::update_runstate says ("don't
    permit transitions while armed"), a stop asked for while armed waits for the disarm."""
    from sitl.ardupilot import HOME, PARAMS_DIR, ArduPilotSITL
    from sitl.json_physics import JSONPhysics, standing_yaw_rad
    from tests.arducopter import arducopter_binary, kill_firmware
    from tests.net import free_port

    binary = arducopter_binary()
    master, slave = open_pty()
    physics = JSONPhysics(seed=0, yaw_rad=standing_yaw_rad(HOME[3]))
    dev = LoweheiserDevice(master, physics)
    physics.attach(dev)
    port = free_port()
    client = Client(port)
    wd = tmp_path / "fw"
    # lockstep: --speedup only caps the pace (a loaded machine runs slower, the same frames)
    sitl = ArduPilotSITL(binary, out=f"udp:127.0.0.1:{port}", generator="loweheiser", speedup=10, workdir=wd,
                         params_files=[PARAMS_DIR / "plant_loweheiser.parm"], physics="plant", plant=physics,
                         serial_devices={5: f"uart:{slave}:115200"})
    wall_end = time.monotonic() + WALL_LIMIT_S

    def until(cond, what):
        while not cond():
            assert time.monotonic() < wall_end, f"wall limit waiting for {what}"
            assert sitl.running(), f"the firmware exited waiting for {what}"
            client.pump()

    def for_s(seconds, what):
        t_end = (client.fw_t or 0.0) + seconds
        until(lambda: client.fw_t is not None and client.fw_t >= t_end, what)

    try:
        sitl.start()
        until(lambda: dev.last_command is not None and physics.state.engine_rpm == 0.0, "the boot stop")
        assert physics.engine_mode == "stop"
        client.aux(2)
        until(lambda: physics.engine_mode == "run", "run")
        until(lambda: any("is using GPS" in t for t in client.texts), "the EKF")
        client.conn.mav.set_mode_send(1, 1, 5)                        # LOITER
        last_try = -10.0
        while not client.armed:                                       # pre-arm clears a little after the GPS
            assert time.monotonic() < wall_end, "wall limit waiting to arm"
            if client.fw_t - last_try > 2.0:
                last_try = client.fw_t
                client.conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            client.pump()
        client.aux(0)                                                 # stop, while armed
        until(lambda: any("to (STOP) from (RUN)" in t for t in client.texts), "the driver's new wish")
        for_s(4.0, "4 s armed")
        assert client.armed and physics.engine_mode == "run" and dev.last_command.engine == "run"
        assert physics.state.engine_rpm > 7000.0
        client.conn.mav.command_long_send(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)     # disarm (forced)
        t_disarm = client.fw_t
        until(lambda: physics.engine_mode == "stop", "the stop after the disarm")
        assert client.fw_t - t_disarm < 2.0                           # the driver's next updates, not a timeout
    finally:
        sitl.stop()
        kill_firmware(wd)
        os.close(master)
    modes = [c.engine for k, c in enumerate(dev.received) if k == 0 or dev.received[k - 1].engine != c.engine]
    assert modes == ["stop", "idle", "run", "stop"]
    assert dev.counters.commands_denied == 0 and dev.counters.write_dropped == 0
