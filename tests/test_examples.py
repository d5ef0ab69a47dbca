"""Every example runs (smoke tests with real data and real processes)."""

import numpy as np

from examples import demo


def test_demo_flies_the_closed_loop_logs_ingests_and_identifies(tmp_path):
    s = demo.run(out_dir=tmp_path)
    f = s["flight"]
    # companion + two lockstep vehicles over UDP: decentralized, then the passive baseline
    assert f["policy"] == "decentralized" and f["compare"]["policy"] == "passive"
    assert f["tracking_rms_m"] < 2.0 and f["loop_overruns"] == 0 and f["compare"]["loop_overruns"] == 0
    assert abs(f["saving_vs_passive_pct"]) < 2.0
    assert f["rrd"] and (tmp_path / "m1.rrd").stat().st_size > 10_000
    # M1 is the ~10-minute thesis-like mission; fuel ~0.17 l (1.2 l/h hover-ish burn for 10 min).
    assert 590 < s["duration_s"] < 620 and 0.1 < s["fuel_used_l"] < 0.3
    # The identification flight (mission ID, the battery stepped, the heading held) identifies the plant within the
    # own-vehicle end-to-end tolerances (test_identify_hybrid.py, with their reasons: b from forces rebuilt from a
    # lagging attitude, γ as the hover secant of a nonlinear map). Seen: b_x 1.916, b_y 0.718, γ 1.19e-7.
    for k, tol in (("b_x", 0.06), ("b_y", 0.06), ("gamma", 0.15)):
        got, want = s["identified"][k]["value"], s["truth"][k]
        assert abs(got - want) <= tol * want, (k, got, want)
    assert s["identification_flight"]["policy"] == "excitation" and s["identification_flight"]["yaw"] == 0.0
    assert f["lateral_design_model"] == "identified"               # M1 flown on the identified model
    assert "m_dry" in s["not_identifiable"]
    assert s["real_log"]["rows"] > 100 and s["real_log"]["vendor"] == "ArduPilot"
    assert np.isfinite(s["mean_gen_power_w"]) and s["mean_gen_power_w"] > 500
