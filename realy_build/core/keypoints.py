"""Keypoint files: REALY barycentric files, vertex-index lists, plain point rows, menpo ``.ljson``.

REALY barycentric format (``HIFI3D.txt`` and friends): a JSON list of ``[triangle, b1, b2]``, one
row per keypoint; the point is ``b1*v0 + b2*v1 + (1-b1-b2)*v2`` over the three corners of that
triangle, triangles counted after splitting quads ``(0,1,2),(0,2,3)`` (see :mod:`realy_build.core.mesh`).
Keypoints 0..67 follow iBUG-68 order; 68..84 are REALY's extra cheek/nose points.
"""

from __future__ import annotations

import ast
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .guard import read_input_bytes
from .mesh import coordinate_problem, read_text_input
from .obj import read_vertex_rows

N_IBUG = 68
N_REALY = 85


#: How far a barycentric weight may lie outside [0, 1]: float32 round-off in REALY's own files
#: (Deep3D and 3DDFA_v2 have weights down to -1.4e-6); anything beyond puts the keypoint off its
#: triangle.
WEIGHT_TOLERANCE = 1e-4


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
        """A one-line :class:`InputError` naming ``path`` when a keypoint's triangle is not one of
        the mesh's ``n_faces``."""
        if not len(self):
            return
        bad = (self.triangles < 0) | (self.triangles >= n_faces)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(
                f"keypoint file refers to triangle {int(self.triangles[k])} (keypoint {k + 1}) but the mesh has "
                f"{n_faces} triangles (prediction topology does not match the keypoint file)", path, subject)

    @classmethod
    def from_vertex_indices(cls, indices: np.ndarray, faces: np.ndarray, n_vertices: int | None = None,
                            path=None, subject=None) -> BarycentricKeypoints:
        """Express keypoints given as 0-based vertex indices in barycentric form (weight 1 on a
        corner). An index past the mesh (``n_vertices``, else the largest vertex a face uses) or of
        a vertex no triangle uses is a one-line :class:`InputError` naming ``path``."""
        indices = np.asarray(indices, dtype=np.int64).ravel()
        faces = np.asarray(faces, dtype=np.int64)
        used_up_to = int(faces.max()) + 1 if faces.size else 0
        n = used_up_to if n_vertices is None else int(n_vertices)
        bad = (indices < 0) | (indices >= n)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise InputError(f"keypoint {k + 1} is vertex {int(indices[k])}, past the mesh (it has {n} vertices, "
                             "counted from 0)" if indices[k] >= 0 else
                             f"keypoint {k + 1} is the negative vertex index {int(indices[k])}", path, subject)
        tri_of_vertex = np.full(max(n, used_up_to), -1, dtype=np.int64)
        corner_of_vertex = np.zeros_like(tri_of_vertex)
        for c in (2, 1, 0):  # any triangle holding the vertex will do
            tri_of_vertex[faces[:, c]] = np.arange(faces.shape[0])
            corner_of_vertex[faces[:, c]] = c
        unused = tri_of_vertex[indices] < 0
        if unused.any():
            k = int(np.flatnonzero(unused)[0])
            raise InputError(f"keypoint {k + 1} is vertex {int(indices[k])}, which no triangle uses", path, subject)
        w = np.zeros((indices.size, 3))
        w[np.arange(indices.size), corner_of_vertex[indices]] = 1.0
        return cls(tri_of_vertex[indices], w)


def _json(text: str, what: str, path, subject):
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not {what}: invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})",
                         path, subject) from None
    except RecursionError:
        raise InputError(f"not {what}: JSON nested too deeply", path, subject) from None


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def parse_barycentric(text: str, path=None, subject=None, n_faces: int | None = None) -> BarycentricKeypoints:
    """A REALY barycentric keypoint file's text: a JSON list of ``[triangle, b1, b2]`` rows, the
    weights ``(b1, b2, 1 - b1 - b2)`` each in [0, 1] within :data:`WEIGHT_TOLERANCE`."""
    what = "a REALY barycentric keypoint file"
    rows = _json(text, what, path, subject)
    if not isinstance(rows, list) or not rows:
        raise InputError(f"not {what}: expected a non-empty JSON list of [triangle, b1, b2] rows", path, subject)
    tri = np.empty(len(rows), dtype=np.int64)
    b = np.empty((len(rows), 2))
    for k, row in enumerate(rows):
        if not (isinstance(row, list) and len(row) == 3 and all(_is_number(x) for x in row)):
            raise InputError(f"keypoint {k + 1}: expected [triangle, b1, b2] (three numbers), got "
                             f"{json.dumps(row)[:60]}", path, subject)
        t = row[0]
        if isinstance(t, float) and not (math.isfinite(t) and t.is_integer()) or not 0 <= t < 2 ** 53:
            raise InputError(f"keypoint {k + 1}: triangle index {str(t)[:24]} is not a whole number from 0", path,
                             subject)
        tri[k] = int(t)
        try:
            b[k] = float(row[1]), float(row[2])
        except OverflowError:
            b[k] = math.inf, math.inf
    w = np.stack([b[:, 0], b[:, 1], 1.0 - b[:, 0] - b[:, 1]], axis=1)
    bad = ~(np.isfinite(w) & (w >= -WEIGHT_TOLERANCE) & (w <= 1 + WEIGHT_TOLERANCE)).all(axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        ws = ", ".join(f"{x:.6g}" for x in w[k])
        more = f" ({int(bad.sum())} such keypoints)" if bad.sum() > 1 else ""
        raise InputError(f"keypoint {k + 1}: barycentric weights ({ws}) lie outside [0, 1] (or are not finite): a "
                         f"keypoint must lie on its triangle{more}", path, subject)
    kp = BarycentricKeypoints(tri, w)
    if n_faces is not None:
        kp.check_topology(n_faces, path, subject)
    return kp


def read_barycentric(path: str | Path, subject: str | None = None, n_faces: int | None = None) -> BarycentricKeypoints:
    """Read a REALY barycentric keypoint file (JSON list of ``[triangle, b1, b2]``); with ``n_faces``,
    triangles past the mesh are an error naming the file."""
    return parse_barycentric(read_text_input(path, "keypoint file", subject), path, subject, n_faces)


def _number_rows(text: str, path, subject, width: int, what: str) -> tuple[list[list[str]], list[int]]:
    """Rows of ``width`` values (white space or commas between them; blank lines and ``#`` comments
    skipped) with their line numbers."""
    rows, lines = [], []
    for lineno, raw in enumerate(text.splitlines(), 1):
        toks = raw.partition("#")[0].replace(",", " ").split()
        if not toks:
            continue
        if len(toks) != width:
            raise InputError(f"line {lineno}: expected {what}, got {len(toks)} values", path, subject)
        rows.append(toks)
        lines.append(lineno)
    return rows, lines


def _points_text(text: str, path, subject) -> np.ndarray:
    rows, lines = _number_rows(text, path, subject, 3, "one 'x y z' row per keypoint")
    out = np.empty((len(rows), 3))
    for i, (toks, lineno) in enumerate(zip(rows, lines)):
        try:
            out[i] = [float(t) for t in toks]
        except ValueError:
            bad = next(t for t in toks if not _parses(t))
            raise InputError(f"line {lineno}: {bad[:40]!r} is not a number", path, subject) from None
    return out


def _parses(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


#: The longest ``.npy`` header read (numpy's own limit).
_NPY_HEADER_MAX = 10_000


def _npy_header(data: bytes, what: str, path, subject) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, Fortran order, dtype, offset of the data) from a ``.npy`` header, parsed here (a
    literal dict of three known keys) rather than by numpy, whose parser lets tokenizer errors out."""
    def bad(why: str) -> InputError:
        return InputError(f"not a readable {what} ({why})", path, subject)

    if data[:6] != b"\x93NUMPY" or len(data) < 10:
        raise bad("no .npy magic")
    major = data[6]
    if major not in (1, 2, 3):
        raise bad(f"format version {major}.{data[7]} is not read")
    size_bytes = 2 if major == 1 else 4
    start = 8 + size_bytes
    length = int.from_bytes(data[8:start], "little")
    if length > _NPY_HEADER_MAX or start + length > len(data):
        raise bad(f"header of {length} bytes, the file has {len(data)}")
    try:
        text = data[start:start + length].decode("latin1" if major < 3 else "utf-8")
    except UnicodeDecodeError:
        raise bad("header is not text") from None
    if "\x00" in text:
        raise bad("header holds NUL bytes")
    try:
        header = ast.literal_eval(text.strip())
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        raise bad("header is not a Python dict literal") from None
    if not isinstance(header, dict) or set(header) != {"descr", "fortran_order", "shape"}:
        raise bad("header lacks descr, fortran_order or shape")
    descr, fortran, shape = header["descr"], header["fortran_order"], header["shape"]
    if not isinstance(descr, str):
        raise InputError(f"{what} holds structured values (descr {str(descr)[:40]}), not plain numbers", path, subject)
    if descr.lstrip("<>|=")[:1] == "O":
        raise InputError(f"{what} holds Python objects (a pickled array), which is refused: loading it could run "
                         "code", path, subject)
    if not isinstance(fortran, bool) or not isinstance(shape, tuple) \
            or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 2 ** 62 for n in shape):
        raise bad(f"bad shape {str(shape)[:40]} or fortran_order")
    try:
        dtype = np.dtype(descr)
    except (TypeError, ValueError, SyntaxError, OverflowError, MemoryError):
        raise bad(f"unknown data type {descr[:20]!r}") from None
    return shape, fortran, dtype, start + length


def read_npy(path: str | Path, subject: str | None = None, what: str = ".npy file") -> np.ndarray:
    """A numeric ``.npy`` array. Its header is read first and its shape checked against the file's
    size before anything is allocated; pickles and object arrays are refused (loading them can run
    code), as are structured and complex arrays."""
    data = read_input_bytes(path, what, subject)
    if data[:1] == b"\x80":
        raise InputError(f"{what} is a Python pickle, which is refused (loading it could run code); save the "
                         "array with numpy.save", path, subject)
    shape, fortran, dtype, offset = _npy_header(data, what, path, subject)
    if dtype.hasobject:
        raise InputError(f"{what} holds Python objects (a pickled array), which is refused: loading it could run "
                         "code", path, subject)
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in "biuf":
        raise InputError(f"{what} holds {dtype} values, not plain numbers", path, subject)
    count = math.prod(shape)
    have = len(data) - offset
    if count * dtype.itemsize != have:
        raise InputError(f"{what} declares shape {tuple(shape)} ({count * dtype.itemsize} bytes of data) but holds "
                         f"{have} bytes: {'truncated' if have < count * dtype.itemsize else 'extra data'}",
                         path, subject)
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return arr.reshape(shape, order="F" if fortran else "C")


def read_points(path: str | Path, subject: str | None = None, expected: tuple[int, ...] | None = None) -> np.ndarray:
    """Read keypoints as 3D points from ``.npy``, ``.txt`` (``x y z`` rows) or ``.obj`` (``v`` rows)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        pts = read_npy(path, subject, "keypoint file")
    elif path.suffix.lower() == ".obj":
        pts = read_vertex_rows(path, subject)
    else:
        pts = _points_text(read_text_input(path, "keypoint file", subject), path, subject)
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"expected one 'x y z' row per keypoint, got an array of shape {pts.shape}", path, subject)
    if pts.shape[0] == 0:
        raise InputError("no keypoints in the file", path, subject)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0]) + 1
        raise InputError(f"keypoints contain NaN or infinite values (first: keypoint {first})", path, subject)
    problem = coordinate_problem(pts, "keypoint")
    if problem:
        raise InputError(problem, path, subject)
    if expected is not None and pts.shape[0] not in expected:
        want = " or ".join(str(e) for e in expected)
        raise InputError(f"wrong keypoint count: {pts.shape[0]} (expected {want})", path, subject)
    return pts


def _vertex_indices(text: str, path, subject) -> np.ndarray:
    rows, lines = _number_rows(text, path, subject, 1, "one vertex index per line (an 'x y z' point file?)")
    if not rows:
        raise InputError("no keypoints in the file", path, subject)
    out = np.empty(len(rows), dtype=np.int64)
    for i, ((tok,), lineno) in enumerate(zip(rows, lines)):
        try:
            value = int(tok)
        except ValueError:
            try:  # np.savetxt writes 1.200000000000000000e+01 by default
                x = float(tok)
            except ValueError:
                x = math.nan
            if not (math.isfinite(x) and x.is_integer()):
                raise InputError(f"line {lineno}: {tok[:40]!r} is not a vertex index (a whole number)",
                                 path, subject) from None
            value = int(x)
        if not -(2 ** 62) < value < 2 ** 62:
            raise InputError(f"line {lineno}: vertex index {tok[:40]} is out of any mesh's range", path, subject)
        out[i] = value
    return out


def read_keypoint_definition(path: str | Path, faces: np.ndarray | None = None, subject: str | None = None,
                             n_vertices: int | None = None) -> BarycentricKeypoints:
    """Read a template keypoint file: REALY barycentric JSON, or plain 0-based vertex indices (one
    per line). With ``faces``, triangles and vertices past the mesh are one-line errors naming the file."""
    path = Path(path)
    text = read_text_input(path, "keypoint file", subject)
    n_faces = None if faces is None else int(np.asarray(faces).shape[0])
    if text.lstrip().startswith("["):
        return parse_barycentric(text, path, subject, n_faces)
    if faces is None:
        raise InputError("vertex-index keypoints need the template's faces", path, subject)
    idx = _vertex_indices(text, path, subject)
    return BarycentricKeypoints.from_vertex_indices(idx, faces, n_vertices, path, subject)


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


def _index(x) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x < 2 ** 31:
        raise ValueError(f"a label mask holds {json.dumps(x)[:20]}, not a point index")
    return x


def read_ljson(path: str | Path, subject: str | None = None) -> np.ndarray:
    """Read 68 landmarks (68, 3) in iBUG order from a menpo ``.ljson`` file.

    Point order is rebuilt from the label groups (jaw/chin, left/right eyebrow, nose, left/right
    eye, mouth, in that order, each with a ``mask`` of point indices), so both menpo's iBUG-ordered
    ``template.ljson`` and the grouped ``james.ljson`` come out in iBUG-68 order.
    """
    path = Path(path)
    what = "a menpo ljson landmark file"
    doc = _json(read_text_input(path, "landmark file", subject), what, path, subject)
    try:
        groups = doc["groups"] if isinstance(doc, dict) and "groups" in doc else {"": doc}
        group = next(iter(groups.values()))
        raw = group["landmarks"]["points"]
        if not isinstance(raw, list) or not all(isinstance(r, list) and all(x is None or _is_number(x) for x in r)
                                                for r in raw):
            raise ValueError("points must be a list of [x, y, z] numbers")
        pts = np.asarray([[math.nan if x is None else float(x) for x in r] for r in raw], dtype=np.float64)
        labels = {str(lb["label"]).lower(): [_index(i) for i in lb["mask"]] for lb in group.get("labels", [])}
    except (KeyError, TypeError, ValueError, StopIteration, AttributeError, OverflowError, IndexError) as exc:
        raise InputError(f"not {what} ({exc.__class__.__name__}: {' '.join(str(exc).split())[:80]})",
                         path, subject) from None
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
    problem = coordinate_problem(pts, "landmark")
    if problem:
        raise InputError(problem, path, subject)
    return pts


# ------------------------------------------------------------------------------ names and writers

def _ibug_names() -> list[str]:
    """iBUG-68 point names. "right"/"left" are the subject's own sides (iBUG 36 is the right eye's
    outer corner, on the left of a frontal image)."""
    names = [f"jaw {i}" for i in range(17)]
    names += [f"right brow {i}" for i in range(5)] + [f"left brow {i}" for i in range(5)]
    names += [f"nose bridge {i}" for i in range(4)] + [f"nose base {i}" for i in range(5)]
    names += [f"right eye {i}" for i in range(6)] + [f"left eye {i}" for i in range(6)]
    names += [f"outer lip {i}" for i in range(12)] + [f"inner lip {i}" for i in range(8)]
    return names


#: REALY's 17 points after iBUG-68 (68..84), named by where they lie on the REALY templates
#: (measured in the face frame of HIFI3D, BFM09 and FLAME, which agree).
REALY_EXTRA_NAMES: tuple[str, ...] = (
    "right below eye", "left below eye", "right beside nose", "left beside nose",
    "right beside mouth", "left beside mouth", "right cheekbone", "left cheekbone",
    "right mid cheek", "left mid cheek", "right chin", "chin centre", "left chin",
    "right upper jaw side", "left upper jaw side", "right lower jaw side", "left lower jaw side",
)
#: Slot names: iBUG-68 then REALY's extras, each prefixed with its 0-based index.
KEYPOINT_NAMES: tuple[str, ...] = tuple(f"{i:02d} {n}" for i, n in enumerate([*_ibug_names(), *REALY_EXTRA_NAMES]))


def _mirror_pairs() -> tuple[int, ...]:
    pairs = [(i, 16 - i) for i in range(8)] + [(17 + i, 26 - i) for i in range(5)]
    pairs += [(31, 35), (32, 34), (36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46)]
    pairs += [(48, 54), (49, 53), (50, 52), (55, 59), (56, 58), (60, 64), (61, 63), (65, 67)]
    pairs += [(68, 69), (70, 71), (72, 73), (74, 75), (76, 77), (78, 80), (81, 82), (83, 84)]
    out = list(range(N_REALY))
    for a, b in pairs:
        out[a], out[b] = b, a
    return tuple(out)


#: ``MIRROR[k]``: the keypoint on the other side of the face (itself on the midline). Measured by
#: reflecting the keypoints of HIFI3D, BFM09 and FLAME in their face frame (all three agree).
MIRROR: tuple[int, ...] = _mirror_pairs()


def format_barycentric(kp: BarycentricKeypoints) -> str:
    """A REALY barycentric file's text: ``[[triangle, b1, b2], ...]``, weights as shortest exact reprs."""
    rows = (f"[{int(t)}, {float(w[0])!r}, {float(w[1])!r}]" for t, w in zip(kp.triangles, kp.weights))
    return "[" + ",\n ".join(rows) + "]\n"


def format_vertex_indices(indices: np.ndarray) -> str:
    """A vertex-index keypoint file: one 0-based index per line."""
    return "".join(f"{int(i)}\n" for i in np.asarray(indices).ravel())


def format_points(points: np.ndarray) -> str:
    """``x y z`` rows, each coordinate the shortest text that reads back to the same float64."""
    return "".join(" ".join(repr(float(x)) for x in p) + "\n" for p in np.asarray(points, dtype=np.float64))
