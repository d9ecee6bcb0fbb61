"""The error-map colour map in numpy alone: matplotlib's 'jet', sampled exactly as matplotlib samples it.

REALY's error maps (``realy-eval``'s ``error_maps/*.ply``) and the Blender add-on's heat-map colour
the per-vertex error the same way: ``t = clip(error_mm / max_mm, 0, 1)`` looked up in a 256-entry
table built from jet's segment data, the lookup index ``min(int(t * 256), 255)`` as in
``matplotlib.colors.Colormap.__call__``. No matplotlib here: this module is imported inside
Blender's own Python, which has numpy only.
"""

from __future__ import annotations

import numpy as np

#: matplotlib's ``_jet_data`` (x, y0, y1) per channel (matplotlib/_cm.py).
_JET = {
    "red": ((0.0, 0, 0), (0.35, 0, 0), (0.66, 1, 1), (0.89, 1, 1), (1.0, 0.5, 0.5)),
    "green": ((0.0, 0, 0), (0.125, 0, 0), (0.375, 1, 1), (0.64, 1, 1), (0.91, 0, 0), (1.0, 0, 0)),
    "blue": ((0.0, 0.5, 0.5), (0.11, 1, 1), (0.34, 1, 1), (0.65, 0, 0), (1.0, 0, 0)),
}
N = 256


def _table() -> np.ndarray:
    """The 256-entry table, with matplotlib's own arithmetic (``colors._create_lookup_table``), so
    that even the values that round at x.5 when scaled to 0-255 come out the same."""
    xind = (N - 1) * np.linspace(0.0, 1.0, N)
    out = np.empty((N, 3))
    for c, name in enumerate(("red", "green", "blue")):
        seg = np.asarray(_JET[name], dtype=np.float64)
        x, y0, y1 = seg[:, 0] * (N - 1), seg[:, 1], seg[:, 2]
        ind = np.searchsorted(x, xind)[1:-1]
        distance = (xind[1:-1] - x[ind - 1]) / (x[ind] - x[ind - 1])
        out[:, c] = np.concatenate([[y1[0]], distance * (y0[ind] - y1[ind - 1]) + y1[ind - 1], [y0[-1]]])
    return np.clip(out, 0.0, 1.0)


JET_TABLE = _table()


def jet(t: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] (n, 3) for values ``t`` in [0, 1] (clipped; NaN maps to 0)."""
    t = np.nan_to_num(np.asarray(t, dtype=np.float64).ravel(), nan=0.0)
    idx = np.clip((np.clip(t, 0.0, 1.0) * N).astype(np.int64), 0, N - 1)
    return JET_TABLE[idx]


def error_rgb(error_mm: np.ndarray, max_mm: float) -> np.ndarray:
    """Float RGB (n, 3) of per-vertex errors: 0 mm dark blue, ``max_mm`` and above dark red."""
    return jet(np.asarray(error_mm, dtype=np.float64) / float(max_mm))


def error_colors_u8(error_mm: np.ndarray, max_mm: float) -> np.ndarray:
    """uint8 RGB (n, 3), as written into the error-map PLY files."""
    return (error_rgb(error_mm, max_mm) * 255).round().astype(np.uint8)
