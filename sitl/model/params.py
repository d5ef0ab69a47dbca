"""Plant parameters: frozen dataclasses with units in their names, each default with its source.

Sources are abbreviated: ``CAM §x`` = reference/CONTROL_AND_MODEL.md section x; ``LIMITS`` = reference/LIMITS.md
("Loads and numbers chosen"); ``thesis T6.1`` = thesis Table 6.1; "estimate" = chosen here, calibrate against logs.

Presets (:func:`default`, :func:`large_battery`, :func:`affine_map`, :func:`variable_speed`) return a
:class:`HybridParams`; change a field with ``dataclasses.replace`` (or :func:`replace_in` for a nested field).
:func:`load_params` reads TOML (one table per sub-dataclass) and rejects unknown keys; :func:`dump_params` writes it.
"""

from __future__ import annotations

import math
import pathlib
import tomllib
from dataclasses import dataclass, field, fields, replace
from typing import Any

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
KT_TO_M_S = 1852.0 / 3600.0


@dataclass(frozen=True)
class AirframeParams:
    """~18 kg hexacopter (CAM §3, §3.2)."""

    dry_mass_kg: float = 12.04          # estimate: 18 kg take-off mass (CAM §3) − 3 kg payload − 4 L fuel (2.96 kg)
    payload_kg: float = 3.0             # CAM §6 M4 releases 3 kg; carried on every mission so 18 kg is the default
    n_rotors: int = 6                   # CAM §3.2 (6 × 28" props)
    rotor_area_total_m2: float = 2.38   # nA1, CAM §3.2
    figure_of_merit: float = 0.65       # CAM §3.2
    eta_motor_esc: float = 0.85         # CAM §3.2
    avionics_power_w: float = 60.0      # P_aux, CAM §3.2
    induced_kappa: float = 1.15         # κ, CAM §3.2
    tip_speed_m_s: float = 140.0        # for μ = V/(ΩR), LIMITS (chosen)
    shaft_power_floor_frac: float = 0.4  # shaft ≥ 0.4 × hover in braking/descent, LIMITS (chosen)
    air_density_kg_m3: float = 1.225    # ISA sea level
    drag_b_x_n_s_m: float = 1.9         # linear drag, thesis EKF (T6.1: 1.9072), CAM §3.2
    drag_b_y_n_s_m: float = 0.7         # thesis T6.1: 0.7021, CAM §3.2
    drag_b_z_n_s_m: float = 1.5         # estimate (vertical; not in the references)
    drag_cda_x_m2: float = 0.25         # quadratic C_D·A, CAM §3.2 (estimate)
    drag_cda_y_m2: float = 0.30         # CAM §3.2 (estimate)
    drag_blend_lo_m_s: float = 6.0      # smoothstep linear→quadratic, CAM §3.2
    drag_blend_hi_m_s: float = 8.0      # CAM §3.2
    attitude_time_constant_s: float = 0.2   # estimate (first-order roll/pitch response of a heavy hexa)
    yaw_time_constant_s: float = 0.5    # estimate
    max_tilt_rad: float = math.radians(35.0)  # estimate (ArduPilot ANGLE_MAX for heavy frames: 30-45°)
    max_thrust_n: float = 350.0         # estimate: thrust/weight ≈ 2 at 18 kg

    @property
    def take_off_mass_kg(self) -> float:
        return self.dry_mass_kg + self.payload_kg


@dataclass(frozen=True)
class EngineParams:
    """Two-stroke EFI engine, Willans line (CAM §3.3; LIMITS "Engine and generator")."""

    willans_e: float = 0.22             # e, CAM §3.3 (Guzzella & Sciarretta)
    friction_loss_rated_w: float = 350.0  # P_loss(ω) = 350 W·(ω/ω_n)², CAM §3.3
    rated_rpm: float = 8000.0           # ω_n, CAM §3.3
    inertia_kg_m2: float = 3e-3         # J, CAM §3.3 (estimate)
    wot_torque_nm: float = 4.0          # T_e,max (brake), CAM §3.3 (~3.35 kW at 8000 rpm)
    enrichment_start_frac: float = 0.85  # full-load enrichment from 85 % torque, LIMITS (chosen)
    enrichment_max_frac: float = 0.25   # +25 % fuel at WOT, LIMITS (chosen)
    idle_rpm: float = 4800.0            # RichenPower SITL idle, CAM §3.7
    restart_fuel_j: float = 10e3        # LIMITS (chosen): 0.23 g ≈ 6 s of rated-speed idle
    cranking_energy_j: float = 2e3      # from the battery, LIMITS (chosen)
    cranking_time_s: float = 1.0        # estimate
    governor_kp_nm_s_rad: float = 0.03  # PI speed loop, ~1 s load recovery (CAM §3.3, Krznar et al.): 2ζω_c J, ω_c≈5
    governor_ki_nm_rad: float = 0.075   # ω_c² J
    throttle_time_constant_s: float = 0.08  # throttle/manifold lag 0.05-0.1 s, CAM §3.3
    setpoint_slew_rpm_s: float = 2000.0  # ArduPilot SITL slews ≤ 2000 rpm/s, CAM §3.3
    speed_mode: str = "fixed"           # "fixed" (rated_rpm) or "variable" (schedule below)
    speed_floor_rpm: float = 4000.0     # variable-speed floor, LIMITS (chosen)
    schedule_torque_frac: float = 0.85  # variable speed holds 85 % torque, LIMITS (chosen)

    @property
    def rated_rad_s(self) -> float:
        return self.rated_rpm * RPM_TO_RAD_S


@dataclass(frozen=True)
class GeneratorParams:
    """BLDC generator with rectifier (CAM §3.3)."""

    no_load_loss_w: float = 40.0        # P_0g, CAM §3.3
    r_loss_ohm: float = 0.10            # R_g (copper + rectifier loss, P = R_g I²), CAM §3.3
    emf_rated_v: float = 50.0           # V_0 = k_e ω = 50 V at ω_n, CAM §3.3
    r_droop_ohm: float = 0.06           # R_d output resistance (−3 V at 50 A), CAM §3.3
    max_current_a: float = 50.0         # CAM §3.3 / §3.5
    rated_power_w: float = 2500.0       # CAM §3.3
    rectifier: str = "passive"          # "passive": EMF ∝ ω; "active": EMF held at emf_rated_v (variable speed, LIMITS)


@dataclass(frozen=True)
class BatteryParams:
    """12S LiPo, one-RC equivalent circuit (CAM §3.4)."""

    n_series: int = 12
    # OCV per cell, ArduPilot SITL table (CAM §3.4), ascending SOC.
    ocv_soc: tuple[float, ...] = (0.0385, 0.115, 0.192, 0.269, 0.385, 0.50, 0.692, 0.808, 0.885, 1.0)
    ocv_cell_v: tuple[float, ...] = (3.091, 3.218, 3.379, 3.503, 3.636, 3.742, 3.887, 3.987, 4.071, 4.173)
    capacity_ah: float = 5.0            # "buffer" pack, CAM §3.4
    r0_ohm: float = 0.05                # CAM §3.4
    r1_ohm: float = 0.015               # CAM §3.4
    tau1_s: float = 30.0                # R1·C1, CAM §3.4
    max_charge_c: float = 1.0           # CAM §3.4
    max_discharge_c: float = 10.0       # continuous, CAM §3.4
    burst_discharge_c: float = 25.0     # for 10 s, CAM §3.4
    soc_min: float = 0.20               # CAM §3.4
    soc_max: float = 0.95               # CAM §3.4
    undervoltage_cell_v: float = 3.5    # CAM §3.4 (42 V)

    @property
    def max_charge_a(self) -> float:
        return self.max_charge_c * self.capacity_ah

    @property
    def max_discharge_a(self) -> float:
        return self.max_discharge_c * self.capacity_ah


@dataclass(frozen=True)
class BusParams:
    """DC bus topology (CAM §3.5)."""

    mode: str = "passive"               # "passive" (battery across the bus) or "active" (bidirectional DC-DC)
    converter_eff: float = 0.965        # CAM §3.5 (0.96-0.97)


@dataclass(frozen=True)
class FuelParams:
    lhv_j_kg: float = 43.4e6            # gasoline, CAM §3.3
    density_kg_l: float = 0.74          # CAM §3.3
    tank_l: float = 4.0                 # CAM §3.3


@dataclass(frozen=True)
class WindParams:
    """Mean wind plus Dryden low-altitude turbulence (CAM §3.6). ``w20_kt = 0`` is calm."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w20_kt: float = 0.0                 # wind at 20 ft: 15 / 30 / 45 kt = light / moderate / severe (CAM §3.6)
    min_airspeed_m_s: float = 1.0       # frozen-turbulence floor V = max(|v_a|, |w̄|, 1 m/s), CAM §3.6

    @classmethod
    def calm(cls) -> "WindParams":
        return cls()

    @classmethod
    def light(cls, mean_ned_m_s=(0.0, 0.0, 0.0)) -> "WindParams":
        return cls(tuple(float(v) for v in mean_ned_m_s), 15.0)

    @classmethod
    def moderate(cls, mean_ned_m_s=(0.0, 0.0, 0.0)) -> "WindParams":
        return cls(tuple(float(v) for v in mean_ned_m_s), 30.0)

    @classmethod
    def severe(cls, mean_ned_m_s=(0.0, 0.0, 0.0)) -> "WindParams":
        return cls(tuple(float(v) for v in mean_ned_m_s), 45.0)


@dataclass(frozen=True)
class HybridParams:
    airframe: AirframeParams = field(default_factory=AirframeParams)
    engine: EngineParams = field(default_factory=EngineParams)
    generator: GeneratorParams = field(default_factory=GeneratorParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    bus: BusParams = field(default_factory=BusParams)
    fuel: FuelParams = field(default_factory=FuelParams)
    wind: WindParams = field(default_factory=WindParams)


@dataclass(frozen=True)
class ThesisParams:
    """Parameters of thesis eq. 2.26-2.30 (Tables 6.1/6.2), exactly as printed.

    Units as printed: α, β, γ "[l/sW]" (the fuel state f is in litres by the table, although CAM §2.3.5 argues it
    is percent of tank); T_f is printed "[1/s]" but −f/T_f needs seconds (CAM §2.3.2), so it is stored as seconds.
    """

    m_kg: float
    b_x_n_s_m: float
    b_y_n_s_m: float
    alpha: float
    beta: float
    gamma: float
    t_f_s: float


#: Thesis Table 6.1 (m, b_x, b_y) and Table 6.2 (α, β, γ, T_f) as printed (thesis.txt, "398.2434").
THESIS_TABLE_6_1 = ThesisParams(m_kg=17.4869, b_x_n_s_m=1.9072, b_y_n_s_m=0.7021,
                                alpha=7.541e-6, beta=2.289e-6, gamma=7.23e-4, t_f_s=398.2434)


# --------------------------------------------------------------------------------------------------- presets
def default() -> HybridParams:
    """18 kg hexa, 5 Ah buffer pack, fixed 8000 rpm with full-load enrichment, passive bus (CAM §3)."""
    return HybridParams()


def large_battery() -> HybridParams:
    """The 16 Ah (710 Wh) pack of CAM §3.4, to test the thesis's full-battery claims."""
    return replace(HybridParams(), battery=BatteryParams(capacity_ah=16.0))


def affine_map() -> HybridParams:
    """Map (a) of LIMITS T5: affine Willans at fixed speed, no enrichment, no generator copper loss.

    Fuel power is then exactly affine in electrical power, so no dispatch can save anything (regression case).
    """
    p = HybridParams()
    return replace(p, engine=replace(p.engine, speed_mode="fixed", enrichment_max_frac=0.0),
                   generator=replace(p.generator, r_loss_ohm=0.0))


def variable_speed() -> HybridParams:
    """Map (iii) of LIMITS: governed speed schedule 4000-8000 rpm at 85 % torque, enrichment, active rectifier."""
    p = HybridParams()
    return replace(p, engine=replace(p.engine, speed_mode="variable"),
                   generator=replace(p.generator, rectifier="active"))


PRESETS = {"default": default, "large_battery": large_battery, "affine_map": affine_map,
           "variable_speed": variable_speed}


# --------------------------------------------------------------------------------------------------- TOML
def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _coerce(cls, table: dict, where: str):
    if not isinstance(table, dict):
        raise ValueError(f"params: [{where}] must be a table")
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, value in table.items():
        if key not in known:
            raise ValueError(f"params: unknown key '{where}.{key}' (known: {', '.join(sorted(known))})")
        default_value = getattr(cls(), key)
        if isinstance(default_value, tuple):
            if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
                raise ValueError(f"params: '{where}.{key}' must be an array of numbers")
            value = tuple(float(v) for v in value)
        elif isinstance(default_value, float):
            if not _is_number(value):
                raise ValueError(f"params: '{where}.{key}' must be a number, not {value!r}")
            value = float(value)
        elif type(value) is not type(default_value):
            raise ValueError(f"params: '{where}.{key}' must be {type(default_value).__name__}, not {value!r}")
        kwargs[key] = value
    return kwargs


def load_params(source: str | pathlib.Path | dict[str, Any]) -> HybridParams:
    """Parameters from a TOML file (or an already-parsed dict): tables ``[airframe]``, ``[engine]``, ... over the
    defaults; an optional top-level ``preset = "large_battery"`` picks the base. Unknown keys raise ValueError."""
    if isinstance(source, dict):
        data = dict(source)
    else:
        with open(source, "rb") as fh:
            data = tomllib.load(fh)
    base = HybridParams()
    preset = data.pop("preset", None)
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"params: unknown preset '{preset}' (known: {', '.join(PRESETS)})")
        base = PRESETS[preset]()
    sub = {f.name: f for f in fields(HybridParams)}
    changes = {}
    for name, table in data.items():
        if name not in sub:
            raise ValueError(f"params: unknown key '{name}' (known tables: {', '.join(sub)})")
        current = getattr(base, name)
        changes[name] = replace(current, **_coerce(type(current), table, name))
    return replace(base, **changes)


def params_from_spec(spec: str) -> HybridParams:
    """Plant parameters from a command-line value: a preset name (:data:`PRESETS`) or a TOML file
    (:func:`load_params`). ValueError with the problem otherwise."""
    if spec in PRESETS:
        return PRESETS[spec]()
    path = pathlib.Path(spec)
    if not path.exists():
        raise ValueError(f"neither a preset ({', '.join(PRESETS)}) nor an existing file")
    try:
        return load_params(path)
    except (TypeError, OSError) as exc:
        raise ValueError(str(exc)) from None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not (isinstance(v, float) and math.isinf(v)) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_params(params: HybridParams, path: str | pathlib.Path | None = None) -> str:
    """TOML text of every field (round-trips through :func:`load_params`); written to ``path`` if given."""
    lines = []
    for f in fields(params):
        lines.append(f"[{f.name}]")
        sub = getattr(params, f.name)
        for g in fields(sub):
            lines.append(f"{g.name} = {_toml_value(getattr(sub, g.name))}")
        lines.append("")
    text = "\n".join(lines)
    if path is not None:
        pathlib.Path(path).write_text(text)
    return text


def replace_in(params: HybridParams, **changes: Any) -> HybridParams:
    """``replace_in(p, battery__capacity_ah=16)``: replace nested fields by ``table__field`` names."""
    grouped: dict[str, dict] = {}
    for key, value in changes.items():
        table, _, name = key.partition("__")
        grouped.setdefault(table, {})[name] = value
    return replace(params, **{t: replace(getattr(params, t), **kv) for t, kv in grouped.items()})


__all__ = ["AirframeParams", "EngineParams", "GeneratorParams", "BatteryParams", "BusParams", "FuelParams",
           "WindParams", "HybridParams", "ThesisParams", "THESIS_TABLE_6_1", "default", "large_battery",
           "affine_map", "variable_speed", "load_params", "params_from_spec", "dump_params", "replace_in"]
