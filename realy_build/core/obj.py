"""Wavefront OBJ files: meshes in and out, vertex-only point files, material libraries.

Fan split and vertex order as in :mod:`realy_build.core.mesh`. numpy only: this module is imported
inside Blender's own Python.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from itertools import repeat
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path, format_rows, write_text_atomic
from .mesh import Mesh, coordinate_problem, fan_triangles, read_text_input, validate_mesh

_V_COUNTS = (3, 4, 6, 7)  # x y z [w] | x y z r g b [a]
_KINDS = ("vertex", "texture coordinate", "normal")
_PLURAL = {"vertex": "vertices", "texture coordinate": "texture coordinates", "normal": "normals"}


@dataclass
class _Statements:
    """The lines of one OBJ statement kind (``v``, ``vt``, ``vn``, ``f``), each kept whole
    (``"v 1 2 3"``), with their line numbers."""

    tag: str
    rows: list[str] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.rows)

    def uniform(self) -> tuple[list[str], int] | None:
        """(the value tokens of every row, values per row) when each row has the same number of
        values, else None. One split of the joined rows: the tag token must recur every k tokens."""
        n = len(self.rows)
        joined = " ".join(self.rows)
        if "#" in joined:  # trailing comments: cut them row by row (rare)
            self.rows = [r.partition("#")[0] for r in self.rows]
            joined = " ".join(self.rows)
        toks = joined.split()
        k = len(toks) // n
        if k * n != len(toks) or k < 2 or toks[::k].count(self.tag) != n:
            return None
        del toks[::k]
        return toks, k - 1

    def values(self, i: int) -> list[str]:
        return self.rows[i].partition("#")[0].split()[1:]


def _first_bad_number(st: _Statements, kind: str, path, subject, exc: Exception):
    """The one-line error for the first value of ``st`` that is not a number."""
    for i in range(len(st)):
        for tok in st.values(i):
            try:
                float(tok)
            except ValueError:
                raise InputError(f"line {st.lines[i]}: unparsable {kind} {tok[:40]!r} (not a number)", path,
                                 subject) from None
    raise InputError(f"unparsable {kind} ({exc})", path, subject) from None


def _numbers(st: _Statements, counts: tuple[int, ...], keep: int, kind: str, need: str, path, subject,
             value: str | None = None) -> np.ndarray:
    """The rows of ``st`` as an (n, w) float64 array: w values per row when every row has the same
    count (one of ``counts``), else the first ``keep`` of each; a row with another count is an
    error naming its line (``need`` says what a ``kind`` row holds, ``value`` names one of its
    values). Missing values (fewer than ``keep``) are 0."""
    found = st.uniform()
    if found is not None and found[1] in counts and found[1] >= keep:
        toks, w = found
    else:
        toks, w = [], keep
        for i in range(len(st)):
            vals = st.values(i)
            if len(vals) not in counts:
                raise InputError(f"line {st.lines[i]}: {kind} needs {need}, got {len(vals)}", path, subject)
            toks.extend(vals[:keep] + ["0"] * (keep - len(vals)))
    try:
        return np.array(toks, dtype=np.float64).reshape(len(st), w)
    except ValueError as exc:
        _first_bad_number(st, value or kind, path, subject, exc)


def _bad_corner(lineno: int, tok: str, why: str, path, subject):
    return InputError(f"line {lineno}: bad face corner {tok[:40]!r} ({why})", path, subject)


def _out_of_range(lineno: int, kind: str, idx: int, total: int, path, subject) -> InputError:
    """A face's index ``idx`` (1-based, as in the file) of a ``kind`` the file has ``total`` of."""
    if idx <= 0:
        return InputError(f"line {lineno}: a face uses {kind} index {idx} (OBJ counts from 1)", path, subject)
    return InputError(f"line {lineno}: a face references {kind} {idx} but the file has {total} {_PLURAL[kind]}",
                      path, subject)


def _corner_index(tok: str, part: str, count: int, kind: str, lineno: int, path, subject) -> int:
    """One 0-based index of a face corner (``part`` of corner ``tok``); relative indices resolved
    against the ``count`` elements of that kind before the line."""
    try:
        idx = int(part)
    except ValueError:
        raise _bad_corner(lineno, tok, f"{kind} index {part[:20]!r} is not a whole number", path, subject) from None
    if idx == 0:
        raise _out_of_range(lineno, kind, 0, count, path, subject)
    if idx < 0:  # OBJ relative index: -1 is the latest one
        if -idx > count:
            raise _bad_corner(lineno, tok, f"relative {kind} index {idx} but only {count} {_PLURAL[kind]} come "
                              "before the line", path, subject)
        return count + idx
    return idx - 1


def _fast_faces(faces: _Statements, before, totals, path, subject):
    """Faces of a uniform file (one corner count, one corner pattern) in one vectorised pass, or
    None for anything else. Returns (k-gons of vertex indices, of texture indices or None), 0-based."""
    found = faces.uniform()
    if found is None or found[1] < 3:
        return None
    toks, k = found
    n = len(faces) * k
    slashes = toks[0].count("/")
    double = "//" in toks[0]
    joined = " ".join(toks)
    if slashes > 2 or set(map(str.count, toks, repeat("/"))) != {slashes} or (double and joined.count("//") != n):
        return None  # corners of different forms
    per_corner = 1 + slashes - double
    fields = joined.replace("//", "/").replace("/", " ").split()
    if len(fields) != n * per_corner:
        return None
    try:
        arr = np.array(fields, dtype=np.int64).reshape(len(faces), k, per_corner) - 1
    except (ValueError, OverflowError):
        return None
    kinds = [0] + ([2] if double else [1, 2][: per_corner - 1])
    if (arr < -1).any():  # relative indices: against the counts before each line
        counts = before()[:, kinds]  # (rows, per_corner)
        neg = arr < -1
        resolved = arr + counts[:, None, :] + 1
        if (neg & (resolved < 0)).any():
            return None  # the general parser names the line
        arr = np.where(neg, resolved, arr)
    for j, kind in enumerate(kinds):
        if kind == 2 or (kind == 1 and totals[1] == 0):
            continue  # normals are not read, nor texture indices without texture coordinates
        bad = (arr[:, :, j] < 0) | (arr[:, :, j] >= totals[kind])
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise _out_of_range(faces.lines[r], _KINDS[kind], int(arr[r, c, j]) + 1, totals[kind], path, subject)
    uv = arr[:, :, 1] if kinds[1:2] == [1] and totals[1] else None
    return arr[:, :, 0], uv


def _parse_faces(faces: _Statements, before, totals, path, subject) -> tuple[np.ndarray, np.ndarray | None]:
    """Faces (and face UV indices when every corner has one), 0-based, polygons fan-split.

    ``before()`` gives, per face line, the vertices, texture coordinates and normals that come
    before it (for relative indices); ``totals`` the file's counts. Uniform files (one corner
    count, one index pattern) are parsed in one vectorised pass; anything else goes through the
    general per-token parser, which names the line of any problem.
    """
    if not len(faces):
        return np.zeros((0, 3), dtype=np.int64), None
    fast = _fast_faces(faces, before, totals, path, subject)
    if fast is not None:
        corners, uv = fast
        return fan_triangles(corners), None if uv is None else fan_triangles(uv)
    tris: list[tuple[int, int, int]] = []
    face_uv: list[tuple[int, int, int]] = []
    have_face_uv = totals[1] > 0
    counts = before().tolist()
    for i in range(len(faces)):
        lineno, (nv, nvt, nvn) = faces.lines[i], counts[i]
        toks = faces.values(i)
        if len(toks) < 3:
            raise InputError(f"line {lineno}: face needs at least 3 corners, got {len(toks)}", path, subject)
        vi = []
        ti = []
        for tok in toks:
            parts = tok.split("/")
            if len(parts) > 3 or not parts[0]:
                raise _bad_corner(lineno, tok, "expected v, v/vt, v//vn or v/vt/vn", path, subject)
            v = _corner_index(tok, parts[0], nv, "vertex", lineno, path, subject)
            if v >= totals[0]:
                raise _out_of_range(lineno, "vertex", v + 1, totals[0], path, subject)
            vi.append(v)
            if len(parts) > 1 and parts[1]:
                t = _corner_index(tok, parts[1], nvt, "texture coordinate", lineno, path, subject)
                if totals[1] and t >= totals[1]:
                    raise _out_of_range(lineno, "texture coordinate", t + 1, totals[1], path, subject)
                ti.append(t)
            if len(parts) > 2 and parts[2]:
                _corner_index(tok, parts[2], nvn, "normal", lineno, path, subject)
        if len(ti) != len(vi):
            have_face_uv = False
        for j in range(1, len(vi) - 1):  # fan split: quads -> (0,1,2), (0,2,3)
            tris.append((vi[0], vi[j], vi[j + 1]))
            if have_face_uv:
                face_uv.append((ti[0], ti[j], ti[j + 1]))
    fa = np.array(tris, dtype=np.int64).reshape(-1, 3)
    fu = np.array(face_uv, dtype=np.int64).reshape(-1, 3) if have_face_uv else None
    return fa, fu


def _statements(text: str, tags=("v", "vt", "vn", "f")) -> tuple[dict[str, _Statements], str | None]:
    """The ``tags`` statements of an OBJ text, and its (last) ``mtllib``. The common spelling
    (``"v 1 2 3"`` from the line's start) is kept as it is; any other (tabs, leading white space)
    is rewritten to it."""
    out = {t: _Statements(t) for t in tags}
    v, f = out.get("v"), out.get("f")
    vt = out.get("vt")
    mtllib = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        head = raw[:2]
        if head == "v " and v is not None:
            v.rows.append(raw)
            v.lines.append(lineno)
        elif head == "f " and f is not None:
            f.rows.append(raw)
            f.lines.append(lineno)
        elif head == "vt" and raw[2:3] == " " and vt is not None:
            vt.rows.append(raw)
            vt.lines.append(lineno)
        elif not head or head[0] == "#":
            continue
        else:
            parts = raw.split(None, 1)
            if not parts:
                continue
            tag = parts[0]
            st = out.get(tag)
            if st is not None:
                st.rows.append(tag + " " + (parts[1] if len(parts) > 1 else ""))
                st.lines.append(lineno)
            elif tag == "mtllib" and len(parts) > 1:
                mtllib = parts[1].strip()
    return out, mtllib


def read_obj(path: str | Path, subject: str | None = None, allow_degenerate: bool = True) -> Mesh:
    """Read a Wavefront OBJ (v, vt, f; optional per-vertex RGB after xyz).

    Raises a one-line :class:`InputError` naming the line for malformed statements (a vertex
    without 3 numbers, a bad face corner, an index out of range), and for a missing or unreadable
    file, non-finite or stray coordinates, meshes without faces and (unless ``allow_degenerate``)
    zero-area triangles. Tabs, CRLF, a byte order mark, trailing ``# comments``, relative
    indices, quads and n-gons, and ``v x y z r g b`` colours are read.
    """
    path = Path(path)
    text = read_text_input(path, "mesh file", subject)
    st, mtllib = _statements(text)
    v, vt, vn, f = st["v"], st["vt"], st["vn"], st["f"]
    if not len(v):
        raise InputError("no vertices (no 'v' lines: " + ("the file is empty)" if not text.strip()
                                                            else "not an OBJ mesh)"), path, subject)
    arr = _numbers(v, _V_COUNTS, 3, "vertex", "3 coordinates", path, subject, "vertex coordinate")
    uv = _numbers(vt, (1, 2, 3), 2, "texture coordinate", "2 values (u v)", path, subject)[:, :2] if len(vt) else None
    if len(vn):  # normals are not kept, but a broken one is a broken file
        _numbers(vn, (3,), 3, "normal", "3 values", path, subject)

    def before() -> np.ndarray:
        return np.stack([np.searchsorted(np.asarray(s.lines, dtype=np.int64), f.lines) for s in (v, vt, vn)], axis=1)

    faces, face_uv = _parse_faces(f, before, (len(v), len(vt), len(vn)), path, subject)
    vertices = np.ascontiguousarray(arr[:, :3])
    colors = None
    if arr.shape[1] >= 6:
        colors = arr[:, 3:6].copy()
        if colors[np.isfinite(colors)].max(initial=0.0) > 1.0:
            colors /= 255.0
    mesh = Mesh(vertices=vertices, faces=faces, mtllib=mtllib, vertex_colors=colors, path=str(path))
    if uv is not None:
        mesh.uv = np.ascontiguousarray(uv)
        if face_uv is not None and len(face_uv) == len(faces):
            mesh.face_uv = face_uv
    validate_mesh(mesh, path, subject, allow_degenerate=allow_degenerate, where=lambda i: f"line {v.lines[i]}")
    return mesh


def read_vertex_rows(path: str | Path, subject: str | None = None) -> np.ndarray:
    """The ``v x y z`` rows of an OBJ as an (n, 3) finite array (faces and everything else
    ignored): how REALY's keypoint files (``REALY_HIFI3D_keypoints/<id>.obj``) are read."""
    v = _statements(read_text_input(path, "point file", subject), ("v",))[0]["v"]
    if not len(v):
        return np.zeros((0, 3), dtype=np.float64)
    pts = np.ascontiguousarray(_numbers(v, _V_COUNTS, 3, "vertex", "3 coordinates", path, subject, "coordinate")[:, :3])
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        many = f"{int(bad.sum())} points have" if bad.sum() > 1 else "a point has"
        raise InputError(f"{many} NaN or infinite coordinates (first: point {i + 1}, line {v.lines[i]})", path, subject)
    problem = coordinate_problem(pts, "point", lambda i: f"line {v.lines[i]}")
    if problem:
        raise InputError(problem, path, subject)
    return pts


def _map_statement(line: str) -> tuple[list[str], str] | None:
    """A material library line ``map_* [options] file`` as (its tokens, the file name), else None."""
    toks = line.strip().split()
    if toks and toks[0].lower().startswith("map_") and len(toks) >= 2:
        return toks, toks[-1]
    return None


def material_maps(mtl_path: str | Path) -> dict[str, str]:
    """The ``map_*`` lines of a material library: statement (lower case, e.g. ``map_kd``) -> file
    name as written (the last token, options before it skipped). The first of each kind wins."""
    maps: dict[str, str] = {}
    for line in read_text_input(mtl_path, "material library").splitlines():
        found = _map_statement(line)
        if found:
            maps.setdefault(found[0][0].lower(), found[1])
    return maps


def copy_material(obj_path: str | Path, mesh: Mesh, dst_dir: str | Path, mtl_name: str) -> str | None:
    """Copy an OBJ's material library (as ``dst_dir/mtl_name``) and the images its ``map_*`` lines
    name into ``dst_dir``, those lines pointing at the copies; returns ``mtl_name`` (None without one)."""
    if not mesh.mtllib:
        return None
    obj_path, dst_dir = Path(obj_path), Path(dst_dir)
    src_mtl = obj_path.parent / mesh.mtllib
    text = read_text_input(src_mtl, f"material library {mesh.mtllib!r}")
    out = []
    for line in text.splitlines():
        found = _map_statement(line)
        if found:
            toks, name = found
            img = src_mtl.parent / name
            if img.is_file():
                shutil.copyfile(img, dst_dir / img.name)
                line = " ".join(toks[:-1] + [img.name])
        out.append(line)
    write_text_atomic(dst_dir / mtl_name, "\n".join(out) + "\n")
    return mtl_name


def write_obj(path: str | Path, mesh: Mesh, precision: int = 6) -> None:
    """Write an OBJ (atomically). UVs and the mtllib line are kept when present."""
    fmt = f"%.{precision}f"
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        if mesh.mtllib:
            fh.write(f"mtllib {mesh.mtllib}\n")
        if mesh.vertex_colors is not None:
            fh.write(format_rows(f"v {fmt} {fmt} {fmt} %.4f %.4f %.4f", np.hstack([mesh.vertices, mesh.vertex_colors])))
        else:
            fh.write(format_rows(f"v {fmt} {fmt} {fmt}", mesh.vertices))
        if mesh.uv is not None and mesh.face_uv is not None:
            fh.write(format_rows("vt %.6f %.6f", mesh.uv))
            fh.write(format_rows("f %d/%d %d/%d %d/%d",
                                 np.stack([mesh.faces + 1, mesh.face_uv + 1], axis=2).reshape(-1, 6)))
        else:
            fh.write(format_rows("f %d %d %d", mesh.faces + 1))


def write_points_obj(path: str | Path, points: np.ndarray) -> None:
    """An OBJ of vertices only (the REALY keypoint files are such files)."""
    write_text_atomic(path, format_rows("v %.6f %.6f %.6f", np.asarray(points, dtype=np.float64).reshape(-1, 3)))
