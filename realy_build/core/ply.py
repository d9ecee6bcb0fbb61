"""PLY files: meshes in (ascii and binary little-endian), error maps out (binary, with per-vertex
scalars). numpy only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path
from .mesh import Mesh, fan_triangles, validate_mesh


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
