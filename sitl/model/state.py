"""Flat state vectors: named slices and label tuples (DataFrame columns, Rerun paths).

Three layouts: the thesis model (eq. 2.26-2.30), the corrected hybrid model (CONTROL_AND_MODEL §2.4) and the full
plant (sitl.plant), with inputs of the two models.
"""

from __future__ import annotations


class Layout:
    """Index map of one flat vector: ``L.vx`` is an int, ``L.pos`` a slice, ``L.LABELS`` the column names."""

    def __init__(self, *groups: tuple[str, tuple[str, ...]]):
        labels: list[str] = []
        for group, names in groups:
            start = len(labels)
            for name in names:
                setattr(self, _attr(name), len(labels))
                labels.append(name)
            setattr(self, group, slice(start, len(labels)))
        self.LABELS = tuple(labels)
        self.SIZE = len(labels)

    def __len__(self) -> int:
        return self.SIZE


def _attr(label: str) -> str:
    # the attribute is the label without its unit suffix: "vx_m_s" -> "vx"
    for unit in ("_m_s2", "_m_s", "_m", "_kg", "_j", "_rad_s", "_rad", "_n", "_w", "_v", "_nm", "_ah", "_s"):
        if label.endswith(unit):
            return label[: -len(unit)]
    return label


#: thesis eq. 2.26-2.30: [x, y, vx, vy, f]; inputs [Fx, Fy, Pb]
THESIS = Layout(("pos", ("x_m", "y_m")), ("vel", ("vx_m_s", "vy_m_s")), ("fuel", ("f",)))
THESIS_INPUT = Layout(("force", ("fx_n", "fy_n")), ("power", ("pb_w",)))

#: corrected model (CAM §2.4): [x, y, vx, vy, m_f, E_b]; inputs [Fx, Fy, Pb]
HYBRID = Layout(("pos", ("x_m", "y_m")), ("vel", ("vx_m_s", "vy_m_s")), ("stores", ("fuel_kg", "batt_energy_j")))
HYBRID_INPUT = THESIS_INPUT

#: the plant's integrated state (sitl.plant.Plant.state_vector)
PLANT = Layout(("pos", ("pn_m", "pe_m", "pd_m")), ("vel", ("vn_m_s", "ve_m_s", "vd_m_s")),
               ("att", ("roll_rad", "pitch_rad", "yaw_rad")), ("rotor", ("thrust_n",)),
               ("engine", ("omega_rad_s", "gov_integral_rad", "torque_nm")),
               ("battery", ("soc", "v1_v")), ("mass", ("fuel_kg", "payload_kg")))

LABELS = PLANT.LABELS
