"""Minimal OpenEXR reader and writer in pure numpy, for use inside Blender's Python.

Why this exists: the render scripts run in Blender's bundled Python, which has numpy but neither
the ``OpenEXR`` package nor OpenCV, so depth and other float passes are written with
:func:`write_exr` below. And Blender 5.0 saves multilayer EXRs as *multi-part* files (one part
per pass, channels named like ``ViewLayer.Depth.Z``), which OpenCV cannot read at all, so
:func:`read_exr` reads those too.

Scope, deliberately small:

* writing: one scanline part, 32-bit FLOAT channels, compression NONE or ZIP;
* reading: scanline parts (single- or multi-part) with compression NONE, ZIPS or ZIP and
  HALF/FLOAT/UINT channels without subsampling. HALF and FLOAT come back as float32, UINT as
  uint32. The channels of all parts come back in one dict keyed by channel name (Blender's
  names are unique across parts; a name already taken by an earlier part is keyed
  ``"<part name>.<channel>"``). Anything else (tiled, deep, PIZ, DWAA, ...) raises a one-line
  :class:`InputError` (a ``ValueError``) naming the file.

File layout follows "OpenEXR File Layout", https://openexr.com/en/latest/OpenEXRFileLayout.html
(magic, version+flags, header(s) of ``name\\0 type\\0 int32 size value`` attributes, offset
table(s) of uint64, then chunks ``[int32 part] int32 y, int32 size, data``; all little-endian).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path, parse_bytes
from .guard import check_input_file

MAGIC = 20000630
_COMPRESSIONS = ["NONE", "RLE", "ZIPS", "ZIP", "PIZ", "PXR24", "B44", "B44A", "DWAA", "DWAB",
                 "HTJ2K256", "HTJ2K32"]
_LINES_PER_BLOCK = {0: 1, 2: 1, 3: 16}  # the compressions we read
_WRITE = {"none": 0, "zip": 3}
_PIXEL = {0: ("<u4", np.uint32), 1: ("<f2", np.float32), 2: ("<f4", np.float32)}  # UINT HALF FLOAT
_KNOWN_FLAGS = 0x200 | 0x400 | 0x800 | 0x1000  # tiled, long names, non-image (deep), multi-part


def _zip_encode(data: bytes) -> bytes:
    """ZIP/ZIPS block: split bytes into even/odd halves, delta-predict, deflate."""
    b = np.frombuffer(data, np.uint8)
    t = np.concatenate([b[0::2], b[1::2]])
    t[1:] = t[1:] - t[:-1] + np.uint8(128)  # RHS is evaluated before the assignment: uses old t
    return zlib.compress(t.tobytes(), 4)  # OpenEXR's default ZIP level


def _zip_decode(data, size: int) -> bytes:
    t = np.frombuffer(zlib.decompress(data), np.uint8).copy()
    if t.size != size:
        raise ValueError(f"ZIP block inflates to {t.size} bytes, expected {size}")
    t[1:] -= np.uint8(128)
    t = np.cumsum(t, dtype=np.uint8)  # wraps modulo 256, undoing the predictor
    out = np.empty_like(t)
    half = (size + 1) // 2
    out[0::2], out[1::2] = t[:half], t[half:]
    return out.tobytes()


def _attr(name: str, typ: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(value)) + value


def write_exr(path, channels: dict, compression: str = "zip") -> None:
    """Write 2-D arrays as FLOAT channels of a single-part scanline EXR, atomically."""
    path = Path(path)
    if compression not in _WRITE:
        raise ValueError(f"{path}: compression must be one of {sorted(_WRITE)}, not {compression!r}")
    if not channels:
        raise ValueError(f"{path}: no channels to write")
    names = sorted(channels)  # EXR wants channels in alphabetical (strcmp) order
    arrays = [np.asarray(channels[n], dtype="<f4") for n in names]
    shape = arrays[0].shape
    if len(shape) != 2 or 0 in shape or any(a.shape != shape for a in arrays):
        raise ValueError(f"{path}: channels must be non-empty 2-D arrays of one shape, got "
                         f"{[a.shape for a in arrays]}")
    if any(not n or "\0" in n or len(n.encode()) > 255 for n in names):
        raise ValueError(f"{path}: bad channel name in {names}")
    h, w = shape
    comp = _WRITE[compression]
    lpb = _LINES_PER_BLOCK[comp]
    rec = np.empty(h, np.dtype([(n, "<f4", (w,)) for n in names]))  # one record per scanline
    for n, a in zip(names, arrays):
        rec[n] = a
    raw = memoryview(rec.tobytes())
    line = rec.dtype.itemsize
    chunks = []
    for y in range(0, h, lpb):
        data = raw[y * line:(y + lpb) * line]
        if comp:
            packed = _zip_encode(data)
            data = packed if len(packed) < len(data) else data  # readers treat equal size as raw
        chunks.append(struct.pack("<ii", y, len(data)) + bytes(data))
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) for n in names)
    box = struct.pack("<4i", 0, 0, w - 1, h - 1)
    header = b"".join([
        _attr("channels", "chlist", chlist + b"\0"),
        _attr("compression", "compression", bytes([comp])),
        _attr("dataWindow", "box2i", box),
        _attr("displayWindow", "box2i", box),
        _attr("lineOrder", "lineOrder", b"\0"),  # INCREASING_Y
        _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attr("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
        _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ]) + b"\0"
    flags = 0x400 if any(len(n.encode()) > 31 for n in names) else 0
    head = struct.pack("<ii", MAGIC, 2 | flags) + header
    offsets = len(head) + 8 * len(chunks) + np.concatenate([[0], np.cumsum([len(c) for c in chunks])[:-1]])
    _write_atomic(path, [head, offsets.astype("<u8").tobytes(), *chunks])


def _write_atomic(path: Path, pieces) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        for piece in pieces:
            f.write(piece)


def _cstr(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("utf-8", "replace"), end + 1


def _header(buf: bytes, pos: int) -> tuple[dict, int]:
    attrs = {}
    while buf[pos]:
        name, pos = _cstr(buf, pos)
        typ, pos = _cstr(buf, pos)
        (size,) = struct.unpack_from("<i", buf, pos)
        attrs[name] = (typ, buf[pos + 4:pos + 4 + size])
        pos += 4 + size
    return attrs, pos + 1


def _part_layout(attrs: dict, path: Path) -> dict:
    kind = attrs.get("type", ("", b"scanlineimage"))[1].decode(errors="replace")
    if kind != "scanlineimage" or "tiles" in attrs:
        raise InputError(f"{kind if kind != 'scanlineimage' else 'tiled'} EXR parts are not "
                         "supported (only scanline images)", path)
    comp = attrs["compression"][1][0]
    if comp not in _LINES_PER_BLOCK:
        label = _COMPRESSIONS[comp] if comp < len(_COMPRESSIONS) else f"code {comp}"
        raise InputError(f"EXR compression {label} is not supported (only NONE, ZIPS, ZIP)", path)
    x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"][1])
    chans, data, pos = [], attrs["channels"][1], 0
    while data[pos]:
        name, pos = _cstr(data, pos)
        ptype, _, xs, ys = struct.unpack_from("<iB3xii", data, pos)
        pos += 16
        if ptype not in _PIXEL or (xs, ys) != (1, 1):
            raise InputError(f"EXR channel {name!r}: pixel type {ptype} / sampling {xs}x{ys} "
                             "is not supported", path)
        chans.append((name, ptype))
    w, h = x1 - x0 + 1, y1 - y0 + 1
    lpb = _LINES_PER_BLOCK[comp]
    nchunks = struct.unpack("<i", attrs["chunkCount"][1])[0] if "chunkCount" in attrs else -(-h // lpb)
    name = attrs["name"][1].decode(errors="replace") if "name" in attrs else ""
    line = np.dtype([(n, _PIXEL[t][0], (w,)) for n, t in chans])
    return dict(comp=comp, y0=y0, h=h, lpb=lpb, nchunks=nchunks, chans=chans, line=line, name=name)


def read_exr(path) -> dict:
    """Read all channels of a scanline EXR (single- or multi-part) as ``{name: 2-D array}``."""
    check_input_file(path, "OpenEXR file")  # a folder, a FIFO (which would hang), a link loop: one line
    return parse_bytes(path, _read, "OpenEXR", (ValueError, KeyError, IndexError, struct.error, zlib.error))


def _read(buf: bytes, path: Path) -> dict:
    magic, version = struct.unpack_from("<ii", buf, 0)
    if magic != MAGIC:
        raise InputError("not an OpenEXR file (bad magic number)", path)
    flags = version & ~0xFF
    if version & 0xFF != 2 or flags & ~_KNOWN_FLAGS:
        raise InputError(f"unsupported OpenEXR version field 0x{version:x}", path)
    if flags & 0x200 or flags & 0x1800 == 0x800:  # single-part tiled / deep
        kind = "tiled" if flags & 0x200 else "deep"
        raise InputError(f"{kind} EXR files are not supported (only scanline images)", path)
    multi, pos, parts = bool(flags & 0x1000), 8, []
    while True:
        attrs, pos = _header(buf, pos)
        parts.append(_part_layout(attrs, path))
        if not multi or not buf[pos]:
            pos += multi  # skip the empty header that ends the list of headers
            break
    view = memoryview(buf)
    out: dict = {}
    for index, part in enumerate(parts):
        offsets = np.frombuffer(buf, "<u8", part["nchunks"], pos)
        pos += 8 * part["nchunks"]
        blocks = [b""] * part["nchunks"]
        for off in offsets.tolist():
            if multi and struct.unpack_from("<i", buf, off)[0] != index:
                raise InputError(f"chunk at byte {off} does not belong to part {index}", path)
            off += 4 * multi
            y, size = struct.unpack_from("<ii", buf, off)
            line = y - part["y0"]
            n = min(part["lpb"], part["h"] - line)
            if line % part["lpb"] or n <= 0 or off + 8 + size > len(buf):
                raise InputError(f"bad or truncated chunk at byte {off} (y={y}, size={size})", path)
            data, raw_size = view[off + 8:off + 8 + size], n * part["line"].itemsize
            if part["comp"] and size != raw_size:  # equal size means stored uncompressed
                data = _zip_decode(data, raw_size)
            blocks[line // part["lpb"]] = data
        rec = np.frombuffer(b"".join(blocks), part["line"], part["h"])
        for name, ptype in part["chans"]:
            key = name if name not in out else f"{part['name']}.{name}"
            if key in out:
                raise InputError(f"EXR channel {name!r} occurs in more than one part", path)
            out[key] = rec[name].astype(_PIXEL[ptype][1])
    return out
