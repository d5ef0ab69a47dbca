"""``identify_hybrid`` on a 15-minute 10 Hz log (9000 samples) against a naive per-step EKF on the same data.

Data: a flight simulated with sitl.model.hybrid (tests/logtools/simdata_hybrid.py: sensor noise like real logs,
measured fuel flow), built before timing. Ours: the full ``logtools.identify.hybrid.identify_hybrid`` (velocity
rows by integral equation error + Gauss-Newton, fuel row by linear least squares, Newey-West covariances), best
of ``--repeat``. Anchor (measured in the same run, on the same data): one forward pass of a plain filterpy
``ExtendedKalmanFilter`` over the hybrid model's 6 states with the parameters *known* (no augmentation, no
smoother), i.e. per sample ``F = I + dt A`` from ``sitl.model.hybrid.jacobians``, ``x += dt f`` and
``predict()``/``update()``: the least any EKF-based identification of this model has to spend (an augmented
filter adds parameter states, a smoother and usually a second pass). Target: ours under 10 s on one core.

Run: ``.venv/bin/python -m bench.bench_identify [--minutes M] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def anchor_ekf(df, p) -> float:
    """One naive forward EKF pass with filterpy; returns the wall time."""
    from filterpy.kalman import ExtendedKalmanFilter

    from sitl.model import hybrid

    t = df["time_s"].to_numpy()
    dt = float(np.median(np.diff(t)))
    z = np.column_stack([df[c].to_numpy() for c in ("x_m", "y_m", "vx_m_s", "vy_m_s")]
                        + [df["fuel_l"].to_numpy() * 0.74])
    u = np.column_stack([df["fx_n"].to_numpy(), df["fy_n"].to_numpy(), df["batt_power_w"].to_numpy()])
    H = np.hstack([np.eye(5), np.zeros((5, 1))])
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=5)
    ekf.x = np.concatenate([z[0], [5e5]])
    ekf.P = np.eye(6)
    ekf.R = np.diag([4e-4, 4e-4, 4e-4, 4e-4, 1e-6])
    ekf.Q = np.eye(6) * 1e-6
    t0 = time.perf_counter()
    for k in range(1, t.size):
        x = ekf.x
        a, _ = hybrid.jacobians(x, u[k - 1], p)
        ekf.F = np.eye(6) + dt * a
        xn = x + dt * hybrid.f(x, u[k - 1], p)
        ekf.predict()
        ekf.x = xn
        ekf.update(z[k], HJacobian=lambda _x: H, Hx=lambda _x: H @ _x)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    from logtools.identify.hybrid import identify_hybrid
    from tests.logtools.simdata_hybrid import hybrid_dataset, param_sets

    p = param_sets()["plant"]
    df = hybrid_dataset(p, seed=0, duration_s=args.minutes * 60.0)
    t_anchor = min(anchor_ekf(df, p) for _ in range(max(1, args.repeat - 1)))
    times = []
    r = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        r = identify_hybrid(df, dry_mass_kg=p.dry_mass_kg)
        times.append(time.perf_counter() - t0)
    t_ours = min(times)
    print(f"log: {args.minutes:g} min at 10 Hz, {len(df)} samples")
    print(f"anchor (naive filterpy EKF, one forward pass, parameters known): {t_anchor:.2f} s")
    print(f"identify_hybrid (all parameters, covariances):                  {t_ours:.2f} s "
          f"(ratio to anchor {t_ours / t_anchor:.2f}; target < 10 s: {'ok' if t_ours < 10.0 else 'MISSED'})")
    b = r["params"]["b_x"]
    print(f"check: b_x = {b['value']:.4f} ± {b['std']:.4f} (truth {p.b_x_n_s_m})")
    # The thesis model: augmented-state EKF (two passes) + RTS + output-error cross-check + validation.
    from logtools.identify import identify
    from sitl.model.thesis import THESIS_TABLE_6_1
    from tests.logtools.simdata import thesis_dataset

    dft = thesis_dataset(THESIS_TABLE_6_1, seed=0, duration_s=args.minutes * 60.0)
    tt = []
    for _ in range(max(1, args.repeat - 1)):
        t0 = time.perf_counter()
        identify(dft, model="thesis")
        tt.append(time.perf_counter() - t0)
    t_th = min(tt)
    print(f"identify --model thesis (EKF x2 + RTS + output error + validation): {t_th:.2f} s "
          f"(ratio to anchor {t_th / t_anchor:.2f}; target < 10 s: {'ok' if t_th < 10.0 else 'MISSED'})")
    return 0 if max(t_ours, t_th) < 10.0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
