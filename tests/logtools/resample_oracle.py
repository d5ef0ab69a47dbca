"""The oracle for the channels resampled as interval means (power, current, flow:
``logtools.dataset.INTERVAL_MEAN_COLUMNS``).

Independent of the implementation: the mean over each grid cell [g - step/2, g + step/2], clipped to the logged span,
of the piecewise-linear signal through the samples, by the midpoint rule on ``sub`` points per cell (np.interp). A
piecewise-linear signal is integrated exactly by it except in the sub-interval holding a kink: O((step/sub)^2).
"""

from __future__ import annotations

import numpy as np


def cell_means(t, values, grid, step=None, sub=400):
    t, values, grid = (np.asarray(a, float) for a in (t, values, grid))
    step = float(grid[1] - grid[0]) if step is None else step
    a = np.clip(grid - step / 2, t[0], t[-1])
    b = np.clip(grid + step / 2, t[0], t[-1])
    u = (np.arange(sub) + 0.5) / sub
    out = np.empty(grid.shape)
    for k in range(0, grid.size, 4096):  # in blocks: sub points per cell
        x = a[k:k + 4096, None] + (b - a)[k:k + 4096, None] * u[None, :]
        out[k:k + 4096] = np.interp(x, t, values).mean(axis=1)
    return out
