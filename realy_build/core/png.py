"""Minimal 8-bit PNG reader and writer in pure numpy, for use inside Blender's Python.

Why this exists: masks and previews are written by scripts running in Blender's bundled Python,
which has numpy but no OpenCV or Pillow. Only what those scripts need is covered:

* writing 8-bit gray (H, W), RGB (H, W, 3) or RGBA (H, W, 4) from uint8, and bool masks as
  0/255 gray; each row is "Up" or "Sub" filtered, whichever has the smaller sum of absolute
  (signed) bytes, then deflated at zlib level 6;
* reading 8-bit non-interlaced gray, gray+alpha, RGB and RGBA with all five filter types.
  16-bit, palette and interlaced PNGs raise a one-line :class:`InputError` (a ``ValueError``)
  naming the file.

Format: PNG specification (Third Edition), https://www.w3.org/TR/png-3/ (chunks, filtering).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_path, parse_bytes
from .guard import check_input_file

SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: The largest image read (2^28 pixels, 16k x 16k): a header claiming more is refused before inflating.
MAX_PIXELS = 1 << 28
_COLOR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}  # samples per pixel -> PNG colour type
_SAMPLES = {v: k for k, v in _COLOR_TYPE.items()}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def write_png(path, image: np.ndarray) -> None:
    """Write a uint8 gray/RGB/RGBA image (or a bool mask as 0/255 gray) as an 8-bit PNG, atomically."""
    path = Path(path)
    img = np.asarray(image)
    if img.dtype == bool:
        img = img.astype(np.uint8) * np.uint8(255)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))) \
            or 0 in img.shape:
        raise ValueError(f"{path}: need a non-empty uint8 (H,W), (H,W,3) or (H,W,4) image or a bool "
                         f"mask, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    bpp = 1 if img.ndim == 2 else img.shape[2]
    raw = img.reshape(h, w * bpp)
    up = raw.copy()
    up[1:] -= raw[:-1]
    sub = raw.copy()
    sub[:, bpp:] -= raw[:, :-bpp]
    cost = lambda f: np.abs(f.view(np.int8).astype(np.int32)).sum(axis=1)  # noqa: E731
    use_sub = cost(sub) < cost(up)
    rows = np.empty((h, 1 + w * bpp), np.uint8)
    rows[:, 0] = np.where(use_sub, 1, 2)
    rows[:, 1:] = np.where(use_sub[:, None], sub, up)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, _COLOR_TYPE[bpp], 0, 0, 0)
    data = SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) \
        + _chunk(b"IEND", b"")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def read_png(path) -> np.ndarray:
    """Read an 8-bit non-interlaced PNG as uint8 (H, W) gray or (H, W, C) with C = 2, 3 or 4."""
    check_input_file(path, "PNG file")  # a folder, a FIFO (which would hang), a link loop: one line
    return parse_bytes(path, _read, "PNG", (ValueError, IndexError, struct.error, zlib.error))


def _read(buf: bytes, path: Path) -> np.ndarray:
    if buf[:8] != SIGNATURE:
        raise InputError("not a PNG file (bad signature)", path)
    pos, ihdr, idat = 8, None, []
    while pos < len(buf):
        length, kind = struct.unpack_from(">I4s", buf, pos)
        data = buf[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack_from(">I", buf, pos + 8 + length)
        if zlib.crc32(kind + data) != crc:
            raise InputError(f"PNG chunk {kind.decode(errors='replace')} has a bad CRC", path)
        pos += 12 + length
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", data)
        elif kind == b"IDAT":
            idat.append(data)
        elif kind == b"IEND":
            break
    if ihdr is None or not idat:
        raise InputError("PNG has no IHDR or no IDAT chunk", path)
    w, h, depth, ctype, _, _, interlace = ihdr
    if depth != 8 or ctype not in _SAMPLES or interlace:
        what = "palette" if ctype == 3 else f"colour type {ctype}" if ctype not in _SAMPLES else \
            f"{depth}-bit" if depth != 8 else "interlaced"
        raise InputError(f"{what} PNGs are not supported (only 8-bit non-interlaced gray, gray+alpha, "
                         "RGB, RGBA)", path)
    bpp = _SAMPLES[ctype]
    if not w or not h or w * h > MAX_PIXELS:
        raise InputError(f"PNG image is {w} x {h} pixels ({'empty' if not w * h else 'more than this reader takes'})",
                         path)
    expected = h * (1 + w * bpp)
    inflate = zlib.decompressobj()  # at most the bytes the image needs: a deflate bomb cannot fill memory
    raw = np.frombuffer(inflate.decompress(b"".join(idat), expected + 1), np.uint8)
    if raw.size != expected:
        more = " or more" if raw.size > expected else ""
        raise InputError(f"PNG image data has {raw.size}{more} bytes, expected {expected}", path)
    rows = raw.reshape(h, 1 + w * bpp)
    filters = rows[:, 0]
    if filters.max() > 4:
        raise InputError(f"PNG row filter type {filters.max()} is invalid", path)
    x = rows[:, 1:].reshape(h, w, bpp)
    out = _unfilter_simple(x, filters) if filters.max() <= 2 else _unfilter_wavefront(x, filters)
    return out[:, :, 0] if bpp == 1 else out


def _unfilter_simple(x: np.ndarray, filters: np.ndarray) -> np.ndarray:
    """None/Sub/Up only: each row is one numpy operation."""
    out = np.empty_like(x)
    prev = np.zeros_like(x[0])
    for r, f in enumerate(filters.tolist()):
        out[r] = x[r] if f == 0 else np.cumsum(x[r], axis=0, dtype=np.uint8) if f == 1 else x[r] + prev
        prev = out[r]
    return out


def _unfilter_wavefront(x: np.ndarray, filters: np.ndarray) -> np.ndarray:
    """Any filters, including Average and Paeth, whose predictor needs the decoded left pixel.

    Pixel (r, c) depends on (r, c-1), (r-1, c) and (r-1, c-1), so all pixels on one
    anti-diagonal r + c = d are independent: decode diagonal by diagonal, vectorised along each.
    """
    h, w, bpp = x.shape
    o = np.zeros((h + 1, w + 1, bpp), np.int16)  # zero top row and left column = PNG's "outside"
    ftype = filters.astype(np.intp)
    xi = x.astype(np.int16)
    for d in range(h + w - 1):
        r = np.arange(max(0, d - w + 1), min(h - 1, d) + 1)
        c = d - r
        a, b, ul = o[r + 1, c], o[r, c + 1], o[r, c]
        p = a + b - ul
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - ul)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, ul))
        pred = np.choose(ftype[r][:, None], [np.zeros_like(a), a, b, (a + b) >> 1, paeth])
        o[r + 1, c + 1] = (xi[r, c] + pred) & 255
    return o[1:, 1:].astype(np.uint8)
