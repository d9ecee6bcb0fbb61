"""Triangle meshes and their files: OBJ in and out, PLY out, checks, atomic writes.

Conventions (written down because other tools differ):

* Vertex order is kept exactly as in the file; nothing is merged or re-indexed. Other readers
  (trimesh with UVs, for instance) split vertices at texture seams, which breaks keypoint files
  that index vertices or triangles.
* Polygons are split into triangles as a fan from their first corner: a quad ``a b c d`` gives
  ``(a, b, c), (a, c, d)``. This is the split REALY's barycentric keypoint files assume (their
  triangle indices count faces *after* this split).
* Coordinates are float64 in memory, in the units of the file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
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

    def copy(self, vertices: np.ndarray | None = None) -> "Mesh":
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

    def submesh(self, face_mask: np.ndarray) -> tuple["Mesh", np.ndarray]:
        """The faces selected by ``face_mask`` with only the vertices they use.

        Returns the new mesh and, for each of its vertices, the index in this mesh.
        """
        faces = self.faces[np.asarray(face_mask)]
        used = np.unique(faces)
        remap = np.full(self.n_vertices, -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        colors = None if self.vertex_colors is None else self.vertex_colors[used]
        return Mesh(self.vertices[used].copy(), remap[faces], vertex_colors=colors), used


# ----------------------------------------------------------------------------------------- OBJ


def _parse_index(token: str, count: int, kind: str, path, lineno: int) -> int:
    try:
        idx = int(token)
    except ValueError:
        raise InputError(f"line {lineno}: bad {kind} index {token!r} in a face", path) from None
    if idx < 0:  # OBJ relative index
        idx = count + idx + 1
    return idx - 1


def fan_triangles(corners: np.ndarray) -> np.ndarray:
    """Fan-split (n, k) polygons into (n*(k-2), 3) triangles, polygon by polygon: (0,1,2), (0,2,3), ..."""
    k = corners.shape[1]
    tris = [corners[:, [0, j, j + 1]] for j in range(1, k - 1)]
    return np.stack(tris, axis=1).reshape(-1, 3)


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
    if k >= 3 and "-" not in joined and "//" not in joined and all(r.count("/") == k * (per_corner - 1) for r in rests) \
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
            area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
            scale = np.ptp(v, axis=0).max() or 1.0
            degenerate = area2 <= 1e-12 * scale * scale
            if degenerate.all():
                raise InputError("all faces are degenerate (zero area)", path, subject)
            if degenerate.any():
                first = int(np.flatnonzero(degenerate)[0])
                raise InputError(f"{int(degenerate.sum())} degenerate (zero-area) triangles, first is face {first + 1}",
                                 path, subject)


def degenerate_faces(mesh: Mesh) -> np.ndarray:
    """Boolean mask of zero-area triangles (repeated vertices or collinear corners)."""
    v, f = mesh.vertices, mesh.faces
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    scale = np.ptp(v, axis=0).max() or 1.0
    return area2 <= 1e-12 * scale * scale


# -------------------------------------------------------------------------------- atomic writes


_UMASK = os.umask(0)
os.umask(_UMASK)


def _rows(fmt: str, arr: np.ndarray) -> str:
    """Format every row of ``arr`` with ``fmt`` (one "%" operation for the whole array: fast)."""
    arr = np.asarray(arr)
    if arr.shape[0] == 0:
        return ""
    return ((fmt + "\n") * arr.shape[0]) % tuple(arr.ravel().tolist())


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; rename it into place only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def staged_outputs(out_dir: str | Path, tag: str):
    """Yield a hidden staging folder inside ``out_dir``; when the block succeeds, move everything in
    it into ``out_dir`` (replacing files and folders of the same names). The stage is always removed,
    so a failure leaves nothing half-written."""
    import shutil

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = out_dir / f".{tag}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage
        for item in sorted(stage.iterdir()):
            dest = out_dir / item.name
            if item.is_dir() and dest.is_dir():
                shutil.rmtree(dest)
            os.replace(item, dest)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def copy_material(obj_path: str | Path, mesh: Mesh, dst_dir: str | Path, mtl_name: str) -> str | None:
    """Copy an OBJ's material library (as ``dst_dir/mtl_name``) and the images its ``map_*`` lines
    name into ``dst_dir``, those lines pointing at the copies; returns ``mtl_name`` (None without one)."""
    import shutil

    if not mesh.mtllib:
        return None
    obj_path, dst_dir = Path(obj_path), Path(dst_dir)
    src_mtl = obj_path.parent / mesh.mtllib
    if not src_mtl.is_file():
        raise InputError(f"material library {mesh.mtllib!r} not found", src_mtl)
    out = []
    for line in src_mtl.read_text(errors="replace").splitlines():
        toks = line.strip().split()
        if toks and toks[0].lower().startswith("map_") and len(toks) >= 2:
            img = src_mtl.parent / toks[-1]
            if img.is_file():
                shutil.copyfile(img, dst_dir / img.name)
                line = " ".join(toks[:-1] + [img.name])
        out.append(line)
    (dst_dir / mtl_name).write_text("\n".join(out) + "\n")
    return mtl_name


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_obj(path: str | Path, mesh: Mesh, precision: int = 6) -> None:
    """Write an OBJ (atomically). UVs and the mtllib line are kept when present."""
    fmt = f"%.{precision}f"
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        if mesh.mtllib:
            fh.write(f"mtllib {mesh.mtllib}\n")
        if mesh.vertex_colors is not None:
            fh.write(_rows(f"v {fmt} {fmt} {fmt} %.4f %.4f %.4f", np.hstack([mesh.vertices, mesh.vertex_colors])))
        else:
            fh.write(_rows(f"v {fmt} {fmt} {fmt}", mesh.vertices))
        if mesh.uv is not None and mesh.face_uv is not None:
            fh.write(_rows("vt %.6f %.6f", mesh.uv))
            fh.write(_rows("f %d/%d %d/%d %d/%d", np.stack([mesh.faces + 1, mesh.face_uv + 1], axis=2).reshape(-1, 6)))
        else:
            fh.write(_rows("f %d %d %d", mesh.faces + 1))


def write_points_obj(path: str | Path, points: np.ndarray) -> None:
    """An OBJ of vertices only (the REALY keypoint files are such files)."""
    write_text_atomic(path, _rows("v %.6f %.6f %.6f", np.asarray(points, dtype=np.float64).reshape(-1, 3)))


def write_ply(path: str | Path, mesh: Mesh, vertex_colors_u8: np.ndarray | None = None,
              vertex_scalars: dict[str, np.ndarray] | None = None) -> None:
    """Write a binary little-endian PLY with optional uchar RGB and float32 per-vertex scalars."""
    n = mesh.n_vertices
    props = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              "property float x", "property float y", "property float z"]
    cols = [mesh.vertices.astype("<f4")]
    if vertex_colors_u8 is not None:
        for c in ("red", "green", "blue"):
            header.append(f"property uchar {c}")
            props.append((c, "u1"))
    for name in (vertex_scalars or {}):
        header.append(f"property float {name}")
        props.append((name, "<f4"))
    header += [f"element face {mesh.n_faces}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(n, dtype=props)
    vert["x"], vert["y"], vert["z"] = cols[0].T
    if vertex_colors_u8 is not None:
        vc = np.asarray(vertex_colors_u8, dtype=np.uint8)
        vert["red"], vert["green"], vert["blue"] = vc[:, 0], vc[:, 1], vc[:, 2]
    for name, values in (vertex_scalars or {}).items():
        vert[name] = np.asarray(values, dtype="<f4")
    face = np.empty(mesh.n_faces, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = mesh.faces
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def read_ply_vertices(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read back the binary PLY written by :func:`write_ply` (vertices and per-vertex properties)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = 0
    props = []
    in_vertex = False
    for line in header:
        toks = line.split()
        if toks[:2] == ["element", "vertex"]:
            n, in_vertex = int(toks[2]), True
        elif toks[:1] == ["element"]:
            in_vertex = False
        elif toks[:1] == ["property"] and in_vertex:
            props.append((toks[2], {"float": "<f4", "uchar": "u1", "int": "<i4"}[toks[1]]))
    arr = np.frombuffer(data[end:end + n * np.dtype(props).itemsize], dtype=props)
    verts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    return verts, {name: np.array(arr[name]) for name, _ in props if name not in ("x", "y", "z")}


# ------------------------------------------------------------------------------------- PLY read

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _fan(polys: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Triangles from polygons, a fan from the first corner (as :func:`read_obj` does)."""
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        return fan_triangles(polys)
    tris = [(poly[0], poly[i], poly[i + 1]) for poly in polys for i in range(1, len(poly) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def read_ply(path: str | Path, subject: str | None = None) -> Mesh:
    """Read a PLY mesh (ascii or binary little-endian): vertex x y z [red green blue], face lists.

    Polygons are fan-split into triangles; vertex colours become floats in [0, 1].
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path, subject)
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError("not a PLY file (no 'ply' magic or no end_header)", path, subject)
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[dict] = []
    for line in header:
        toks = line.split()
        if not toks or toks[0] in ("comment", "obj_info", "ply"):
            continue
        if toks[0] == "format":
            fmt = toks[1]
        elif toks[0] == "element":
            elements.append({"name": toks[1], "count": int(toks[2]), "props": []})
        elif toks[0] == "property" and elements:
            if toks[1] == "list":
                elements[-1]["props"].append((toks[4], "list", _PLY_TYPES.get(toks[2]), _PLY_TYPES.get(toks[3])))
            else:
                elements[-1]["props"].append((toks[2], _PLY_TYPES.get(toks[1]), None, None))
    if fmt not in ("ascii", "binary_little_endian"):
        raise InputError(f"unsupported PLY format {fmt!r} (ascii or binary_little_endian only)", path, subject)
    for el in elements:
        if any(p[1] is None or (p[1] == "list" and (p[2] is None or p[3] is None)) for p in el["props"]):
            raise InputError(f"unknown property type in element {el['name']!r}", path, subject)
    try:
        parsed = _ply_ascii(data[body_start:], elements) if fmt == "ascii" else _ply_binary(data, body_start, elements)
    except (ValueError, IndexError) as exc:
        raise InputError(f"truncated or malformed PLY body ({exc})", path, subject) from None
    if "vertex" not in parsed:
        raise InputError("no vertex element", path, subject)
    vert = parsed["vertex"]
    try:
        vertices = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    except KeyError:
        raise InputError("vertex element lacks x, y or z", path, subject) from None
    colors = None
    if all(c in vert for c in ("red", "green", "blue")):
        colors = np.stack([vert["red"], vert["green"], vert["blue"]], axis=1).astype(np.float64)
        if colors.max(initial=0.0) > 1.0:
            colors /= 255.0
    polys = parsed.get("face", {}).get("vertex_indices", parsed.get("face", {}).get("vertex_index"))
    faces = np.zeros((0, 3), dtype=np.int64) if polys is None else _fan(polys).astype(np.int64)
    mesh = Mesh(vertices=np.ascontiguousarray(vertices), faces=np.ascontiguousarray(faces),
                vertex_colors=colors, path=str(path))
    validate_mesh(mesh, path, subject)
    return mesh


def _ply_binary(data: bytes, pos: int, elements: list[dict]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for el in elements:
        props, count = el["props"], el["count"]
        if not any(p[1] == "list" for p in props):
            dt = np.dtype([(p[0], "<" + p[1]) for p in props])
            arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
            pos += count * dt.itemsize
            out[el["name"]] = {p[0]: np.array(arr[p[0]]) for p in props}
            continue
        # common case: one list property with a constant length -> one structured read
        if len(props) == 1 and count:
            name, _, ct, it = props[0]
            n0 = int(np.frombuffer(data, dtype="<" + ct, count=1, offset=pos)[0])
            dt = np.dtype([("n", "<" + ct), ("i", "<" + it, (n0,))])
            if pos + count * dt.itemsize <= len(data):
                arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
                if (arr["n"] == n0).all():
                    out[el["name"]] = {name: np.array(arr["i"], dtype=np.int64)}
                    pos += count * dt.itemsize
                    continue
        values: dict[str, list] = {p[0]: [] for p in props}
        for _ in range(count):
            for name, kind, ct, it in props:
                if kind == "list":
                    k = int(np.frombuffer(data, dtype="<" + ct, count=1, offset=pos)[0])
                    pos += np.dtype(ct).itemsize
                    values[name].append(np.frombuffer(data, dtype="<" + it, count=k, offset=pos).astype(np.int64))
                    pos += k * np.dtype(it).itemsize
                else:
                    values[name].append(np.frombuffer(data, dtype="<" + kind, count=1, offset=pos)[0])
                    pos += np.dtype(kind).itemsize
        out[el["name"]] = {k: (v if props[[p[0] for p in props].index(k)][1] == "list" else np.array(v))
                           for k, v in values.items()}
    return out


def _ply_ascii(body: bytes, elements: list[dict]) -> dict[str, dict]:
    lines = body.decode("ascii", errors="replace").splitlines()
    out: dict[str, dict] = {}
    row = 0
    for el in elements:
        props = el["props"]
        rows = lines[row:row + el["count"]]
        if len(rows) < el["count"]:
            raise ValueError(f"element {el['name']} has {len(rows)} of {el['count']} rows")
        row += el["count"]
        if not any(p[1] == "list" for p in props):
            arr = np.array(" ".join(rows).split(), dtype=np.float64).reshape(el["count"], len(props))
            out[el["name"]] = {p[0]: arr[:, i] for i, p in enumerate(props)}
            continue
        values: dict[str, list] = {p[0]: [] for p in props}
        for r in rows:
            toks = r.split()
            t = 0
            for name, kind, _, _ in props:
                if kind == "list":
                    k = int(toks[t])
                    values[name].append(np.array(toks[t + 1:t + 1 + k], dtype=np.int64))
                    if len(values[name][-1]) != k:
                        raise ValueError("short face row")
                    t += 1 + k
                else:
                    values[name].append(float(toks[t]))
                    t += 1
        out[el["name"]] = {k: v for k, v in values.items()}
    return out


# ---------------------------------------------------------------------------------------- LJSON


def read_mesh(path: str | Path, subject: str | None = None) -> Mesh:
    """OBJ or PLY by file extension."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        return read_ply(path, subject)
    return read_obj(path, subject)
