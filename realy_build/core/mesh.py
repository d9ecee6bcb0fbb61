"""The triangle mesh type, the one validation every reader calls (:func:`validate_mesh`), and the
text input every reader starts from (:func:`read_text_input`: a regular file, BOM and UTF-16 read).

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
from .guard import read_input_bytes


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


#: The largest coordinate magnitude a mesh may have, in its own units. Far beyond any scan (a face
#: in picometres spans 2e11), and squared distances of such values still fit a float32 (3.4e38), which
#: the evaluation's float32 emulation uses.
MAX_COORDINATE = 1e15

#: A vertex this many times farther from the mesh's centre than its typical vertex is a stray or
#: corrupted value (a face scan's farthest vertices lie within ~10x). Beyond this the mesh's extent
#: says nothing about its faces, and the zero-area test, which is relative to the extent, would call
#: every face degenerate.
OUTLIER_FACTOR = 1e6


def _point(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in p) + ")"


def coordinate_problem(points: np.ndarray, what: str = "vertex", where=None) -> str | None:
    """Why finite (n, 3) coordinates cannot be used, or None: a value beyond :data:`MAX_COORDINATE`,
    or a point :data:`OUTLIER_FACTOR` times farther from the centre (the median) than the typical
    (median) point. ``where(i)`` may say where point ``i`` is written (``"line 12"``)."""
    v = np.asarray(points, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] == 0:
        return None

    def loc(i: int, fmt: str) -> str:
        return fmt.format(where(i)) if where else ""

    mag = np.abs(v).max(axis=1)
    huge = mag > MAX_COORDINATE
    if huge.any():
        i = int(np.flatnonzero(huge)[0])
        many = f"{int(huge.sum())} {what} coordinates exceed" if huge.sum() > 1 else "a coordinate exceeds"
        return (f"{many} {MAX_COORDINATE:g} in magnitude (first: {what} {i + 1} at {_point(v[i])}{loc(i, ', {}')}), "
                "beyond any usable scale: a corrupted or overflowed value")
    if v.shape[0] < 3:
        return None
    d = np.abs(v - np.median(v, axis=0)).max(axis=1)
    typical = float(np.median(d))
    if typical <= 0:
        return None
    far = d > OUTLIER_FACTOR * typical
    if far.any():
        i = int(np.flatnonzero(far)[0])
        orders = int(np.floor(np.log10(d[i]) - np.log10(typical)))  # no overflow for tiny ``typical``
        others = f" ({int(far.sum())} such {what}s)" if far.sum() > 1 else ""
        return (f"{what} {i + 1}{loc(i, ' ({})')} lies at {_point(v[i])}, {orders} orders of magnitude farther from "
                f"the centre than the typical {what} ({typical:.3g} units away){others}: a stray or corrupted {what}")
    return None


def robust_extent(vertices: np.ndarray) -> float:
    """The mesh's size along its longest axis, from the 1st to the 99th percentile of its
    coordinates, so a few stray vertices do not set it (0 for a single point)."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.shape[0] == 0:
        return 0.0
    lo, hi = np.percentile(v, [1.0, 99.0], axis=0)
    return float((hi - lo).max())


def degenerate_faces(mesh: Mesh) -> np.ndarray:
    """Boolean mask of zero-area triangles (repeated vertices or collinear corners): twice the area
    at most 1e-12 of the squared :func:`robust_extent` of the vertices the faces use."""
    v, f = mesh.vertices, mesh.faces
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    used = v[np.unique(f)] if f.size else v
    scale = robust_extent(used) or float(np.ptp(used, axis=0).max()) or 1.0
    return area2 <= 1e-12 * scale * scale


def validate_mesh(mesh: Mesh, path=None, subject=None, allow_degenerate: bool = True,
                  need_faces: bool = True, where=None) -> None:
    """Check a mesh is usable: finite vertices of a sane magnitude without stray outliers
    (:func:`coordinate_problem`), faces in range, texture coordinates and vertex colours consistent,
    (optionally) no zero-area faces. ``where(i)`` may say where vertex ``i`` is written
    (``"line 12"``) for the messages."""
    v = mesh.vertices
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise InputError("no vertices", path, subject)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        many = f"{int(bad.sum())} vertices have" if bad.sum() > 1 else "a vertex has"
        raise InputError(f"{many} NaN or infinite coordinates (first: vertex {first + 1}"
                         f"{', ' + where(first) if where else ''})", path, subject)
    problem = coordinate_problem(v, "vertex", where)
    if problem:
        raise InputError(problem, path, subject)
    f = mesh.faces
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"faces have shape {f.shape}, expected (m, 3) triangles", path, subject)
    if need_faces and f.shape[0] == 0:
        raise InputError("no faces (a point cloud cannot be evaluated)", path, subject)
    if f.size:
        lo, hi = int(f.min()), int(f.max())
        if lo < 0 or hi >= v.shape[0]:
            bad_idx = hi + 1 if hi >= v.shape[0] else lo + 1
            raise InputError(f"a face references vertex {bad_idx} but the file has {v.shape[0]} vertices",
                             path, subject)
    _check_attributes(mesh, path, subject, where)
    if f.size and not allow_degenerate:
        degenerate = degenerate_faces(mesh)
        if degenerate.all():
            raise InputError("all faces are degenerate (zero area)", path, subject)
        if degenerate.any():
            first = int(np.flatnonzero(degenerate)[0])
            raise InputError(f"{int(degenerate.sum())} degenerate (zero-area) triangles, first is face {first + 1}",
                             path, subject)


def _check_attributes(mesh: Mesh, path, subject, where=None) -> None:
    """Texture coordinates finite and their face indices in range; vertex colours finite in [0, 1]."""
    if mesh.uv is not None:
        uv = mesh.uv
        if uv.ndim != 2 or uv.shape[1] != 2 or not np.isfinite(uv).all():
            raise InputError("texture coordinates hold NaN or infinite values" if uv.ndim == 2 and uv.shape[1] == 2
                             else f"texture coordinates have shape {uv.shape}, expected (k, 2)", path, subject)
        if mesh.face_uv is not None and mesh.face_uv.size:
            fu = mesh.face_uv
            if fu.shape != mesh.faces.shape:
                raise InputError(f"face texture indices have shape {fu.shape}, the faces {mesh.faces.shape}",
                                 path, subject)
            lo, hi = int(fu.min()), int(fu.max())
            if lo < 0 or hi >= uv.shape[0]:
                bad_idx = hi + 1 if hi >= uv.shape[0] else lo + 1
                raise InputError(f"a face references texture coordinate {bad_idx} but the file has {uv.shape[0]}",
                                 path, subject)
    elif mesh.face_uv is not None:
        raise InputError("faces reference texture coordinates but the file has none", path, subject)
    c = mesh.vertex_colors
    if c is not None:
        if c.shape != mesh.vertices.shape:
            raise InputError(f"vertex colours have shape {c.shape}, the vertices {mesh.vertices.shape}", path, subject)
        bad = ~(np.isfinite(c) & (c >= 0) & (c <= 1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            many = f"{int(bad.sum())} vertex colours are" if bad.sum() > 1 else "a vertex colour is"
            raise InputError(f"{many} NaN or outside 0..1 (0..255 as bytes) "
                             f"(first: vertex {i + 1}{', ' + where(i) if where else ''})", path, subject)


def decode_text(data: bytes, path=None, subject=None, what: str = "file") -> str:
    """The text of a file's bytes: UTF-8 (undecodable bytes replaced) without a leading byte order
    mark, or UTF-16 when the file starts with its byte order mark. A file holding NUL bytes is
    binary, not text: a one-line :class:`InputError` says so."""
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        try:
            return data.decode("utf-16").removeprefix("\ufeff")
        except UnicodeDecodeError:
            raise InputError(f"{what} starts with a UTF-16 byte order mark but is not UTF-16 text", path,
                             subject) from None
    if b"\x00" in data:
        raise InputError(f"{what} holds binary data (NUL bytes at byte {data.index(0)}), not text", path, subject)
    return data.decode("utf-8", errors="replace").removeprefix("\ufeff")


def read_text_input(path, what: str = "file", subject: str | None = None) -> str:
    """A text input file (see :func:`decode_text`) with :func:`~realy_build.core.guard.read_input_bytes`'
    one-line errors for a missing file, a folder, a FIFO, a link loop, no permission."""
    return decode_text(read_input_bytes(path, what, subject), path, subject, what)


def read_vertex_mask(path: str | Path, n_vertices: int, subject: str | None = None,
                     what: str = "template mask") -> np.ndarray:
    """A 0/1 mask with one value per vertex (REALY's ``template_mask``: white space, commas or one
    per line) as a boolean array; a value that is not 0 or 1, or a count other than ``n_vertices``,
    is a one-line :class:`InputError` naming the file."""
    text = read_text_input(path, what, subject)
    tokens = text.replace(",", " ").split()
    values = np.zeros(len(tokens), dtype=bool)
    for i, tok in enumerate(tokens):
        try:
            x = float(tok)
        except ValueError:
            x = None
        if x not in (0.0, 1.0):
            raise InputError(f"{what} value {i + 1} is {tok[:40]!r}: only 0 and 1 are allowed (1: the vertex is in "
                             "the mask)", path, subject)
        values[i] = x == 1.0
    if values.size != n_vertices:
        raise InputError(f"{what} has {values.size} values but the mesh has {n_vertices} vertices (one 0/1 value "
                         "per vertex is expected)", path, subject)
    return values


def read_mesh(path: str | Path, subject: str | None = None) -> Mesh:
    """OBJ or PLY by file extension."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        from .ply import read_ply

        return read_ply(path, subject)
    from .obj import read_obj

    return read_obj(path, subject)
