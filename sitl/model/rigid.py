"""Rigid-body hexa-X multirotor: six motors commanded by PWM, for ArduCopter's JSON physics backend.

The translational model of the project (:mod:`sitl.plant`, CONTROL_AND_MODEL §3.1-3.2) takes an attitude and a
total thrust; real firmware instead commands six motor PWMs and flies the attitude itself. This module turns the
PWMs into thrust and torque and integrates a rigid body, with the SAME translational forces as the plant:

- **Throttle** of a motor, ``a = (pwm − MOT_PWM_MIN) / (MOT_PWM_MAX − MOT_PWM_MIN)`` clamped to [0, 1].
- **Thrust curve** (the inverse of what ArduPilot's ``AP_MotorsMulticopter`` applies, so its linearisation is exact):
  ArduPilot maps a thrust demand f ∈ [0, 1] to ``u = ((e − 1) + sqrt((1 − e)² + 4 e f)) / (2 e)`` (MOT_THST_EXPO e,
  battery-voltage scaling off), then to ``a = MOT_SPIN_MIN + (MOT_SPIN_MAX − MOT_SPIN_MIN) u``. So a motor at
  throttle a gives ``u = (a − spin_min) / (spin_max − spin_min)`` and thrust ``T = T_max,motor ((1 − e) u + e u²)``
  (eq. R1), with ``T_max,motor = AirframeParams.max_thrust_n / n_rotors``. Below MOT_SPIN_MIN a motor gives none.
- **Motor lag**: each thrust follows its target with a first-order lag ``τ_m`` (eq. R2, exact for a held target).
- **Geometry and spin** (ArduPilot's ``AP_MotorsMatrix`` hexa X, motors 1..6 at 90°, −90°, −30°, 150°, 30°, −150°
  from the nose, clockwise positive seen from above; yaw factors CW −1, CCW +1 in that order: −1, +1, −1, +1, +1, −1).
  Motor i at ``r_i = L (cos θ_i, sin θ_i, 0)`` (FRD), thrust ``(0, 0, −T_i)``: torque ``τ = Σ r_i × F_i``, i.e.
  ``τ_x = −Σ y_i T_i``, ``τ_y = Σ x_i T_i`` (eq. R3), and the rotor reaction ``τ_z = Σ k_i k_Q T_i`` with k_i the
  yaw factor (a CCW rotor turns the body clockwise seen from above, +z in FRD) (eq. R4).
- **Reaction torque per thrust** ``k_Q = Q / T = P_shaft,hover / (Ω T)`` at the hover of one rotor, from the same
  momentum theory as the power model (CAM §3.2: ``P = T^1.5 / sqrt(2 ρ A_1) / FM``, Ω = tip speed / R): ≈ 0.021 m.
- **Rotation**: Euler's equation ``I ω̇ = τ − ω × I ω`` (eq. R5), the attitude quaternion ``q̇ = ½ q ⊗ (0, ω)``
  integrated exactly for the step's rate (eq. R6).
- **Translation**: ``m a = R(q) (0, 0, −ΣT) − D(v_a) + m g e_down`` (eq. R7) with the drag of
  :func:`sitl.model.airframe.drag_axis_n` along the heading frame's forward/right axes and ``b_z v_a,d`` vertically,
  exactly as :class:`sitl.plant.Plant` applies it (:func:`translational_accel_ned`, a test holds the two equal).
- **IMU**: the specific force in the body frame ``f_b = Rᵀ (a − g e_down)`` (eq. R8), which on the ground is the
  ground's reaction (−g along body z when level); the gyro reads ω.
- **Ground contact**: on the ground (down position 0, not climbing) the vehicle stands level at its heading, at rest,
  until the thrust's vertical part exceeds the weight.
- **Rotor power** for the powertrain: :func:`sitl.model.rotor.shaft_power_w` on the total thrust, the horizontal
  airspeed and the thrust's work ``T⃗·v⃗_a``, then :func:`sitl.model.rotor.electrical_power_w`, as the plant does.

Inertia estimate (``RigidParams`` defaults) for the ~18 kg hexa with 28" props: adjacent motors of a hexagon are one
arm length apart, so the 0.71 m props need an arm of ~0.8 m (a 1.6 m motor-to-motor frame, the size sold for 28").
Six motor+prop+ESC sets of ~0.6 kg at 0.8 m give ``I_z = 6 · 0.6 · 0.8² = 2.30 kg m²`` and, for a ring,
``I_x = I_y = I_z / 2``; six 0.2 kg arms as rods add ``6 · 0.2 · 0.8² / 3 = 0.26`` to I_z (0.13 to I_x, I_y); the
remaining 13.2 kg (engine-generator, fuel, battery, payload) as a 0.4 × 0.4 × 0.3 m box adds
``13.2 (0.4² + 0.4²) / 12 = 0.35`` to I_z and ``13.2 (0.4² + 0.3²) / 12 = 0.28`` to I_x, I_y. Total ≈ (1.55, 1.55,
2.9) kg m². Motor lag 0.08 s: large low-kV motors on 28" props spin up in 50-100 ms.

Plain floats throughout: the JSON backend steps this 400-1200 times per simulated second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.model.airframe import drag_axis_n
from sitl.model.constants import GRAVITY_M_S2
from sitl.model.params import AirframeParams
from sitl.model.rotor import electrical_power_w, hover_ideal_power_w, shaft_power_w

__all__ = ["HEXA_X", "RigidParams", "RigidBody", "throttle_from_pwm", "thrust_fraction", "pwm_for_thrust_fraction",
           "torque_per_thrust_m", "translational_accel_ned", "quat_from_euler", "euler_from_quat",
           "rotation_matrix"]

#: ArduPilot AP_MotorsMatrix hexa X, motors 1..6: (angle from the nose, deg, clockwise positive; yaw factor:
#: −1 a clockwise rotor, +1 a counter-clockwise one)
HEXA_X: tuple[tuple[float, float], ...] = ((90.0, -1.0), (-90.0, 1.0), (-30.0, -1.0), (150.0, 1.0), (30.0, 1.0),
                                           (-150.0, -1.0))


@dataclass(frozen=True)
class RigidParams:
    """What the rigid body adds to :class:`sitl.model.params.AirframeParams` (estimates: module docstring)."""

    arm_m: float = 0.80                 # motor distance from the centre (28" props on a hexagon)
    inertia_xx_kg_m2: float = 1.55
    inertia_yy_kg_m2: float = 1.55
    inertia_zz_kg_m2: float = 2.90
    motor_time_constant_s: float = 0.08
    # the ArduPilot parameters the thrust curve is matched to (ardupilot/params/plant.parm sets the same values)
    pwm_min_us: float = 1000.0          # MOT_PWM_MIN
    pwm_max_us: float = 2000.0          # MOT_PWM_MAX
    spin_min: float = 0.15              # MOT_SPIN_MIN
    spin_max: float = 0.95              # MOT_SPIN_MAX
    thrust_expo: float = 0.55           # MOT_THST_EXPO (large props: 0.5-0.6)


def throttle_from_pwm(pwm_us: float, rp: RigidParams) -> float:
    """Motor throttle a ∈ [0, 1] from its PWM, µs."""
    a = (pwm_us - rp.pwm_min_us) / (rp.pwm_max_us - rp.pwm_min_us)
    return 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)


def thrust_fraction(throttle: float, rp: RigidParams) -> float:
    """Thrust as a fraction of a motor's maximum at throttle a (eq. R1): ``(1 − e) u + e u²``, u the throttle
    above MOT_SPIN_MIN scaled to the spin range, clamped to [0, 1]."""
    u = (throttle - rp.spin_min) / (rp.spin_max - rp.spin_min)
    if u <= 0.0:
        return 0.0
    if u > 1.0:
        u = 1.0
    e = rp.thrust_expo
    return (1.0 - e) * u + e * u * u


def pwm_for_thrust_fraction(fraction: float, rp: RigidParams) -> float:
    """The PWM (µs) ArduPilot outputs for a thrust demand ``fraction`` ∈ (0, 1]: the inverse of eq. R1 (the
    curve of AP_MotorsMulticopter with MOT_THST_EXPO e and no battery-voltage scaling)."""
    e = rp.thrust_expo
    f = min(max(float(fraction), 0.0), 1.0)
    u = f if e == 0.0 else ((e - 1.0) + math.sqrt((1.0 - e) ** 2 + 4.0 * e * f)) / (2.0 * e)
    a = rp.spin_min + (rp.spin_max - rp.spin_min) * u
    return rp.pwm_min_us + a * (rp.pwm_max_us - rp.pwm_min_us)


def torque_per_thrust_m(ap: AirframeParams, mass_kg: float) -> float:
    """k_Q = Q / T of one rotor at the hover of ``mass_kg``, m: hover shaft power P_id/FM (CAM §3.2) over Ω T,
    Ω = tip speed / rotor radius."""
    t = mass_kg * GRAVITY_M_S2 / ap.n_rotors
    area = ap.rotor_area_total_m2 / ap.n_rotors
    p_shaft = hover_ideal_power_w(t * ap.n_rotors, ap) / ap.figure_of_merit / ap.n_rotors
    omega = ap.tip_speed_m_s / math.sqrt(area / math.pi)
    return p_shaft / (omega * t)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the ZYX Euler angles (body FRD relative to NED)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def rotation_matrix(q) -> tuple[tuple[float, float, float], ...]:
    """Body-to-NED rotation of the unit quaternion (w, x, y, z), rows."""
    w, x, y, z = q
    return ((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
            (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
            (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)))


def euler_from_quat(q) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw), rad, of the unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def translational_accel_ned(r, thrust_n: float, vel_air_ned, mass_kg: float, ap: AirframeParams):
    """Eq. R7: acceleration (north, east, down), m/s², of the thrust ``thrust_n`` along body −z of the rotation
    ``r`` (rows, body to NED), the drag of the air-relative velocity in the heading frame (forward b_x/C_D,x, right
    b_y/C_D,y: :func:`sitl.model.airframe.drag_axis_n`), ``b_z`` vertically, and gravity; also returns the thrust
    vector (N, NED). The heading is the body x axis projected on the horizontal (the ZYX yaw)."""
    ftn, fte, ftd = -thrust_n * r[0][2], -thrust_n * r[1][2], -thrust_n * r[2][2]
    yaw = math.atan2(r[1][0], r[0][0])
    cy, sy = math.cos(yaw), math.sin(yaw)
    van, vae, vad = vel_air_ned
    vf, vr = cy * van + sy * vae, -sy * van + cy * vae
    lo, hi, rho = ap.drag_blend_lo_m_s, ap.drag_blend_hi_m_s, ap.air_density_kg_m3
    dfw = drag_axis_n(vf, ap.drag_b_x_n_s_m, ap.drag_cda_x_m2, rho, lo, hi)
    drt = drag_axis_n(vr, ap.drag_b_y_n_s_m, ap.drag_cda_y_m2, rho, lo, hi)
    an = (ftn - (cy * dfw - sy * drt)) / mass_kg
    ae = (fte - (sy * dfw + cy * drt)) / mass_kg
    ad = (ftd - ap.drag_b_z_n_s_m * vad) / mass_kg + GRAVITY_M_S2
    return (an, ae, ad), (ftn, fte, ftd)


class RigidBody:
    """The hexa-X rigid body (module docstring), NED position/velocity, quaternion attitude, body rates, six motor
    thrusts. Starts at rest on the ground at the origin, level, facing ``yaw_rad``.

    After :meth:`step`: ``accel_ned`` (m/s²), ``specific_force_body`` (m/s², the accelerometer), ``gyro_body``
    (rad/s), ``thrust_n`` (total), ``electrical_power_w`` (rotors and avionics, W).
    """

    def __init__(self, airframe: AirframeParams | None = None, rigid: RigidParams | None = None,
                 yaw_rad: float = 0.0, mass_ref_kg: float | None = None):
        self.ap = AirframeParams() if airframe is None else airframe
        self.rp = RigidParams() if rigid is None else rigid
        ap, rp = self.ap, self.rp
        self.t_max_motor_n = ap.max_thrust_n / ap.n_rotors
        self.k_q_m = torque_per_thrust_m(ap, 18.0 if mass_ref_kg is None else float(mass_ref_kg))  # CAM §3 18 kg
        self.motors = tuple((rp.arm_m * math.cos(math.radians(a)), rp.arm_m * math.sin(math.radians(a)), k)
                            for a, k in HEXA_X)
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.q = quat_from_euler(0.0, 0.0, yaw_rad)
        self.rate = [0.0, 0.0, 0.0]
        self.motor_thrust = [0.0] * ap.n_rotors
        self.on_ground = True
        self.accel_ned = (0.0, 0.0, 0.0)
        self.specific_force_body = (0.0, 0.0, -GRAVITY_M_S2)
        self.gyro_body = (0.0, 0.0, 0.0)
        self.thrust_n = 0.0
        self.electrical_power_w = ap.avionics_power_w

    @property
    def euler(self) -> tuple[float, float, float]:
        return euler_from_quat(self.q)

    def motor_targets_n(self, pwm_us) -> list[float]:
        """Each motor's thrust target (eq. R1), N, from ArduPilot's servo outputs 1..6, µs."""
        rp, tm = self.rp, self.t_max_motor_n
        return [tm * thrust_fraction(throttle_from_pwm(float(pwm_us[i]), rp), rp) for i in range(len(self.motors))]

    def step(self, pwm_us, h_s: float, mass_kg: float, wind_ned=(0.0, 0.0, 0.0)) -> None:
        """Advance ``h_s`` seconds holding the PWMs (motors 1..6 = servo outputs 1..6), at ``mass_kg`` in the wind
        ``wind_ned`` (m/s, NED)."""
        ap, rp = self.ap, self.rp
        g = GRAVITY_M_S2
        targets = self.motor_targets_n(pwm_us)
        k_m = 1.0 - math.exp(-h_s / rp.motor_time_constant_s)          # eq. R2
        thr = self.motor_thrust
        tx = ty = tz = total = 0.0
        kq = self.k_q_m
        for i, (x, y, k) in enumerate(self.motors):
            ti = thr[i] + k_m * (targets[i] - thr[i])
            thr[i] = ti
            total += ti
            tx -= y * ti                                                # eq. R3
            ty += x * ti
            tz += k * kq * ti                                           # eq. R4
        self.thrust_n = total
        r = rotation_matrix(self.q)
        wn, we, wd = (float(w) for w in wind_ned)
        vn, ve, vd = self.vel
        va = (vn - wn, ve - we, vd - wd)
        (an, ae, ad), (ftn, fte, ftd) = translational_accel_ned(r, total, va, mass_kg, ap)
        p, q_, rr = self.rate
        ixx, iyy, izz = rp.inertia_xx_kg_m2, rp.inertia_yy_kg_m2, rp.inertia_zz_kg_m2
        if self.on_ground and -ftd <= mass_kg * g:
            # standing: level at its heading, at rest; the ground carries what the thrust does not
            _, _, yaw = euler_from_quat(self.q)
            self.q = quat_from_euler(0.0, 0.0, yaw)
            r = rotation_matrix(self.q)
            self.vel = [0.0, 0.0, 0.0]
            self.pos[2] = 0.0
            self.rate = [0.0, 0.0, 0.0]
            an = ae = ad = 0.0
        else:
            self.on_ground = False
            # eq. R5: I ω̇ = τ − ω × I ω (principal axes)
            dp = (tx - (q_ * izz * rr - rr * iyy * q_)) / ixx
            dq = (ty - (rr * ixx * p - p * izz * rr)) / iyy
            dr = (tz - (p * iyy * q_ - q_ * ixx * p)) / izz
            p, q_, rr = p + dp * h_s, q_ + dq * h_s, rr + dr * h_s
            self.rate = [p, q_, rr]
            # eq. R6: q ← q ⊗ exp(½ ω h)
            wmag = math.sqrt(p * p + q_ * q_ + rr * rr)
            if wmag > 0.0:
                half = 0.5 * wmag * h_s
                s = math.sin(half) / wmag
                dw, dx, dy, dz = math.cos(half), p * s, q_ * s, rr * s
                w0, x0, y0, z0 = self.q
                qn = (w0 * dw - x0 * dx - y0 * dy - z0 * dz, w0 * dx + x0 * dw + y0 * dz - z0 * dy,
                      w0 * dy - x0 * dz + y0 * dw + z0 * dx, w0 * dz + x0 * dy - y0 * dx + z0 * dw)
                nrm = 1.0 / math.sqrt(sum(c * c for c in qn))
                self.q = tuple(c * nrm for c in qn)
            # translation: semi-implicit Euler as the plant
            vn, ve, vd = vn + an * h_s, ve + ae * h_s, vd + ad * h_s
            self.vel = [vn, ve, vd]
            self.pos = [self.pos[0] + vn * h_s, self.pos[1] + ve * h_s, self.pos[2] + vd * h_s]
            if self.pos[2] > 0.0 and vd >= 0.0:                         # touchdown
                self.pos[2] = 0.0
                self.vel = [0.0, 0.0, 0.0]
                self.rate = [0.0, 0.0, 0.0]
                self.on_ground = True
        self.accel_ned = (an, ae, ad)
        # eq. R8: f_b = Rᵀ (a − g e_down)
        fn, fe, fd = an, ae, ad - g
        self.specific_force_body = (r[0][0] * fn + r[1][0] * fe + r[2][0] * fd,
                                    r[0][1] * fn + r[1][1] * fe + r[2][1] * fd,
                                    r[0][2] * fn + r[1][2] * fe + r[2][2] * fd)
        self.gyro_body = tuple(self.rate)
        # rotor power (CAM §3.2) on the total thrust, horizontal airspeed and thrust work, as sitl.plant
        work = ftn * va[0] + fte * va[1] + ftd * va[2]
        shaft = shaft_power_w(total, math.sqrt(va[0] * va[0] + va[1] * va[1]), work, ap) if total > 0.0 else 0.0
        self.electrical_power_w = electrical_power_w(shaft, ap)
