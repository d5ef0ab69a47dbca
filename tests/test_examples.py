"""Every example runs (smoke tests with real data and real processes)."""

import numpy as np

from examples import demo


def test_demo_flies_logs_ingests_and_identifies(tmp_path):
    s = demo.run(out_dir=tmp_path)
    # M1 is the ~10-minute thesis-like mission; fuel ~0.17 l (1.2 l/h hover-ish burn for 10 min).
    assert 590 < s["duration_s"] < 620 and 0.1 < s["fuel_used_l"] < 0.3
    assert 1.0 < s["identified"]["b_x"]["value"] < 3.0  # the plant's 1.9 N s/m, from forces rebuilt from attitude
    assert "m_dry" in s["not_identifiable"]
    assert s["real_log"]["rows"] > 100 and s["real_log"]["vendor"] == "ArduPilot"
    assert np.isfinite(s["mean_gen_power_w"]) and s["mean_gen_power_w"] > 500
