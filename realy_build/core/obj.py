"""Wavefront OBJ files: meshes in and out, vertex-only point files, material libraries.

Fan split and vertex order as in :mod:`realy_build.core.mesh`. numpy only: this module is imported
inside Blender's own Python.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path, format_rows, write_text_atomic
from .mesh import Mesh, fan_triangles, validate_mesh


def _parse_index(token: str, count: int, kind: str, path, lineno: int) -> int:
    try:
        idx = int(token)
    except ValueError:
        raise InputError(f"line {lineno}: bad {kind} index {token!r} in a face", path) from None
    if idx < 0:  # OBJ relative index
        idx = count + idx + 1
    return idx - 1


def _parse_faces(rows, path, subject) -> tuple[np.ndarray, np.ndarray | None]:
    """Faces (and face UV indices when every corner has one), 0-based, polygons fan-split.

    Uniform files (one corner count, one index pattern, positive indices) are parsed in one
    vectorised pass; anything else goes through the general per-token parser.
    """
    if not rows:
        return np.zeros((0, 3), dtype=np.int64), None
    rests = [r for _, r, _, _ in rows]
    first = rests[0].split()
    k = len(first)
    per_corner = len(first[0].split("/"))
    joined = " ".join(rests)
    if k >= 3 and "-" not in joined and "//" not in joined \
            and all(r.count("/") == k * (per_corner - 1) for r in rests) \
            and all(len(r.split()) == k for r in rests):
        fields = joined.replace("/", " ").split()
        if len(fields) == len(rests) * k * per_corner:
            try:
                arr = np.array(fields, dtype=np.int64).reshape(len(rests), k, per_corner) - 1
            except ValueError:
                arr = None
            if arr is not None:
                faces = fan_triangles(arr[:, :, 0])
                face_uv = fan_triangles(arr[:, :, 1]) if per_corner >= 2 else None
                return faces, face_uv
    faces: list[tuple[int, int, int]] = []
    face_uv: list[tuple[int, int, int]] = []
    have_face_uv = True
    for lineno, rest, nv, nvt in rows:
        toks = rest.split()
        if len(toks) < 3:
            raise InputError(f"line {lineno}: face needs at least 3 corners, got {len(toks)}", path, subject)
        vi = []
        ti = []
        for tok in toks:
            parts = tok.split("/")
            vi.append(_parse_index(parts[0], nv, "vertex", path, lineno))
            if len(parts) > 1 and parts[1]:
                ti.append(_parse_index(parts[1], nvt, "texture", path, lineno))
        if len(ti) != len(vi):
            have_face_uv = False
        for j in range(1, len(vi) - 1):  # fan split: quads -> (0,1,2), (0,2,3)
            faces.append((vi[0], vi[j], vi[j + 1]))
            if len(ti) == len(vi):
                face_uv.append((ti[0], ti[j], ti[j + 1]))
    fa = np.array(faces, dtype=np.int64).reshape(-1, 3)
    fu = np.array(face_uv, dtype=np.int64).reshape(-1, 3) if have_face_uv and len(face_uv) == len(faces) else None
    return fa, fu


def read_obj(path: str | Path, subject: str | None = None, allow_degenerate: bool = True) -> Mesh:
    """Read a Wavefront OBJ (v, vt, f; optional per-vertex RGB after xyz).

    Raises :class:`InputError` for a missing file, malformed or truncated lines, face indices
    out of range, non-finite coordinates, meshes without faces and (unless ``allow_degenerate``)
    zero-area triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path, subject)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read file ({exc.strerror})", path, subject) from None

    v_rows: list[str] = []
    vt_rows: list[str] = []
    face_rows: list[tuple[int, str, int, int]] = []
    mtllib = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        tag, _, rest = line.partition(" ")
        if tag == "v":
            toks = rest.split()
            if len(toks) not in (3, 4, 6, 7):
                raise InputError(f"line {lineno}: vertex needs 3 coordinates, got {len(toks)}", path, subject)
            v_rows.append(rest)
        elif tag == "vt":
            toks = rest.split()
            if len(toks) < 2:
                raise InputError(f"line {lineno}: texture coordinate needs 2 values", path, subject)
            vt_rows.append(" ".join(toks[:2]))
        elif tag == "f":
            face_rows.append((lineno, rest, len(v_rows), len(vt_rows)))
        elif tag == "mtllib":
            mtllib = rest.strip()

    if not v_rows:
        raise InputError("no vertices (empty or not an OBJ file)", path, subject)
    faces, face_uv = _parse_faces(face_rows, path, subject)
    ncols = {len(r.split()) for r in v_rows}
    colors = None
    try:
        if len(ncols) == 1:
            arr = np.array(" ".join(v_rows).split(), dtype=np.float64).reshape(len(v_rows), -1)
        else:
            arr = np.array([[float(t) for t in r.split()[:3]] for r in v_rows], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"unparsable vertex coordinate ({exc})", path, subject) from None
    vertices = np.ascontiguousarray(arr[:, :3])
    if arr.shape[1] >= 6:
        colors = arr[:, 3:6].copy()
        if colors.max(initial=0.0) > 1.0:
            colors /= 255.0
    mesh = Mesh(vertices=vertices, faces=faces, mtllib=mtllib, vertex_colors=colors, path=str(path))
    if vt_rows:
        mesh.uv = np.array(" ".join(vt_rows).split(), dtype=np.float64).reshape(-1, 2)
        if face_uv is not None and len(face_uv) == len(faces):
            mesh.face_uv = face_uv
    validate_mesh(mesh, path, subject, allow_degenerate=allow_degenerate)
    return mesh


def read_vertex_rows(path: str | Path, subject: str | None = None) -> np.ndarray:
    """The ``v x y z`` rows of an OBJ as an (n, 3) array (faces and everything else ignored): how
    REALY's keypoint files (``REALY_HIFI3D_keypoints/<id>.obj``) are read."""
    rows = []
    for lineno, line in enumerate(Path(path).read_text(errors="replace").splitlines(), 1):
        if line.startswith("v "):
            toks = line.split()[1:4]
            if len(toks) != 3:
                raise InputError(f"line {lineno}: vertex needs 3 coordinates", path, subject)
            rows.append(toks)
    try:
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise InputError(f"unparsable coordinate ({exc})", path, subject) from None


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
    for line in Path(mtl_path).read_text(errors="replace").splitlines():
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
    if not src_mtl.is_file():
        raise InputError(f"material library {mesh.mtllib!r} not found", src_mtl)
    out = []
    for line in src_mtl.read_text(errors="replace").splitlines():
        found = _map_statement(line)
        if found:
            toks, name = found
            img = src_mtl.parent / name
            if img.is_file():
                shutil.copyfile(img, dst_dir / img.name)
                line = " ".join(toks[:-1] + [img.name])
        out.append(line)
    (dst_dir / mtl_name).write_text("\n".join(out) + "\n")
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
