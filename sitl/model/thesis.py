"""The thesis model, eq. 2.26-2.30, exactly as printed (kept for reproduction; the default model is
:mod:`sitl.model.hybrid`, see CONTROL_AND_MODEL §2.3 for what is wrong with this one).

State ``x = [x, y, v_x, v_y, f]``, input ``u = [F_x, F_y, P_b]``, parameters :class:`ThesisParams`
(Tables 6.1/6.2 in :data:`THESIS_TABLE_6_1`; T_f taken in seconds although the table prints [1/s]).
"""

from __future__ import annotations

import numpy as np

from sitl.model.params import THESIS_TABLE_6_1, ThesisParams

__all__ = ["f", "jacobians", "trim_hover", "THESIS_TABLE_6_1", "ThesisParams"]


def f(x, u, p: ThesisParams) -> np.ndarray:
    """ẋ of thesis eq. 2.26-2.30.

    Parameters
    ----------
    x : (5,) [x_m, y_m, vx_m_s, vy_m_s, f] (lateral position and velocity, thesis frame; f as in Table 6.2).
    u : (3,) [Fx_n, Fy_n, Pb_w].
    """
    _, _, vx, vy, fuel = x
    fx, fy, pb = u
    return np.array([
        vx,                                                   # thesis eq. 2.26
        vy,                                                   # thesis eq. 2.27
        fx / p.m_kg - p.b_x_n_s_m / p.m_kg * vx,              # thesis eq. 2.28
        fy / p.m_kg - p.b_y_n_s_m / p.m_kg * vy,              # thesis eq. 2.29
        -p.alpha * fx * vx - p.beta * fy * vy - p.gamma * pb - fuel / p.t_f_s,   # thesis eq. 2.30 (sign as printed)
    ])


def jacobians(x, u, p: ThesisParams) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (A, B) = (∂f/∂x, ∂f/∂u) of :func:`f`. (The thesis's own linearisation drops A12 and the factor 2,
    CONTROL_AND_MODEL §2.3.6; these are the exact derivatives.)"""
    _, _, vx, vy, _ = x
    fx, fy, _ = u
    a = np.zeros((5, 5))
    a[0, 2] = a[1, 3] = 1.0
    a[2, 2] = -p.b_x_n_s_m / p.m_kg
    a[3, 3] = -p.b_y_n_s_m / p.m_kg
    a[4, 2] = -p.alpha * fx
    a[4, 3] = -p.beta * fy
    a[4, 4] = -1.0 / p.t_f_s
    b = np.zeros((5, 3))
    b[2, 0] = b[3, 1] = 1.0 / p.m_kg
    b[4, 0] = -p.alpha * vx
    b[4, 1] = -p.beta * vy
    b[4, 2] = -p.gamma
    return a, b


def trim_hover(p: ThesisParams, f0: float = 100.0, pos=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Hover equilibrium of eq. 2.26-2.30: v = 0, F = 0 and the P_b that zeroes ḟ, P_b = −f/(γ T_f).

    That this P_b is a *charging* power proportional to the fuel left is one of the oddities of the printed model
    (CONTROL_AND_MODEL §2.3.3-4): with F = 0 the model has no hover consumption at all."""
    x = np.array([pos[0], pos[1], 0.0, 0.0, f0])
    return x, np.array([0.0, 0.0, -f0 / (p.gamma * p.t_f_s)])
