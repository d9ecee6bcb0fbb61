"""The basis figures: the mean and +-3 sd shapes (rendered by a renderer passed in, or projected)
and the measures plot."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from realy_build.core.camera import Camera, centred_intrinsics, distance_to_fit, look_at
from realy_build.core.errors import InputError
from realy_build.core.figure import face_normals, lambert, mesh_image
from realy_build.core.fileio import atomic_path
from realy_build.core.mesh import Mesh, read_mesh

from .model import Basis

log = logging.getLogger(__name__)


def _view_frame(basis: Basis, template_keypoints: np.ndarray | None):
    """A viewing rotation (rows: image right, image up, towards the viewer) for the mean face."""
    if template_keypoints is not None and len(template_keypoints) >= 68:
        try:
            from realy_build.core.face import face_frame

            return face_frame(template_keypoints).axes
        except InputError:
            pass
    return np.eye(3)


#: ``renderer(mesh, camera) -> (H, W, 3) image``: how the variation figure is rendered when one is
#: given (the CLI layer passes the render stage's; this package never imports a stage or bpy).
Renderer = Callable[[Mesh, Camera], np.ndarray]
FIGURE_SIZE = 320  # pixels per rendered panel


def variation_camera(vertices: np.ndarray, axes: np.ndarray, size: int = FIGURE_SIZE) -> Camera:
    """A camera looking at a mesh along ``axes[2]`` (image up ``axes[1]``), the mesh filling the image."""
    v = np.asarray(vertices, dtype=np.float64)
    centre = (v.min(0) + v.max(0)) / 2
    radius = float(np.linalg.norm(v - centre, axis=1).max())
    K = centred_intrinsics(2.44 * size, size)
    dist = distance_to_fit(radius, K, size, 0.45, depth=radius)
    return look_at(K, size, size, centre + axes[2] * dist, centre, axes[1])


def plot_variations(basis: Basis, meshes: list[tuple[str, Path]], path: Path, keypoint_positions=None,
                    plot: str = "auto", renderer: Renderer | None = None) -> str:
    """A PNG of the mean and the +-3 sd shapes: rendered by ``renderer`` when one is given (``plot``
    "auto" or "render"), otherwise a shaded orthographic projection. Returns which was used."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = _view_frame(basis, keypoint_positions)
    images, how = [], "projection"
    if plot == "render" and renderer is None:
        raise InputError("--plot render needs a renderer (the bpy wheel, through the realy-eval command)")
    if plot != "projection" and renderer is not None:
        try:
            for _, p in meshes:
                mesh = read_mesh(p)
                images.append(renderer(mesh, variation_camera(mesh.vertices, axes)))
            how = "cycles"
        except Exception as exc:  # a broken Blender: fall back, say so
            log.warning("rendering the variations failed (%s); using a projection plot", exc)
            images = []
    if not images:
        images = [_project_shaded(read_mesh(p).vertices, basis.triangles, axes) for _, p in meshes]
    n_pc = (len(meshes) - 1) // 2
    rows = max(1, n_pc)
    fig, ax = plt.subplots(rows, 3, figsize=(9, 3 * rows), squeeze=False)
    for r in range(rows):
        trio = [meshes[1 + 2 * r + 1], meshes[0], meshes[1 + 2 * r]] if n_pc else [meshes[0]] * 3
        imgs = [images[1 + 2 * r + 1], images[0], images[1 + 2 * r]] if n_pc else [images[0]] * 3
        for c in range(3):
            ax[r, c].imshow(imgs[c])
            ax[r, c].set_title(trio[c][0], fontsize=9)
            ax[r, c].axis("off")
    fig.suptitle(f"PCA basis: {basis.k} components from {basis.n_meshes} meshes ({how})", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return how


def _project_shaded(v: np.ndarray, f: np.ndarray, axes: np.ndarray, size: int = 300) -> np.ndarray:
    """Orthographic, Lambert-shaded, painter's-algorithm image of a mesh (no Blender needed)."""
    p = (v - v.mean(0)) @ axes.T
    shade = lambert(face_normals(p, f), np.array([0.3, 0.4, 0.87]), 0.15, 0.8)
    return mesh_image(p, f, np.stack([shade * 0.93, shade * 0.78, shade * 0.70], axis=1), size)





def plot_measures(meas: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    comp = meas["compactness"]
    ax[0].plot(comp["components"], comp["cumulative_variance"], "-", color="tab:blue")
    ax[0].axhline(0.999, color="grey", lw=0.8, ls="--")
    ax[0].set(xlabel="components", ylabel="cumulative explained variance", title="compactness", xscale="log")
    for a, key, title in ((ax[1], "generalisation", "generalisation (held-out)"),
                          (ax[2], "specificity", "specificity (random samples)")):
        d = meas[key]
        a.errorbar(d["ks"], d["mean_mm"], yerr=d["std_mm"], fmt="o-", ms=3, capsize=2)
        a.set(xlabel="components", ylabel="mean vertex distance (mm)", title=title, xscale="log")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
