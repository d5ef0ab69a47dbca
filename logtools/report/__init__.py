"""``logtools report``: the figures of one flight as PNG files and one HTML page that shows them.

From a canonical dataset alone: trajectory (map and altitude), velocity, attitude, force inputs, generator /
battery / load power, currents, voltages and generator speed, state of charge, fuel (level, flow, used) and the
volatility of the model states. With the ``params.json`` of ``logtools identify`` as well: the parameter table with
2σ bands (filter and output-error estimates side by side), an open-loop simulation of the identified thesis model
on the log's own inputs against the measured states, and the time-scale analysis of :mod:`logtools.timescale`
(eigenvalues, ε, verdict) with the list of parameters on which the two estimators disagree.

A channel the log has no data for (an all-NaN column) gets no empty plot: it is listed under "Channels without data"
on the page. The output folder appears complete or not at all: everything is written into a temporary folder
beside it and renamed into place at the end.

The package: :mod:`~logtools.report.render` (inputs, output folder, :func:`render_report`),
:mod:`~logtools.report.figures` (the PNGs) and :mod:`~logtools.report.page` (the HTML).
"""

from logtools.report.render import Progress, render_report

__all__ = ["render_report", "Progress"]
