"""The triangle mesh type and the one validation every reader calls.

Conventions (written down because other tools differ):

* Vertex order is kept exactly as in the file; nothing is merged or re-indexed. Other readers
  (trimesh with UVs, for instance) split vertices at texture seams, which breaks keypoint files
  that index vertices or triangles.
* Polygons are split into triangles as a fan from their first corner: a quad ``a b c d`` gives
  ``(a, b, c), (a, c, d)``. This is the split REALY's barycentric keypoint files assume (their
  triangle indices count faces *after* this split).
* Coordinates are float64 in memory, in the units of the file.

numpy only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass
class Mesh:
    """A triangle mesh with optional texture coordinates and vertex colours."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64, 0-based
    uv: np.ndarray | None = None  # (k, 2) float64
    face_uv: np.ndarray | None = None  # (m, 3) int64 indices into uv
    vertex_colors: np.ndarray | None = None  # (n, 3) float in [0, 1]
    mtllib: str | None = None
    path: str | None = field(default=None, compare=False)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def copy(self, vertices: np.ndarray | None = None) -> Mesh:
        """A copy, optionally with new vertex positions (same topology, UVs, colours)."""
        return Mesh(
            vertices=np.array(self.vertices if vertices is None else vertices, dtype=np.float64),
            faces=self.faces.copy(),
            uv=None if self.uv is None else self.uv.copy(),
            face_uv=None if self.face_uv is None else self.face_uv.copy(),
            vertex_colors=None if self.vertex_colors is None else self.vertex_colors.copy(),
            mtllib=self.mtllib,
            path=self.path,
        )

    def submesh(self, face_mask: np.ndarray) -> tuple[Mesh, np.ndarray]:
        """The faces selected by ``face_mask`` with only the vertices they use.

        Returns the new mesh and, for each of its vertices, the index in this mesh.
        """
        faces = self.faces[np.asarray(face_mask)]
        used = np.unique(faces)
        remap = np.full(self.n_vertices, -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        colors = None if self.vertex_colors is None else self.vertex_colors[used]
        return Mesh(self.vertices[used].copy(), remap[faces], vertex_colors=colors), used



def fan_triangles(corners: np.ndarray) -> np.ndarray:
    """Fan-split (n, k) polygons into (n*(k-2), 3) triangles, polygon by polygon: (0,1,2), (0,2,3), ..."""
    k = corners.shape[1]
    tris = [corners[:, [0, j, j + 1]] for j in range(1, k - 1)]
    return np.stack(tris, axis=1).reshape(-1, 3)


def degenerate_faces(mesh: Mesh) -> np.ndarray:
    """Boolean mask of zero-area triangles (repeated vertices or collinear corners)."""
    v, f = mesh.vertices, mesh.faces
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    scale = np.ptp(v, axis=0).max() or 1.0
    return area2 <= 1e-12 * scale * scale


def validate_mesh(mesh: Mesh, path=None, subject=None, allow_degenerate: bool = True,
                  need_faces: bool = True) -> None:
    """Check a mesh is usable: finite vertices, faces in range, (optionally) no zero-area faces."""
    v = mesh.vertices
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise InputError("no vertices", path, subject)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InputError(f"{int(bad.sum())} vertices have NaN or infinite coordinates (first: vertex {first + 1})",
                         path, subject)
    f = mesh.faces
    if need_faces and f.shape[0] == 0:
        raise InputError("no faces (a point cloud cannot be evaluated)", path, subject)
    if f.size:
        lo, hi = int(f.min()), int(f.max())
        if lo < 0 or hi >= v.shape[0]:
            bad_idx = hi + 1 if hi >= v.shape[0] else lo + 1
            raise InputError(f"a face references vertex {bad_idx} but the file has {v.shape[0]} vertices",
                             path, subject)
        if not allow_degenerate:
            degenerate = degenerate_faces(mesh)
            if degenerate.all():
                raise InputError("all faces are degenerate (zero area)", path, subject)
            if degenerate.any():
                first = int(np.flatnonzero(degenerate)[0])
                raise InputError(f"{int(degenerate.sum())} degenerate (zero-area) triangles, first is face {first + 1}",
                                 path, subject)


def read_mesh(path: str | Path, subject: str | None = None) -> Mesh:
    """OBJ or PLY by file extension."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        from .ply import read_ply

        return read_ply(path, subject)
    from .obj import read_obj

    return read_obj(path, subject)
