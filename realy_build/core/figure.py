"""Mesh figures without a renderer: the painter's algorithm in matplotlib.

matplotlib is imported inside the functions (it is only needed when a figure is drawn).
"""

from __future__ import annotations

import numpy as np


def face_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals of the triangles (zero-area ones get a zero normal)."""
    tri = np.asarray(points, dtype=np.float64)[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def lambert(normals: np.ndarray, light: np.ndarray, ambient: float, diffuse: float) -> np.ndarray:
    """Per-face brightness ``ambient + diffuse * max(0, n . l)`` for a unit light direction."""
    light = np.asarray(light, dtype=np.float64)
    return ambient + diffuse * np.clip(normals @ (light / np.linalg.norm(light)), 0, 1)


def draw_faces(ax, points: np.ndarray, faces: np.ndarray, colours: np.ndarray, x: int = 0, y: int = 1,
               depth: int = 2, **kwargs) -> np.ndarray:
    """Draw the triangles that face the viewer (looking down ``-depth``), far ones first, as one
    ``PolyCollection`` on ``ax``; ``colours`` has one row per face. Returns the drawn faces' indices."""
    from matplotlib.collections import PolyCollection

    points = np.asarray(points, dtype=np.float64)
    tri = points[faces]
    facing = np.flatnonzero(face_normals(points, faces)[:, depth] > 0)
    order = facing[np.argsort(tri[facing][:, :, depth].mean(axis=1), kind="stable")]
    ax.add_collection(PolyCollection(tri[order][:, :, [x, y]], facecolors=np.asarray(colours)[order],
                                     edgecolors="none", **kwargs))
    return order


def mesh_image(points: np.ndarray, faces: np.ndarray, colours: np.ndarray, size: int = 300,
               background: str = "black") -> np.ndarray:
    """An orthographic ``size`` x ``size`` RGB image (uint8) of a mesh given in view coordinates
    (x right, y up, z towards the viewer), centred, through :func:`draw_faces`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes([0, 0, 1, 1])
    draw_faces(ax, points, faces, colours)
    r = np.abs(np.asarray(points)[:, :2]).max() * 1.05
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_facecolor(background)
    fig.patch.set_facecolor(background)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
