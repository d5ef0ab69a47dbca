"""``ardupilot/scripts/hybrid_battery_setpoint.lua``, the battery setpoint's receiving end on a real ArduPilot vehicle,
run in a real Lua 5.4 interpreter (lupa) against the part of ArduPilot's scripting API it uses (param, Parameter,
mavlink, millis, arming, SRV_Channels, gcs), which is what cannot exist here: the firmware. The frames it receives
are packed by pymavlink's codec exactly as `companion run` sends them (both transports; MAVLink 2 truncates trailing
zero bytes, which the NAMED_VALUE_FLOAT's name exercises) and handed over as ArduPilot's ``mavlink:receive_chan()``
does: the bytes of its C message struct, not the wire frame (an earlier version of the script read the wire layout
and, in real ArduCopter SITL, never took a setpoint; tests/integration/test_companion_ardupilot.py flies it there).
"""

from __future__ import annotations

import math
import os

import pytest

from tests.logpaths import REPO

os.environ.setdefault("MAVLINK20", "1")
lupa = pytest.importorskip("lupa.lua54", reason="lupa (a Lua 5.4 runtime) is in the test extra: pip install -e .[test]")

SCRIPT = REPO / "ardupilot" / "scripts" / "hybrid_battery_setpoint.lua"


class FakeArduPilot:
    """The scripting API calls the script makes, recorded; ``step(ms)`` runs the scheduler for that long."""

    def __init__(self, sysid: int = 1, sysid_name: str = "MAV_SYSID"):
        self.params = {sysid_name: float(sysid)}
        self.prefix: dict[int, str] = {}
        self.rx: list[bytes] = []
        self.registered: set[int] = set()
        self.now_ms = 0
        self.armed = True
        self.pwm: dict[int, int] = {}
        self.texts: list[tuple[int, str]] = []
        self.named: list[tuple[str, float]] = []
        self.lua = lupa.LuaRuntime(unpack_returned_tuples=True, encoding=None)
        api = self

        class Param:
            def add_table(self, key, prefix, n):
                api.prefix[int(key)] = prefix.decode()
                return True

            def add_param(self, key, idx, name, default):
                api.params.setdefault(api.prefix[int(key)] + name.decode(), float(default))
                return True

            def get(self, name):          # nil (None) for a name the firmware does not have
                return api.params.get(name.decode())

        class Mavlink:
            def init(self, n_ids, depth):
                return True

            def register_rx_msgid(self, msgid):
                api.registered.add(int(msgid))
                return True

            def receive_chan(self):
                if not api.rx:
                    return None
                return api.rx.pop(0), 0, api.now_ms

        class Millis:
            def __init__(self, v):
                self.v = v

            def toint(self):
                return self.v

        class Arming:
            def is_armed(self):
                return api.armed

        class Servo:
            def set_output_pwm(self, fn, pwm):
                api.pwm[int(fn)] = int(pwm)

        class Gcs:
            def send_text(self, severity, text):
                api.texts.append((int(severity), text.decode()))

            def send_named_float(self, name, value):
                api.named.append((name.decode(), float(value)))

        class ParamHandle:
            def __init__(self, name):
                self.name = name.decode()

            def get(self):
                return api.params[self.name]

        g = self.lua.globals()
        g.param, g.mavlink, g.arming, g.SRV_Channels, g.gcs = Param(), Mavlink(), Arming(), Servo(), Gcs()
        g.millis = lambda: Millis(api.now_ms)
        g.Parameter = ParamHandle
        self.fn, self.delay = self.lua.execute(SCRIPT.read_bytes())

    def step(self, ms: int) -> None:
        end = self.now_ms + ms
        while self.now_ms + self.delay <= end:
            self.now_ms += self.delay
            self.fn, self.delay = self.fn()
        self.now_ms = end

    @property
    def out(self) -> int:
        return self.pwm[int(self.params["HBS_SRV_FN"])]


@pytest.fixture()
def mav():
    from infra.mavlink import dialect
    mod = dialect.load()
    return mod, mod.MAVLink(None, srcSystem=255, srcComponent=190)


MESSAGE_STRUCT_BYTES = 291   # sizeof(mavlink_message_t): 2 + 7 + 3 + 33 * 8 (payload64) + 2 + 13


def as_received(wire: bytes) -> bytes:
    """A MAVLink 2 frame as ArduPilot's ``mavlink:receive_chan()`` gives it to a script: the bytes of its
    ``mavlink_message_t`` (AP_Scripting's lua_bindings.cpp pushes the struct): the checksum (uint16, little-endian),
    the header from the magic byte to the 24-bit message id, the payload, then the rest of the struct, filled with
    0xAA here: the script must read no further than the header's length (what lies there is not its payload)."""
    assert wire[0] == 0xFD
    n = wire[1]
    header, payload, ck = wire[:10], wire[10:10 + n], wire[10 + n:12 + n]
    body = ck + header + payload
    return body + b"\xaa" * (MESSAGE_STRUCT_BYTES - len(body))


def dialect_frame(mav, power_w, target=(1, 1)) -> bytes:
    mod, m = mav
    return as_received(m.hybrid_battery_setpoint_encode(target[0], target[1], power_w).pack(m))


def named_frame(mav, value, name=b"HBS_SETP") -> bytes:
    mod, m = mav
    return as_received(m.named_value_float_encode(1234, name, value).pack(m))


def test_setpoints_map_onto_the_converter_output_and_nan_is_passive(mav):
    ap = FakeArduPilot()
    assert ap.registered == {42200, 251}
    ap.step(40)
    assert ap.out == 1000                                    # nothing received yet: passive
    for power_w, pwm in ((500.0, 1600), (-1000.0, 1300), (2000.0, 1900), (9e3, 1900), (-9e3, 1100), (0.0, 1500)):
        ap.rx.append(dialect_frame(mav, power_w))
        ap.step(40)
        assert ap.out == pwm, power_w                        # HBS_PWR_MIN..MAX onto HBS_PWM_MIN..MAX, clamped
    ap.rx.append(dialect_frame(mav, math.nan))
    ap.step(40)
    assert ap.out == 1000                                    # NaN: back to the passive bus


def test_the_named_value_transport_stock_firmware_carries(mav):
    ap = FakeArduPilot()
    frame = named_frame(mav, -1000.0)
    assert frame[3] < 18                                      # MAVLink 2 truncated the name's trailing zeros (len)
    ap.rx.append(frame)
    ap.step(40)
    assert ap.out == 1300
    ap.rx.append(named_frame(mav, 700.0, name=b"OTHER"))     # another named value: not a setpoint
    ap.step(40)
    assert ap.out == 1300
    ap.rx.append(named_frame(mav, math.nan))
    ap.step(40)
    assert ap.out == 1000


@pytest.mark.parametrize("sysid_name", ["MAV_SYSID", "SYSID_THISMAV"])   # ArduPilot 4.7's name, and the older one
def test_setpoints_for_another_vehicle_or_from_another_system_are_ignored(mav, sysid_name):
    ap = FakeArduPilot(sysid=1, sysid_name=sysid_name)
    ap.rx.append(dialect_frame(mav, 500.0))
    ap.step(40)
    ap.rx.append(dialect_frame(mav, -1500.0, target=(2, 1)))   # addressed to system 2
    ap.rx.append(dialect_frame(mav, -1500.0, target=(1, 50)))  # to another component of ours
    ap.step(40)
    assert ap.out == 1600
    ap.params["HBS_SRC_SYS"] = 254.0                           # only the companion at system 254 may command
    ap.rx.append(dialect_frame(mav, -1500.0))                  # ours comes from 255
    ap.step(40)
    assert ap.out == 1600
    ap.params[sysid_name] = 2.0                                # this vehicle is now system 2: ours to 1 ignored
    ap.params["HBS_SRC_SYS"] = 0.0
    ap.rx.append(dialect_frame(mav, 0.0))
    ap.step(40)
    assert ap.out == 1600
    ap.rx.append(dialect_frame(mav, 0.0, target=(2, 1)))
    ap.step(40)
    assert ap.out == 1500


def test_silence_disarming_and_disable_make_it_passive(mav):
    ap = FakeArduPilot()
    ap.rx.append(dialect_frame(mav, 500.0))
    ap.step(900)
    assert ap.out == 1600 and ap.texts == []                   # 900 ms of silence: still inside HBS_TIMEOUT
    ap.step(200)
    assert ap.out == 1000                                      # over 1000 ms: the companion is gone
    assert ap.texts == [(4, "HBS: no battery setpoint, converter passive")]
    ap.step(2000)
    assert len(ap.texts) == 1                                  # said once
    ap.rx.append(dialect_frame(mav, -500.0))
    ap.step(40)
    assert ap.out == 1400 and ap.texts[-1] == (6, "HBS: battery setpoints again")
    ap.armed = False
    ap.step(40)
    assert ap.out == 1000                                      # disarmed: never regulate
    ap.armed = True
    ap.rx.append(dialect_frame(mav, -500.0))
    ap.step(40)
    assert ap.out == 1400
    ap.params["HBS_ENABLE"] = 0.0
    ap.step(40)
    assert ap.out == 1000


def test_the_applied_setpoint_is_reported_at_2_hz(mav):
    ap = FakeArduPilot()
    for _ in range(20):                                                     # the companion's 10 Hz
        ap.rx.append(dialect_frame(mav, 250.0))
        ap.step(100)
    reports = [v for n, v in ap.named if n == "HBS_W"]
    assert len(reports) == 4 and reports == pytest.approx([250.0] * 4)      # every 500 ms, as applied
    ap.rx.append(dialect_frame(mav, math.nan))
    ap.step(500)
    assert math.isnan(ap.named[-1][1])                                      # passive: NaN


def test_the_generator_setpoint_drives_its_own_output_while_the_converter_is_active(mav):
    ap = FakeArduPilot()
    gen_out = lambda: ap.pwm[int(ap.params["HBS_GSRV_FN"])]     # noqa: E731
    ap.rx.append(named_frame(mav, 1500.0, name=b"HBS_GEN"))
    ap.step(40)
    assert gen_out() == 1000                                 # no battery setpoint yet: the converter is passive
    ap.rx.append(named_frame(mav, 100.0))
    ap.step(40)
    assert ap.out == 1520 and gen_out() == 1400              # 0..HBS_GEN_MAX (4000 W) onto 1100..1900 us
    for power_w, pwm in ((0.0, 1100), (4000.0, 1900), (9e3, 1900), (-50.0, 1100)):
        ap.rx.append(named_frame(mav, power_w, name=b"HBS_GEN"))
        ap.step(40)
        assert gen_out() == pwm, power_w
    ap.rx.append(named_frame(mav, math.nan, name=b"HBS_GEN"))
    ap.step(40)
    assert gen_out() == 1000 and ap.out == 1520              # NaN: none; the battery setpoint stays
    ap.rx.append(named_frame(mav, 2000.0, name=b"HBS_GEN"))
    ap.step(40)
    ap.armed = False
    ap.step(40)
    assert gen_out() == 1000 and ap.out == 1000              # disarmed: both passive
    ap.armed = True
    ap.rx.append(named_frame(mav, 100.0))
    ap.step(40)
    assert gen_out() == 1500                                 # 2000 W held while disarmed, applied again armed
    ap.step(1200)
    assert gen_out() == 1000 and ap.out == 1000              # silence past HBS_TIMEOUT: both lapse
