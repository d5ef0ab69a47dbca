"""Composite slow/fast LQR (companion.design) against the full-order optimum: CONTROL_AND_MODEL §2.1-§2.2.

The random system is drawn from a seeded numpy Generator. The near-optimality claims tested are the ones the theory
makes: cost gap O(ε²) (÷4 per halving of ε), gain gap O(ε) (÷2 per halving).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from companion.design import (
    composite_lqr,
    composite_lqr_discrete,
    epsilon_from_drag,
    feedback_cost,
    full_plant,
    optimal_lqr_gain,
    sampled_lqr_weights,
    slow_model,
    zoh,
)
from sitl.model.params import THESIS_TABLE_6_1

EPS_SWEEP = (0.1, 0.05, 0.025, 0.0125)      # the sweep of CAM §2.2


def _system(seed: int = 0):
    """Random 2 + 2 state, 1 input system with A22 Hurwitz (eigenvalues shifted left of −1)."""
    rng = np.random.default_rng(seed)
    A11, A12, A21 = (rng.standard_normal((2, 2)) for _ in range(3))
    A22 = rng.standard_normal((2, 2))
    A22 -= (np.abs(np.linalg.eigvals(A22)).max() + 1.0) * np.eye(2)
    B1, B2 = rng.standard_normal((2, 1)), rng.standard_normal((2, 1))
    C1, C2 = rng.standard_normal((2, 2)), rng.standard_normal((2, 2))
    return dict(A11=A11, A12=A12, A21=A21, A22=A22, B1=B1, B2=B2, C1=C1, C2=C2, R=np.eye(1))


def _plant_args(s):
    return s["A11"], s["A12"], s["A21"], s["A22"], s["B1"], s["B2"]


def _args(s):
    return (*_plant_args(s), s["C1"], s["C2"], s["R"])


def _gaps(s, x0):
    C = np.hstack([s["C1"], s["C2"]])
    cost_gap, gain_gap = [], []
    for eps in EPS_SWEEP:
        d = composite_lqr(*_args(s), eps)
        A, B = full_plant(*_plant_args(s), eps)
        K, P = optimal_lqr_gain(*_args(s), eps)
        j_c = feedback_cost(A, B, C.T @ C, s["R"], d.gain, x0)
        j_opt = float(x0 @ P @ x0)
        assert j_c >= j_opt * (1 - 1e-10), "the composite cannot beat the optimum"
        cost_gap.append(j_c - j_opt)
        gain_gap.append(float(np.linalg.norm(d.gain - K)))
    return np.array(cost_gap), np.array(gain_gap)


def test_cost_gap_is_second_order_in_eps():
    s = _system(0)
    cost_gap, _ = _gaps(s, np.ones(4))
    ratios = cost_gap[:-1] / cost_gap[1:]
    # O(ε²) gives 4 per halving; higher-order terms at ε = 0.1 move it by ~5 % here (CAM §2.2 saw 4.2, 4.1, 4.1).
    # [3, 5] separates it from O(ε) (2) and O(ε³) (8).
    assert np.all((ratios > 3.0) & (ratios < 5.0)), ratios
    assert cost_gap[-1] < cost_gap[0] / 30.0      # three halvings: ~1/64 of the ε = 0.1 gap (1/8 if only O(ε))


def test_composite_gain_tends_to_optimal_gain():
    s = _system(0)
    _, gain_gap = _gaps(s, np.ones(4))
    ratios = gain_gap[:-1] / gain_gap[1:]
    assert np.all((ratios > 1.6) & (ratios < 2.5)), ratios        # O(ε): 2 per halving
    K, _ = optimal_lqr_gain(*_args(s), EPS_SWEEP[-1])
    assert gain_gap[-1] < 0.05 * np.linalg.norm(K)               # within 5 % at ε = 0.0125


def test_composite_gain_does_not_depend_on_eps():
    # Both halves are designed on ε-free models: ε only enters the full plant, i.e. the check.
    s = _system(0)
    g1 = composite_lqr(*_args(s), 0.1).gain
    g2 = composite_lqr(*_args(s), 0.01).gain
    np.testing.assert_allclose(g1, g2, rtol=1e-12)


def test_slow_model_is_the_quasi_steady_state():
    # Independent check of A0, B0, C0, D0: put x2 at its quasi-steady value and evaluate the full model.
    s = _system(1)
    sm = slow_model(*_args(s))
    rng = np.random.default_rng(7)
    for _ in range(5):
        x1, u = rng.standard_normal(2), rng.standard_normal(1)
        x2 = np.linalg.solve(s["A22"], -(s["A21"] @ x1 + s["B2"] @ u))
        np.testing.assert_allclose(s["A22"] @ x2 + s["A21"] @ x1 + s["B2"] @ u, 0.0, atol=1e-12)
        np.testing.assert_allclose(sm.A0 @ x1 + sm.B0 @ u, s["A11"] @ x1 + s["A12"] @ x2 + s["B1"] @ u, atol=1e-12)
        np.testing.assert_allclose(sm.C0 @ x1 + sm.D0 @ u, s["C1"] @ x1 + s["C2"] @ x2, atol=1e-12)
    np.testing.assert_allclose(sm.R0, s["R"] + sm.D0.T @ sm.D0)
    np.testing.assert_allclose(sm.N0, sm.C0.T @ sm.D0)


def test_sampled_weights_match_quadrature():
    # Van Loan's block exponential against direct quadrature of the period cost, on a random (A, B, W).
    rng = np.random.default_rng(3)
    A, B = rng.standard_normal((3, 3)), rng.standard_normal((3, 2))
    L = rng.standard_normal((5, 5))
    W = L @ L.T
    Q, N, R = W[:3, :3], W[:3, 3:], W[3:, 3:]
    dt = 0.3
    Ad, Bd, Qd, Rd, Nd = sampled_lqr_weights(A, B, Q, R, N, dt)
    F = np.zeros((5, 5))
    F[:3, :3], F[:3, 3:] = A, B

    def integrand(t):
        E = scipy.linalg.expm(F * t)
        return (E.T @ W @ E).ravel()

    ref = scipy.integrate.quad_vec(integrand, 0.0, dt, epsabs=1e-13, epsrel=1e-12)[0].reshape(5, 5)
    np.testing.assert_allclose(np.block([[Qd, Nd], [Nd.T, Rd]]), ref, rtol=1e-9, atol=1e-12)
    Ad2, Bd2 = zoh(A, B, dt)
    np.testing.assert_allclose(Ad, scipy.linalg.expm(A * dt), rtol=1e-12)
    np.testing.assert_allclose(Ad2, Ad)
    np.testing.assert_allclose(Bd, Bd2)


def test_discrete_closed_loop_is_stable_and_tends_to_continuous():
    s = _system(0)
    cont = composite_lqr(*_args(s), 0.05)
    for dt in (0.05, 1e-4):
        d = composite_lqr_discrete(*_args(s), 0.05, dt)
        A, B = full_plant(*_plant_args(s), 0.05)
        Ad, Bd = zoh(A, B, dt)
        rho = float(np.abs(np.linalg.eigvals(Ad - Bd @ d.gain)).max())
        assert rho == pytest.approx(d.spectral_radius, rel=1e-12)
        assert rho < 1.0
        assert d.dt == dt and d.eps == 0.05
    # ZOH design → continuous design as dt → 0, O(dt·|fast pole|): the fast poles sit near −100 (A22/ε), so
    # dt = 1e-4 leaves ~1 %; 2 % per entry is the bound (it was 49 % at dt = 0.01).
    np.testing.assert_allclose(d.gain, cont.gain, rtol=0.02)
    assert d.spectral_abscissa == pytest.approx(cont.spectral_abscissa, rel=1e-3)


def test_poles_reported():
    s = _system(0)
    d = composite_lqr(*_args(s), 0.05)
    assert d.slow_poles.shape == (2,) and d.fast_poles.shape == (2,)
    assert np.all(d.slow_poles.real < 0) and np.all(d.fast_poles.real < 0)
    # fast poles in the original time are the stretched-time ones divided by ε: far left of the slow ones
    assert d.fast_poles.real.max() < 10 * d.slow_poles.real.min()
    np.testing.assert_allclose(d.closed_loop_poles.real.max(), d.spectral_abscissa)


def _bad(s, **changes):
    t = dict(s)
    t.update(changes)
    return _args(t)


def test_singular_a22_raises():
    s = _system(0)
    with pytest.raises(ValueError, match="A22 is singular"):
        composite_lqr(*_bad(s, A22=np.array([[-1.0, 2.0], [0.5, -1.0]])), 0.05)


def test_non_hurwitz_a22_raises():
    s = _system(0)
    with pytest.raises(ValueError, match="A22 is not Hurwitz"):
        composite_lqr(*_bad(s, A22=np.array([[0.5, 0.0], [0.0, -2.0]])), 0.05)
    with pytest.raises(ValueError, match="A22 is not Hurwitz"):
        composite_lqr_discrete(*_bad(s, A22=np.array([[0.0, 1.0], [-1.0, 0.0]])), 0.05, 0.01)


@pytest.mark.parametrize("eps", [0.0, -0.1, float("nan"), float("inf")])
def test_bad_eps_raises(eps):
    with pytest.raises(ValueError, match="eps"):
        composite_lqr(*_args(_system(0)), eps)


def test_shape_mismatch_raises():
    s = _system(0)
    with pytest.raises(ValueError, match="B2"):
        composite_lqr(*_bad(s, B2=np.ones((3, 1))), 0.05)


def test_eps_too_large_raises():
    # ẋ1 = x1 + x2, ε ẋ2 = −x2 + u, cost on x1 only: Gf = 0 and u = −G0 x1 gives the characteristic polynomial
    # s² + (1/ε − 1) s + (G0 − 1)/ε, unstable for every ε > 1 whatever G0.
    args = ([[1.0]], [[1.0]], [[0.0]], [[-1.0]], [[0.0]], [[1.0]], [[1.0]], [[0.0]], [[0.1]])
    assert composite_lqr(*args, 0.5).spectral_abscissa < 0
    with pytest.raises(ValueError, match="unstable on the full plant"):
        composite_lqr(*args, 2.0)
    with pytest.raises(ValueError, match="spectral radius"):
        composite_lqr_discrete(*args, 2.0, 0.1)


def test_epsilon_from_drag_thesis_values():
    # CAM §2.3.1: m/b_x = 9.2 s, m/b_y = 24.9 s against T_f = 398 s gives ε ≈ 0.023 / 0.063
    t = THESIS_TABLE_6_1
    assert epsilon_from_drag(t.m_kg, t.b_x_n_s_m, t.t_f_s) == pytest.approx(0.023, abs=5e-4)
    assert epsilon_from_drag(t.m_kg, t.b_y_n_s_m, t.t_f_s) == pytest.approx(0.063, abs=5e-4)
    with pytest.raises(ValueError):
        epsilon_from_drag(18.0, 0.0, 10.0)
