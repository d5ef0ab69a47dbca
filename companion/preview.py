"""Disturbance-aware (preview) LQR for x_{t+1} = A x_t + B u_t + w_t with w known ahead.

Cost ``J = x_T' Q_f x_T + sum_{t<T} (x_t' Q x_t + u_t' R u_t)``. All functions are pure numpy/scipy;
nothing here does I/O. Equation numbers refer to shared/reference/CONTROL_AND_MODEL.md (section 1) and,
with a "T-" prefix, to the thesis.

Conventions (units are whatever the model uses; shapes are what matter):

- ``A`` (n, n), ``B`` (n, m), ``Q`` (n, n) PSD, ``R`` (m, m) PD, ``Qf`` (n, n) PSD.
- ``w_seq`` (T, n): row ``t`` is the disturbance that enters ``x_{t+1}``.
- ``x_seq`` (T+1, n), ``u_seq`` (T, m).
- An affine policy is ``u_t = -K_t x_t - k_t`` with ``K_seq`` (T, m, n) and ``k_seq`` (T, m).

The value function is ``V_t(x) = x' P_t x + 2 s_t' x + q_t``; ``s_t`` is the thesis's ``v_t / 2``
(T-4.42), kept halved so that no factor 2 or 1/4 appears in the recursions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = [
    "PreviewGain",
    "batch_qp_solution",
    "cost",
    "finite_horizon_lqr_known_disturbance",
    "optimal_cost",
    "preview_feedforward_seq",
    "preview_gain",
    "preview_lqr_step",
    "simulate_policy",
    "thesis_printed_index_policy",
]


def _as_2d(name: str, a, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    arr = np.atleast_2d(np.asarray(a, dtype=float))
    if arr.ndim != 2 or (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        raise ValueError(f"{name} has shape {arr.shape}, expected ({rows}, {cols})")
    return arr


def _check_system(A, B, Q, R, Qf=None):
    A = _as_2d("A", A)
    n = A.shape[0]
    A = _as_2d("A", A, n, n)
    B = _as_2d("B", B, n)
    m = B.shape[1]
    Q = _as_2d("Q", Q, n, n)
    R = _as_2d("R", R, m, m)
    Qf = None if Qf is None else _as_2d("Qf", Qf, n, n)
    return A, B, Q, R, Qf, n, m


def _w_rows(w_seq, n: int) -> np.ndarray:
    w = np.asarray(w_seq, dtype=float)
    if w.ndim == 1 and n == 1:
        w = w[:, None]
    if w.ndim != 2 or w.shape[1] != n:
        raise ValueError(f"w_seq has shape {w.shape}, expected (T, {n})")
    return w


def _backward_pass(A, B, Q, R, Qf, w_seq):
    """Exact finite-horizon recursion of section 1.2, returning also the constant term q_t."""
    A, B, Q, R, Qf, n, m = _check_system(A, B, Q, R, Qf)
    w = _w_rows(w_seq, n)
    T = w.shape[0]
    K_seq = np.zeros((T, m, n))
    k_seq = np.zeros((T, m))
    P_seq = np.zeros((T + 1, n, n))
    s_seq = np.zeros((T + 1, n))
    q_seq = np.zeros(T + 1)
    P_seq[T] = Qf
    for t in range(T - 1, -1, -1):
        P1, s1 = P_seq[t + 1], s_seq[t + 1]
        M = R + B.T @ P1 @ B
        # One factorisation serves the feedback and the feed-forward; M is PD because R is.
        cho = scipy.linalg.cho_factor(M)
        K = scipy.linalg.cho_solve(cho, B.T @ P1 @ A)
        # g is the costate seen by x_{t+1}: w_t acts on x_{t+1}, hence P_{t+1} w_t (not w_{t+1}, cf. T-4.41).
        g = P1 @ w[t] + s1
        Btg = B.T @ g
        k = scipy.linalg.cho_solve(cho, Btg)
        F = A - B @ K
        P = Q + A.T @ P1 @ F
        # Symmetrise so round-off does not accumulate an antisymmetric part over long horizons.
        P_seq[t] = 0.5 * (P + P.T)
        s_seq[t] = F.T @ g
        q_seq[t] = q_seq[t + 1] + w[t] @ P1 @ w[t] + 2.0 * s1 @ w[t] - Btg @ k
        K_seq[t], k_seq[t] = K, k
    return K_seq, k_seq, P_seq, s_seq, q_seq


def finite_horizon_lqr_known_disturbance(A, B, Q, R, Qf, w_seq):
    """Optimal affine policy for a finite horizon when every disturbance is known in advance.

    Minimises ``x_T' Qf x_T + sum_{t<T} (x_t' Q x_t + u_t' R u_t)`` subject to
    ``x_{t+1} = A x_t + B u_t + w_t``. The optimum is ``u_t = -K_t x_t - k_t`` (reference eq. 1.2)::

        M_t = R + B' P_{t+1} B,   K_t = M_t^{-1} B' P_{t+1} A,   F_t = A - B K_t
        P_t = Q + A' P_{t+1} F_t,                    P_T = Qf
        s_t = F_t' (P_{t+1} w_t + s_{t+1}),          s_T = 0
        k_t = M_t^{-1} B' (P_{t+1} w_t + s_{t+1})

    The feedback K_t is the ordinary Riccati gain; only the feed-forward k_t depends on w, and it
    depends on all future w through the costate s.

    Parameters
    ----------
    A : (n, n) array_like
        State matrix of one sample step.
    B : (n, m) array_like
        Input matrix.
    Q : (n, n) array_like
        Stage state weight, PSD, in cost units per (state unit)^2.
    R : (m, m) array_like
        Stage input weight, PD, in cost units per (input unit)^2.
    Qf : (n, n) array_like
        Terminal state weight, PSD. May be singular: no inverse of P is used.
    w_seq : (T, n) array_like
        Known disturbances in state units per step; row t enters x_{t+1}.

    Returns
    -------
    K_seq : (T, m, n) ndarray
        Feedback gains.
    k_seq : (T, m) ndarray
        Feed-forward terms, input units.
    P_seq : (T+1, n, n) ndarray
        Quadratic part of the cost-to-go, ``P_seq[T] == Qf``.
    s_seq : (T+1, n) ndarray
        Half the linear part of the cost-to-go (thesis ``v_t / 2``), ``s_seq[T] == 0``.
    """
    K_seq, k_seq, P_seq, s_seq, _ = _backward_pass(A, B, Q, R, Qf, w_seq)
    return K_seq, k_seq, P_seq, s_seq


def optimal_cost(A, B, Q, R, Qf, x0, w_seq) -> float:
    """Optimal cost from ``x0`` read off the value function, ``x0' P_0 x0 + 2 s_0' x0 + q_0``.

    Parameters are as in :func:`finite_horizon_lqr_known_disturbance`; ``x0`` is the (n,) initial
    state. The constant ``q_t`` follows the corrected T-4.44 (``S_t``, not ``S_{t+1}``), written in
    the inverse-free form ``q_t = q_{t+1} + w'P w + 2 s' w - g' B M^{-1} B' g`` with
    ``g = P_{t+1} w_t + s_{t+1}``.

    Returns
    -------
    float
        Cost in the units of Q and R.
    """
    _, _, P_seq, s_seq, q_seq = _backward_pass(A, B, Q, R, Qf, w_seq)
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    return float(x0 @ P_seq[0] @ x0 + 2.0 * s_seq[0] @ x0 + q_seq[0])


def simulate_policy(A, B, K_seq, k_seq, x0, w_seq):
    """Roll the plant forward under an affine policy ``u_t = -K_t x_t - k_t``.

    Parameters
    ----------
    A, B : array_like
        Plant, shapes (n, n) and (n, m).
    K_seq : (T, m, n) or (m, n) array_like
        Feedback gains; a single (m, n) gain is used at every step.
    k_seq : (T, m) array_like
        Feed-forward terms, input units.
    x0 : (n,) array_like
        Initial state.
    w_seq : (T, n) array_like
        Disturbances actually applied; row t enters x_{t+1}.

    Returns
    -------
    x_seq : (T+1, n) ndarray
    u_seq : (T, m) ndarray
    """
    A = _as_2d("A", A)
    B = _as_2d("B", B, A.shape[0])
    n, m = B.shape
    w = _w_rows(w_seq, n)
    T = w.shape[0]
    K = np.asarray(K_seq, dtype=float)
    if K.ndim == 2:
        K = np.broadcast_to(K, (T, m, n))
    k = np.asarray(k_seq, dtype=float).reshape(T, m)
    x_seq = np.zeros((T + 1, n))
    u_seq = np.zeros((T, m))
    x_seq[0] = np.asarray(x0, dtype=float).reshape(n)
    for t in range(T):
        u_seq[t] = -K[t] @ x_seq[t] - k[t]
        x_seq[t + 1] = A @ x_seq[t] + B @ u_seq[t] + w[t]
    return x_seq, u_seq


def cost(Q, R, Qf, x_seq, u_seq) -> float:
    """Realised quadratic cost ``x_T' Qf x_T + sum_{t<T} (x_t' Q x_t + u_t' R u_t)``.

    Parameters
    ----------
    Q, R, Qf : array_like
        Weights, shapes (n, n), (m, m), (n, n).
    x_seq : (T+1, n) array_like
        States x_0..x_T.
    u_seq : (T, m) array_like
        Inputs u_0..u_{T-1}.

    Returns
    -------
    float
        Cost in the units of Q and R.
    """
    x = np.atleast_2d(np.asarray(x_seq, dtype=float))
    u = np.asarray(u_seq, dtype=float).reshape(x.shape[0] - 1, -1)
    Q, R, Qf = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (Q, R, Qf))
    stage = np.einsum("ti,ij,tj->", x[:-1], Q, x[:-1]) + np.einsum("ti,ij,tj->", u, R, u)
    return float(stage + x[-1] @ Qf @ x[-1])


def batch_qp_solution(A, B, Q, R, Qf, x0, w_seq):
    """The same finite-horizon problem solved as one unconstrained QP over all inputs at once.

    Stacks ``X = Sx x0 + Su U + Sw W`` (reference eq. 1.5, test 1) and solves the normal equations
    ``(Su' Qbar Su + Rbar) U = -Su' Qbar (Sx x0 + Sw W)``. It shares no code with the recursion, which
    is why the tests use it as the independent check; it costs O((T m)^3), so it is for tests only.

    Parameters
    ----------
    A, B, Q, R, Qf : array_like
        As in :func:`finite_horizon_lqr_known_disturbance`.
    x0 : (n,) array_like
        Initial state.
    w_seq : (T, n) array_like
        Known disturbances; row t enters x_{t+1}.

    Returns
    -------
    u_seq : (T, m) ndarray
        Optimal open-loop inputs.
    x_seq : (T+1, n) ndarray
        Resulting states.
    J : float
        Optimal cost.
    """
    A, B, Q, R, Qf, n, m = _check_system(A, B, Q, R, Qf)
    w = _w_rows(w_seq, n)
    T = w.shape[0]
    x0 = np.asarray(x0, dtype=float).reshape(n)
    powers = [np.eye(n)]
    for _ in range(T):
        powers.append(A @ powers[-1])
    Sx = np.vstack(powers)  # x_t = A^t x0 + ...
    Su = np.zeros(((T + 1) * n, T * m))
    Sw = np.zeros(((T + 1) * n, T * n))
    for t in range(1, T + 1):
        for j in range(t):
            Apow = powers[t - 1 - j]
            Su[t * n:(t + 1) * n, j * m:(j + 1) * m] = Apow @ B
            Sw[t * n:(t + 1) * n, j * n:(j + 1) * n] = Apow
    Qbar = scipy.linalg.block_diag(*([Q] * T + [Qf]))
    Rbar = scipy.linalg.block_diag(*([R] * T))
    c = Sx @ x0 + Sw @ w.reshape(-1)
    H = Su.T @ Qbar @ Su + Rbar
    f = Su.T @ Qbar @ c
    U = scipy.linalg.solve(0.5 * (H + H.T), -f, assume_a="pos")
    X = c + Su @ U
    J = float(X @ Qbar @ X + U @ Rbar @ U)
    return U.reshape(T, m), X.reshape(T + 1, n), J


@dataclass(frozen=True)
class PreviewGain:
    """Infinite-horizon LQR with a k-step disturbance preview (reference eq. 1.3).

    Attributes
    ----------
    K : (m, n) ndarray
        Stabilising DARE feedback gain.
    P : (n, n) ndarray
        Stabilising DARE solution.
    F : (n, n) ndarray
        Closed-loop matrix ``A - B K``.
    G : (k, m, n) ndarray
        Preview gains ``G[i] = M^{-1} B' (F')^i P``, ``M = R + B' P B``; the law is
        ``u_t = -K x_t - sum_i G[i] w_{t+i}``.
    """

    K: np.ndarray
    P: np.ndarray
    F: np.ndarray
    G: np.ndarray

    @property
    def horizon_k(self) -> int:
        """Number of previewed disturbances, steps."""
        return int(self.G.shape[0])


def preview_gain(A, B, Q, R, horizon_k: int) -> PreviewGain:
    """Gains of the infinite-horizon k-step preview law.

    ``u_t = -K x_t - M^{-1} B' sum_{i=0}^{k-1} (F')^i P w_{t+i}``, with P the stabilising DARE
    solution, ``M = R + B'PB``, ``K = M^{-1}B'PA``, ``F = A - BK``. Unpreviewed disturbances are
    treated as zero (their certainty-equivalent value when zero-mean). The law equals the first
    move of k-horizon MPC with terminal cost P, since P is a fixed point of the Riccati map.
    The neglected tail shrinks like ``rho(F)^k``, so k should span several closed-loop time
    constants, not one step (thesis Alg. 2 uses one).

    Parameters
    ----------
    A, B, Q, R : array_like
        Plant and weights, shapes (n, n), (n, m), (n, n), (m, m); (A, B) stabilisable.
    horizon_k : int
        Preview length in steps, >= 0 (0 gives the blind certainty-equivalent LQR).

    Returns
    -------
    PreviewGain
    """
    A, B, Q, R, _, n, m = _check_system(A, B, Q, R)
    if horizon_k < 0:
        raise ValueError("horizon_k must be >= 0")
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    P = 0.5 * (P + P.T)
    M = R + B.T @ P @ B
    cho = scipy.linalg.cho_factor(M)
    K = scipy.linalg.cho_solve(cho, B.T @ P @ A)
    F = A - B @ K
    G = np.zeros((horizon_k, m, n))
    FtiP = P.copy()  # (F')^i P, built by repeated products to avoid matrix_power per i
    MinvBt = scipy.linalg.cho_solve(cho, B.T)
    for i in range(horizon_k):
        G[i] = MinvBt @ FtiP
        FtiP = F.T @ FtiP
    return PreviewGain(K=K, P=P, F=F, G=G)


def preview_lqr_step(x, w_preview, gain: PreviewGain) -> np.ndarray:
    """One move of the k-step preview law, ``u = -K x - sum_i G[i] w_preview[i]``.

    Parameters
    ----------
    x : (n,) array_like
        Current state x_t.
    w_preview : (j, n) array_like, j <= k
        Forecast w_t, w_{t+1}, ...; rows missing beyond j (e.g. near the end of a mission) count as
        zero.
    gain : PreviewGain
        From :func:`preview_gain`.

    Returns
    -------
    (m,) ndarray
        Input u_t.
    """
    n = gain.K.shape[1]
    w = _w_rows(np.reshape(np.asarray(w_preview, dtype=float), (-1, n)), n)
    if w.shape[0] > gain.horizon_k:
        # Silently dropping forecast rows would hide a mis-sized preview window.
        raise ValueError(f"{w.shape[0]} previewed rows but the gain has horizon {gain.horizon_k}")
    j = w.shape[0]
    ff = np.einsum("imn,in->m", gain.G[:j], w) if j else np.zeros(gain.K.shape[0])
    return -gain.K @ np.asarray(x, dtype=float).reshape(n) - ff


def preview_feedforward_seq(gain: PreviewGain, w_seq) -> np.ndarray:
    """Feed-forward ``k_t`` of the receding-horizon preview law over a whole disturbance sequence.

    At step t the window is ``w_seq[t : t+k]`` (shorter near the end, the rest taken as zero), so
    ``simulate_policy(A, B, gain.K, k_seq, x0, w_seq)`` reproduces calling :func:`preview_lqr_step`
    at every step.

    Parameters
    ----------
    gain : PreviewGain
    w_seq : (T, n) array_like
        Disturbances; row t enters x_{t+1}.

    Returns
    -------
    (T, m) ndarray
    """
    n = gain.K.shape[1]
    w = _w_rows(w_seq, n)
    T, k = w.shape[0], gain.horizon_k
    out = np.zeros((T, gain.K.shape[0]))
    for t in range(T):
        j = min(k, T - t)
        if j:
            out[t] = np.einsum("imn,in->m", gain.G[:j], w[t:t + j])
    return out


def thesis_printed_index_policy(A, B, Q, R, Qf, w_seq):
    """The feed-forward as printed in T-4.41, with ``P_{t+1} w_{t+1}`` in place of ``P_{t+1} w_t``.

    Kept only as a regression guard: the tests show it costs more than the correct law. The costate
    ``s`` is the correct one (T-4.43 is right); only the index in the feed-forward is shifted, with
    ``w_T`` taken as zero.

    Parameters
    ----------
    A, B, Q, R, Qf, w_seq : array_like
        As in :func:`finite_horizon_lqr_known_disturbance`.

    Returns
    -------
    K_seq : (T, m, n) ndarray
    k_seq : (T, m) ndarray
    """
    A, B, Q, R, Qf, n, m = _check_system(A, B, Q, R, Qf)
    w = _w_rows(w_seq, n)
    K_seq, _, P_seq, s_seq, _ = _backward_pass(A, B, Q, R, Qf, w)
    T = w.shape[0]
    w_next = np.vstack([w[1:], np.zeros((1, n))])
    k_seq = np.zeros((T, m))
    for t in range(T):
        P1 = P_seq[t + 1]
        M = R + B.T @ P1 @ B
        k_seq[t] = np.linalg.solve(M, B.T @ (P1 @ w_next[t] + s_seq[t + 1]))
    return K_seq, k_seq
