"""The electrical load model from a log: the bus power the rotors and avionics draw for a speed, a climb rate and an
acceleration, ``P_load = f(v_a, climb, a)``: CAM §2.4 ``P_dem = P_ind+prof(m, v_a)/η_m + F·v_a/η_m + P_aux`` with
the rotor power of CAM §3.2, i.e. :func:`sitl.model.rotor.load_power_w`, the equation the plant integrates. Nothing
here re-derives it: every prediction is a call of that function and the Jacobian is a finite difference through it.

Identified: the figure of merit FM and the motor+ESC efficiency η. Away from the shaft-power floor the equation is
linear in c = (1/η, 1/(FM η), P_aux) (the induced and work terms go with 1/η, the profile term with 1/(FM η)), so
the fit is Gauss-Newton in c (it converges in one or two steps) and the reported values and stds follow by the delta
method, as does the hover power's. η is carried by the work term (climbs, accelerations, drag work): on a log whose
power does not follow it (the fit leaves (0, 1]) η is fixed at its prior and FM alone is fitted, and the output says
so. P_aux is fixed (the plant's avionics power per kg times the mass): a constant cannot be told from the hover term
in a flight that mostly hovers. Samples where the floor binds (steep descent, braking) are left out: there the power
says nothing about c.

Fixed (a log does not separate them from FM): the rotor disk area, κ, the tip speed. For a vehicle whose rotors are
not known the disk area is the plant's disk loading (``sitl.model.params.AirframeParams``: 2.38 m² for 18 kg)
applied to the given mass; FM is then "the figure of merit for that area", and the hover power, which is what the
dispatch needs, does not depend on the choice (FM absorbs it).

Inputs: the measured electrical load (``load_power_w`` when the log has it, else ``batt_power_w``: a battery-only
vehicle's load is its battery), the mass, the air-relative velocity (the lateral fit's mean wind removed) and the
acceleration, the central difference of the logged velocity averaged over ``ACCEL_WINDOW_S``; the power is averaged
over the same window so that both see the same interval.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from logtools.identify.common import VALIDATION_FRAC, sandwich

ACCEL_WINDOW_S = 1.0        # the acceleration and the power are averaged over this (the attitude/thrust lag ~0.2 s)
LOAD_PARAMS = ("figure_of_merit", "eta_motor_esc", "avionics_power_w")
LOAD_UNITS = {"figure_of_merit": "-", "eta_motor_esc": "-", "avionics_power_w": "W", "hover_power_w": "W"}
AUX_REASON = ("a constant power cannot be told from the hover term in a flight that mostly hovers (the thrust, and "
              "so the rotor power, changes by a few % only); fixed to the plant's avionics power per kg "
              "(CAM §3.2: 60 W at 18 kg) times the mass")
REFERENCE_MASS_KG = 18.0    # the mass the plant's rotor area is sized for (CAM §3.2: "18 kg -> 1.82 kW")


def airframe_for(mass_kg: float, rotor_area_m2: float | None = None, **fields):
    """The plant's airframe parameters with the rotor area for ``mass_kg`` (the plant's disk loading, module
    docstring) unless given, and ``fields`` replaced (drag from the lateral fit)."""
    from sitl.model.params import AirframeParams

    a = AirframeParams()
    area = a.rotor_area_total_m2 * mass_kg / REFERENCE_MASS_KG if rotor_area_m2 is None else float(rotor_area_m2)
    aux = a.avionics_power_w * mass_kg / REFERENCE_MASS_KG
    return dataclasses.replace(a, rotor_area_total_m2=area, avionics_power_w=aux, **fields)


def moving_mean(y, k: int):
    """Centred moving mean over ``k`` samples (shorter at the ends)."""
    if k <= 1:
        return np.asarray(y, float)
    c = np.concatenate([[0.0], np.cumsum(y)])
    n = y.size
    i = np.arange(n)
    lo = np.clip(i - k // 2, 0, n)
    hi = np.clip(i - k // 2 + k, 0, n)
    return (c[hi] - c[lo]) / (hi - lo)


def motion_inputs(t, vel_ned, wind_ne, dt: float):
    """(air-relative velocity (n, 3), acceleration (n, 3), averaging samples k) from the logged ground velocity."""
    k = max(1, int(round(ACCEL_WINDOW_S / dt)))
    acc = np.column_stack([np.gradient(vel_ned[:, j], t) for j in range(3)])
    acc = np.column_stack([moving_mean(acc[:, j], k) for j in range(3)])
    va = vel_ned - np.array([wind_ne[0], wind_ne[1], 0.0])
    va = np.column_stack([moving_mean(va[:, j], k) for j in range(3)])
    return va, acc, k


def _air(c, air0):
    inv_eta, inv_fm_eta, aux = (float(v) for v in c)
    return dataclasses.replace(air0, eta_motor_esc=1.0 / inv_eta, figure_of_merit=inv_eta / inv_fm_eta,
                               avionics_power_w=aux)


def predict(air, mass_kg, va, acc) -> np.ndarray:
    """The load equation (:func:`sitl.model.rotor.load_power_w`) at every sample, W."""
    from sitl.model.rotor import load_power_w

    m = np.broadcast_to(np.asarray(mass_kg, float), (va.shape[0],))
    return np.array([load_power_w(m[i], va[i], acc[i], air) for i in range(va.shape[0])])


def floor_active(air, mass_kg, va, acc) -> np.ndarray:
    """Samples where the plant's shaft-power floor binds for ``air`` (the power there does not follow c)."""
    hi = predict(dataclasses.replace(air, shaft_power_floor_frac=0.0), mass_kg, va, acc)
    return np.abs(predict(air, mass_kg, va, acc) - hi) > 1e-9 * np.maximum(np.abs(hi), 1.0)


def fit(power_w, mass_kg, va, acc, air0, lag: int, free=(0, 1)) -> dict:
    """Least squares of the load equation on ``power_w`` over the components ``free`` of c = (1/η, 1/(FM η),
    P_aux) (the others stay at ``air0``'s): c, its Newey-West covariance (3 x 3, zero for the fixed ones), the
    airframe, the residuals. ValueError when the fit leaves the physical range (η or FM not in (0, 1])."""
    c = np.array([1.0 / air0.eta_motor_esc, 1.0 / (air0.figure_of_merit * air0.eta_motor_esc),
                  air0.avionics_power_w])
    free = list(free)
    keep = ~floor_active(air0, mass_kg, va, acc)
    m = np.broadcast_to(np.asarray(mass_kg, float), (va.shape[0],))[keep]
    y, v, a = power_w[keep], va[keep], acc[keep]
    if y.size < 30:
        raise ValueError("fewer than 30 samples where the rotor power is not at its floor")
    for _ in range(8):
        p0 = predict(_air(c, air0), m, v, a)
        J = np.empty((y.size, len(free)))
        for col, j in enumerate(free):
            h = 1e-6 * max(abs(c[j]), 1e-3)
            cj = c.copy()
            cj[j] += h
            J[:, col] = (predict(_air(cj, air0), m, v, a) - p0) / h
        step = np.linalg.lstsq(J, y - p0, rcond=None)[0]
        c[free] = c[free] + step
        if not (c[0] >= 1.0 and c[1] >= c[0]):
            raise ValueError(f"the fit leaves the physical range (η = {1 / c[0]:.3g}, FM = {c[0] / c[1]:.3g}; both "
                             "must be in (0, 1]): the power does not follow that term of the rotor model here")
        if np.all(np.abs(step) <= 1e-9 * np.maximum(np.abs(c[free]), 1e-6)):
            break
    r = y - predict(_air(c, air0), m, v, a)
    cov = np.zeros((3, 3))
    cov[np.ix_(free, free)] = sandwich(J, r, lag)
    return {"c": c, "cov": cov, "air": _air(c, air0), "residual": r, "samples": int(y.size),
            "floor_samples": int((~keep).sum()), "free": free}


def hover_power(air, mass_kg) -> float:
    """The load equation at rest (no speed, climb or acceleration), W."""
    from sitl.model.rotor import load_power_w

    return float(load_power_w(mass_kg, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), air))


def report(res, mass_kg: float, air0) -> dict:
    """Per-parameter value/std (delta method from c) and the hover power with its std."""
    c, cov = res["c"], res["cov"]
    vals = {"eta_motor_esc": (1.0 / c[0], np.array([-1.0 / c[0] ** 2, 0.0, 0.0])),
            "figure_of_merit": (c[0] / c[1], np.array([1.0 / c[1], -c[0] / c[1] ** 2, 0.0])),
            "avionics_power_w": (c[2], np.array([0.0, 0.0, 1.0]))}
    m_hov = float(np.mean(mass_kg))
    ph = hover_power(res["air"], m_hov)
    gh = np.empty(3)
    for j in range(3):
        h = 1e-6 * max(abs(c[j]), 1e-3)
        cj = c.copy()
        cj[j] += h
        gh[j] = (hover_power(_air(cj, air0), m_hov) - ph) / h
    vals["hover_power_w"] = (ph, gh)
    out = {}
    for k, (v, g) in vals.items():
        out[k] = {"value": float(v), "std": float(math.sqrt(max(g @ cov @ g, 0.0))), "unit": LOAD_UNITS[k],
                  "identifiable": True}
    out["hover_power_w"]["at_mass_kg"] = m_hov
    free = res["free"]
    if 0 not in free:
        out["eta_motor_esc"].update(identifiable=False, std=None, fixed_to=out["eta_motor_esc"]["value"],
                                    reason=res.get("eta_reason", "fixed"))
    if 2 not in free:
        out["avionics_power_w"].update(identifiable=False, std=None, fixed_to=out["avionics_power_w"]["value"],
                                       reason=AUX_REASON)
    return out


def identify_load(t, power_w, mass_kg, vel_ned, wind_ne, dt: float, air0) -> dict:
    """Fit, cross-check and held-back validation of the load model on one gap-free stretch (module docstring).

    Returns ``params`` (FM, η, P_aux and the hover power, each with value, std, unit), ``air`` (the fitted
    AirframeParams), ``fit``, ``cross_check`` (the two halves fitted apart; the mean power of the near-hover
    samples against the model's hover power) and ``validation`` (fitted on the first 80 %, RMSE and R² on the rest).
    Raises ValueError when the log cannot carry the fit (the caller names the dataset)."""
    va, acc, k = motion_inputs(t, vel_ned, wind_ne, dt)
    pw = moving_mean(power_w, k)
    mass = np.broadcast_to(np.asarray(mass_kg, float), (t.size,))
    lag = max(1, 5 * k)                                   # residuals correlated over a few averaging windows
    free = (0, 1)
    try:
        res = fit(pw, mass, va, acc, air0, lag, free)
    except ValueError as e:                   # η not carried by this log: fix it at the prior, fit FM alone
        free = (1,)
        res = fit(pw, mass, va, acc, air0, lag, free)
        res["eta_reason"] = (f"not identifiable on this log ({e}); fixed to the prior {air0.eta_motor_esc} "
                             "(CAM §3.2)")
    params = report(res, mass, air0)
    r = res["residual"]
    out = {"params": params, "air": res["air"],
           "fit": {"samples": res["samples"], "floor_samples_left_out": res["floor_samples"],
                   "rmse_w": float(np.sqrt(np.mean(r ** 2))), "r2": float(1.0 - np.var(r) / max(np.var(pw), 1e-300)),
                   "averaging_s": k * dt}}
    # Cross-check 1: the two halves, fitted apart, give the same hover power (within 3 combined sigma).
    half = t.size // 2
    halves = []
    for sl in (slice(0, half), slice(half, t.size)):
        try:
            rh = fit(pw[sl], mass[sl], va[sl], acc[sl], air0, lag, free)
            halves.append(report(rh, mass[sl], air0)["hover_power_w"])
        except ValueError as e:
            halves.append({"skipped": str(e)})
    cc = {"halves_hover_power_w": halves}
    if all("value" in h for h in halves):
        # both at the whole stretch's mean mass, so a mass change between the halves is not a disagreement
        gap = abs(halves[0]["value"] - halves[1]["value"])
        cc["halves_agree"] = bool(gap <= 3.0 * math.hypot(halves[0]["std"], halves[1]["std"]))
        cc["halves_gap_w"] = float(gap)
    # Cross-check 2: the mean measured power of the near-hover samples against the model at their mean mass.
    speed = np.hypot(va[:, 0], va[:, 1])
    hov = (speed < 0.5) & (np.abs(va[:, 2]) < 0.2) & (np.linalg.norm(acc, axis=1) < 0.3)
    if hov.sum() >= 20:
        mh = float(np.mean(mass[hov]))
        cc["hover_samples"] = {"samples": int(hov.sum()), "mean_power_w": float(np.mean(pw[hov])),
                               "model_w": hover_power(res["air"], mh), "at_mass_kg": mh}
    else:
        cc["hover_samples"] = {"samples": int(hov.sum()), "skipped": "fewer than 20 near-hover samples"}
    out["cross_check"] = cc
    # Held-back validation: fit on the first part, predict the rest.
    ks = int(round(t.size * (1.0 - VALIDATION_FRAC)))
    try:
        rt = fit(pw[:ks], mass[:ks], va[:ks], acc[:ks], air0, lag, free)
        keep = ~floor_active(rt["air"], mass[ks:], va[ks:], acc[ks:])
        e = pw[ks:][keep] - predict(rt["air"], mass[ks:][keep], va[ks:][keep], acc[ks:][keep])
        y = pw[ks:][keep]
        out["validation"] = {"held_back_s": float(t[-1] - t[ks]), "from_time_s": float(t[ks]),
                             "samples": int(keep.sum()), "rmse_w": float(np.sqrt(np.mean(e ** 2))),
                             "bias_w": float(np.mean(e)),
                             # the baseline a load model has to beat: the training part's mean power
                             "rmse_constant_w": float(np.sqrt(np.mean((y - float(np.mean(pw[:ks]))) ** 2))),
                             "r2": float(1.0 - np.sum(e ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-300)),
                             "hover_power_train_w": hover_power(rt["air"], float(np.mean(mass)))}
    except ValueError as e:
        out["validation"] = {"skipped": f"training part not identifiable: {e}"}
    return out
