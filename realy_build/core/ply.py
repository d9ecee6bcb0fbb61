"""PLY files: meshes in (ascii and binary little-endian), error maps out (binary, with per-vertex
scalars). numpy only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path
from .guard import read_input_bytes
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
    """Read back a PLY's vertices and per-vertex properties (the error maps :func:`write_ply` writes)."""
    path = Path(path)
    elements = _read_elements(path, None)
    vert = _vertex_element(elements, path, None)
    verts = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    return verts, {name: values if isinstance(values, list) else np.asarray(values)
                   for name, values in vert.items() if name not in ("x", "y", "z")}


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<"}
#: A header longer than this is not a PLY header (real ones are a few hundred bytes).
MAX_HEADER_BYTES = 1 << 20
_FACE_LISTS = ("vertex_indices", "vertex_index")


@dataclass(frozen=True)
class _Property:
    name: str
    type: str  # numpy type code ("f4", ...)
    count_type: str | None = None  # list properties: the type of the length that precedes the items


@dataclass
class _Element:
    name: str
    count: int
    line: int  # header line
    props: list[_Property] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(p.count_type for p in self.props)

    def min_bytes(self) -> int:
        """Bytes one binary row takes at least (lists empty)."""
        return sum(np.dtype(p.count_type or p.type).itemsize for p in self.props)


def _fan(polys: list[np.ndarray] | np.ndarray, path, subject) -> np.ndarray:
    """Triangles from polygons, a fan from the first corner (as :func:`read_obj` does)."""
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        if polys.shape[1] < 3 and polys.shape[0]:
            raise InputError(f"face 1 has {polys.shape[1]} corners (a face needs at least 3)", path, subject)
        return fan_triangles(polys) if polys.shape[0] else np.zeros((0, 3), dtype=np.int64)
    short = next((i for i, poly in enumerate(polys) if len(poly) < 3), None)
    if short is not None:
        raise InputError(f"face {short + 1} has {len(polys[short])} corners (a face needs at least 3)", path, subject)
    tris = [(poly[0], poly[i], poly[i + 1]) for poly in polys for i in range(1, len(poly) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _header(data: bytes, path, subject) -> tuple[str, list[_Element], int]:
    """(format, elements, offset of the body) from a PLY header, or a one-line error."""
    magic = data[:5].replace(b"\r", b"")
    if not magic.startswith(b"ply\n"):
        raise InputError("not a PLY file (no 'ply' magic line)", path, subject)
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    if end < 0 or data[end - 1:end] not in (b"\n", b"\r"):
        raise InputError("not a PLY file (no end_header line" + (" in its first MiB" if len(data) > MAX_HEADER_BYTES
                                                                 else "") + ")", path, subject)
    nl = data.find(b"\n", end)
    if nl < 0 or data[end + len(b"end_header"):nl].strip():
        raise InputError("truncated or malformed PLY header (nothing may follow end_header on its line, which "
                         "must end in a newline)", path, subject)
    fmt = None
    elements: list[_Element] = []
    for lineno, line in enumerate(data[:end].decode("ascii", errors="replace").splitlines(), start=1):
        toks = line.split()
        if not toks or toks[0] in ("comment", "obj_info") or (lineno == 1 and toks == ["ply"]):
            continue
        key = toks[0]
        where = f"header line {lineno}"
        if key == "format":
            if len(toks) != 3:
                raise InputError(f"{where}: expected 'format <ascii|binary_little_endian> 1.0'", path, subject)
            fmt = toks[1]
        elif key == "element":
            if len(toks) != 3 or not toks[2].isdigit() or not toks[2].isascii():
                raise InputError(f"{where}: expected 'element <name> <count>' with a whole count, got {line[:60]!r}",
                                 path, subject)
            if any(e.name == toks[1] for e in elements):
                raise InputError(f"{where}: element {toks[1]!r} declared twice", path, subject)
            elements.append(_Element(toks[1], int(toks[2]), lineno))
        elif key == "property":
            if not elements:
                raise InputError(f"{where}: property before any element", path, subject)
            if len(toks) == 5 and toks[1] == "list":
                ct, it, name = _PLY_TYPES.get(toks[2]), _PLY_TYPES.get(toks[3]), toks[4]
                if ct is None or it is None or ct[0] == "f":
                    raise InputError(f"{where}: unknown property type in element {elements[-1].name!r} "
                                     f"(list {toks[2]} {toks[3]}; a list length is an integer type)", path, subject)
                prop = _Property(name, it, ct)
            elif len(toks) == 3 and toks[1] != "list":
                if toks[1] not in _PLY_TYPES:
                    raise InputError(f"{where}: unknown property type {toks[1]!r} in element "
                                     f"{elements[-1].name!r}", path, subject)
                prop = _Property(toks[2], _PLY_TYPES[toks[1]])
            else:
                raise InputError(f"{where}: expected 'property <type> <name>' or 'property list <type> <type> "
                                 f"<name>', got {line[:60]!r}", path, subject)
            if any(q.name == prop.name for q in elements[-1].props):
                raise InputError(f"{where}: property {prop.name!r} declared twice in element {elements[-1].name!r}",
                                 path, subject)
            elements[-1].props.append(prop)
        else:
            raise InputError(f"{where}: unknown header keyword {key[:30]!r}", path, subject)
    if fmt not in _FORMATS:
        raise InputError(f"unsupported PLY format {fmt!r} (ascii or binary_little_endian only)", path, subject)
    for el in elements:
        if el.count and not el.props:
            raise InputError(f"element {el.name!r} has {el.count} rows but no properties", path, subject)
    return fmt, elements, nl + 1


def _read_elements(path: Path, subject) -> dict[str, dict[str, np.ndarray | list]]:
    """Every element of a PLY file: name -> property -> values (an array; a list of arrays, or an
    (n, k) array when all lists have k items, for list properties)."""
    data = read_input_bytes(path, "mesh file", subject)
    fmt, elements, body = _header(data, path, subject)
    try:
        if fmt == "ascii":
            return _ply_ascii(data[body:], elements, data[:body].count(b"\n") + 1, path, subject)
        return _ply_binary(data, body, elements, path, subject)
    except InputError:
        raise
    except (ValueError, IndexError, OverflowError) as exc:  # a case the checks below did not foresee
        raise InputError(f"truncated or malformed PLY body ({exc})", path, subject) from None


def _vertex_element(elements: dict, path, subject) -> dict:
    if "vertex" not in elements:
        raise InputError("no vertex element", path, subject)
    vert = elements["vertex"]
    missing = [c for c in "xyz" if c not in vert or isinstance(vert[c], list) or np.ndim(vert[c]) != 1]
    if missing:
        raise InputError(f"vertex element lacks x, y or z (as single values; missing: {', '.join(missing)})",
                         path, subject)
    return vert


def read_ply(path: str | Path, subject: str | None = None) -> Mesh:
    """Read a PLY mesh (ascii or binary little-endian): vertex x y z [red green blue], face lists.

    Polygons are fan-split into triangles; vertex colours become floats in [0, 1]. The counts the
    header declares are checked against the file's size before anything is allocated; a malformed
    header, a truncated body, a short row, non-finite or stray coordinates and faces out of range
    are one-line :class:`InputError` s.
    """
    path = Path(path)
    elements = _read_elements(path, subject)
    vert = _vertex_element(elements, path, subject)
    vertices = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    colors = None
    if all(c in vert and not isinstance(vert[c], list) and np.ndim(vert[c]) == 1 for c in ("red", "green", "blue")):
        raw = np.stack([vert["red"], vert["green"], vert["blue"]], axis=1)
        colors = raw.astype(np.float64)
        if raw.dtype.kind in "iu" or colors[np.isfinite(colors)].max(initial=0.0) > 1.0:
            colors /= 255.0
    face = elements.get("face", {})
    polys = next((face[k] for k in _FACE_LISTS if k in face), None)
    if face and polys is None:
        raise InputError("face element has no vertex_indices list", path, subject)
    kinds = set() if polys is None else {polys.dtype.kind} if isinstance(polys, np.ndarray) else \
        {np.asarray(q).dtype.kind for q in polys[:1]}
    if "f" in kinds:
        raise InputError("face vertex_indices are floating-point numbers; vertex indices are integers", path, subject)
    faces = np.zeros((0, 3), dtype=np.int64) if polys is None else _fan(polys, path, subject).astype(np.int64)
    mesh = Mesh(vertices=np.ascontiguousarray(vertices), faces=np.ascontiguousarray(faces),
                vertex_colors=colors, path=str(path))
    validate_mesh(mesh, path, subject)
    return mesh


def _truncated(el: _Element, have: int, need: int, unit: str, path, subject) -> InputError:
    return InputError(f"truncated PLY body: element {el.name!r} declares {el.count} rows (header line {el.line}), "
                      f"which need at least {need} {unit}, but only {have} are left", path, subject)


def _ply_binary(data: bytes, pos: int, elements: list[_Element], path, subject) -> dict[str, dict]:
    out: dict[str, dict] = {}
    need = 0
    for el in elements:  # every count against the file's size, before any allocation
        need += el.count * el.min_bytes()
    if need > len(data) - pos:
        el = next(e for e in elements if e.count)
        total = sum(e.count for e in elements)
        raise InputError(f"truncated PLY body: the header declares {total} rows ("
                         + ", ".join(f"{e.count} {e.name}" for e in elements)
                         + f"), at least {need} bytes, but the body has {len(data) - pos} (from header line "
                         f"{el.line})", path, subject)
    for el in elements:
        props, count = el.props, el.count
        if not el.has_lists:
            dt = np.dtype([(p.name, "<" + p.type) for p in props])
            if pos + count * dt.itemsize > len(data):
                raise _truncated(el, len(data) - pos, count * dt.itemsize, "bytes", path, subject)
            arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
            pos += count * dt.itemsize
            out[el.name] = {p.name: np.array(arr[p.name]) for p in props}
            continue
        # common case: one list property with a constant length -> one structured read
        if len(props) == 1 and count:
            p = props[0]
            n0 = int(np.frombuffer(data, dtype="<" + p.count_type, count=1, offset=pos)[0])
            if n0 >= 0:
                dt = np.dtype([("n", "<" + p.count_type), ("i", "<" + p.type, (n0,))])
                if pos + count * dt.itemsize <= len(data):
                    arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
                    if (arr["n"] == n0).all():
                        out[el.name] = {p.name: np.array(arr["i"], dtype=np.float64 if p.type[0] == "f"
                                                         else np.int64).reshape(count, n0)}
                        pos += count * dt.itemsize
                        continue
        values: dict[str, list] = {p.name: [] for p in props}
        for row in range(count):
            for p in props:
                size = np.dtype(p.count_type or p.type).itemsize
                if pos + size > len(data):
                    raise _truncated(el, len(data) - pos, size, f"bytes for row {row + 1}", path, subject)
                if p.count_type:
                    k = int(np.frombuffer(data, dtype="<" + p.count_type, count=1, offset=pos)[0])
                    pos += size
                    isize = np.dtype(p.type).itemsize
                    if k < 0 or pos + k * isize > len(data):
                        raise InputError(f"element {el.name!r} row {row + 1}: list {p.name!r} of {k} items "
                                         f"{'is negative' if k < 0 else 'runs past the end of the file'}",
                                         path, subject)
                    values[p.name].append(np.frombuffer(data, dtype="<" + p.type, count=k, offset=pos))
                    pos += k * isize
                else:
                    values[p.name].append(np.frombuffer(data, dtype="<" + p.type, count=1, offset=pos)[0])
                    pos += size
        out[el.name] = {p.name: (values[p.name] if p.count_type else np.array(values[p.name])) for p in props}
    return out


def _ply_ascii(body: bytes, elements: list[_Element], first_line: int, path, subject) -> dict[str, dict]:
    """The rows of an ascii body (one line each, blank lines skipped), ``first_line`` its line in the file."""
    text = body.decode("ascii", errors="replace")
    total = sum(el.count for el in elements)
    if total > text.count("\n") + 1:  # each row is a line: check before reading any
        raise InputError(f"truncated PLY body: the header declares {total} rows ("
                         + ", ".join(f"{e.count} {e.name}" for e in elements)
                         + f") but the body has {text.count(chr(10)) + 1} lines", path, subject)
    numbered = [(i, ln) for i, ln in enumerate(text.splitlines(), start=first_line) if ln.strip()]
    lines = [ln for _, ln in numbered]
    out: dict[str, dict] = {}
    row = 0
    for el in elements:
        props = el.props
        rows = lines[row:row + el.count]
        if len(rows) < el.count:
            raise _truncated(el, len(rows), el.count, "lines", path, subject)
        start = row
        row += el.count

        def at(i: int, start=start, name=el.name) -> str:  # row i (0-based) of this element and its line
            return f"line {numbered[start + i][0]}: element {name!r} row {i + 1}"

        if not el.has_lists:
            split = [r.split() for r in rows]
            short = next((i for i, t in enumerate(split) if len(t) != len(props)), None)
            if short is not None:
                raise InputError(f"{at(short)}: expected {len(props)} values, got {len(split[short])}", path, subject)
            try:
                arr = np.array([t for r in split for t in r], dtype=np.float64).reshape(el.count, len(props))
            except ValueError:
                bad = next((i for i, t in enumerate(split) if not _all_numbers(t)), 0)
                raise InputError(f"{at(bad)}: not a number in {rows[bad][:60]!r}", path, subject) from None
            out[el.name] = {p.name: arr[:, i] for i, p in enumerate(props)}
            continue
        values: dict[str, list] = {p.name: [] for p in props}
        for i, r in enumerate(rows):
            toks = r.split()
            t = 0
            try:
                for p in props:
                    if p.count_type:
                        k = int(toks[t])
                        if k < 0 or t + 1 + k > len(toks):
                            raise ValueError(f"list {p.name!r} says {k} items")
                        items = toks[t + 1:t + 1 + k]
                        values[p.name].append(np.array(items, dtype=np.float64 if p.type[0] == "f" else np.int64))
                        t += 1 + k
                    else:
                        values[p.name].append(float(toks[t]))
                        t += 1
                if t != len(toks):
                    raise ValueError(f"{len(toks) - t} values too many")
            except (ValueError, IndexError, OverflowError) as exc:
                why = "too few values" if isinstance(exc, IndexError) else str(exc)
                raise InputError(f"{at(i)}: {why} in {r[:60]!r}", path, subject) from None
        out[el.name] = {p.name: (values[p.name] if p.count_type else np.array(values[p.name])) for p in props}
    return out


def _all_numbers(tokens: list[str]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True
