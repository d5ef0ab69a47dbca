"""Composite (slow/fast) LQR for singularly perturbed systems: Chow & Kokotović (CONTROL_AND_MODEL §2.1).

Standard form, time in any unit the caller picks (the slow time scale is the natural one)::

    ẋ1   = A11 x1 + A12 x2 + B1 u                 slow states, n1
    ε ẋ2 = A21 x1 + A22 x2 + B2 u                 fast states, n2 (A22 Hurwitz)
    y    = C1 x1 + C2 x2,     J = ∫ (y'y + u'R u) dt

ε is dimensionless: the ratio of the fast time constant to the slow one (for a lateral axis (m/b)/T_slow,
:func:`epsilon_from_drag`; CAM §2.3.1). The design splits the problem in two ε-free halves:

* slow (ε = 0, x2 replaced by its quasi-steady value −A22⁻¹(A21 x1 + B2 u)): (A0, B0) with the output
  C0 x1 + D0 u, i.e. weights Q0 = C0'C0, R0 = R + D0'D0 and cross term N0 = C0'D0; gain G0 from the CARE;
* fast (stretched time t/ε, x1 frozen): (A22, B2) with weights C2'C2 and R; gain Gf from its CARE;

and recombines them as ``u = -[(I − Gf A22⁻¹ B2) G0 + Gf A22⁻¹ A21] x1 − Gf x2`` on the full plant. The composite
gain is ε-independent; ε only decides how close it is to the full-order optimum (gains O(ε), cost O(ε²)).

The discrete variant samples both halves with a zero-order hold at the control period (the cost sampled exactly,
Van Loan's block exponential), solves the two DAREs and recombines with the same formula (the quasi-steady fast state
of a ZOH-sampled fast system is the continuous one). Either way the composite gain is checked on the *full* plant
(continuous: every eigenvalue in the open left half-plane; discrete: spectral radius below one on the ZOH-sampled
full plant) and a failure raises ValueError saying which.

Pure numpy/scipy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ["SlowModel", "CompositeDesign", "slow_model", "full_plant", "composite_lqr", "composite_lqr_discrete",
           "optimal_lqr_gain", "feedback_cost", "sampled_lqr_weights", "zoh", "epsilon_from_drag"]

#: an A22 eigenvalue with real part above −this (relative to its size) counts as not Hurwitz
_HURWITZ_TOL = 1e-12


@dataclass(frozen=True)
class SlowModel:
    """Reduced (ε = 0) model: ẋ1 = A0 x1 + B0 u, output C0 x1 + D0 u; LQR weights Q0 = C0'C0, R0, N0."""

    A0: np.ndarray
    B0: np.ndarray
    C0: np.ndarray
    D0: np.ndarray
    R0: np.ndarray
    N0: np.ndarray


@dataclass(frozen=True)
class CompositeDesign:
    """Result of :func:`composite_lqr` (continuous, ``dt is None``) or :func:`composite_lqr_discrete`.

    ``gain`` (m, n1+n2) is the law ``u = -gain @ [x1; x2]``; ``slow_gain`` acts on x1 in the reduced model,
    ``fast_gain`` on the fast deviation x2 − x̄2. Poles are in the design's time unit: continuous eigenvalues
    (1/time) or, for a discrete design, z-plane eigenvalues of one sample. ``fast_poles`` are those of the fast
    subsystem in the original time (the stretched-time ones divided by ε). ``closed_loop_poles`` are of the full
    plant under the composite gain. ``spectral_abscissa`` is max Re of the continuous closed-loop poles (for a
    discrete design, ln(spectral radius)/dt, its continuous equivalent); ``spectral_radius`` is max |z| (nan for
    a continuous design).
    """

    eps: float
    dt: float | None
    gain: np.ndarray
    slow_gain: np.ndarray
    fast_gain: np.ndarray
    slow: SlowModel
    slow_riccati: np.ndarray
    fast_riccati: np.ndarray
    slow_poles: np.ndarray
    fast_poles: np.ndarray
    closed_loop_poles: np.ndarray
    spectral_abscissa: float
    spectral_radius: float

    @property
    def n_slow(self) -> int:
        return int(self.slow_gain.shape[1])

    @property
    def n_fast(self) -> int:
        return int(self.fast_gain.shape[1])


# ------------------------------------------------------------------------------------------------ checks
def _mat(name: str, a, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        column = rows is not None and arr.size == rows and cols in (None, 1) and rows != 1
        arr = arr.reshape(-1, 1) if column else arr.reshape(1, -1)
    if arr.ndim != 2 or (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        raise ValueError(f"{name} has shape {arr.shape}, expected ({rows}, {cols})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    return arr


def _check(A11, A12, A21, A22, B1, B2, C1, C2, R):
    A11 = _mat("A11", A11)
    n1 = A11.shape[0]
    A11 = _mat("A11", A11, n1, n1)
    A22 = _mat("A22", A22)
    n2 = A22.shape[0]
    A22 = _mat("A22", A22, n2, n2)
    A12 = _mat("A12", A12, n1, n2)
    A21 = _mat("A21", A21, n2, n1)
    B1 = _mat("B1", B1, n1)
    m = B1.shape[1]
    B2 = _mat("B2", B2, n2, m)
    C1 = _mat("C1", C1, None, n1)
    p = C1.shape[0]
    C2 = _mat("C2", C2, p, n2)
    R = _mat("R", R, m, m)
    if not np.allclose(R, R.T, rtol=1e-12, atol=1e-14 * max(1.0, float(np.abs(R).max()))):
        raise ValueError("R must be symmetric")
    if np.linalg.eigvalsh(0.5 * (R + R.T)).min() <= 0.0:
        raise ValueError("R must be positive definite")
    # A22 Hurwitz: the fast subsystem must settle by itself for x̄2 to exist and be the attractor (CAM §2.1)
    if np.linalg.cond(A22) > 1e12:
        raise ValueError(f"A22 is singular (condition number {np.linalg.cond(A22):.3g}): the fast states have no "
                         "quasi-steady value, so no slow model exists")
    lam = np.linalg.eigvals(A22)
    scale = max(1.0, float(np.abs(lam).max()))
    if lam.real.max() >= -_HURWITZ_TOL * scale:
        raise ValueError(f"A22 is not Hurwitz (eigenvalue with real part {lam.real.max():.3g} >= 0): the fast "
                         "subsystem is not stable, so the slow/fast split does not hold")
    return A11, A12, A21, A22, B1, B2, C1, C2, R


def _check_eps(eps: float) -> float:
    eps = float(eps)
    if not (math.isfinite(eps) and eps > 0.0):
        raise ValueError(f"eps must be a positive finite number, not {eps!r}")
    return eps


# ------------------------------------------------------------------------------------------------ pieces
def slow_model(A11, A12, A21, A22, B1, B2, C1, C2, R) -> SlowModel:
    """The reduced model of CAM §2.1 (C0 included, D0 once)."""
    A11, A12, A21, A22, B1, B2, C1, C2, R = _check(A11, A12, A21, A22, B1, B2, C1, C2, R)
    inv21 = np.linalg.solve(A22, A21)            # A22⁻¹ A21
    invB2 = np.linalg.solve(A22, B2)             # A22⁻¹ B2
    A0 = A11 - A12 @ inv21
    B0 = B1 - A12 @ invB2
    C0 = C1 - C2 @ inv21
    D0 = -C2 @ invB2
    R0 = R + D0.T @ D0
    N0 = C0.T @ D0
    return SlowModel(A0, B0, C0, D0, R0, N0)


def full_plant(A11, A12, A21, A22, B1, B2, eps) -> tuple[np.ndarray, np.ndarray]:
    """The full plant ẋ = A x + B u in the original time: the fast rows divided by ε."""
    eps = _check_eps(eps)
    A11, A12, A21, A22 = (np.atleast_2d(np.asarray(a, float)) for a in (A11, A12, A21, A22))
    B1, B2 = (np.asarray(b, float).reshape(a.shape[0], -1) for b, a in ((B1, A11), (B2, A22)))
    A = np.block([[A11, A12], [A21 / eps, A22 / eps]])
    B = np.vstack([B1, B2 / eps])
    return A, B


def _output(C1, C2) -> np.ndarray:
    return np.hstack([np.atleast_2d(np.asarray(C1, float)), np.atleast_2d(np.asarray(C2, float))])


def _composite(G0, Gf, A21, A22, B2) -> np.ndarray:
    inv21 = np.linalg.solve(A22, A21)
    invB2 = np.linalg.solve(A22, B2)
    m = G0.shape[0]
    g1 = (np.eye(m) - Gf @ invB2) @ G0 + Gf @ inv21
    return np.hstack([g1, Gf])


def _care_gain(A, B, Q, R, N=None, what="") -> tuple[np.ndarray, np.ndarray]:
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R, s=N)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"{what} CARE has no stabilising solution ({exc}): check stabilisability and weights")
    P = 0.5 * (P + P.T)
    rhs = B.T @ P if N is None else B.T @ P + N.T
    return P, np.linalg.solve(R, rhs)


def _dare_gain(A, B, Q, R, N=None, what="") -> tuple[np.ndarray, np.ndarray]:
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"{what} DARE has no stabilising solution ({exc}): check stabilisability and weights")
    P = 0.5 * (P + P.T)
    M = R + B.T @ P @ B
    rhs = B.T @ P @ A if N is None else B.T @ P @ A + N.T
    return P, np.linalg.solve(M, rhs)


def zoh(A, B, dt) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold sampling (Ad, Bd) of ẋ = A x + B u at period dt (block exponential)."""
    A = np.atleast_2d(np.asarray(A, float))
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    n, m = B.shape
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    return E[:n, :n], E[:n, n:]


def sampled_lqr_weights(A, B, Q, R, N, dt):
    """Exact sampled cost of ∫ (x'Qx + 2x'Nu + u'Ru) dt over one ZOH period (Van Loan 1978).

    With z = [x; u] and ż = F z (u held), the period cost is z_k' (∫₀^dt e^{F's} W e^{Fs} ds) z_k with
    W = [[Q, N], [N', R]]; the integral is E22' E12 of expm([[−F', W], [0, F]] dt).

    Returns (Ad, Bd, Qd, Rd, Nd)."""
    A = np.atleast_2d(np.asarray(A, float))
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    n, m = B.shape
    Q = np.atleast_2d(np.asarray(Q, float))
    R = np.atleast_2d(np.asarray(R, float))
    N = np.zeros((n, m)) if N is None else np.asarray(N, float).reshape(n, m)
    F = np.zeros((n + m, n + m))
    F[:n, :n], F[:n, n:] = A, B
    W = np.block([[Q, N], [N.T, R]])
    k = n + m
    big = np.zeros((2 * k, 2 * k))
    big[:k, :k], big[:k, k:], big[k:, k:] = -F.T, W, F
    E = scipy.linalg.expm(big * dt)
    E22, E12 = E[k:, k:], E[:k, k:]
    Wd = E22.T @ E12
    Wd = 0.5 * (Wd + Wd.T)
    return E22[:n, :n], E22[:n, n:], Wd[:n, :n], Wd[n:, n:], Wd[:n, n:]


# ------------------------------------------------------------------------------------------------ designs
def composite_lqr(A11, A12, A21, A22, B1, B2, C1, C2, R, eps) -> CompositeDesign:
    """Continuous composite LQR (CAM §2.1). Raises ValueError on bad input or an unstable full closed loop."""
    eps = _check_eps(eps)
    A11, A12, A21, A22, B1, B2, C1, C2, R = _check(A11, A12, A21, A22, B1, B2, C1, C2, R)
    s = slow_model(A11, A12, A21, A22, B1, B2, C1, C2, R)
    Ks, G0 = _care_gain(s.A0, s.B0, s.C0.T @ s.C0, s.R0, s.N0, "slow")
    Kf, Gf = _care_gain(A22, B2, C2.T @ C2, R, None, "fast")
    G = _composite(G0, Gf, A21, A22, B2)
    A, B = full_plant(A11, A12, A21, A22, B1, B2, eps)
    cl = np.linalg.eigvals(A - B @ G)
    abscissa = float(cl.real.max())
    if abscissa >= 0.0:
        raise ValueError(f"composite closed loop unstable on the full plant at eps={eps:g} (max Re = {abscissa:.3g}):"
                         " eps is too large for the slow/fast approximation")
    return CompositeDesign(eps=eps, dt=None, gain=G, slow_gain=G0, fast_gain=Gf, slow=s, slow_riccati=Ks,
                           fast_riccati=Kf, slow_poles=np.linalg.eigvals(s.A0 - s.B0 @ G0),
                           fast_poles=np.linalg.eigvals(A22 - B2 @ Gf) / eps, closed_loop_poles=cl,
                           spectral_abscissa=abscissa, spectral_radius=float("nan"))


def composite_lqr_discrete(A11, A12, A21, A22, B1, B2, C1, C2, R, eps, dt) -> CompositeDesign:
    """Discrete composite LQR at sample period ``dt`` (design time unit): ZOH + sampled cost + two DAREs.

    Raises ValueError on bad input or when the composite gain does not stabilise the ZOH-sampled full plant
    (spectral radius ≥ 1)."""
    eps = _check_eps(eps)
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive finite number, not {dt!r}")
    A11, A12, A21, A22, B1, B2, C1, C2, R = _check(A11, A12, A21, A22, B1, B2, C1, C2, R)
    s = slow_model(A11, A12, A21, A22, B1, B2, C1, C2, R)
    A0d, B0d, Q0d, R0d, N0d = sampled_lqr_weights(s.A0, s.B0, s.C0.T @ s.C0, s.R0, s.N0, dt)
    Ks, G0 = _dare_gain(A0d, B0d, Q0d, R0d, N0d, "slow")
    # fast subsystem in the original time: ẋ_f = (A22 x_f + B2 u_f)/ε
    Afd, Bfd, Qfd, Rfd, Nfd = sampled_lqr_weights(A22 / eps, B2 / eps, C2.T @ C2, R, None, dt)
    Kf, Gf = _dare_gain(Afd, Bfd, Qfd, Rfd, Nfd, "fast")
    G = _composite(G0, Gf, A21, A22, B2)
    A, B = full_plant(A11, A12, A21, A22, B1, B2, eps)
    Ad, Bd = zoh(A, B, dt)
    cl = np.linalg.eigvals(Ad - Bd @ G)
    rho = float(np.abs(cl).max())
    if not rho < 1.0:
        raise ValueError(f"composite closed loop unstable on the discretised full plant at eps={eps:g}, dt={dt:g}: "
                         f"spectral radius {rho:.4f} >= 1 (eps too large, or the period too long for the fast modes)")
    return CompositeDesign(eps=eps, dt=dt, gain=G, slow_gain=G0, fast_gain=Gf, slow=s, slow_riccati=Ks,
                           fast_riccati=Kf, slow_poles=np.linalg.eigvals(A0d - B0d @ G0),
                           fast_poles=np.linalg.eigvals(Afd - Bfd @ Gf), closed_loop_poles=cl,
                           spectral_abscissa=math.log(rho) / dt if rho > 0.0 else -math.inf, spectral_radius=rho)


# ------------------------------------------------------------------------------------------------ references
def optimal_lqr_gain(A11, A12, A21, A22, B1, B2, C1, C2, R, eps) -> tuple[np.ndarray, np.ndarray]:
    """Full-order optimum on the full plant: (gain K*, Riccati P*), ``u = -K* x``, J* = x0'P*x0."""
    A, B = full_plant(A11, A12, A21, A22, B1, B2, eps)
    C = _output(C1, C2)
    R = np.atleast_2d(np.asarray(R, float))
    P, K = _care_gain(A, B, C.T @ C, R, None, "full-order")
    return K, P


def feedback_cost(A, B, Q, R, G, x0) -> float:
    """J = ∫ (x'Qx + u'Ru) dt of ``u = -G x`` from x0 on ẋ = Ax + Bu: x0' P x0 with the closed-loop Lyapunov P.
    inf if the loop is unstable."""
    Acl = np.asarray(A, float) - np.asarray(B, float) @ np.asarray(G, float)
    if np.linalg.eigvals(Acl).real.max() >= 0.0:
        return math.inf
    G = np.asarray(G, float)
    P = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(np.asarray(Q, float) + G.T @ np.asarray(R, float) @ G))
    x0 = np.asarray(x0, float).reshape(-1)
    return float(x0 @ P @ x0)


def epsilon_from_drag(mass_kg: float, b_n_s_m: float, t_slow_s: float) -> float:
    """Dimensionless ε = (m/b)/T_slow of a lateral axis (CAM §2.3.1): the velocity (drag) time constant m/b over
    the slow time scale. Not ε = m, which has units of mass."""
    if not (mass_kg > 0.0 and b_n_s_m > 0.0 and t_slow_s > 0.0):
        raise ValueError(f"epsilon needs m, b, T_slow > 0 (got m={mass_kg!r} kg, b={b_n_s_m!r} N s/m, "
                         f"T_slow={t_slow_s!r} s)")
    return (mass_kg / b_n_s_m) / t_slow_s
