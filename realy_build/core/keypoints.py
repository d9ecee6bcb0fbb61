"""Keypoint files: REALY barycentric files, vertex-index lists, plain point rows, menpo ``.ljson``.

REALY barycentric format (``HIFI3D.txt`` and friends): a JSON list of ``[triangle, b1, b2]``, one
row per keypoint; the point is ``b1*v0 + b2*v1 + (1-b1-b2)*v2`` over the three corners of that
triangle, triangles counted after splitting quads ``(0,1,2),(0,2,3)`` (see :mod:`realy_build.core.mesh`).
Keypoints 0..67 follow iBUG-68 order; 68..84 are REALY's extra cheek/nose points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .obj import read_vertex_rows

N_IBUG = 68
N_REALY = 85


@dataclass(frozen=True)
class BarycentricKeypoints:
    """Keypoints defined on a topology: triangle index and three barycentric weights each."""

    triangles: np.ndarray  # (k,) int64
    weights: np.ndarray  # (k, 3) float64, rows sum to 1

    def __len__(self) -> int:
        return int(self.triangles.shape[0])

    def evaluate(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Keypoint positions (k, 3) on a mesh of this topology."""
        corners = np.asarray(vertices)[faces[self.triangles]]  # (k, 3, 3)
        return np.einsum("kc,kcd->kd", self.weights, corners)

    def check_topology(self, n_faces: int, path=None, subject=None) -> None:
        if len(self) and int(self.triangles.max()) >= n_faces:
            raise InputError(
                f"keypoint file refers to triangle {int(self.triangles.max())} but the mesh has {n_faces} "
                "triangles (prediction topology does not match the keypoint file)", path, subject)

    @classmethod
    def from_vertex_indices(cls, indices: np.ndarray, faces: np.ndarray) -> BarycentricKeypoints:
        """Express keypoints given as vertex indices in barycentric form (weight 1 on a corner)."""
        indices = np.asarray(indices, dtype=np.int64)
        tri_of_vertex = np.full(int(faces.max()) + 1, -1, dtype=np.int64)
        corner_of_vertex = np.zeros_like(tri_of_vertex)
        for c in (2, 1, 0):  # any triangle holding the vertex will do
            tri_of_vertex[faces[:, c]] = np.arange(faces.shape[0])
            corner_of_vertex[faces[:, c]] = c
        if (tri_of_vertex[indices] < 0).any():
            raise InputError("a keypoint vertex is not used by any triangle")
        w = np.zeros((indices.size, 3))
        w[np.arange(indices.size), corner_of_vertex[indices]] = 1.0
        return cls(tri_of_vertex[indices], w)


def read_barycentric(path: str | Path, subject: str | None = None) -> BarycentricKeypoints:
    """Read a REALY barycentric keypoint file (JSON list of ``[triangle, b1, b2]``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("keypoint file not found", path, subject)
    try:
        rows = json.loads(path.read_text())
        arr = np.asarray(rows, dtype=np.float64)
    except (json.JSONDecodeError, ValueError, TypeError) as exc:
        raise InputError(f"not a REALY barycentric keypoint file ({exc.__class__.__name__})", path, subject) from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError("expected rows of [triangle, b1, b2]", path, subject)
    tri = arr[:, 0].astype(np.int64)
    w = np.stack([arr[:, 1], arr[:, 2], 1.0 - arr[:, 1] - arr[:, 2]], axis=1)
    if (tri < 0).any() or not np.isfinite(w).all():
        raise InputError("negative triangle index or non-finite weight", path, subject)
    return BarycentricKeypoints(tri, w)


def read_points(path: str | Path, subject: str | None = None, expected: tuple[int, ...] | None = None) -> np.ndarray:
    """Read keypoints as 3D points from ``.npy``, ``.txt`` (``x y z`` rows) or ``.obj`` (``v`` rows)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("keypoint file not found", path, subject)
    try:
        if path.suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif path.suffix == ".obj":
            pts = read_vertex_rows(path, subject)
        else:
            pts = np.loadtxt(path, dtype=np.float64, ndmin=2, delimiter=None)
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot parse keypoints ({exc})", path, subject) from None
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"expected one 'x y z' row per keypoint, got an array of shape {pts.shape}", path, subject)
    if pts.shape[0] == 0:
        raise InputError("no keypoints in the file", path, subject)
    if not np.isfinite(pts).all():
        raise InputError("keypoints contain NaN or infinite values", path, subject)
    if expected is not None and pts.shape[0] not in expected:
        want = " or ".join(str(e) for e in expected)
        raise InputError(f"wrong keypoint count: {pts.shape[0]} (expected {want})", path, subject)
    return pts


def read_keypoint_definition(path: str | Path, faces: np.ndarray | None = None,
                             subject: str | None = None) -> BarycentricKeypoints:
    """Read a template keypoint file: REALY barycentric JSON, or plain vertex indices (one per line)."""
    path = Path(path)
    text = path.read_text() if path.is_file() else None
    if text is None:
        raise InputError("keypoint file not found", path, subject)
    if text.lstrip().startswith("["):
        return read_barycentric(path, subject)
    if faces is None:
        raise InputError("vertex-index keypoints need the template's faces", path, subject)
    try:
        idx = np.loadtxt(path, dtype=np.int64, ndmin=1)
    except ValueError as exc:
        raise InputError(f"cannot parse vertex indices ({exc})", path, subject) from None
    return BarycentricKeypoints.from_vertex_indices(idx.ravel(), faces)


#: Label groups of menpo's ljson files, in the order that gives iBUG-68 point order.
_LJSON_GROUP_ORDER = (
    ("jaw", "chin"),
    ("left_eyebrow", "leyebrow"),
    ("right_eyebrow", "reyebrow"),
    ("nose",),
    ("left_eye", "leye"),
    ("right_eye", "reye"),
    ("mouth",),
)


def read_ljson(path: str | Path, subject: str | None = None) -> np.ndarray:
    """Read 68 landmarks (68, 3) in iBUG order from a menpo ``.ljson`` file.

    Point order is rebuilt from the label groups (jaw/chin, left/right eyebrow, nose, left/right
    eye, mouth, in that order, each with a ``mask`` of point indices), so both menpo's iBUG-ordered
    ``template.ljson`` and the grouped ``james.ljson`` come out in iBUG-68 order.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("landmark file not found", path, subject)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        groups = doc["groups"] if "groups" in doc else {"": doc}
        group = next(iter(groups.values()))
        pts = np.asarray(group["landmarks"]["points"], dtype=np.float64)
        labels = {str(lb["label"]).lower(): [int(i) for i in lb["mask"]] for lb in group.get("labels", [])}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, StopIteration, AttributeError) as exc:
        raise InputError(f"not a menpo ljson landmark file ({exc.__class__.__name__}: {exc})", path, subject) from None
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise InputError(f"landmark points have shape {pts.shape}, expected (68, 3)", path, subject)
    if pts.shape[1] == 2:
        raise InputError("2D landmarks; a template needs 3D points", path, subject)
    order = None
    if labels:
        masks = []
        for names in _LJSON_GROUP_ORDER:
            hit = next((labels[n] for n in names if n in labels), None)
            if hit is None:
                masks = None
                break
            masks.append(hit)
        if masks is not None:
            order = np.concatenate([np.asarray(m, dtype=np.int64) for m in masks])
    if order is None:
        order = np.arange(pts.shape[0])
    if order.size != 68 or sorted(order.tolist()) != list(range(pts.shape[0])) or pts.shape[0] != 68:
        raise InputError(f"expected 68 iBUG landmarks in groups jaw..mouth, got {pts.shape[0]} points", path, subject)
    pts = pts[order]
    if not np.isfinite(pts).all():
        raise InputError("landmarks contain NaN or infinite values (missing points?)", path, subject)
    return pts
