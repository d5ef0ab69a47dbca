"""Preview LQR (companion.preview) against independent solutions: CONTROL_AND_MODEL.md section 1.5.

Every random case draws from a seeded numpy Generator. Tolerances: 1e-9 relative for quantities
that are the same optimum computed two ways (the reference reports ~1e-15 agreement, so 1e-9 leaves
room for conditioning, not for a wrong index).
"""

from __future__ import annotations

import numpy as np
import pytest
import control

from companion.preview import (
    batch_qp_solution,
    cost,
    finite_horizon_lqr_known_disturbance,
    optimal_cost,
    preview_feedforward_seq,
    preview_gain,
    preview_lqr_step,
    simulate_policy,
    thesis_printed_index_policy,
)

REL = 1e-9


def _random_system(rng: np.random.Generator, n: int, m: int, rho: float = 1.05):
    """Random controllable (A, B) with spectral radius ``rho`` (slightly unstable by default), PD weights."""
    while True:
        A = rng.standard_normal((n, n))
        A *= rho / max(abs(np.linalg.eigvals(A)))
        B = rng.standard_normal((n, m))
        ctrb = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
        if np.linalg.matrix_rank(ctrb) == n:
            break
    L = rng.standard_normal((n, n))
    Q = L @ L.T / n + 0.1 * np.eye(n)
    Lr = rng.standard_normal((m, m))
    R = Lr @ Lr.T / m + 0.1 * np.eye(m)
    return A, B, Q, R


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / max(np.linalg.norm(np.ravel(b)), 1e-300))


@pytest.mark.parametrize("seed,n,m,T", [(0, 3, 2, 25), (1, 4, 1, 30), (2, 2, 2, 15), (3, 5, 3, 20)])
def test_recursion_matches_batch_qp(seed, n, m, T):
    rng = np.random.default_rng(seed)
    A, B, Q, R = _random_system(rng, n, m)
    Lf = rng.standard_normal((n, n))
    Qf = Lf @ Lf.T
    x0 = rng.standard_normal(n)
    w = rng.standard_normal((T, n))

    K_seq, k_seq, P_seq, s_seq = finite_horizon_lqr_known_disturbance(A, B, Q, R, Qf, w)
    x_rec, u_rec = simulate_policy(A, B, K_seq, k_seq, x0, w)
    J_rec = cost(Q, R, Qf, x_rec, u_rec)
    u_qp, x_qp, J_qp = batch_qp_solution(A, B, Q, R, Qf, x0, w)

    assert K_seq.shape == (T, m, n) and k_seq.shape == (T, m)
    assert P_seq.shape == (T + 1, n, n) and s_seq.shape == (T + 1, n)
    np.testing.assert_array_equal(P_seq[-1], Qf)
    np.testing.assert_array_equal(s_seq[-1], 0.0)
    assert _rel(u_rec, u_qp) < REL
    assert _rel(x_rec, x_qp) < REL
    assert abs(J_rec - J_qp) / J_qp < REL
    # Value identity (section 1.5 test 2): x0'P0x0 + 2 s0'x0 + q0 is the realised optimal cost.
    assert abs(optimal_cost(A, B, Q, R, Qf, x0, w) - J_qp) / J_qp < REL


def test_singular_terminal_weight_is_fine():
    # Qf = 0 makes P_T singular; the inverse-free recursion must not care (thesis T-4.43 uses P^{-1}).
    rng = np.random.default_rng(10)
    A, B, Q, R = _random_system(rng, 3, 1)
    w = rng.standard_normal((12, 3))
    x0 = rng.standard_normal(3)
    K_seq, k_seq, _, _ = finite_horizon_lqr_known_disturbance(A, B, Q, R, np.zeros((3, 3)), w)
    x, u = simulate_policy(A, B, K_seq, k_seq, x0, w)
    u_qp, _, J_qp = batch_qp_solution(A, B, Q, R, np.zeros((3, 3)), x0, w)
    assert _rel(u, u_qp) < REL
    assert abs(cost(Q, R, np.zeros((3, 3)), x, u) - J_qp) / J_qp < REL


@pytest.mark.parametrize("seed,k", [(20, 1), (21, 5), (22, 12)])
def test_k_step_preview_equals_mpc_first_move(seed, k):
    rng = np.random.default_rng(seed)
    n, m = 3, 2
    A, B, Q, R = _random_system(rng, n, m)
    gain = preview_gain(A, B, Q, R, k)
    x0 = rng.standard_normal(n)
    w = rng.standard_normal((k, n))
    u_preview = preview_lqr_step(x0, w, gain)
    u_mpc, _, _ = batch_qp_solution(A, B, Q, R, gain.P, x0, w)
    assert _rel(u_preview, u_mpc[0]) < REL


def test_receding_preview_matches_stepwise_calls():
    rng = np.random.default_rng(30)
    A, B, Q, R = _random_system(rng, 3, 2)
    T, k = 20, 6
    gain = preview_gain(A, B, Q, R, k)
    w = rng.standard_normal((T, 3))
    x0 = rng.standard_normal(3)
    x, u = simulate_policy(A, B, gain.K, preview_feedforward_seq(gain, w), x0, w)
    for t in range(T):
        np.testing.assert_allclose(preview_lqr_step(x[t], w[t:t + k], gain), u[t], rtol=0, atol=1e-12)
    with pytest.raises(ValueError):
        preview_lqr_step(x0, np.zeros((k + 1, 3)), gain)


def _preview_cost(A, B, Q, R, x0, w, k):
    gain = preview_gain(A, B, Q, R, k)
    x, u = simulate_policy(A, B, gain.K, preview_feedforward_seq(gain, w), x0, w)
    return cost(Q, R, gain.P, x, u), gain


def test_full_preview_is_the_optimum_and_excess_is_the_neglected_tail():
    rng = np.random.default_rng(40)
    n, m, T = 3, 2, 40
    A, B, Q, R = _random_system(rng, n, m, rho=1.02)
    x0 = rng.standard_normal(n)
    w = rng.standard_normal((T, n))
    J_star = batch_qp_solution(A, B, Q, R, preview_gain(A, B, Q, R, 0).P, x0, w)[2]
    J_full, _ = _preview_cost(A, B, Q, R, x0, w, T)
    assert abs(J_full - J_star) / J_star < REL
    # With terminal cost P every P_t = P, so the only difference from the optimum is the truncated
    # feed-forward tail d_t, and completing the square gives J(k) - J* = sum_t d_t' M d_t exactly.
    for k in (0, 3, 10):
        J_k, gain = _preview_cost(A, B, Q, R, x0, w, k)
        full = preview_gain(A, B, Q, R, T)
        M = R + B.T @ gain.P @ B
        excess = 0.0
        for t in range(T):
            d = np.einsum("imn,in->m", full.G[k:T - t], w[t + k:T]) if T - t > k else np.zeros(m)
            excess += d @ M @ d
        assert J_k >= J_star * (1 - REL)
        assert abs((J_k - J_star) - excess) / J_star < 1e-8


def test_expected_cost_non_increasing_in_k():
    # Averaged over 300 seeded realisations of i.i.d. zero-mean w (the setting of Yu et al. 2020).
    rng = np.random.default_rng(50)
    n, m, T, N = 3, 2, 30, 300
    A, B, Q, R = _random_system(rng, n, m, rho=1.05)
    x0s = rng.standard_normal((N, n))
    ws = rng.standard_normal((N, T, n))
    ks = [0, 1, 2, 4, 8, 16, T]
    means = []
    for k in ks:
        means.append(np.mean([_preview_cost(A, B, Q, R, x0s[i], ws[i], k)[0] for i in range(N)]))
    J_star = np.mean([batch_qp_solution(A, B, Q, R, preview_gain(A, B, Q, R, 0).P, x0s[i], ws[i])[2]
                      for i in range(N)])
    assert all(a >= b for a, b in zip(means, means[1:])), means
    assert means[0] > means[-1] * 1.01  # preview is worth something on this example
    assert abs(means[-1] - J_star) / J_star < REL


def test_scalar_realised_cost_is_monotone_in_k():
    # Scalar case: the neglected tail is d_t(k) = f^k tau_{t+k} (tau the full feed-forward), so
    # J(k) - J* = f^(2k) sum_{s>=k} g tau_s^2 falls with k for every realisation.
    rng = np.random.default_rng(80)
    A, B, Q, R = np.array([[1.1]]), np.array([[0.4]]), np.array([[2.0]]), np.array([[0.5]])
    for _ in range(20):
        w = rng.standard_normal((12, 1))
        x0 = rng.standard_normal(1)
        J = [_preview_cost(A, B, Q, R, x0, w, k)[0] for k in range(13)]
        assert all(a >= b * (1 - REL) for a, b in zip(J, J[1:])), J


def test_realised_cost_need_not_be_monotone_in_k_for_matrices():
    # With n > 1, (F')^k need not shrink in the B M^-1 B' norm, so one realisation can be hurt by
    # more preview: here one-step preview (thesis Alg. 2) costs 1.5x the blind LQR. "Non-increasing
    # in k" (reference 1.3/1.5) holds in expectation, or per realisation only for scalar systems.
    rng = np.random.default_rng(12)
    A, B, Q, R = _random_system(rng, 2, 1)
    w = rng.standard_normal((6, 2))
    J = [_preview_cost(A, B, Q, R, np.zeros(2), w, k)[0] for k in range(7)]
    assert J[1] > 1.4 * J[0]
    assert J[6] < J[0]  # full preview is still the optimum


@pytest.mark.parametrize("a,b,q,r", [(1.0, 1.0, 1.0, 1.0), (1.0, 0.5, 2.0, 3.0), (1.2, 0.3, 0.5, 0.1), (0.9, 2.0, 4.0, 1.0)])
def test_zero_disturbance_is_scalar_lqr_closed_form(a, b, q, r):
    # Scalar DARE: b^2 P^2 + (r - q b^2 - a^2 r) P - q r = 0, positive root.
    c = q * b**2 + a**2 * r - r
    P_closed = (c + np.sqrt(c**2 + 4 * b**2 * q * r)) / (2 * b**2)
    K_closed = a * b * P_closed / (r + b**2 * P_closed)
    A, B, Q, R = (np.array([[v]]) for v in (a, b, q, r))
    gain = preview_gain(A, B, Q, R, 5)
    assert abs(gain.P[0, 0] - P_closed) / P_closed < REL
    assert abs(gain.K[0, 0] - K_closed) / K_closed < REL
    # Long horizon from Qf = 0 converges to the DARE; with w = 0 the feed-forward is exactly zero.
    K_seq, k_seq, P_seq, s_seq = finite_horizon_lqr_known_disturbance(A, B, Q, R, np.zeros((1, 1)), np.zeros((400, 1)))
    assert abs(P_seq[0, 0, 0] - P_closed) / P_closed < REL
    np.testing.assert_array_equal(k_seq, 0.0)
    np.testing.assert_array_equal(s_seq, 0.0)
    np.testing.assert_array_equal(preview_lqr_step(np.array([2.0]), np.zeros((5, 1)), gain), -gain.K @ [2.0])


def test_continuous_limit_gives_sqrt_qr():
    # x' = u with cost int(q x^2 + r u^2): S = sqrt(q r). Euler-discretised with weights q dt, r dt,
    # P -> sqrt(q r) as dt -> 0 (error O(dt)); the house-style closed form.
    q, r = 3.0, 0.7
    for dt, tol in ((1e-2, 2e-2), (1e-4, 2e-4)):
        gain = preview_gain(np.array([[1.0]]), np.array([[dt]]), np.array([[q * dt]]), np.array([[r * dt]]), 0)
        assert abs(gain.P[0, 0] - np.sqrt(q * r)) / np.sqrt(q * r) < tol


@pytest.mark.parametrize("seed", [60, 61])
def test_zero_disturbance_matches_control_dlqr(seed):
    rng = np.random.default_rng(seed)
    A, B, Q, R = _random_system(rng, 4, 2)
    K_ref, S_ref, _ = control.dlqr(A, B, Q, R)
    gain = preview_gain(A, B, Q, R, 3)
    assert _rel(gain.K, K_ref) < REL
    assert _rel(gain.P, S_ref) < REL
    K_seq, k_seq, _, _ = finite_horizon_lqr_known_disturbance(A, B, Q, R, S_ref, np.zeros((10, 4)))
    for K in K_seq:
        assert _rel(K, K_ref) < 1e-8
    np.testing.assert_array_equal(k_seq, 0.0)


def test_thesis_printed_index_costs_more():
    rng = np.random.default_rng(70)
    n, m, T = 3, 2, 25
    A, B, Q, R = _random_system(rng, n, m)
    Qf = np.eye(n)
    x0 = rng.standard_normal(n)
    w = rng.standard_normal((T, n))
    K_seq, k_seq, _, _ = finite_horizon_lqr_known_disturbance(A, B, Q, R, Qf, w)
    J_opt = cost(Q, R, Qf, *simulate_policy(A, B, K_seq, k_seq, x0, w))
    K_th, k_th = thesis_printed_index_policy(A, B, Q, R, Qf, w)
    J_th = cost(Q, R, Qf, *simulate_policy(A, B, K_th, k_th, x0, w))
    np.testing.assert_array_equal(K_th, K_seq)  # only the feed-forward differs
    assert J_th > 1.5 * J_opt, (J_th, J_opt)  # 1.72x on this seed
