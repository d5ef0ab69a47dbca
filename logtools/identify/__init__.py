"""``logtools identify``: the flight-and-fuel model's parameters from a canonical dataset.

:func:`identify` picks the model: ``hybrid`` (default, the corrected model of :mod:`sitl.model.hybrid`, fitted in
:mod:`logtools.identify.hybrid`) or ``thesis`` (eq. 2.26-2.30 as printed, :mod:`logtools.identify.thesis`). What
both fits share (data selection, the noise rule, the held-back validation) is :mod:`logtools.identify.common`.
On a dataset without fuel (no ``fuel_flow_l_h``, no ``fuel_l``) the hybrid model's fuel row has nothing to be fitted
to: :func:`identify` then fits what the data supports, the lateral model and the electrical load model
(:mod:`logtools.identify.nofuel`), and lists the fuel parameters as not identifiable. Neither writes a model equation: every prediction is a call into :mod:`sitl.model`.
"""

from __future__ import annotations

from infra.errors import LogError
from logtools.identify.hybrid import identify_hybrid
from logtools.identify.nofuel import has_fuel, identify_without_fuel
from logtools.identify.thesis import identify_thesis

__all__ = ["identify", "identify_hybrid", "identify_thesis", "identify_without_fuel"]


def identify(df, model: str = "hybrid", segment=None, mass_known_kg: float | None = None, **kw) -> dict:
    """Identify the model's parameters from a canonical dataset.

    Parameters
    ----------
    df : pandas.DataFrame with the canonical columns (``logtools.ingest``).
    model : "hybrid" (default: the corrected model, :func:`~logtools.identify.hybrid.identify_hybrid`, which takes
        the further keywords ``kw``; without fuel :func:`~logtools.identify.nofuel.identify_without_fuel`) or "thesis" (eq. 2.26-2.30 as printed, f = ``fuel_l``; ``kw`` is not used).
    segment : optional (t0_s, t1_s) to use only part of the log.
    mass_known_kg : when the force inputs were reconstructed from attitude with an assumed mass, that mass; m is then
        fixed to it and reported as not identifiable.

    Returns
    -------
    dict with, per parameter, its value, std and unit, plus the model name, the dataset hash, fit metrics and the
    identifiability notes (each model's function says what else).
    """
    if model == "hybrid":
        if not has_fuel(df):
            return identify_without_fuel(df, segment=segment, mass_known_kg=mass_known_kg,
                                         dry_mass_kg=kw.get("dry_mass_kg"))
        return identify_hybrid(df, segment=segment, mass_known_kg=mass_known_kg, **kw)
    if model != "thesis":
        raise LogError(None, f"unknown model {model!r} (thesis or hybrid)")
    return identify_thesis(df, segment=segment, mass_known_kg=mass_known_kg)
