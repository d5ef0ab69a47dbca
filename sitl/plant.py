"""The plant: sitl.model integrated one control period per ``step``, whichever clock (real, fast, lockstep) calls it.

Everything physical (airframe, rotor power, engine, generator, bus, battery, fuel, wind) lives in :mod:`sitl.model`;
this module only holds the state and steps it. Each ``step(cmd, dt_s)`` holds the command over ``dt_s`` and
advances in sub-steps of ``internal_dt_s`` (0.01 s, CONTROL_AND_MODEL §3.1): the wind (Dryden, one sample per call)
is held over the call; attitude (first-order lag), translation (semi-implicit Euler, drag time constant
m/b ≈ 9 s ≫ 0.01 s), bus solve, governor and engine speed (explicit Euler), battery (exact for the sub-step's
constant current), fuel and mass evolve every sub-step. Plain floats in the inner loop: numpy on 3-vectors costs
more than it saves here.

Conventions: NED, thrust along body −z (FRD), ZYX Euler angles; battery current and power > 0 = discharging. The
commanded acceleration is the autopilot's (gravity excluded); the plant adds nothing to it (no drag feed-forward),
so the autopilot's integrators see the drag and wind like a real vehicle's. On the ground, command
``accel_ned_m_s2[2] >= g`` (zero thrust) to idle the rotors: a hover-thrust command on the ground costs hover power.
Powers, currents and fuel flow in :class:`PlantState` are means over the last step (so Σ I·dt is the exact charge);
voltages, rpm and kinematics are end-of-step values.

The electrical side (bus, engine, governor, battery, fuel, cranking) is :class:`Powertrain`, shared with the
rigid-body plant that answers ArduCopter's JSON backend (:mod:`sitl.json_physics`): it is stepped with the bus load
in W and the commands (battery power setpoint or passive, engine run/idle/stop, governor rpm), one sub-step at a
time, and knows nothing of the motion but that load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.model import powertrain as pt
from sitl.model import tracking
from sitl.model.params import HybridParams, RPM_TO_RAD_S, WindParams, default
from sitl.model.wind import DrydenWind

__all__ = ["Command", "PlantState", "Plant", "Powertrain", "PowertrainOutput"]

_ENGINE_STOPPED_RAD_S = 300.0 * RPM_TO_RAD_S    # below this a coasting engine is taken as stopped


@dataclass
class Command:
    accel_ned_m_s2: np.ndarray            # (3,) desired acceleration from the autopilot, NED, gravity not included
    yaw_rad: float = 0.0
    batt_power_setpoint_w: float | None = None   # active DC-DC battery power (> 0 = discharge); None = passive bus
    engine: str = "run"                   # "run" | "idle" | "stop"
    governor_rpm: float | None = None     # engine speed setpoint; None = the governor's schedule
    release_payload: bool = False
    gen_power_setpoint_w: float | None = None   # the DC-DC regulating the generator's power instead (the battery takes
                                                # the rest at every sub-step); overrides batt_power_setpoint_w


class _MassOf:
    """The powertrain generator seen by :func:`sitl.model.tracking.substeps`: each substep's electrical power in, the
    vehicle's mass for the next substep out (everything but fuel, plus the fuel left)."""

    __slots__ = ("power", "m_other")

    def __init__(self, power, m_other: float):
        self.power, self.m_other = power, m_other

    def send(self, electrical_w: float) -> float:
        return self.m_other + self.power.send(electrical_w)


@dataclass(frozen=True)
class PlantState:
    time_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_n: float
    mass_kg: float
    on_ground: bool
    load_power_w: float
    gen_power_w: float
    batt_power_w: float
    bus_voltage_v: float
    batt_voltage_v: float
    batt_current_a: float
    gen_current_a: float
    soc: float
    batt_consumed_ah: float
    engine_rpm: float
    engine_on: bool
    throttle_pct: float
    fuel_l: float
    fuel_used_l: float
    fuel_flow_l_h: float
    fuel_capacity_l: float
    wind_ned_m_s: np.ndarray
    payload_kg: float


@dataclass(frozen=True)
class PowertrainOutput:
    """Means over the last :meth:`Powertrain.step` (or plant step) of the powers, currents and fuel power, and the
    end-of-step bus and battery voltages."""

    load_power_w: float
    gen_power_w: float
    batt_power_w: float
    batt_current_a: float
    gen_current_a: float
    bus_voltage_v: float
    batt_voltage_v: float
    fuel_power_w: float


class Powertrain:
    """Bus, engine, governor, battery ECM, fuel and cranking of the hybrid (sitl.model.powertrain integrated).

    The state: ``soc``, ``v1`` (the RC branch voltage), ``ah`` (charge drawn), ``fuel_kg``, ``fuel_used_kg``,
    ``omega`` (engine rad/s), ``omega_sp`` (governor setpoint after its slew), ``gov`` (governor state),
    ``engine_on``, ``crank_left_s``; ``last`` the :class:`PowertrainOutput` of the last step. Starts with the engine
    running at idle and the battery at rest at ``soc0``.

    Two ways to step it: :meth:`step` (one sub-step of ``h`` seconds at a load), and :meth:`substeps`, the
    coroutine :class:`Plant` drives (the set-up once per control step, then one ``send(load)`` per sub-step, the
    sub-step's loop state kept in local variables: the plant's speed).
    """

    def __init__(self, params: HybridParams, soc0: float = 0.8, fuel_l0: float | None = None):
        self.params = p = params
        self.soc = float(soc0)
        self.v1 = 0.0
        self.ah = 0.0
        fuel_l0 = p.fuel.tank_l if fuel_l0 is None else float(fuel_l0)
        self.fuel_kg = fuel_l0 * p.fuel.density_kg_l
        self.fuel_used_kg = 0.0
        self.engine_on = True
        self.omega = p.engine.idle_rpm * RPM_TO_RAD_S
        self.omega_sp = self.omega
        # governor integral pre-loaded with the idle load torque (generator no-load loss), so idle starts settled
        idle_torque = pt.generator_loss_w(0.0, self.omega, p.engine, p.generator) / self.omega
        self.gov = pt.GovernorState(idle_torque / p.engine.governor_ki_nm_rad, idle_torque)
        self.crank_left_s = 0.0
        e = pt.ocv_v(self.soc, p.battery)
        self.last = PowertrainOutput(0.0, 0.0, 0.0, 0.0, 0.0, e, e, 0.0)

    @property
    def throttle_pct(self) -> float:
        """Engine torque as % of wide-open-throttle torque (0 with the engine off)."""
        torque = self.gov.torque_nm if self.engine_on else 0.0
        return max(0.0, min(100.0, 100.0 * torque / self.params.engine.wot_torque_nm))

    def step(self, load_power_w: float, h_s: float, batt_power_setpoint_w: float | None = None,
             engine: str = "run", governor_rpm: float | None = None,
             gen_power_setpoint_w: float | None = None) -> PowertrainOutput:
        """Advance one sub-step of ``h_s`` at the bus load ``load_power_w`` (rotors and avionics; the cranking
        power is added here while the engine cranks). ``batt_power_setpoint_w`` None = passive bus;
        ``gen_power_setpoint_w``: the active bus regulating the generator's power instead (:class:`Command`)."""
        co = self.substeps(batt_power_setpoint_w, engine, governor_rpm, h_s, gen_power_setpoint_w)
        next(co)
        co.send(float(load_power_w))
        try:
            co.send(None)
        except StopIteration:
            pass
        return self.last

    def substeps(self, batt_power_setpoint_w: float | None, engine: str, governor_rpm: float | None, h: float,
                 gen_power_setpoint_w: float | None = None):
        """Coroutine over the sub-steps of one control step: applies the engine mode at once, then yields the fuel
        mass (kg) before each sub-step; send each sub-step's bus load (W), then None to end (means into ``last``).
        ``gen_power_setpoint_w``: the active bus with the battery's setpoint recomputed at every sub-step so that
        the generator delivers that power (:func:`sitl.model.powertrain.battery_setpoint_for_generator_w`)."""
        p = self.params
        ep, gp, bp, fp = p.engine, p.generator, p.battery, p.fuel
        self._engine_mode(engine)
        gen_reg = gen_power_setpoint_w is not None
        if gen_reg:
            batt_power_setpoint_w = 0.0
            p_g_cmd = float(gen_power_setpoint_w)
        passive = batt_power_setpoint_w is None
        p_b_cmd = 0.0 if passive else float(batt_power_setpoint_w)
        p_b_bus_cmd = p_b_cmd * p.bus.converter_eff if p_b_cmd > 0.0 else p_b_cmd / p.bus.converter_eff
        active_rect = gp.rectifier == "active"
        v_bus, i_g_prev = self.last.bus_voltage_v, self.last.gen_current_a
        if engine == "idle":
            target = ep.idle_rpm * RPM_TO_RAD_S
        elif governor_rpm is not None:
            target = float(governor_rpm) * RPM_TO_RAD_S
        else:
            target = None                               # the schedule, evaluated on the shaft load below
        slew = ep.setpoint_slew_rpm_s * RPM_TO_RAD_S * h
        a_batt = math.exp(-h / bp.tau1_s)
        q_as = 3600.0 * bp.capacity_ah
        crank_w = ep.cranking_energy_j / ep.cranking_time_s
        lhv = fp.lhv_j_kg

        soc, v1, ah, fuel_kg, omega, gov = self.soc, self.v1, self.ah, self.fuel_kg, self.omega, self.gov
        omega_sp = self.omega_sp
        n = 0
        sum_load = sum_gen = sum_batt = sum_ib = sum_ig = sum_fuel = 0.0
        sol = None
        while True:
            p_load = yield fuel_kg
            if p_load is None:
                break
            n += 1
            if self.crank_left_s > 0.0:
                p_load += crank_w
            if gen_reg:
                p_b_cmd = pt.battery_setpoint_for_generator_w(p_load, p_g_cmd, p.bus)
                p_b_bus_cmd = p_load - p_g_cmd
            # bus
            emf = pt.generator_emf_v(omega, ep, gp) if omega > _ENGINE_STOPPED_RAD_S else 0.0
            ocv = pt.ocv_v(soc, bp)
            i_lim = (pt.active_rectifier_current_limit_a(omega, v_bus, i_g_prev, ep, gp) if active_rect else None)
            if passive:
                sol = pt.passive_bus(p_load, emf, ocv, v1, omega, ep, gp, bp, i_lim)
            else:
                sol = pt.active_bus(p_load, p_b_cmd, emf, ocv, v1, soc, omega, ep, gp, bp, p.bus, i_lim)
            p_mech = sol.p_gen_mech_w
            v_bus, i_g_prev = sol.v_bus_v, sol.i_gen_a
            # engine and governor
            if self.engine_on:
                if target is None:
                    # the schedule sees what the generator is asked for, not what a power limit lets through
                    p_want = p_load - p_b_bus_cmd
                    p_sched = p_want + pt.generator_loss_w(p_want / v_bus, omega, ep, gp) if p_want > 0.0 else 0.0
                    tgt = pt.speed_schedule_rad_s(p_sched if p_sched > p_mech else p_mech, ep)
                else:
                    tgt = target
                d = tgt - omega_sp
                omega_sp += d if -slew <= d <= slew else (slew if d > 0.0 else -slew)
                gov = pt.governor_step(gov, omega, omega_sp, h, ep)
                torque = gov.torque_nm
                fuel_w = pt.engine_fuel_power_w(torque, omega, ep)
            else:
                torque = -pt.engine_friction_w(omega, ep) / omega if omega > 1.0 else 0.0
                fuel_w = 0.0
            omega += h * pt.engine_speed_derivative(omega, torque, p_mech, ep)
            if omega < 0.0:
                omega = 0.0
            # battery (exact at constant current) and fuel
            i_b = sol.i_batt_a
            soc -= i_b * h / q_as                                       # CAM §3.4, dSOC/dt = −I/(3600 Q)
            ah += i_b * h / 3600.0
            v1 = v1 * a_batt + bp.r1_ohm * i_b * (1.0 - a_batt)         # pt.battery_step, inlined
            burn = fuel_w * h / lhv                                     # Willans, CAM §3.3
            fuel_kg -= burn
            self.fuel_used_kg += burn
            if fuel_kg <= 0.0:
                fuel_kg = 0.0
                self.engine_on = False
            if self.crank_left_s > 0.0:
                self.crank_left_s -= h
                if self.crank_left_s <= 1e-12:
                    self._finish_crank()
                    omega, gov, omega_sp = self.omega, self.gov, self.omega_sp
            sum_load += sol.p_load_w
            sum_gen += sol.p_gen_el_w
            sum_batt += sol.p_batt_term_w
            sum_ib += i_b
            sum_ig += sol.i_gen_a
            sum_fuel += fuel_w
        if not self.engine_on and omega < _ENGINE_STOPPED_RAD_S:
            omega = 0.0
        self.soc, self.v1, self.ah, self.fuel_kg, self.omega, self.gov = soc, v1, ah, fuel_kg, omega, gov
        self.omega_sp = omega_sp
        if n:
            inv = 1.0 / n
            self.last = PowertrainOutput(sum_load * inv, sum_gen * inv, sum_batt * inv, sum_ib * inv, sum_ig * inv,
                                         sol.v_bus_v, sol.v_batt_v, sum_fuel * inv)

    def _engine_mode(self, engine: str) -> None:
        ep = self.params.engine
        if engine == "stop":
            self.engine_on = False
            self.crank_left_s = 0.0
        elif engine in ("run", "idle"):
            if not self.engine_on and self.crank_left_s <= 0.0 and self.fuel_kg > 0.0:
                # restart: a lump of fuel now (LIMITS: 10 kJ) and the cranking energy from the bus
                lump = min(ep.restart_fuel_j / self.params.fuel.lhv_j_kg, self.fuel_kg)
                self.fuel_kg -= lump
                self.fuel_used_kg += lump
                self.crank_left_s = ep.cranking_time_s
        else:
            raise ValueError(f"Command.engine must be 'run', 'idle' or 'stop', not {engine!r}")

    def _finish_crank(self) -> None:
        ep, gp = self.params.engine, self.params.generator
        self.crank_left_s = 0.0
        self.engine_on = True
        self.omega = self.omega_sp = ep.idle_rpm * RPM_TO_RAD_S
        idle_torque = pt.generator_loss_w(0.0, self.omega, ep, gp) / self.omega
        self.gov = pt.GovernorState(idle_torque / ep.governor_ki_nm_rad, idle_torque)


class Plant:
    """Hybrid hexacopter plant. Starts landed at the origin, engine running at idle, rotors stopped."""

    internal_dt_s: float = 0.01

    def __init__(self, params: HybridParams | None = None, seed: int = 0, wind: WindParams | None = None,
                 soc0: float = 0.8, fuel_l0: float | None = None):
        self.params = default() if params is None else params
        p = self.params
        self.wind_params = p.wind if wind is None else wind
        self._wind = DrydenWind(self.wind_params, np.random.default_rng(seed))
        self.t = 0.0
        self.pn = self.pe = self.pd = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = self.ad = 0.0
        self.roll = self.pitch = self.yaw = 0.0
        self.thrust = 0.0
        self.on_ground = True
        self.payload_kg = p.airframe.payload_kg
        self.powertrain = Powertrain(p, soc0, fuel_l0)
        self.wind_ned = self._wind.mean.copy()
        self._state = self._make_state()

    # the powertrain's state, read through the plant (as before the split)
    soc = property(lambda self: self.powertrain.soc)
    v1 = property(lambda self: self.powertrain.v1)
    ah = property(lambda self: self.powertrain.ah)
    fuel_kg = property(lambda self: self.powertrain.fuel_kg)
    fuel_used_kg = property(lambda self: self.powertrain.fuel_used_kg)
    omega = property(lambda self: self.powertrain.omega)
    omega_sp = property(lambda self: self.powertrain.omega_sp)
    gov = property(lambda self: self.powertrain.gov)
    engine_on = property(lambda self: self.powertrain.engine_on)
    crank_left_s = property(lambda self: self.powertrain.crank_left_s)

    # ------------------------------------------------------------------------------------------------ public
    @property
    def state(self) -> PlantState:
        return self._state

    @property
    def mass_kg(self) -> float:
        return self.params.airframe.dry_mass_kg + self.payload_kg + self.powertrain.fuel_kg

    def state_vector(self) -> np.ndarray:
        """The integrated state in the layout sitl.model.state.PLANT."""
        w = self.powertrain
        return np.array([self.pn, self.pe, self.pd, self.vn, self.ve, self.vd, self.roll, self.pitch, self.yaw,
                         self.thrust, w.omega, w.gov.integral_rad, w.gov.torque_nm, w.soc, w.v1,
                         w.fuel_kg, self.payload_kg])

    def step(self, cmd: Command, dt_s: float) -> PlantState:
        """Advance by dt_s holding ``cmd``; returns the new state."""
        if dt_s <= 0.0:
            return self._state
        p = self.params
        ap = p.airframe
        n = max(1, int(math.ceil(dt_s / self.internal_dt_s - 1e-9)))
        h = dt_s / n

        # --- once per call: wind, payload, engine mode, desired attitude
        airspeed = math.sqrt((self.vn - self.wind_ned[0]) ** 2 + (self.ve - self.wind_ned[1]) ** 2
                             + (self.vd - self.wind_ned[2]) ** 2)
        self.wind_ned = self._wind.step(dt_s, airspeed, -self.pd)
        wn, we, wd = (float(v) for v in self.wind_ned)
        if cmd.release_payload:
            self.payload_kg = 0.0
        power = self.powertrain.substeps(cmd.batt_power_setpoint_w, cmd.engine, cmd.governor_rpm, h,
                                         cmd.gen_power_setpoint_w)
        fuel_kg = next(power)                           # the engine mode applies now (a restart's fuel lump)

        fz, idle_rotors, roll_d, pitch_d = tracking.attitude_command(cmd.accel_ned_m_s2, self.yaw,
                                                                     math.tan(ap.max_tilt_rad))
        m_other = ap.dry_mass_kg + self.payload_kg
        mass = _MassOf(power, m_other)
        s = tracking.substeps(tracking.Motion(self.pn, self.pe, self.pd, self.vn, self.ve, self.vd, self.roll,
                                              self.pitch, self.yaw, self.on_ground),
                              fz, idle_rotors, roll_d, pitch_d, float(cmd.yaw_rad), n, h, ap, (wn, we, wd),
                              m_other + fuel_kg, mass)
        try:
            power.send(None)
        except StopIteration:
            pass

        (self.pn, self.pe, self.pd, self.vn, self.ve, self.vd, self.roll, self.pitch, self.yaw, self.on_ground,
         self.an, self.ae, self.ad, self.thrust) = s
        self.t += dt_s
        self._state = self._make_state()
        return self._state

    # ----------------------------------------------------------------------------------------------- internals
    def _make_state(self) -> PlantState:
        p = self.params
        rho_f = p.fuel.density_kg_l
        w = self.powertrain
        last = w.last
        return PlantState(
            time_s=self.t, pos_ned_m=np.array([self.pn, self.pe, self.pd]),
            vel_ned_m_s=np.array([self.vn, self.ve, self.vd]), accel_ned_m_s2=np.array([self.an, self.ae, self.ad]),
            roll_rad=self.roll, pitch_rad=self.pitch, yaw_rad=self.yaw, thrust_n=self.thrust, mass_kg=self.mass_kg,
            on_ground=self.on_ground, load_power_w=last.load_power_w, gen_power_w=last.gen_power_w,
            batt_power_w=last.batt_power_w, bus_voltage_v=last.bus_voltage_v, batt_voltage_v=last.batt_voltage_v,
            batt_current_a=last.batt_current_a, gen_current_a=last.gen_current_a, soc=w.soc,
            batt_consumed_ah=w.ah, engine_rpm=w.omega / RPM_TO_RAD_S, engine_on=w.engine_on,
            throttle_pct=w.throttle_pct,
            fuel_l=w.fuel_kg / rho_f, fuel_used_l=w.fuel_used_kg / rho_f,
            fuel_flow_l_h=pt.fuel_rate_l_h(last.fuel_power_w, p.fuel), fuel_capacity_l=p.fuel.tank_l,
            wind_ned_m_s=np.array(self.wind_ned, float), payload_kg=self.payload_kg)
