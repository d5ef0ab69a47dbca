"""Every example runs (smoke tests with real data)."""

import numpy as np

from examples import demo


def test_demo_ingests_the_default_log(tmp_path):
    s = demo.run(out_dir=tmp_path)
    assert s["rows"] > 100 and s["vendor"] == "ArduPilot"
    assert 0 < s["distance_m"] < 10_000 and np.isfinite(s["battery_energy_wh"]) and s["battery_energy_wh"] > 0
    assert (tmp_path / "spark404_log.parquet").exists()
