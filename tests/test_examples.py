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
    assert 1.0 < s["identified"]["b_x"]["value"] < 3.0  # the plant's 1.9 N s/m, from forces rebuilt from attitude
    assert "m_dry" in s["not_identifiable"]
    assert s["real_log"]["rows"] > 100 and s["real_log"]["vendor"] == "ArduPilot"
    assert np.isfinite(s["mean_gen_power_w"]) and s["mean_gen_power_w"] > 500
