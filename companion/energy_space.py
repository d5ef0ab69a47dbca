"""Energy-space (interaction-variable) model of the hybrid powertrain, per component (CONTROL_AND_MODEL §5).

Each component i (fuel tank, engine, generator, battery, DC bus, load) is described by its stored energy ``E_i``,
its ports (effort ``e``, flow ``f``; the flow is signed so that ``P = e f > 0`` flows *into* the component) and
the lumped dissipation. For every port

    P = e f ,   Ṗ = e ḟ + ė f ,   Q̇ = e ḟ − ė f          (Q̇: generalised reactive power rate, W/s)

and the component's energy-space state ``x_z = [E; p]`` obeys (CAM §5.1; thesis T-5.1-5.4, corrected per CAM §5.2)

    Ė = p = −E/τ + Σ P_ports                               (−E/τ: the lumped dissipation, here −P_diss)
    ṗ = 4 E_t + 2 Q̇_C − Σ Q̇_ports − Q̇_m

with ``E_t`` the tangent-space energy and ``Q̇_C`` the reactive rate absorbed by internal capacitive stores. For an
RLC-type component (storage elements plus resistors) Tellegen's theorem applied to ``Q̇`` makes the second line
exact with ``Q̇_m = 0``: resistors carry no ``Q̇`` (``e = R f`` gives ``e ḟ − ė f = 0``), an inductive store
contributes ``E_t = ½ e ḟ`` and a capacitive store ``E_t = ½ ė f``. Energy *converters* (the engine's fuel → torque,
the generator's shaft → EMF, which swaps effort and flow like a gyrator) create reactive rate; that term is
reported separately as ``qdot_m_w_s`` (T-5.2's internal port ``m``) and closes the second line by construction, so
it is bookkeeping, not a check.

Components are wired by a signed node–link incidence matrix ``D`` (one column per physical link, +1 at the head,
−1 at the tail), so ``P_in = D P_links`` and ``1ᵀ D = 0``: Tellegen's power balance holds by construction for
lossless links. The thesis's adjacency matrix ``L_z`` (T-5.19-5.24) is not used: it is singular for the
powertrain's own graphs (CAM §5.2), see :func:`thesis_adjacency_lz`.

Component physics comes from :mod:`sitl.model.powertrain` (generator loss, OCV table, battery limits); only the
stored-energy definitions (``½ J ω²``, ``m_f H_LV``, ``∫ OCV dq + ½ C1 V1²``) live here. Pure numpy/scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.signal import lfilter

from sitl.model import powertrain as pt
from sitl.model.params import BatteryParams, EngineParams, FuelParams, GeneratorParams, HybridParams, RPM_TO_RAD_S

__all__ = [
    "PortInteraction", "port_interaction", "EnergySpaceModel", "ComponentInteraction", "Interconnection",
    "incidence_matrix", "thesis_adjacency_lz", "powertrain_interconnection", "PlantSeries", "battery_energy_j",
    "plant_rc_voltage_v", "tank_interaction", "engine_interaction", "generator_interaction", "battery_interaction",
    "bus_interaction", "load_interaction", "PlantEnergySpace", "plant_interactions", "DispatchParams",
    "DispatchMessages", "generator_reference_w", "direct_battery_setpoint_w", "decentralized_exchange",
]


def _rate(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Time derivative of a point-sampled series: central differences, second order also at the ends."""
    x = np.asarray(x, float)
    return np.gradient(x, dt_s, edge_order=2) if x.size >= 3 else np.zeros_like(x)


# ------------------------------------------------------------------------------------------------------- ports
@dataclass(frozen=True)
class PortInteraction:
    """One port's interaction variables over time. ``flow`` is signed into the component."""

    name: str
    effort: np.ndarray
    flow: np.ndarray
    effort_rate: np.ndarray
    flow_rate: np.ndarray

    @property
    def power_w(self) -> np.ndarray:
        return self.effort * self.flow

    @property
    def power_rate_w_s(self) -> np.ndarray:
        return self.effort * self.flow_rate + self.effort_rate * self.flow

    @property
    def qdot_w_s(self) -> np.ndarray:
        return self.effort * self.flow_rate - self.effort_rate * self.flow


def port_interaction(name: str, effort, flow, dt_s: float, effort_rate=None, flow_rate=None) -> PortInteraction:
    """Port from sampled effort and flow (into the component); rates by finite differences unless given."""
    e = np.atleast_1d(np.asarray(effort, float))
    f = np.atleast_1d(np.asarray(flow, float))
    e, f = np.broadcast_arrays(e, f)
    de = _rate(e, dt_s) if effort_rate is None else np.broadcast_to(np.asarray(effort_rate, float), e.shape)
    df = _rate(f, dt_s) if flow_rate is None else np.broadcast_to(np.asarray(flow_rate, float), f.shape)
    return PortInteraction(name, e.copy(), f.copy(), np.array(de), np.array(df))


# ------------------------------------------------------------------------------------------- energy-space state
@dataclass(frozen=True)
class EnergySpaceModel:
    """Upper-layer model of one component with a constant dissipation time constant τ (``inf``: lossless).

    ``ẋ_z = A x_z + B_t E_t + B_c Q̇_C + B_z [ΣP; ΣQ̇]`` with ``A = [[−1/τ, 0], [0, 0]]``, ``B_t = [0; 4]``,
    ``B_c = [0; 2]``, ``B_z = diag(1, −1)`` (column vectors; the thesis prints them as rows and puts −1/τ in the
    wrong place, CAM §5.2)."""

    tau_s: float = math.inf

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        inv_tau = 0.0 if math.isinf(self.tau_s) else 1.0 / self.tau_s
        a = np.array([[-inv_tau, 0.0], [0.0, 0.0]])
        return a, np.array([[0.0], [4.0]]), np.array([[0.0], [2.0]]), np.diag([1.0, -1.0])

    def rhs(self, x_z, tangent_energy_j, qdot_c_w_s, port_power_w, port_qdot_w_s) -> np.ndarray:
        a, b_t, b_c, b_z = self.matrices()
        x = np.asarray(x_z, float).reshape(2)
        z = np.array([port_power_w, port_qdot_w_s], float)
        return a @ x + b_t[:, 0] * tangent_energy_j + b_c[:, 0] * qdot_c_w_s + b_z @ z

    def consistent_initial_state(self, energy0_j: float, port_power0_w: float) -> np.ndarray:
        """``[E(0); p(0)]`` with ``p(0) = Ė(0) = −E(0)/τ + ΣP(0)``; any other p(0) leaves p ≠ Ė for ever."""
        inv_tau = 0.0 if math.isinf(self.tau_s) else 1.0 / self.tau_s
        return np.array([energy0_j, -energy0_j * inv_tau + port_power0_w])

    def simulate(self, dt_s: float, x0, tangent_energy_j, qdot_c_w_s, port_power_w, port_qdot_w_s,
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Integrate the two rows with the trapezoidal rule (inputs sampled at dt_s, linear in between; second
        order, A-stable). Returns ``(E, p)`` at the input samples."""
        pp = np.asarray(port_power_w, float)
        n = pp.size
        w = (4.0 * np.broadcast_to(np.asarray(tangent_energy_j, float), (n,))
             + 2.0 * np.broadcast_to(np.asarray(qdot_c_w_s, float), (n,))
             - np.broadcast_to(np.asarray(port_qdot_w_s, float), (n,)))
        inv_tau = 0.0 if math.isinf(self.tau_s) else 1.0 / self.tau_s
        e = np.empty(n)
        p = np.empty(n)
        e[0], p[0] = float(x0[0]), float(x0[1])
        h = 0.5 * dt_s
        den = 1.0 + h * inv_tau
        num = 1.0 - h * inv_tau
        for k in range(n - 1):
            e[k + 1] = (e[k] * num + h * (pp[k] + pp[k + 1])) / den
            p[k + 1] = p[k] + h * (w[k] + w[k + 1])
        return e, p


# ------------------------------------------------------------------------------------------------ components
@dataclass(frozen=True)
class ComponentInteraction:
    """A component's energy-space quantities over time (all arrays of the same length, point samples)."""

    name: str
    energy_j: np.ndarray
    ports: tuple[PortInteraction, ...]
    dissipation_w: np.ndarray
    tangent_energy_j: np.ndarray
    qdot_c_w_s: np.ndarray
    qdot_m_w_s: np.ndarray          # converter's reactive rate (by construction; zero for RLC-type components)

    def port(self, name: str) -> PortInteraction:
        for p in self.ports:
            if p.name == name:
                return p
        raise KeyError(f"{self.name} has no port {name!r} (ports: {[p.name for p in self.ports]})")

    @property
    def port_power_w(self) -> np.ndarray:
        return np.sum([p.power_w for p in self.ports], axis=0)

    @property
    def port_qdot_w_s(self) -> np.ndarray:
        return np.sum([p.qdot_w_s for p in self.ports], axis=0)

    @property
    def p_w(self) -> np.ndarray:
        """The model's ``p = −E/τ + ΣP``, W (with E/τ = the lumped dissipation)."""
        return self.port_power_w - self.dissipation_w

    @property
    def pdot_w_s(self) -> np.ndarray:
        """The model's ``ṗ = 4E_t + 2Q̇_C − ΣQ̇ − Q̇_m``, W/s."""
        return 4.0 * self.tangent_energy_j + 2.0 * self.qdot_c_w_s - self.port_qdot_w_s - self.qdot_m_w_s

    @property
    def tau_s(self) -> np.ndarray:
        """Effective dissipation time constant E/P_diss, s (inf where lossless; 0 if lossy with no store)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.dissipation_w == 0.0, np.inf, self.energy_j / self.dissipation_w)

    def power_balance_residual_w(self, dt_s: float, scheme: str = "central") -> np.ndarray:
        """Ė (finite differences of E) − p, W. ``scheme="central"`` for point samples; ``"backward"`` for plant
        steps, where E is the end-of-step value and the port powers act during the step, so that
        (E[k] − E[k−1])/dt − p[k] is exact for a store integrated with the step's constant flow (first entry nan)."""
        if scheme == "central":
            return _rate(self.energy_j, dt_s) - self.p_w
        if scheme == "backward":
            r = np.full(self.energy_j.shape, np.nan)
            r[1:] = np.diff(self.energy_j) / dt_s - self.p_w[1:]
            return r
        raise ValueError(f"scheme must be 'central' or 'backward', not {scheme!r}")

    def reactive_balance_residual_w_s(self, dt_s: float) -> np.ndarray:
        """Ë (finite differences of p) − ṗ, W/s. Differentiates p (not E twice) so that E's large offset does not
        cost precision."""
        return _rate(self.p_w, dt_s) - self.pdot_w_s


def _component(name, energy_j, ports, dissipation_w=0.0, tangent_energy_j=0.0, qdot_c_w_s=0.0, qdot_m_w_s=0.0):
    e = np.asarray(energy_j, float)
    n = e.shape

    def full(x):
        return np.array(np.broadcast_to(np.asarray(x, float), n))
    return ComponentInteraction(name, full(e), tuple(ports), full(dissipation_w), full(tangent_energy_j),
                                full(qdot_c_w_s), full(qdot_m_w_s))


# -------------------------------------------------------------------------------------------- interconnection
def incidence_matrix(n_nodes: int, links: Sequence[tuple[int, int]]) -> np.ndarray:
    """Signed node–link incidence D (n_nodes × n_links): link ℓ = (tail, head) carries P_ℓ from tail to head, so
    D[head, ℓ] = +1, D[tail, ℓ] = −1 and every column sums to zero."""
    d = np.zeros((n_nodes, len(links)))
    for k, (tail, head) in enumerate(links):
        if tail == head or not (0 <= tail < n_nodes and 0 <= head < n_nodes):
            raise ValueError(f"incidence_matrix: bad link {k}: {(tail, head)}")
        d[head, k] += 1.0
        d[tail, k] -= 1.0
    return d


def thesis_adjacency_lz(n_nodes: int, links: Sequence[tuple[int, int]]) -> np.ndarray:
    """The thesis's interconnection matrix (T-5.19): L_z[i, j] = −1 if i and j are linked, else 0 (zero diagonal,
    as printed). Kept only to show it is singular for a star or a chain (CAM §5.2); never inverted here."""
    lz = np.zeros((n_nodes, n_nodes))
    for tail, head in links:
        lz[tail, head] = lz[head, tail] = -1.0
    return lz


@dataclass(frozen=True)
class Interconnection:
    nodes: tuple[str, ...]
    links: tuple[tuple[str, str, str], ...]        # (link name, tail node, head node)

    @property
    def incidence(self) -> np.ndarray:
        idx = {n: i for i, n in enumerate(self.nodes)}
        return incidence_matrix(len(self.nodes), [(idx[t], idx[h]) for _, t, h in self.links])

    def node_inflow_w(self, link_power_w: np.ndarray) -> np.ndarray:
        """P_in = D P_links, (n_nodes, N) from (n_links, N)."""
        return self.incidence @ np.asarray(link_power_w, float)


def powertrain_interconnection() -> Interconnection:
    """tank → engine → generator → bus ← battery; bus → load (a chain into a star around the bus)."""
    return Interconnection(("tank", "engine", "generator", "battery", "bus", "load"),
                           (("fuel", "tank", "engine"), ("shaft", "engine", "generator"),
                            ("gen_bus", "generator", "bus"), ("batt_bus", "battery", "bus"),
                            ("bus_load", "bus", "load")))


# ----------------------------------------------------------------------------------------------- plant series
@dataclass(frozen=True)
class PlantSeries:
    """Plant signals at a fixed step (PlantState fields). Step the plant at its internal step (0.01 s) so each
    PlantState mean equals the instantaneous value; at longer steps powers are step means while voltages, rpm,
    SOC and fuel are end-of-step values (sitl/plant.py) and the balances hold only to O(dt)."""

    dt_s: float
    bus_voltage_v: np.ndarray
    batt_voltage_v: np.ndarray
    gen_current_a: np.ndarray
    batt_current_a: np.ndarray        # > 0 discharging
    load_power_w: np.ndarray
    engine_rpm: np.ndarray
    throttle_pct: np.ndarray           # 100 T_e / T_max (clipped at 0: motoring torque is not reported)
    fuel_l: np.ndarray
    fuel_flow_l_h: np.ndarray
    soc: np.ndarray
    gen_power_w: np.ndarray | None = None
    batt_power_w: np.ndarray | None = None
    batt_bus_power_w: np.ndarray | None = None   # bus side of an active DC-DC; None: passive (= V_bus I_b)

    @classmethod
    def from_states(cls, states: Sequence, dt_s: float, batt_bus_power_w=None) -> "PlantSeries":
        def col(name):
            return np.array([float(getattr(s, name)) for s in states])
        return cls(dt_s, col("bus_voltage_v"), col("batt_voltage_v"), col("gen_current_a"), col("batt_current_a"),
                   col("load_power_w"), col("engine_rpm"), col("throttle_pct"), col("fuel_l"),
                   col("fuel_flow_l_h"), col("soc"), col("gen_power_w"), col("batt_power_w"),
                   None if batt_bus_power_w is None else np.asarray(batt_bus_power_w, float))


# ---------------------------------------------------------------------------------------- component builders
def tank_interaction(fuel_kg, burn_kg_s, dt_s: float, fp: FuelParams) -> ComponentInteraction:
    """Tank: E = m_f H_LV (chemical energy, J). Port "fuel": effort H_LV (J/kg), flow −ṁ_burn (kg/s into the tank).
    A linear capacitive store with no resistance: E_t = ½ ė f = 0, Q̇_C = the port's Q̇, no dissipation."""
    m = np.asarray(fuel_kg, float)
    port = port_interaction("fuel", np.full(m.shape, fp.lhv_j_kg), -np.asarray(burn_kg_s, float), dt_s,
                            effort_rate=0.0)
    return _component("tank", m * fp.lhv_j_kg, [port], qdot_c_w_s=port.qdot_w_s)


def engine_interaction(omega_rad_s, brake_torque_nm, burn_kg_s, shaft_power_w, dt_s: float, ep: EngineParams,
                       fp: FuelParams) -> ComponentInteraction:
    """Engine: E = ½ J ω² (crank + rotor inertia, an inductive store with flow ω). Ports "fuel" (effort H_LV, flow
    +ṁ) and "shaft" (effort P_mech/ω, flow −ω). Dissipation = fuel power − brake power T_e ω (the Willans losses
    of sitl.model.powertrain.engine_fuel_power_w). E_t = ½ J ω̇²; the fuel → torque conversion's reactive rate is
    Q̇_m = Q̇(T_e, ω) − Q̇_fuel."""
    w = np.asarray(omega_rad_s, float)
    t_e = np.asarray(brake_torque_nm, float)
    wdot = _rate(w, dt_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_load = np.where(w > 1.0, np.asarray(shaft_power_w, float) / w, 0.0)
    fuel = port_interaction("fuel", np.full(w.shape, fp.lhv_j_kg), burn_kg_s, dt_s, effort_rate=0.0)
    shaft = port_interaction("shaft", t_load, -w, dt_s, flow_rate=-wdot)
    brake = port_interaction("brake", t_e, w, dt_s, flow_rate=wdot)        # internal, not a port of the component
    j = ep.inertia_kg_m2
    return _component("engine", 0.5 * j * w * w, [fuel, shaft], dissipation_w=fuel.power_w - brake.power_w,
                      tangent_energy_j=0.5 * j * wdot * wdot, qdot_m_w_s=brake.qdot_w_s - fuel.qdot_w_s)


def generator_interaction(omega_rad_s, i_gen_a, v_bus_v, dt_s: float, ep: EngineParams,
                          gp: GeneratorParams) -> ComponentInteraction:
    """Generator (no storage: its rotor inertia is in the engine's J). Ports "shaft" (effort P_mech/ω, flow +ω)
    and "bus" (effort V, flow −I_g); P_mech = P_el + generator_loss_w (sitl.model.powertrain). The EMF k_e ω
    swaps effort and flow (gyrator), so Q̇ is not conserved across it: Q̇_m = −ΣQ̇_ports."""
    w = np.asarray(omega_rad_s, float)
    i = np.asarray(i_gen_a, float)
    v = np.asarray(v_bus_v, float)
    loss = np.array([pt.generator_loss_w(float(ii), float(ww), ep, gp) for ii, ww in zip(i, w)])
    p_mech = v * i + loss
    with np.errstate(divide="ignore", invalid="ignore"):
        t_shaft = np.where(w > 1.0, p_mech / w, 0.0)
    shaft = port_interaction("shaft", t_shaft, w, dt_s)
    bus = port_interaction("bus", v, -i, dt_s)
    return _component("generator", np.zeros(w.shape), [shaft, bus], dissipation_w=loss,
                      qdot_m_w_s=-(shaft.qdot_w_s + bus.qdot_w_s))


def battery_energy_j(soc, bp: BatteryParams) -> np.ndarray:
    """Chemical energy Q·3600·∫₀^SOC OCV(s) ds, J, with OCV from sitl.model.powertrain.ocv_v (piecewise linear in
    SOC, so the trapezoid over the table's breakpoints is exact)."""
    s = np.atleast_1d(np.asarray(soc, float))
    nodes = np.unique(np.concatenate(([0.0, 1.0], bp.ocv_soc, [min(0.0, s.min()), max(1.0, s.max())])))
    v_nodes = np.array([pt.ocv_v(float(x), bp) for x in nodes])
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (v_nodes[1:] + v_nodes[:-1]) * np.diff(nodes))))
    k = np.clip(np.searchsorted(nodes, s, side="right") - 1, 0, nodes.size - 2)
    v_s = np.array([pt.ocv_v(float(x), bp) for x in s])
    integral = cum[k] + 0.5 * (v_nodes[k] + v_s) * (s - nodes[k]) - cum[np.searchsorted(nodes, 0.0)]
    return 3600.0 * bp.capacity_ah * integral


def battery_interaction(soc, i_batt_a, v_batt_v, dt_s: float, bp: BatteryParams, v1_v=None) -> ComponentInteraction:
    """Battery ECM (CAM §3.4): E = Q·3600·∫OCV dSOC + ½ C1 V1² (C1 = τ1/R1), two capacitive stores. Port "bus":
    effort V_batt, flow −I (discharge > 0 leaves the component). Dissipation R0 I² + V1²/R1. E_t = ½ Σ ė f and
    Q̇_C = Σ(e ḟ − ė f) over the two stores (chemical: e = OCV, f = −I; RC: e = V1, f = C1 V̇1). V1 defaults to
    OCV − V_batt − R0 I (the ECM's terminal equation solved for it)."""
    s = np.asarray(soc, float)
    i = np.asarray(i_batt_a, float)
    vb = np.asarray(v_batt_v, float)
    ocv = np.array([pt.ocv_v(float(x), bp) for x in s])
    v1 = ocv - vb - bp.r0_ohm * i if v1_v is None else np.asarray(v1_v, float)
    c1 = bp.tau1_s / bp.r1_ohm
    chem = port_interaction("chem", ocv, -i, dt_s)           # internal stores, in the component's sign convention
    rc = port_interaction("rc", v1, c1 * _rate(v1, dt_s), dt_s)
    port = port_interaction("bus", vb, -i, dt_s)
    energy = battery_energy_j(s, bp) + 0.5 * c1 * v1 * v1
    return _component("battery", energy, [port], dissipation_w=bp.r0_ohm * i * i + v1 * v1 / bp.r1_ohm,
                      tangent_energy_j=0.5 * (chem.effort_rate * chem.flow + rc.effort_rate * rc.flow),
                      qdot_c_w_s=chem.qdot_w_s + rc.qdot_w_s)


def bus_interaction(v_bus_v, i_gen_a, batt_bus_power_w, p_load_w, dt_s: float) -> ComponentInteraction:
    """DC bus node with C_bus → 0: E = 0, no loss; ports share the effort V (flows I_g, I_b,bus, −P_L/V). The node
    balance ΣP = 0 is the bus model's own algebraic constraint (sitl.model.powertrain passive/active_bus)."""
    v = np.asarray(v_bus_v, float)
    gen = port_interaction("gen", v, i_gen_a, dt_s)
    batt = port_interaction("batt", v, np.asarray(batt_bus_power_w, float) / v, dt_s)
    load = port_interaction("load", v, -np.asarray(p_load_w, float) / v, dt_s)
    return _component("bus", np.zeros(v.shape), [gen, batt, load])


def load_interaction(v_bus_v, p_load_w, dt_s: float) -> ComponentInteraction:
    """ESCs, motors, rotors and avionics as a constant-power sink: port (V, P_L/V), everything lumped as
    dissipation (rotor work included), E = 0. A resistive port: the model's ṗ = −Q̇ is not Ë = 0 unless V, P are
    constant, so it is reported via Q̇_m = −Q̇."""
    v = np.asarray(v_bus_v, float)
    port = port_interaction("bus", v, np.asarray(p_load_w, float) / v, dt_s)
    return _component("load", np.zeros(v.shape), [port], dissipation_w=port.power_w, qdot_m_w_s=-port.qdot_w_s)


@dataclass(frozen=True)
class PlantEnergySpace:
    components: dict[str, ComponentInteraction]
    interconnection: Interconnection
    link_power_w: np.ndarray                 # (n_links, N), tail → head, measured at the tail's port
    link_power_head_w: np.ndarray            # the same links measured at the head's port
    dt_s: float
    notes: tuple[str, ...] = field(default=())

    @property
    def node_inflow_w(self) -> np.ndarray:
        """D P_links: each component's inflow implied by the links."""
        return self.interconnection.node_inflow_w(self.link_power_w)

    @property
    def component_port_power_w(self) -> np.ndarray:
        """Each component's own Σ e f (rows in interconnection.nodes order)."""
        return np.array([self.components[n].port_power_w for n in self.interconnection.nodes])

    @property
    def tellegen_residual_w(self) -> np.ndarray:
        """Σ over components of their inflows through the incidence matrix (0 by construction for lossless links)."""
        return self.node_inflow_w.sum(axis=0)

    @property
    def link_mismatch_w(self) -> np.ndarray:
        """Power leaving the tail − power entering the head, per link (0 for lossless links)."""
        return self.link_power_w - self.link_power_head_w

    def power_balance_residuals_w(self) -> dict[str, np.ndarray]:
        """Per component (E[k] − E[k−1])/dt − p[k] (the plant's step alignment; first entry nan)."""
        return {n: c.power_balance_residual_w(self.dt_s, "backward") for n, c in self.components.items()}

    def reactive_balance_residuals_w_s(self) -> dict[str, np.ndarray]:
        return {n: c.reactive_balance_residual_w_s(self.dt_s) for n, c in self.components.items()}


def plant_rc_voltage_v(series: PlantSeries, bp: BatteryParams) -> np.ndarray:
    """RC voltage at each sample. The plant solves step k's bus with the state at the end of step k−1, so
    V1[k−1] = OCV(SOC[k−1]) − V_batt[k] − R0 I[k] (exact at one sub-step per sample); the last sample uses its
    own terminal values (one step of lag)."""
    ocv = np.array([pt.ocv_v(float(x), bp) for x in series.soc])
    vb = np.asarray(series.batt_voltage_v, float)
    i = np.asarray(series.batt_current_a, float)
    v1 = np.empty_like(ocv)
    v1[:-1] = ocv[:-1] - vb[1:] - bp.r0_ohm * i[1:]
    v1[-1] = ocv[-1] - vb[-1] - bp.r0_ohm * i[-1]
    return v1


def plant_interactions(series: PlantSeries, params: HybridParams) -> PlantEnergySpace:
    """Every component's interaction variables from plant signals, the link powers and the incidence model."""
    ep, gp, bp, fp = params.engine, params.generator, params.battery, params.fuel
    dt = series.dt_s
    omega = np.asarray(series.engine_rpm, float) * RPM_TO_RAD_S
    t_e = np.asarray(series.throttle_pct, float) / 100.0 * ep.wot_torque_nm
    burn = np.asarray(series.fuel_flow_l_h, float) * fp.density_kg_l / 3600.0      # L/h → kg/s
    v = np.asarray(series.bus_voltage_v, float)
    i_g = np.asarray(series.gen_current_a, float)
    i_b = np.asarray(series.batt_current_a, float)
    p_l = np.asarray(series.load_power_w, float)
    passive = series.batt_bus_power_w is None
    p_b_bus = v * i_b if passive else np.asarray(series.batt_bus_power_w, float)

    gen = generator_interaction(omega, i_g, v, dt, ep, gp)
    p_mech = gen.port("shaft").power_w
    comps = {
        "tank": tank_interaction(np.asarray(series.fuel_l, float) * fp.density_kg_l, burn, dt, fp),
        "engine": engine_interaction(omega, t_e, burn, p_mech, dt, ep, fp),
        "generator": gen,
        "battery": battery_interaction(series.soc, i_b, series.batt_voltage_v, dt, bp,
                                       v1_v=plant_rc_voltage_v(series, bp)),
        "bus": bus_interaction(v, i_g, p_b_bus, p_l, dt),
        "load": load_interaction(v, p_l, dt),
    }
    ic = powertrain_interconnection()
    c = comps
    tail = np.array([-c["tank"].port("fuel").power_w, -c["engine"].port("shaft").power_w,
                     -c["generator"].port("bus").power_w, -c["battery"].port("bus").power_w,
                     -c["bus"].port("load").power_w])
    head = np.array([c["engine"].port("fuel").power_w, c["generator"].port("shaft").power_w,
                     c["bus"].port("gen").power_w, c["bus"].port("batt").power_w, c["load"].port("bus").power_w])
    notes = () if passive else ("active bus: the battery link carries converter loss (tail ≠ head)",)
    return PlantEnergySpace(comps, ic, tail, head, dt, notes)


# --------------------------------------------------------------------------------------- decentralised dispatch
@dataclass(frozen=True)
class DispatchParams:
    """CAM §5.4: P_g,ref = LPF_τs(P_L) + k_soc (SOC_ref − SOC), clamped (and optionally ramp-limited);
    P_sup = clip(P_L − P_g,ref, P2_min, P_dis,max)."""

    tau_lpf_s: float = 10.0
    k_soc_w: float = 2000.0             # W per unit SOC error (estimate: 100 W at 5 % SOC)
    soc_ref: float = 0.8
    p2_min_w: float = -250.0            # ≈ 1C charge of the 5 Ah pack (CAM §3.4)
    p_dis_max_w: float = 2000.0
    p_gen_min_w: float = 300.0
    p_gen_rated_w: float = 2500.0
    ramp_w_s: float | None = None       # generator reference ramp limit; None: no limit


def _first_order_gain(dt_s: float, tau_s: float) -> float:
    return 1.0 - math.exp(-dt_s / tau_s)


def generator_reference_w(p_load_w, soc, dt_s: float, dp: DispatchParams, lpf0_w: float | None = None
                          ) -> np.ndarray:
    """The generator's smooth reference (vectorised: exact-discretised LPF by lfilter, then SOC feedback, clamp and
    the optional ramp limit)."""
    pl = np.asarray(p_load_w, float)
    a = _first_order_gain(dt_s, dp.tau_lpf_s)
    y0 = pl[0] if lpf0_w is None else lpf0_w
    lpf, _ = lfilter([a], [1.0, a - 1.0], pl, zi=[(1.0 - a) * y0])
    ref = np.clip(lpf + dp.k_soc_w * (dp.soc_ref - np.asarray(soc, float)), dp.p_gen_min_w, dp.p_gen_rated_w)
    if dp.ramp_w_s is not None:
        step = dp.ramp_w_s * dt_s
        for k in range(1, ref.size):
            ref[k] = min(max(ref[k], ref[k - 1] - step), ref[k - 1] + step)
    return ref


def direct_battery_setpoint_w(p_load_w, soc, dt_s: float, dp: DispatchParams, bp: BatteryParams,
                              v1_v=None, lpf0_w: float | None = None) -> np.ndarray:
    """Centralised form: P_b* = battery_clamp(clip(P_L − P_g,ref, P2_min, P_dis,max)) with the plant's clamp
    (sitl.model.powertrain.clamp_battery_power_w: SOC window and current limits)."""
    pl = np.asarray(p_load_w, float)
    s = np.asarray(soc, float)
    v1 = np.zeros_like(pl) if v1_v is None else np.asarray(v1_v, float)
    p_sup = np.clip(pl - generator_reference_w(pl, s, dt_s, dp, lpf0_w), dp.p2_min_w, dp.p_dis_max_w)
    return np.array([pt.clamp_battery_power_w(float(p), float(x), pt.ocv_v(float(x), bp) - float(u), bp)
                     for p, x, u in zip(p_sup, s, v1)])


@dataclass(frozen=True)
class DispatchMessages:
    """What each component published per step. Battery → generator: its SOC and feasible band (local state);
    load → generator (through the bus node): P_L; generator → battery: P_sup; battery → bus: its setpoint."""

    battery_soc: np.ndarray
    battery_band_w: np.ndarray          # (N, 2): [min, max] terminal power the battery can take now
    load_power_w: np.ndarray
    generator_reference_w: np.ndarray
    support_request_w: np.ndarray       # P_sup published by the generator
    battery_setpoint_w: np.ndarray      # what the battery commits to
    generator_expected_w: np.ndarray    # P_L − setpoint: what the generator expects to carry (lossless bus)


def decentralized_exchange(p_load_w, soc, dt_s: float, dp: DispatchParams, bp: BatteryParams, v1_v=None,
                           lpf0_w: float | None = None) -> DispatchMessages:
    """Step-by-step local exchange (CAM §5.4): only neighbours talk, each keeps its own state.

    At step k the battery publishes (SOC_k, band_k) with band_k from its own clamp; the load publishes P_L,k; the
    generator updates its low-pass state, forms P_g,ref and publishes P_sup,k = clip(P_L,k − P_g,ref,k, P2_min,
    P_dis,max); the battery's local problem max P_2 s.t. band ∧ P_2 ≤ P_sup (uniform weights, energy not binding:
    CAM §5.4) has the solution P_2 = min(max(P_sup, band_lo), band_hi), which it commits to and publishes."""
    pl = np.asarray(p_load_w, float)
    s = np.asarray(soc, float)
    n = pl.size
    v1 = np.zeros(n) if v1_v is None else np.asarray(v1_v, float)
    a = _first_order_gain(dt_s, dp.tau_lpf_s)
    lpf = pl[0] if lpf0_w is None else float(lpf0_w)      # generator's private state
    ref_prev = None
    band = np.empty((n, 2))
    ref = np.empty(n)
    sup = np.empty(n)
    p2 = np.empty(n)
    for k in range(n):
        # battery → generator: local state and feasible band (the plant's own limits)
        e_v = pt.ocv_v(float(s[k]), bp) - float(v1[k])
        band[k] = (pt.clamp_battery_power_w(-math.inf, float(s[k]), e_v, bp),
                   pt.clamp_battery_power_w(math.inf, float(s[k]), e_v, bp))
        # generator (aggregator): its low-pass state, SOC feedback, clamp, ramp
        lpf += a * (pl[k] - lpf)
        r = min(max(lpf + dp.k_soc_w * (dp.soc_ref - s[k]), dp.p_gen_min_w), dp.p_gen_rated_w)
        if dp.ramp_w_s is not None and ref_prev is not None:
            r = min(max(r, ref_prev - dp.ramp_w_s * dt_s), ref_prev + dp.ramp_w_s * dt_s)
        ref[k] = ref_prev = r
        sup[k] = min(max(pl[k] - r, dp.p2_min_w), dp.p_dis_max_w)
        # battery: local LP solution inside its band
        p2[k] = min(max(sup[k], band[k, 0]), band[k, 1])
    return DispatchMessages(s.copy(), band, pl.copy(), ref, sup, p2, pl - p2)
