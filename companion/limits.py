"""What the companion may ask of the vehicle: :class:`SetpointLimits` clamps every outgoing setpoint before
:class:`companion.link.Link` sends it.

Speed, acceleration (the tilt limit), a position fence, and the battery power window of the pack at its present SOC
(C-rates and the SOC window, :func:`companion.dispatch.soc_limits_w`). A non-finite value anywhere in a setpoint is
not clamped but refused (:class:`NonFiniteSetpoint`): the control loop takes that as a failsafe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.model.constants import GRAVITY_M_S2

__all__ = ["SetpointLimits", "NonFiniteSetpoint", "all_finite"]


class NonFiniteSetpoint(ValueError):
    """A setpoint with a NaN or infinity in it: never sent; the loop goes to its failsafe."""


def all_finite(*arrays) -> bool:
    """Whether every value of every argument is finite (``None`` arguments, fields not sent, are skipped)."""
    for a in arrays:
        if a is not None and not np.all(np.isfinite(np.asarray(a, float))):
            return False
    return True


@dataclass
class SetpointLimits:
    """What the companion may ask of the vehicle. Every outgoing setpoint is clamped to these.

    speed_xy_m_s, speed_up_m_s, speed_dn_m_s : velocity limits, m/s (horizontal norm; climb; descent).
    accel_xy_m_s2 : horizontal acceleration limit, m/s^2 (default: g·tan(max tilt)).
    accel_z_m_s2 : vertical acceleration limit, m/s^2 (either sign).
    fence_radius_m, fence_alt_m : position targets are kept within this horizontal radius of the origin and
        between the ground (down = 0) and this height, m.
    params : plant parameters whose battery (C-rates, SOC window) bounds the battery setpoint; None: no bound.
    """

    speed_xy_m_s: float = 15.0
    speed_up_m_s: float = 2.5
    speed_dn_m_s: float = 1.5
    accel_xy_m_s2: float = GRAVITY_M_S2 * math.tan(math.radians(35.0))
    accel_z_m_s2: float = 5.0
    fence_radius_m: float = 5000.0
    fence_alt_m: float = 150.0
    params: object | None = None

    @classmethod
    def for_vehicle(cls, params, speed_xy_m_s: float, speed_up_m_s: float = 2.5, speed_dn_m_s: float = 1.5):
        """Limits from the plant parameters (tilt → horizontal acceleration) and the mission's speed limit."""
        tilt = float(params.airframe.max_tilt_rad)
        return cls(speed_xy_m_s=float(speed_xy_m_s), speed_up_m_s=speed_up_m_s, speed_dn_m_s=speed_dn_m_s,
                   accel_xy_m_s2=GRAVITY_M_S2 * math.tan(tilt), params=params)

    def clamp_position(self, pos) -> np.ndarray:
        """``pos`` (NED, m) pulled back radially inside the fence radius and clipped to [-fence_alt_m, 0] down."""
        p = np.array(pos, float)
        r = math.hypot(p[0], p[1])
        if r > self.fence_radius_m:
            p[:2] *= self.fence_radius_m / r
        p[2] = min(max(p[2], -self.fence_alt_m), 0.0)
        return p

    def clamp_velocity(self, vel) -> np.ndarray:
        """``vel`` (NED, m/s) scaled to the horizontal speed limit and clipped to the climb / descent limits."""
        v = np.array(vel, float)
        n = math.hypot(v[0], v[1])
        if n > self.speed_xy_m_s:
            v[:2] *= self.speed_xy_m_s / n
        v[2] = min(max(v[2], -self.speed_up_m_s), self.speed_dn_m_s)
        return v

    def clamp_accel(self, acc) -> np.ndarray:
        """``acc`` (NED, m/s^2) scaled to the horizontal (tilt) limit and clipped to ±accel_z_m_s2 down."""
        a = np.array(acc, float)
        n = math.hypot(a[0], a[1])
        if n > self.accel_xy_m_s2:
            a[:2] *= self.accel_xy_m_s2 / n
        a[2] = min(max(a[2], -self.accel_z_m_s2), self.accel_z_m_s2)
        return a

    def battery_window_w(self, soc: float) -> tuple[float, float]:
        """(lowest, highest) battery terminal power, W, at ``soc`` (charge < 0)."""
        if self.params is None or not math.isfinite(soc):
            return -math.inf, math.inf
        # deferred: the dispatch module loads SciPy, which limits without a battery bound never need
        from companion.dispatch import soc_limits_w
        chg, dis = soc_limits_w(min(max(soc, 0.0), 1.0), self.params)
        return -chg, dis

    def clamp_battery_w(self, power_w: float, soc: float) -> float:
        """``power_w`` clipped to :meth:`battery_window_w` at ``soc``, W."""
        lo, hi = self.battery_window_w(soc)
        return float(min(max(power_w, lo), hi))

    def check_position_target(self, pos, vel, acc) -> bool:
        """Whether a (pos, vel, acc) target is within these limits (each may be None)."""
        tol = 1e-6
        ok = True
        if pos is not None:
            p = np.asarray(pos, float)
            ok &= math.hypot(p[0], p[1]) <= self.fence_radius_m + tol and -self.fence_alt_m - tol <= p[2] <= tol
        if vel is not None:
            v = np.asarray(vel, float)
            ok &= math.hypot(v[0], v[1]) <= self.speed_xy_m_s + tol and \
                -self.speed_up_m_s - tol <= v[2] <= self.speed_dn_m_s + tol
        if acc is not None:
            a = np.asarray(acc, float)
            ok &= math.hypot(a[0], a[1]) <= self.accel_xy_m_s2 + tol and abs(a[2]) <= self.accel_z_m_s2 + tol
        return bool(ok)
