"""``logtools identify`` on a log without fuel (no ``fuel_flow_l_h``, no ``fuel_l``: almost every real log).

What such a log supports, each with its uncertainty, a cross-check and a held-back validation:

* the **lateral model** of the corrected hybrid model (``m v̇ = F − D(v − w)``, CAM §2.4): b_x, b_y, the mean wind,
  C_D·A where the log flies fast enough, fitted by :func:`logtools.identify.lateral.fit_velocity_rows` (the same
  fit as with fuel) with the fuel mass 0, so m is the vehicle's mass. Cross-check: the two halves of the stretch
  fitted apart agree on b (within 3 combined sigma). Validation: fitted on the first 80 %, the model simulated
  open loop over the rest (:func:`logtools.identify.common.validate_held_back`);
* the **electrical load model** (:mod:`logtools.identify.load`: the load equation of :func:`sitl.model.rotor.load_power_w`
  fitted to the logged bus power; RMSE in W and R² on the held-back part). A log without a usable power channel (no
  battery monitor; a generator but no load channel) or whose power the fit cannot follow gets the lateral model
  alone: the load parameters are then listed as not identifiable with the reason, ``load_model_params`` is null.

The fuel row's parameters (θ0, θ1, α, β, γ, 1/T_f) are listed as not identifiable (no fuel channel). The output has
the hybrid model's structure (``params``, ``hybrid_model_params`` with the fuel fields null) plus ``load_params`` and
``load_model_params`` (the airframe fields of the load equation), which ``companion`` reads.

Samples used: airborne (more than 1 m above the origin, and drawing more than a third of the median power: a
drifting height on the ground is not flight), tilted less than ``MAX_TILT_RAD`` (beyond it the thrust is
not holding the vertical motion, e.g. a flip or a crash: the force reconstruction does not hold), every needed column
present; the longest gap-free stretch of those.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from infra.errors import LogError
from logtools.identify import load as ld
from logtools.identify.common import (MIN_SAMPLES, UNITS, VALIDATION_FRAC, dataset_digest, force_source,
                                      select_columns, validate_held_back)
from logtools.identify.lateral import fit_velocity_rows

AIRBORNE_M = 1.0
MAX_TILT_RAD = math.radians(45.0)     # ArduCopter's default ANGLE_MAX (45°): beyond it, not a holding thrust
IDLE_POWER_FRAC = 1.0 / 3.0         # samples below this fraction of the median power are motors idle
FUEL_PARAMS = ("theta0", "theta1", "alpha", "beta", "gamma", "inv_T_f")
LATERAL_PARAMS = ("m_dry", "b_x", "b_y", "cda_x", "cda_y", "wind_x", "wind_y")
FUEL_COLUMNS = ("fuel_flow_l_h", "fuel_l")
NEEDED = ("time_s", "x_m", "y_m", "vx_m_s", "vy_m_s", "vz_m_s", "fx_n", "fy_n")


def has_fuel(df) -> bool:
    """Whether the dataset carries a fuel channel the fuel fit can use (more than half of it present)."""
    return any(c in df.columns and np.isfinite(df[c].to_numpy(float)).mean() > 0.5 for c in FUEL_COLUMNS)


def _power_column(df) -> tuple[str | None, str | None]:
    """(the column the load model is fitted to, or None and why not)."""
    for c in ("load_power_w", "batt_power_w"):
        if c in df.columns and np.isfinite(df[c].to_numpy(float)).mean() > 0.5:
            if c == "batt_power_w" and "gen_power_w" in df.columns \
                    and np.isfinite(df["gen_power_w"].to_numpy(float)).mean() > 0.1:
                return None, ("the log has a generator but no load_power_w: the battery power is not the load, "
                              "so there is nothing to fit the load model to")
            return c, None
    return None, "no load_power_w or batt_power_w (no battery monitor): nothing to fit the load model to"


def _longest_run(t, ok):
    dtm = float(np.median(np.diff(t[ok]))) if ok.sum() > 1 else 0.0
    brk = np.concatenate([[False], np.diff(t) > 1.5 * dtm])
    best, start = (0, 0), None
    for k in range(t.size + 1):
        end_here = k == t.size or not ok[k] or (brk[k] and start is not None)
        if start is not None and end_here:
            if k - start > best[1] - best[0]:
                best = (start, k)
            start = None
        if k < t.size and ok[k] and start is None:
            start = k
    return best


def _prepare(df, segment):
    pcol, no_load = _power_column(df)
    cols = list(NEEDED) + ([pcol] if pcol else [])
    arr, ok, d = select_columns(df, segment, cols)
    empty = [c for c in cols if not np.isfinite(arr[c]).any()]
    if empty:  # name what is missing rather than count the samples it leaves
        hint = " (the force inputs: ingest the log with --mass-kg)" if {"fx_n", "fy_n"} & set(empty) else ""
        raise LogError(None, "dataset has no data in the columns " + ", ".join(empty) + hint)
    if "z_m" in d.columns:
        z = d["z_m"].to_numpy(np.float64)
        ok &= np.isfinite(z) & (-z > AIRBORNE_M)
    if "roll_rad" in d.columns and "pitch_rad" in d.columns:
        tilt = np.cos(d["roll_rad"].to_numpy(float)) * np.cos(d["pitch_rad"].to_numpy(float))
        ok &= np.isfinite(tilt) & (tilt > math.cos(MAX_TILT_RAD))
    if ok.any() and pcol:
        # Motors idle (on the ground with a drifting height, disarmed): far below any flying power. The plant's
        # shaft power never falls below 0.4 x hover (LIMITS); a third of the median is well below that.
        ok &= arr[pcol] > IDLE_POWER_FRAC * float(np.median(arr[pcol][ok]))
    if ok.sum() < MIN_SAMPLES:
        raise LogError(None, f"too few complete airborne samples to identify ({int(ok.sum())}; at least "
                             f"{MIN_SAMPLES} with every needed column present)")
    a, b = _longest_run(arr["time_s"], ok)
    if b - a < MIN_SAMPLES:
        raise LogError(None, f"no gap-free stretch of {MIN_SAMPLES} samples (longest is {b - a})")
    arr = {c: v[a:b] for c, v in arr.items()}
    for c in ("fx_n", "fy_n") + ((pcol,) if pcol else ()):
        if np.std(arr[c]) < 1e-6 * max(1.0, np.abs(arr[c]).mean()):
            raise LogError(None, f"input {c} is constant: not persistently exciting, nothing to identify from")
    for c in ("vx_m_s", "vy_m_s"):
        if np.std(arr[c]) < 1e-3:
            raise LogError(None, f"{c} is constant: the drag is not excited, nothing to identify from")
    return arr, pcol, no_load, (float(arr["time_s"][0]), float(arr["time_s"][-1])), (b - a) < ok.sum()


def _lateral(hybrid, base, d, mass, m_dry):
    """fit_velocity_rows on a stretch with no fuel (m_f = 0): the mass is the dry mass (fixed, or identified)."""
    t = d["time_s"]
    n = t.size
    dt = float(np.median(np.diff(t)))
    X = np.column_stack([d["x_m"], d["y_m"], d["vx_m_s"], d["vy_m_s"], np.zeros(n), np.zeros(n)])
    U = np.column_stack([d["fx_n"], d["fy_n"], np.zeros(n)])
    base = dataclasses.replace(base, dry_mass_kg=mass if mass is not None else base.dry_mass_kg)
    return fit_velocity_rows(hybrid, base, X, U, t, dt, m_dry, np.zeros(n)), X, U


def _lateral_entries(vs):
    out = {}
    for j, nm in enumerate(vs["names"]):
        out[nm] = {"value": float(vs["theta"][j]), "std": float(math.sqrt(max(vs["cov"][j, j], 0.0))),
                   "unit": UNITS[nm], "identifiable": True}
    return out


def identify_without_fuel(df, segment=None, mass_known_kg: float | None = None,
                          dry_mass_kg: float | None = None) -> dict:
    """The lateral and electrical load models of a log without fuel (module docstring).

    Parameters
    ----------
    df : canonical dataset (``logtools.ingest``) without a fuel channel.
    segment : optional (t0_s, t1_s).
    mass_known_kg : the mass the force inputs were reconstructed from attitude with (``ingest --mass-kg``; also read
        from the dataset's attrs): m is then fixed to it and is not identifiable.
    dry_mass_kg : the vehicle's mass when the force channel is a measured thrust and the mass is known.

    Returns
    -------
    dict in the structure of :func:`logtools.identify.hybrid.identify_hybrid`'s output (``model`` "hybrid",
    ``params``, ``identifiable``, ``not_identifiable``, ``hybrid_model_params`` with null fuel fields), plus
    ``fuel_identified`` False, ``load_params``, ``load_model_params``, ``cross_check``, ``validation``.
    """
    from sitl.model import hybrid

    d, pcol, no_load, span, trimmed = _prepare(df, segment)
    t = d["time_s"]
    n = t.size
    dt = float(np.median(np.diff(t)))
    notes = []
    reconstructed, M = force_source(df, mass_known_kg)
    if reconstructed:
        mass, m_dry = M, M
        notes.append(f"m is not identifiable: fx_n/fy_n were reconstructed from attitude with m = {M} kg, so the "
                     "mass cancels; b and C_D·A are in units of that mass (right only if M is)")
    elif dry_mass_kg is not None:
        mass = m_dry = float(dry_mass_kg)
        notes.append(f"mass given ({mass} kg), not identified")
    else:
        mass, m_dry = None, None
    base = dataclasses.replace(hybrid.model_params(), inv_t_f_1_s=0.0)
    vs, X, U = _lateral(hybrid, base, d, mass, m_dry)
    params = _lateral_entries(vs)
    p_lat = vs["params"]
    mass = float(p_lat.dry_mass_kg)
    speed_hi = vs["speed_hi"]
    if "m_dry" not in params:
        params["m_dry"] = {"value": None, "std": None, "unit": "kg", "identifiable": False, "fixed_to": mass,
                           "reason": ("force inputs reconstructed from attitude with an assumed mass: the mass "
                                      "cancels" if reconstructed else "mass given")}
    v_mid = 0.5 * (base.blend_lo_m_s + base.blend_hi_m_s)
    for nm in ("cda_x", "cda_y"):
        if nm not in params:
            # The prior is the 18 kg plant's; on another vehicle the quadratic drag that continues the identified
            # linear one at the blend's middle (½ρ C_D·A v² = b v) is the neutral choice.
            cda = 2.0 * float(getattr(p_lat, "b_" + nm[-1] + "_n_s_m")) / (base.rho_kg_m3 * v_mid)
            p_lat = dataclasses.replace(p_lat, **{"cda_" + nm[-1] + "_m2": cda})
            params[nm] = {"value": None, "std": None, "unit": "m^2", "identifiable": False, "fixed_to": cda,
                          "reason": f"{100 * speed_hi[nm[-1]]:.1f} % of samples above the linear-drag range "
                                    f"({base.blend_lo_m_s} m/s airspeed): quadratic drag not excited; fixed to "
                                    f"2 b/(ρ v) at v = {v_mid:g} m/s, continuing the linear drag"}
    no_fuel = ("no fuel channel (" + ", ".join(FUEL_COLUMNS) + " absent or empty): the fuel row "
               "−ṁ_f = θ0 + θ1 P_hov + α F_x v_x + β F_y v_y − γ P_b + m_f/T_f has nothing to be fitted to")
    for nm in FUEL_PARAMS:
        params[nm] = {"value": None, "std": None, "unit": UNITS[nm], "identifiable": False, "fixed_to": None,
                      "reason": no_fuel}

    # ---- lateral cross-check (two halves) and held-back validation -----------------------------------------
    cross = {}
    half = n // 2
    halves = []
    for sl in (slice(0, half), slice(half, n)):
        dh = {c: v[sl] for c, v in d.items()}
        try:
            vh, _, _ = _lateral(hybrid, base, dh, mass, m_dry if "m_dry" not in vs["names"] else None)
            halves.append(_lateral_entries(vh))
        except (LogError, ValueError, np.linalg.LinAlgError) as e:
            halves.append({"skipped": str(e)})
    agree = {}
    for nm in ("b_x", "b_y"):
        if all(nm in h for h in halves):
            a, b = halves[0][nm], halves[1][nm]
            agree[nm] = {"first_half": a["value"], "second_half": b["value"], "std": [a["std"], b["std"]],
                         "agree": bool(abs(a["value"] - b["value"]) <= 3.0 * math.hypot(a["std"], b["std"]))}
    cross["lateral_halves"] = agree
    ks = int(round(n * (1.0 - VALIDATION_FRAC)))
    validation = {}
    try:
        dtr = {c: v[:ks] for c, v in d.items()}
        vtr, _, _ = _lateral(hybrid, base, dtr, mass, m_dry if "m_dry" not in vs["names"] else None)
        validation["lateral"] = validate_held_back(X[:, :4], U, dt, ks, vtr["params"], hybrid, x0=X[ks],
                                                   names=("x_m", "y_m", "vx_m_s", "vy_m_s"))
        validation["lateral"]["b_train"] = [float(vtr["params"].b_x_n_s_m), float(vtr["params"].b_y_n_s_m)]
    except (LogError, ValueError, np.linalg.LinAlgError) as e:
        validation["lateral"] = {"skipped": f"training part not identifiable: {e}"}

    # ---- electrical load model -------------------------------------------------------------------------------
    air0 = ld.airframe_for(mass, drag_b_x_n_s_m=float(p_lat.b_x_n_s_m), drag_b_y_n_s_m=float(p_lat.b_y_n_s_m),
                           drag_cda_x_m2=float(p_lat.cda_x_m2), drag_cda_y_m2=float(p_lat.cda_y_m2))
    vel = np.column_stack([d["vx_m_s"], d["vy_m_s"], d["vz_m_s"]])
    lres = None
    if pcol is not None:
        try:
            lres = ld.identify_load(t, d[pcol], mass, vel, (p_lat.wind_x_m_s, p_lat.wind_y_m_s), dt, air0)
        except ValueError as e:
            no_load = f"the load fit failed on {pcol}: {e}"
    if lres is not None:
        notes.append(f"load model fitted to {pcol}; rotor disk area {air0.rotor_area_total_m2:.3f} m² (the plant's "
                     f"disk loading at {mass:g} kg, not identified: FM absorbs it), κ {air0.induced_kappa}, tip "
                     f"speed {air0.tip_speed_m_s} m/s fixed")
        cross.update({"load_" + k: v for k, v in lres["cross_check"].items()})
        validation["load"] = lres["validation"]
        air = lres["air"]
        load_fields = ("rotor_area_total_m2", "figure_of_merit", "eta_motor_esc", "avionics_power_w",
                       "induced_kappa", "tip_speed_m_s", "shaft_power_floor_frac", "air_density_kg_m3",
                       "drag_b_x_n_s_m", "drag_b_y_n_s_m", "drag_b_z_n_s_m", "drag_cda_x_m2", "drag_cda_y_m2",
                       "drag_blend_lo_m_s", "drag_blend_hi_m_s")
        lmp = {k: float(getattr(air, k)) for k in load_fields}
        lmp["mass_kg"] = mass
        load_params = lres["params"]
    else:
        notes.append(f"no load model: {no_load}")
        validation["load"] = {"skipped": no_load}
        lmp = None
        load_params = {k: {"value": None, "std": None, "unit": ld.LOAD_UNITS[k], "identifiable": False,
                           "reason": no_load} for k in ld.LOAD_PARAMS + ("hover_power_w",)}
    if trimmed:
        notes.append("the log has gaps, ground time or tilts beyond 45°: only its longest gap-free airborne "
                     "stretch was used")
    notes.append("no fuel channel: the fuel parameters are not identifiable; companion flies the lateral law on the "
                 "identified drag" + (" and plans the dispatch on the identified load model" if lmp else ""))
    hmp = dataclasses.asdict(p_lat)
    for k in ("theta0_kg_s", "theta1_kg_j", "alpha_kg_j", "beta_kg_j", "gamma_kg_j", "inv_t_f_1_s",
              "hover_coeff_w_kg15"):
        hmp[k] = None
    order = LATERAL_PARAMS + FUEL_PARAMS
    identifiable = [k for k in order if params[k]["identifiable"]]
    out = {
        "model": "hybrid",
        "fuel_identified": False,
        "equations": "CONTROL_AND_MODEL §2.4 (sitl.model.hybrid.f, velocity rows) and the load equation "
                     "P_dem = P_ind+prof/η + F·v_a/η + P_aux (§2.4, §3.2; sitl.model.rotor.load_power_w)",
        "params": {k: params[k] for k in order},
        "identifiable": identifiable,
        "not_identifiable": [k for k in order if k not in identifiable],
        "load_params": load_params,
        "load_model_params": lmp,
        "load_power_source": pcol,
        "hybrid_model_params": hmp,
        "force_inputs": ("reconstructed from attitude with m = %g kg" % M) if reconstructed else "measured",
        "notes": notes,
        "segment_s": list(span), "samples": int(n), "dt_s": dt, "duration_s": float(t[-1] - t[0]),
        "trimmed_to_longest_gap_free_stretch": bool(trimmed),
        "cross_check": cross,
        "validation": validation,
        "fit": {"velocity": vs["fit"], "load": lres["fit"] if lres else None},
        "method": "velocity: integral equation error (trapezoid windows) + Gauss-Newton through sitl.model.hybrid.f; "
                  "load: Gauss-Newton through sitl.model.rotor.load_power_w; std: Newey-West sandwich. Cross-check: "
                  "the two halves fitted apart; validation: fitted on the first 80 %, scored on the rest",
    }
    out["dataset_sha256"] = dataset_digest(d)
    return out
