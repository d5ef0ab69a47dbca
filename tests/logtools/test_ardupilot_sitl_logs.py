"""The hybrid channels of real ArduCopter logs: the SITL fixtures of tests/data/ardupilot/ (written by the firmware
itself, ArduCopter 4.7.0-dev 2598e9d4; see the README there), channel for channel against pymavlink's decode of the
same fields, with the unit each field is really in, and the fuel bookkeeping the dataset derives from them.

The fixtures are committed; the maker script (make_fixtures.py) is run by hand, never here.
"""

from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest

import logtools
from logtools.pipeline import extract
from logtools.readers.dataflash import DataFlashLog
from tests.logpaths import REPO
from tests.logtools.test_dataflash_vs_pymavlink import assert_same_records
from tests.pymavlink_ref import pymavlink_records

FIXTURES = REPO / "tests" / "data" / "ardupilot"
NAMES = ["loweheiser", "richenpower", "ie24", "fuel_level"]
TANK_L = 10.0  # BATT3_CAPACITY 10000 mL in loweheiser.bin (hybrid_loweheiser.parm)


def fixture(name: str):
    p = FIXTURES / f"{name}.bin"
    if not p.exists():
        pytest.skip(f"{p} missing: it is committed with the repository (tests/data/ardupilot/README.md)")
    return p


_REF: dict[str, dict] = {}


def ref(name: str) -> dict:
    """pymavlink's records of a fixture: {type: {field: array}}, BAT split by instance as 'BAT[i]'."""
    if name not in _REF:
        rows: dict[str, list[dict]] = {}
        for typ, d in pymavlink_records(fixture(name)):
            key = f"BAT[{d['Inst']}]" if typ == "BAT" else typ
            rows.setdefault(key, []).append(d)
        _REF[name] = {k: {f: np.array([r[f] for r in v]) for f in v[0] if f != "mavpackettype"}
                      for k, v in rows.items()}
        _REF[name]["PARM"] = {n: v for n, v in zip(_REF[name]["PARM"]["Name"], _REF[name]["PARM"]["Value"])}
    return _REF[name]


_EX: dict[str, object] = {}


def channels(name: str):
    if name not in _EX:
        ex = extract(fixture(name))
        # pipeline.extract returns (extraction, session index) at cfa0a3b, against its docstring: take either.
        _EX[name] = ex[0] if isinstance(ex, tuple) else ex
    return _EX[name]


def series(name: str, column: str):
    ex = channels(name)
    assert column in ex.series, f"{name}: {column} not extracted (has {sorted(ex.series)})"
    return ex.series[column]


def assert_series(name, column, msg, values, source, exact=True):
    """Our channel equals ``values`` computed from pymavlink's ``msg`` records, at the same sample times; NaN where
    ``values`` is NaN (a monitor logged unhealthy)."""
    s = series(name, column)
    r = ref(name)[msg]
    assert s.source == source
    np.testing.assert_array_equal(s.time_s, r["TimeUS"] * 1e-6)  # the same float64 product both sides
    want = np.asarray(values, np.float64)
    np.testing.assert_array_equal(np.isnan(s.values), np.isnan(want))
    if exact:
        np.testing.assert_array_equal(s.values, want)
    else:
        # One float32 -> float64 product or quotient computed in another order: a few ulp of float64.
        np.testing.assert_allclose(s.values, want, rtol=1e-12, atol=1e-12)


def healthy(name, inst):
    return ref(name)[f"BAT[{inst}]"]["H"] != 0


def masked(name, inst, values):
    return np.where(healthy(name, inst), values, np.nan)


# --- the files are the ones the README describes


def readme_sha256() -> dict[str, str]:
    text = (FIXTURES / "README.md").read_text()
    return {m.group(1): m.group(2) for m in re.finditer(r"^\| `([\w.]+\.bin)` \|.*\| `([0-9a-f]{64})` \|$", text,
                                                        re.M)}


@pytest.mark.parametrize("name", NAMES)
def test_fixture_matches_the_readme_sha256(name):
    p = fixture(name)
    listed = readme_sha256()
    assert p.name in listed, f"README.md lists no sha256 for {p.name}"
    assert hashlib.sha256(p.read_bytes()).hexdigest() == listed[p.name]
    assert p.stat().st_size <= 1_500_000  # the size budget of one fixture


def test_fixtures_fit_the_budget():
    sizes = [fixture(n).stat().st_size for n in NAMES]
    assert sum(sizes) <= 4_000_000


@pytest.mark.parametrize("name", NAMES)
def test_fixture_is_the_sitl_firmware_of_record(name):
    ex = channels(name)
    assert ex.firmware == "ArduCopter V4.7.0-dev (2598e9d4)"
    assert ex.vehicle == "ArduCopter"


@pytest.mark.parametrize("name", NAMES)
def test_every_record_equals_pymavlink(name):
    # The reader under the channels: every record of the firmware's own log, field for field, bit for bit (the
    # SIGTERM that stopped the firmware cut the last record short: both readers drop it).
    p = fixture(name)
    with DataFlashLog(p) as log:
        assert_same_records(p, pymavlink_records(p), log.records())
        assert log.truncated


# --- Loweheiser generator + EFI, BATT2 = Generator-Elec (17), BATT3 = Generator-Fuel (18, tank 10000 mL)


def test_loweheiser_generator_channels_equal_loeg():
    r = ref("loweheiser")["LOEG"]
    # LOEG stores float32 with unit labels only (no multipliers): values pass through unchanged.
    assert_series("loweheiser", "gen_voltage_v", "LOEG", r["VB"], "LOEG.VB")
    assert_series("loweheiser", "gen_current_a", "LOEG", r["CG"], "LOEG.CG")
    assert_series("loweheiser", "gen_rpm", "LOEG", r["RPM"], "LOEG.RPM")
    assert_series("loweheiser", "gen_power_w", "LOEG", r["VB"] * r["CG"], "LOEG.VB*CG", exact=False)
    # FF is labelled l/s but is l/h (LOWEHEISER_GOV_EFI.efi_fuel_flow; the driver divides it by 3600e3 per ms).
    assert_series("loweheiser", "fuel_flow_l_h", "LOEG", r["FF"], "LOEG.FF")
    assert any("LOEG.FF: logged as 'l/s', read as 'l/h'" in o for o in channels("loweheiser").unit_overrides)
    # The SITL unit never fills FC (fuel consumed): the consumption comes from the fuel monitor instead.
    assert np.isnan(r["FC"]).all()


def test_loweheiser_elec_monitor_is_not_the_generator_current():
    # AP_Generator_Loweheiser gives monitor 17 the unit's battery current (-0.3 A in the sim), not CG (10.12 A):
    # it must not be read as the generator's output.
    b = ref("loweheiser")["BAT[1]"]
    assert ref("loweheiser")["PARM"]["BATT2_MONITOR"] == 17
    assert np.allclose(b["Curr"][healthy("loweheiser", 1)], -0.3, atol=1e-6)
    assert np.allclose(ref("loweheiser")["LOEG"]["CG"], 10.12, atol=1e-5)
    assert "BAT[1]" not in " ".join(s.source for s in channels("loweheiser").series.values())


def test_loweheiser_fuel_from_tank_size_and_consumed():
    b = ref("loweheiser")["BAT[2]"]
    assert ref("loweheiser")["PARM"]["BATT3_MONITOR"] == 18
    assert ref("loweheiser")["PARM"]["BATT3_CAPACITY"] == 10000
    # CurrTot ("mAh") is millilitres burnt; the tank is BATT3_CAPACITY mL. Unhealthy rows (boot, before the
    # generator answers) are NaN. Dividing by 1000 or subtracting from 10000 is not exact in binary: a few ulp.
    used_ml = masked("loweheiser", 2, b["CurrTot"])
    assert_series("loweheiser", "fuel_consumed_l_total", "BAT[2]", used_ml / 1000.0, "BAT[2].CurrTot", exact=False)
    assert_series("loweheiser", "fuel_l", "BAT[2]", (10000.0 - used_ml) / 1000.0,
                  "BATT3_CAPACITY minus BAT[2].CurrTot", exact=False)
    assert not healthy("loweheiser", 2)[0] and healthy("loweheiser", 2)[1:].all()
    # RemPct is ArduPilot's own reading of the same numbers: floor(100 (1 - CurrTot / CAPACITY)).
    ok = healthy("loweheiser", 2)
    np.testing.assert_array_equal(b["RemPct"][ok], np.floor(100 * (1 - b["CurrTot"][ok] / 10000.0)))


def test_loweheiser_consumed_fuel_agrees_with_the_flow_it_integrates():
    # Independent of the monitor: the driver integrates LOEG.FF (l/h) and the EFI reports the same burn as CFV
    # (cm³). Our litres must be the integral of the flow we read, so the units of both are checked at once.
    lo = ref("loweheiser")["LOEG"]
    ok = np.isfinite(lo["FF"])
    t, ff = lo["TimeUS"][ok] * 1e-6, lo["FF"][ok]
    burnt_l = np.sum(ff[:-1] * np.diff(t)) / 3600.0
    used = series("loweheiser", "fuel_consumed_l_total").values
    # 1 %: the driver integrates each 5 Hz packet with the rate it carries, we with the rate of the one before.
    assert used[-1] - used[np.isfinite(used)][0] == pytest.approx(burnt_l, rel=0.01)
    assert used[-1] * 1000.0 == pytest.approx(ref("loweheiser")["EFI"]["CFV"][-1], abs=1e-3)  # same integrator


def test_loweheiser_dataset_fuel_columns():
    df = logtools.ingest(fixture("loweheiser"))
    m = df.attrs["hybrid_uav"]
    for col in ("gen_voltage_v", "gen_current_a", "gen_power_w", "gen_rpm", "load_power_w", "fuel_l", "fuel_frac",
                "fuel_flow_l_h", "fuel_used_l", "batt_voltage_v", "batt_current_a", "batt_power_w", "batt_soc"):
        assert df[col].notna().mean() > 0.99, col  # the first 0.1 s: the monitors are unhealthy at boot
    assert m["notes"]["tank_l"] == repr(TANK_L)
    both = df["fuel_l"].notna() & df["fuel_used_l"].notna()
    assert both.mean() > 0.99
    # Remaining plus used is the tank (the burn starts at 0 mL): within 1 mL.
    np.testing.assert_allclose((df["fuel_l"] + df["fuel_used_l"])[both], TANK_L, atol=1e-3)
    np.testing.assert_allclose(df["fuel_frac"][both], df["fuel_l"][both] / TANK_L, rtol=1e-12)
    # Used fuel is a counter, held: at each grid time, the monitor's last reading at or before it (minus the first
    # healthy one, 0 mL). Only the mL -> l division separates the two (1e-9 l).
    b = ref("loweheiser")["BAT[2]"]
    t_bat, used_ml = b["TimeUS"] * 1e-6, masked("loweheiser", 2, b["CurrTot"])
    grid = df["time_s"].to_numpy()
    k = np.searchsorted(t_bat, grid, side="right") - 1
    ok = df["fuel_used_l"].notna().to_numpy()
    assert (k[ok] >= 1).all()
    np.testing.assert_allclose(df["fuel_used_l"].to_numpy()[ok], (used_ml[k[ok]] - used_ml[1]) / 1000.0, atol=1e-9)
    assert 0.25 < df["fuel_used_l"].max() < 0.35  # ~0.3 l burnt in the 128 s log at the sim's 10 l/h
    assert df["fuel_used_l"].dropna().is_monotonic_increasing


def test_loweheiser_flight_battery_equals_bat0():
    b = ref("loweheiser")["BAT[0]"]
    assert healthy("loweheiser", 0).all()
    assert_series("loweheiser", "batt_voltage_v", "BAT[0]", b["Volt"], "BAT[0].Volt")
    assert_series("loweheiser", "batt_current_a", "BAT[0]", b["Curr"], "BAT[0].Curr")
    assert_series("loweheiser", "batt_soc", "BAT[0]", b["RemPct"] / 100.0, "BAT[0].RemPct", exact=False)


def test_loweheiser_flight_has_the_lateral_pattern():
    # What the identify engineer needs from this log: a flight with horizontal speeds of 2-6 m/s in several headings.
    vx = series("loweheiser", "vx_m_s").values
    vy = series("loweheiser", "vy_m_s").values
    speed = np.hypot(vx, vy)
    assert speed.max() > 5.0
    heading = np.degrees(np.arctan2(vy, vx))[speed > 2.5]
    occupied = np.unique(np.floor((heading + 180) / 45))
    assert occupied.size >= 5  # at least five of the eight 45° sectors flown at speed


# --- RichenPower + MegaSquirt EFI, BATT2 = Generator-Elec (17), BATT3 = EFI (27)


def test_richenpower_channels_equal_rich_and_monitor_17():
    r = ref("richenpower")
    assert r["PARM"]["BATT2_MONITOR"] == 17 and r["PARM"]["GEN_TYPE"] == 3
    assert_series("richenpower", "gen_rpm", "RICH", r["RICH"]["rpm"].astype(float), "RICH.rpm")
    b = r["BAT[1]"]
    assert_series("richenpower", "gen_voltage_v", "BAT[1]", masked("richenpower", 1, b["Volt"]), "BAT[1].Volt")
    assert_series("richenpower", "gen_current_a", "BAT[1]", masked("richenpower", 1, b["Curr"]), "BAT[1].Curr")
    assert_series("richenpower", "gen_power_w", "BAT[1]", masked("richenpower", 1, b["Volt"] * b["Curr"]),
                  "BAT[1].Volt*Curr", exact=False)
    # Boot: the monitor logs H=0 with Volt 0 before the generator answers; that is no reading, NaN.
    assert not healthy("richenpower", 1)[0] and b["Volt"][0] == 0.0
    # The monitor carries the generator's output (AP_Generator_RichenPower: RICH.ocurr), which follows the
    # vehicle's load in the sim: every value RICH logged is one the monitor logged, and the flight's load shows.
    ocurr = r["RICH"]["ocurr"]
    assert np.isin(ocurr, b["Curr"]).all()
    assert b["Curr"][healthy("richenpower", 1)].max() > 20.0


def test_richenpower_efi_fuel_channels():
    e = ref("richenpower")["EFI"]
    # FCR is cm³/min: × 0.06 for l/h; CFV is cm³ (joined across engine restarts).
    assert_series("richenpower", "fuel_flow_l_h", "EFI", e["FCR"] * 0.06, "EFI.FCR (cm³/min × 0.06)", exact=False)
    s = series("richenpower", "fuel_consumed_l_total")
    assert s.source == "EFI.CFV (resets joined)"
    np.testing.assert_allclose(s.values, e["CFV"] / 1000.0, rtol=1e-12)  # no reset in this log
    df = logtools.ingest(fixture("richenpower"))
    for col in ("gen_voltage_v", "gen_current_a", "gen_power_w", "gen_rpm", "load_power_w", "fuel_flow_l_h",
                "fuel_used_l"):
        assert df[col].notna().mean() > 0.98, col
    # No tank is logged (no fuel monitor, no level): no level is invented.
    assert df["fuel_l"].isna().all() and df["fuel_frac"].isna().all()


# --- IntelligentEnergy 2.4 kW (V2) + Hirth EFI, BATT2 = Generator-Fuel (18), BATT3 = Generator-Elec (17)


def test_ie24_fuel_monitor_is_percent_used():
    r = ref("ie24")
    b = r["BAT[1]"]
    assert r["PARM"]["BATT2_MONITOR"] == 18 and r["PARM"]["BATT2_CAPACITY"] == 3300
    # The fuel cell reports a fraction: CurrTot is the percent of the tank used (RemPct = 100 - CurrTot), whatever
    # BATT2_CAPACITY says.
    assert_series("ie24", "fuel_frac", "BAT[1]", masked("ie24", 1, 1.0 - b["CurrTot"] / 100.0), "BAT[1].CurrTot",
                  exact=False)
    ok = healthy("ie24", 1)
    np.testing.assert_allclose(b["RemPct"][ok], 100 - b["CurrTot"][ok], atol=1.0)  # RemPct truncated to integers
    # Against the fuel cell's own tank fraction (IEFC.Tank, 2 decimals), at the nearest IEFC sample before.
    iefc = r["IEFC"]
    t_bat = b["TimeUS"][ok]
    k = np.searchsorted(iefc["TimeUS"], t_bat) - 1
    keep = k >= 0
    np.testing.assert_allclose(1.0 - b["CurrTot"][ok][keep] / 100.0, iefc["Tank"][k[keep]], atol=0.011)
    assert "fuel_l" not in channels("ie24").series  # no tank volume: hydrogen


def test_ie24_generator_from_monitor_17():
    b = ref("ie24")["BAT[2]"]
    assert ref("ie24")["PARM"]["BATT3_MONITOR"] == 17
    assert_series("ie24", "gen_voltage_v", "BAT[2]", masked("ie24", 2, b["Volt"]), "BAT[2].Volt")
    assert_series("ie24", "gen_current_a", "BAT[2]", masked("ie24", 2, b["Curr"]), "BAT[2].Curr")
    df = logtools.ingest(fixture("ie24"))
    for col in ("gen_voltage_v", "gen_current_a", "gen_power_w", "load_power_w", "fuel_frac"):
        assert df[col].notna().mean() > 0.98, col


# --- fuel level monitors 12 (PWM) and 24 (analog), which the SITL firmware cannot read


def test_missing_fuel_level_monitors_are_nan():
    r = ref("fuel_level")
    assert r["PARM"]["BATT2_MONITOR"] == 12 and r["PARM"]["BATT3_MONITOR"] == 24
    for inst in (1, 2):
        b = r[f"BAT[{inst}]"]
        # How the log says "missing": every record unhealthy, no remaining estimate, placeholder numbers.
        assert (b["H"] == 0).all() and (b["RemPct"] == 255).all()
        assert np.isfinite(b["CurrTot"]).all()  # numbers a careless reader would take (CurrTot 0 = a full tank)
    ex = channels("fuel_level")
    for col in ("fuel_l", "fuel_frac", "fuel_flow_l_h", "fuel_consumed_l_total"):
        assert col not in ex.series
    assert sum("logged unhealthy throughout" in w for w in ex.warnings) == 2
    df = logtools.ingest(fixture("fuel_level"))
    assert df["fuel_l"].isna().all() and df["fuel_frac"].isna().all() and df["fuel_used_l"].isna().all()
    assert df["batt_voltage_v"].notna().mean() > 0.99  # the flight battery (monitor 4) is read as ever
    info = logtools.info(fixture("fuel_level"))
    assert not any(c.startswith("fuel") for c in info["channels"])


def test_a_monitor_unhealthy_for_a_while_is_nan_exactly_then(tmp_path):
    """A fuel-level monitor (12) that drops out for 20 s in the middle of a log (written here, in the BAT layout the
    firmware uses): its records with H = 0 are NaN, the others read as ever, and the dataset has a hole there."""
    from sitl.flightlog.writer import DataFlashWriter

    rng = np.random.default_rng(3)
    t = 30.0 + np.arange(900) / 10.0  # 90 s at 10 Hz
    us = (t * 1e6).astype(np.int64)
    used_ml = 200.0 + np.cumsum(rng.uniform(0.0, 0.6, t.size))
    ok = ~((t >= 60.0) & (t < 80.0))
    n = t.size

    def bat(inst, offset_us, volt, curr, tot, rem, h):
        return {"TimeUS": us + offset_us, "Inst": inst, "Volt": volt, "VoltR": volt, "Curr": curr, "CurrTot": tot,
                "EnrgTot": np.zeros(n), "Temp": 25.0, "Res": 0.0, "RemPct": rem, "H": h, "SH": 0}

    p = tmp_path / "dropout.bin"
    with DataFlashWriter(p) as w:
        w.message("ArduCopter V4.7.0-dev (2598e9d4)", 1000)
        for name, value in (("BATT_MONITOR", 4), ("BATT2_MONITOR", 12), ("BATT2_CAPACITY", 5000)):
            w.param(name, value, default=0)
        w.write_records_interleaved([
            ("ATT", {"TimeUS": us + 5, "DesRoll": 0.0, "Roll": 0.0, "DesPitch": 0.0, "Pitch": 0.0, "DesYaw": 0.0,
                     "Yaw": 0.0, "AEKF": 3}),
            ("BAT", bat(0, 11, 16.0, 5.0, np.zeros(n), 90, 1)),
            # Unhealthy: what the firmware logs for a monitor it cannot read (Volt 1, CurrTot 0, RemPct 255).
            ("BAT", bat(1, 12, 1.0, 0.0, np.where(ok, used_ml, 0.0),
                        np.where(ok, np.floor(100 * (1 - used_ml / 5000)), 255), ok.astype(int))),
        ])
    ex = extract(p)
    ex = ex[0] if isinstance(ex, tuple) else ex
    s = ex.series["fuel_l"]
    np.testing.assert_array_equal(s.time_s, (us + 12) * 1e-6)
    np.testing.assert_array_equal(np.isnan(s.values), ~ok)
    stored = used_ml.astype(np.float32).astype(np.float64)  # CurrTot is a float32 field
    np.testing.assert_allclose(s.values[ok], (5000.0 - stored[ok]) / 1000.0, rtol=1e-12)
    df = logtools.ingest(p)
    g = df["time_s"].to_numpy()
    inside = (g > 61.0) & (g < 79.0)
    outside = ((g > 31.0) & (g < 59.0)) | ((g > 81.0) & (g < 119.0))
    assert df["fuel_l"][inside].isna().all()
    assert df["fuel_l"][outside].notna().all()
    # The 0 mL the monitor logs while unhealthy would read as a full tank: never seen.
    assert df["fuel_l"].max() < 5.0 - 0.2
