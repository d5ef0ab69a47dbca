"""``logtools identify``: the flight-and-fuel model's parameters from a canonical dataset.

:func:`identify` picks the model: ``hybrid`` (default, the corrected model of :mod:`sitl.model.hybrid`, fitted in
:mod:`logtools.identify.hybrid`) or ``thesis`` (eq. 2.26-2.30 as printed, :mod:`logtools.identify.thesis`). What
both fits share (data selection, the noise rule, the held-back validation) is :mod:`logtools.identify.common`.
Neither writes a model equation: every prediction is a call into :mod:`sitl.model`.
"""

from __future__ import annotations

from infra.errors import LogError
from logtools.identify.hybrid import identify_hybrid
from logtools.identify.thesis import identify_thesis

__all__ = ["identify", "identify_hybrid", "identify_thesis"]


def identify(df, model: str = "hybrid", segment=None, mass_known_kg: float | None = None, **kw) -> dict:
    """Identify the model's parameters from a canonical dataset.

    Parameters
    ----------
    df : pandas.DataFrame with the canonical columns (``logtools.ingest``).
    model : "hybrid" (default: the corrected model, :func:`~logtools.identify.hybrid.identify_hybrid`, which takes
        the further keywords ``kw``) or "thesis" (eq. 2.26-2.30 as printed, f = ``fuel_l``; ``kw`` is not used).
    segment : optional (t0_s, t1_s) to use only part of the log.
    mass_known_kg : when the force inputs were reconstructed from attitude with an assumed mass, that mass; m is then
        fixed to it and reported as not identifiable.

    Returns
    -------
    dict with, per parameter, its value, std and unit, plus the model name, the dataset hash, fit metrics and the
    identifiability notes (each model's function says what else).
    """
    if model == "hybrid":
        return identify_hybrid(df, segment=segment, mass_known_kg=mass_known_kg, **kw)
    if model != "thesis":
        raise LogError(None, f"unknown model {model!r} (thesis or hybrid)")
    return identify_thesis(df, segment=segment, mass_known_kg=mass_known_kg)
