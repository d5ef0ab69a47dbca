"""Online battery-dispatch policies behind one interface: ``policy.dispatch(obs) -> battery power setpoint``.

Every policy is a thin stateful shell around pure arithmetic over ``sitl.model`` (fuel map, battery ECM limits). The
setpoint is battery *terminal* power in W (> 0 discharging) for the active DC-DC, or ``None`` for the passive bus
(no command: Kirchhoff decides). Policies that also choose the generator operating point or stop the engine say so
through :meth:`DispatchPolicy.engine_command`, which returns ``(engine, governor_rpm)`` (``"run" | "stop"``, ``None``
= the governor's own schedule).

Policies (CONTROL_AND_MODEL §4, §5.3-5.5, §6; LIMITS "Policies"):

``passive``        B0, no command.
``gen-only``       B1, battery idle (0 W through the converter); on a variable-speed genset the governor keeps a
                   torque reserve for the next second's load rise, because nothing else can absorb it.
``distributed``    D1, thesis eq. 5.25-5.28 as the LP of CAM §5.3, planned once on the mission-plan load forecast
                   and spending the battery's usable energy (the thesis's rule: no end-of-mission condition).
``decentralized``  D2, CAM §5.4: the generator (aggregator) publishes the support request
                   ``P_sup = clip(P_L − P_g,ref)`` with ``P_g,ref = LPF_τ(P_L) + k_soc (SOC_ref − SOC)``.
``ecms``           E1/E2, minimise ``H = F(P_L − η P_b) + s · P_b,chem`` over a grid of setpoints; ``s`` constant (s0)
                   or adaptive ``s = s0 (1 + k_p e + k_i ∫e dt)``, ``e = SOC_ref − SOC``; the generator power
                   moves at most 300 W/s on a variable-speed genset (a penalty outside the ramp window).
``mpc``            P1, the charge-sustaining LP of :mod:`companion.optimal` on a receding horizon over the mission-plan
                   forecast (1-s steps near, coarse steps far); its co-state drives the ECMS move.
``engine-off``     E3+, a mission-end window sized from the forecast and the charge acceptance: pre-charge for it,
                   land on the battery; on long missions also a thermostat with minimum on/off times.
``optimal``        the clairvoyant plan (:func:`companion.optimal.optimal_dispatch_lp`) replayed step by step.
``genset-plan``    the LP planned on the mission-plan forecast with the governor's engine-speed schedule
                   (:mod:`companion.genset_plan`), both replayed by time (``Command.governor_rpm``).
``excitation``     not a fuel saver: seeded ±500 W battery steps every 15 s, the input of an identification flight
                   (``companion run --policy excitation --yaw 0``; docs/logtools.md).

The policies live by kind: :mod:`~companion.dispatch.base` (the interface and the shared arithmetic),
:mod:`~companion.dispatch.rules` (passive, gen-only, decentralized), :mod:`~companion.dispatch.plans` (distributed,
the replayed clairvoyant plans, engine-off) and :mod:`~companion.dispatch.ecms` (ecms, ecms-const, mpc,
engine-off-rule); this module is the registry (:func:`make_policy`) and the names the rest of the project uses.
"""

from __future__ import annotations

from typing import Callable

from companion.dispatch.base import DispatchPolicy, Observation, governor_rpm_for, soc_limits_w, soc_on_plan
from companion.dispatch.ecms import Ecms, EngineOff, Mpc, PlannedCostate
from companion.dispatch.plans import Distributed, EngineOffPlanner, GensetPlanned, Planned, PlannedOnOff
from companion.dispatch.rules import Decentralized, Excitation, GenOnly, Passive

__all__ = ["Observation", "DispatchPolicy", "Passive", "GenOnly", "Distributed", "Decentralized", "Excitation", "Ecms",
           "Mpc", "EngineOff", "EngineOffPlanner", "GensetPlanned", "Planned", "PlannedCostate", "PlannedOnOff",
           "make_policy",
           "POLICY_NAMES", "EXTRA_POLICY_NAMES", "DISPATCH_POLICIES",
           "governor_rpm_for", "soc_limits_w", "soc_on_plan"]

DISPATCH_POLICIES: dict[str, Callable[[], DispatchPolicy]] = {
    "passive": Passive,
    "gen-only": GenOnly,
    "distributed": Distributed,
    "decentralized": Decentralized,
    "ecms": lambda: Ecms(adaptive=True),
    "ecms-const": lambda: Ecms(adaptive=False),
    "mpc": Mpc,
    "engine-off": EngineOffPlanner,
    "engine-off-rule": EngineOff,
    "excitation": Excitation,
    "genset-plan": GensetPlanned,
}

#: Every policy name ``companion evaluate`` knows (the lateral laws and the clairvoyant bounds included).
POLICY_NAMES = ("passive", "gen-only", "lqr-blind", "lqr-aware", "distributed", "decentralized", "ecms",
                "ecms-const", "mpc", "engine-off", "optimal", "optimal-engine-off")


#: Policies ``companion evaluate --policies`` also accepts but does not fly by default.
EXTRA_POLICY_NAMES = ("engine-off-rule", "excitation", "genset-plan")


def make_policy(name: str) -> DispatchPolicy:
    """A fresh online dispatch policy by name (the clairvoyant ones are built by the harness from a plan)."""
    try:
        return DISPATCH_POLICIES[name]()
    except KeyError:
        raise ValueError(f"unknown dispatch policy '{name}' (known: {', '.join(DISPATCH_POLICIES)})") from None
