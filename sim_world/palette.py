"""Agent colours by id, shared by every view (RViz markers, `dhc-render`, the terminal view)."""

from __future__ import annotations

import colorsys

import numpy as np


def agent_palette(n: int) -> np.ndarray:
    """`(n, 3)` uint8 colours by agent id, the same in every view.

    Hues step by the golden angle, so neighbours in id are far apart in hue; value and
    saturation cycle through three levels on their own period, so 64 agents still get
    distinct colours and none is as dark as an obstacle or as pale as a free cell."""
    levels = ((0.92, 0.95), (0.70, 0.80), (0.82, 0.55))  # (value, saturation)
    out = np.empty((n, 3), dtype=np.uint8)
    for i in range(n):
        v, s = levels[i % 3]
        r, g, b = colorsys.hsv_to_rgb((0.03 + i * 0.381966) % 1.0, s, v)
        out[i] = (round(r * 255), round(g * 255), round(b * 255))
    return out
