"""Joint state-parameter estimation with an extended Kalman filter and a Rauch-Tung-Striebel pass.

Model-agnostic: the caller gives the model's ``f(x, u, p)`` and ``jacobians(x, u, p)`` (from :mod:`sitl.model`),
a way to build the parameter object from the estimated parameter vector, and the noise. The augmented state is
``[model states, parameters]``; parameters are constant in the model with a small random walk (the caller's ``q``).
The measurement update is filterpy's (``filterpy.kalman.update``, Joseph form); the prediction is a Heun (2nd order) step over one sample with the inputs at both ends; the state part of the
transition Jacobian is ``I + dt A + dt² A²/2`` and the parameter part forward differences through ``f``.
The filter runs twice (iterated filtering): the second pass starts from the first pass's smoothed parameters with
the prior spread kept, so a far-off start does not bias the weakly excited parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EkfResult:
    smoothed: np.ndarray  # (n, nz) RTS-smoothed augmented states
    smoothed_cov: np.ndarray  # (n, nz, nz)
    theta_before: dict  # {sample index: filtered parameter vector of the first pass at that sample}


def heun_predict(f, jac, s, u0, u1, p, dt):
    """One Heun (2nd-order) step of ``ṡ = f(s, u, p)`` over ``dt`` with the input at both ends, and the state part of
    its transition minus the identity, ``dt·A + dt²·A²/2`` (A at the mean input): the prediction of both the batch
    EKF/RTS here and the online filter (companion.estimator). Returns ``(s_pred, F − I)``."""
    k1 = f(s, u0, p)
    k2 = f(s + dt * k1, u1, p)
    a, _ = jac(s, 0.5 * (u0 + u1), p)
    return s + 0.5 * dt * (k1 + k2), dt * a + 0.5 * dt * dt * (a @ a)


def ekf_rts(meas, u, dt, f, jac, params_of, theta0, prior_var, r_var, q, n_states, keep_at=(), param_jac=None,
            passes: int = 2) -> EkfResult:
    """Run the filter and smoother.

    Parameters
    ----------
    meas : (n, n_meas) measured model states (the first ``n_meas`` of the ``n_states``), SI.
    u : (n, n_inputs) inputs.
    dt : sample period, s.
    f, jac : the model's ``f(x, u, p)`` and ``jacobians(x, u, p) -> (A, B)``.
    params_of : theta (npar,) -> parameter object for ``f``.
    theta0, prior_var : initial parameter vector and its prior variances.
    r_var : (n_meas,) measurement noise variances; q : (n_states + npar,) process noise variances per step.
    keep_at : sample indexes at which to keep the first pass's filtered parameters (held-back validation).
    param_jac : optional ``(x, u, theta) -> (n_states, npar)`` ∂f/∂θ; default forward differences through ``f``.
    """
    from filterpy.kalman import update as kf_update

    n, n_meas = meas.shape
    npar = theta0.size
    ns = n_states
    nz = ns + npar
    H = np.zeros((n_meas, nz))
    H[:, :n_meas] = np.eye(n_meas)
    R = np.diag(r_var)
    Q = np.diag(q)

    def dfdtheta(x, um, th, p):
        if param_jac is not None:
            return param_jac(x, um, th)
        f0 = f(x, um, p)
        out = np.empty((ns, npar))
        for j in range(npar):
            h = 1e-6 * max(1.0, abs(th[j]))
            t2 = th.copy()
            t2[j] += h
            out[:, j] = (f(x, um, params_of(t2)) - f0) / h
        return out

    def one_pass(theta_init):
        x = np.zeros(nz)
        x[:n_meas] = meas[0]
        x[ns:] = theta_init
        P = np.diag(np.concatenate([np.r_[r_var * 4.0, np.full(ns - n_meas, 1e6)], prior_var]))
        xs = np.empty((n, nz))
        ps = np.empty((n, nz, nz))
        xp = np.empty((n, nz))
        pp = np.empty((n, nz, nz))
        fs = np.empty((n, nz, nz))
        xs[0], ps[0] = x, P
        kept = {}
        for k in range(1, n):
            th = x[ns:]
            p = params_of(th)
            s = x[:ns]
            s_pred, d_f = heun_predict(f, jac, s, u[k - 1], u[k], p, dt)
            um = 0.5 * (u[k - 1] + u[k])
            F = np.eye(nz)
            F[:ns, :ns] += d_f
            F[:ns, ns:] = dt * dfdtheta(s, um, th, p)
            x_pred = np.concatenate([s_pred, th])
            P_pred = F @ P @ F.T + Q
            x, P = kf_update(x_pred, P_pred, meas[k], R, H)  # filterpy's update, Joseph form
            xs[k], ps[k], xp[k], pp[k], fs[k] = x, P, x_pred, P_pred, F
            if k in keep_at:
                kept[k] = x[ns:].copy()
        # Rauch-Tung-Striebel pass (extended form: the prediction is the model's, not F x).
        xsm, psm = xs.copy(), ps.copy()
        for k in range(n - 2, -1, -1):
            C = np.linalg.solve(pp[k + 1].T, (ps[k] @ fs[k + 1].T).T).T
            xsm[k] = xs[k] + C @ (xsm[k + 1] - xp[k + 1])
            psm[k] = ps[k] + C @ (psm[k + 1] - pp[k + 1]) @ C.T
        return xsm, psm, kept

    xsm, psm, kept_first = one_pass(np.asarray(theta0, float))
    for _ in range(passes - 1):
        xsm, psm, _ = one_pass(xsm[0, ns:])
    return EkfResult(xsm, psm, kept_first)
