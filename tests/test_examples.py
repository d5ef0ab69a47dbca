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
    # b_x: the plant's 1.9 N s/m, identified from forces rebuilt from attitude. Within 3 of the identification's own
    # std (0.03 N s/m on this flight) or 6 % of the truth (0.11 N s/m), whichever is larger: the rebuilt force (the
    # plant's attitude lags the command, its vertical acceleration is a differentiated vz) and the resampling bias b
    # by a few per cent, which no std shows (test_identify_hybrid.py's SITL end-to-end test holds b to the same 6 %).
    # Seen: 1.974 ± 0.028.
    b_x = s["identified"]["b_x"]
    assert abs(b_x["value"] - 1.9) < max(3.0 * b_x["std"], 0.06 * 1.9), b_x
    assert "m_dry" in s["not_identifiable"]
    assert s["real_log"]["rows"] > 100 and s["real_log"]["vendor"] == "ArduPilot"
    assert np.isfinite(s["mean_gen_power_w"]) and s["mean_gen_power_w"] > 500
