"""The numpy-only EXR and PNG codecs (realy_build.core.exr / .png) against OpenEXR and OpenCV.

Files we write must read back bit-exactly with the reference libraries, and files those
libraries write (every filter / compression we claim) must read back bit-exactly with ours.
"""

from __future__ import annotations

import os
import struct
import zlib

os.environ["OPENCV_IO_ENABLE_OPENEXR"] = "1"  # read when OpenCV first decodes an EXR

import numpy as np
import pytest

from realy_build.core.exr import read_exr, write_exr
from realy_build.core.png import read_png, write_png


@pytest.fixture(scope="module")
def cv2():
    return pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def OpenEXR():  # noqa: N802 - the module's name
    return pytest.importorskip("OpenEXR")


def depth_like(h=45, w=70, seed=0) -> np.ndarray:
    """Depth-map-like float32: smooth positive values, a zero background, huge values and inf."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    z = (1.5 + 0.5 * np.sin(xx / 7 + seed) * np.cos(yy / 5) + 1e-3 * rng.random((h, w))).astype(np.float32)
    z[h // 8:h // 2, w // 7:w // 2] = 0.0
    z[0, 0], z[3, 7], z[-1, -1] = 1e10, 3.4e38, np.float32(1e-30)
    z[h // 4, w * 6 // 7] = np.inf
    return z


# ---------------------------------------------------------------- EXR written by us

@pytest.mark.parametrize("compression", ["none", "zip"])
def test_write_exr_is_read_exactly_by_openexr(tmp_path, OpenEXR, compression):
    chans = {"Z": depth_like(), "Y": depth_like(seed=1), "A.long_channel_name_over_31_bytes": depth_like(seed=2)}
    p = tmp_path / "d.exr"
    write_exr(p, chans, compression)
    with OpenEXR.File(str(p), separate_channels=True) as f:
        assert len(f.parts) == 1
        hdr = f.header()
        assert hdr["compression"] == {"none": OpenEXR.NO_COMPRESSION, "zip": OpenEXR.ZIP_COMPRESSION}[compression]
        assert [c.name for c in hdr["channels"]] == sorted(chans)
        got = {name: ch.pixels for name, ch in f.channels().items()}
    assert sorted(got) == sorted(chans)
    for name, a in chans.items():
        assert got[name].dtype == np.float32
        np.testing.assert_array_equal(got[name], a)
    assert struct.unpack_from("<ii", p.read_bytes()) == (20000630, 2 | 0x400)  # long-names flag
    back = read_exr(p)
    for name, a in chans.items():
        np.testing.assert_array_equal(back[name], a)


def test_zip_compresses_like_openexr(tmp_path, OpenEXR):
    z = depth_like(200, 300)
    write_exr(tmp_path / "n.exr", {"Y": z}, "none")
    write_exr(tmp_path / "z.exr", {"Y": z}, "zip")
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, {"Y": z.copy()}) as f:
        f.write(str(tmp_path / "ref.exr"))
    size = {q.stem: q.stat().st_size for q in tmp_path.iterdir()}
    assert size["z"] < 0.9 * size["n"] and size["z"] < 1.05 * size["ref"], size


@pytest.mark.parametrize("compression", ["none", "zip"])
def test_write_exr_single_channel_y_is_read_exactly_by_opencv(tmp_path, cv2, compression):
    # OpenCV reads a lone "Y" channel as a 1-channel float image. A lone "Z" also comes back as
    # 1-channel float32 but all zeros (OpenCV 4.11), so depth must be written as "Y" for OpenCV.
    z = depth_like()
    p = tmp_path / "d.exr"
    write_exr(p, {"Y": z}, compression)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.float32 and img.shape == z.shape
    assert np.isinf(img).sum() == 1
    np.testing.assert_array_equal(img, z)


def test_write_exr_rgb_is_read_by_opencv_as_bgr(tmp_path, cv2):
    r, g, b = depth_like(seed=3), depth_like(seed=4), depth_like(seed=5)
    write_exr(tmp_path / "c.exr", {"R": r, "G": g, "B": b})
    img = cv2.imread(str(tmp_path / "c.exr"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, np.dstack([b, g, r]))


def test_write_exr_rejects_bad_input_and_leaves_no_files(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="one shape"):
        write_exr(tmp_path / "x.exr", {"A": np.zeros((2, 3)), "B": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="compression"):
        write_exr(tmp_path / "x.exr", {"A": np.zeros((2, 3))}, "piz")
    (tmp_path / "keep.exr").write_bytes(b"old")
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        write_exr(tmp_path / "keep.exr", {"A": np.ones((4, 4))})
    with pytest.raises(OSError, match="disk full"):
        write_png(tmp_path / "keep.png", np.ones((4, 4), np.uint8))
    assert sorted(q.name for q in tmp_path.iterdir()) == ["keep.exr"]
    assert (tmp_path / "keep.exr").read_bytes() == b"old"


def test_exr_1024_square_round_trip(tmp_path):
    z = depth_like(1024, 1024)
    write_exr(tmp_path / "big.exr", {"Y": z})
    np.testing.assert_array_equal(read_exr(tmp_path / "big.exr")["Y"], z)


# ---------------------------------------------------------------- EXR written by OpenEXR

@pytest.mark.parametrize("comp", ["NO_COMPRESSION", "ZIP_COMPRESSION", "ZIPS_COMPRESSION"])
@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_read_exr_of_openexr_files(tmp_path, OpenEXR, comp, dtype):
    rng = np.random.default_rng(7)
    chans = {"B": np.minimum(depth_like(37, 53), 6e4).astype(dtype), "A": (rng.random((37, 53)) * 100).astype(dtype),
             "id": rng.integers(0, 2**32, (37, 53), dtype=np.uint32)}
    chans["B"][1, 1] = np.inf
    p = tmp_path / "o.exr"
    header = {"compression": getattr(OpenEXR, comp), "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, dict(chans)) as f:  # (OpenEXR replaces the dict's values)
        f.write(str(p))
    got = read_exr(p)
    assert sorted(got) == sorted(chans)
    for name, a in chans.items():
        assert got[name].dtype == (np.uint32 if a.dtype == np.uint32 else np.float32)
        np.testing.assert_array_equal(got[name], a.astype(got[name].dtype))


def test_read_exr_of_openexr_multipart_file(tmp_path, OpenEXR, cv2):
    rng = np.random.default_rng(8)
    rgba = {f"ViewLayer.Combined.{c}": rng.random((40, 30)).astype(np.float16) for c in "RGBA"}
    depth = {"ViewLayer.Depth.Z": depth_like(40, 30)}
    parts = [OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION}, dict(rgba), "ViewLayer.Combined"),
             OpenEXR.Part({"compression": OpenEXR.ZIPS_COMPRESSION}, dict(depth), "ViewLayer.Depth")]
    p = tmp_path / "multilayer.exr"
    with OpenEXR.File(parts) as f:
        f.write(str(p))
    got = read_exr(p)
    assert sorted(got) == sorted({**rgba, **depth})
    for name, a in {**rgba, **depth}.items():
        assert got[name].dtype == np.float32
        np.testing.assert_array_equal(got[name], a.astype(np.float32))


def test_read_exr_multipart_with_repeated_channel_names(tmp_path, OpenEXR):
    left, right = depth_like(seed=1), depth_like(seed=2)
    parts = [OpenEXR.Part({}, {"Z": left.copy()}, "left"), OpenEXR.Part({}, {"Z": right.copy()}, "right")]
    with OpenEXR.File(parts) as f:
        f.write(str(tmp_path / "views.exr"))
    got = read_exr(tmp_path / "views.exr")
    assert sorted(got) == ["Z", "right.Z"]  # a name taken by an earlier part gets the part's name
    np.testing.assert_array_equal(got["Z"], left)
    np.testing.assert_array_equal(got["right.Z"], right)


@pytest.mark.parametrize("comp, word", [("PIZ_COMPRESSION", "PIZ"), ("DWAA_COMPRESSION", "DWAA"),
                                        ("RLE_COMPRESSION", "RLE")])
def test_read_exr_names_unsupported_compression_and_file(tmp_path, OpenEXR, comp, word):
    p = tmp_path / f"{word}.exr"
    with OpenEXR.File({"compression": getattr(OpenEXR, comp)}, {"Y": depth_like()}) as f:
        f.write(str(p))
    with pytest.raises(ValueError, match=word) as exc:
        read_exr(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_read_exr_rejects_tiled_truncated_and_garbage(tmp_path, OpenEXR):
    tiled = tmp_path / "tiled.exr"
    header = {"type": OpenEXR.tiledimage, "tiles": OpenEXR.TileDescription()}
    with OpenEXR.File(header, {"Y": depth_like()}) as f:
        f.write(str(tiled))
    with pytest.raises(ValueError, match="tiled") as exc:
        read_exr(tiled)
    assert str(tiled) in str(exc.value)
    good = tmp_path / "good.exr"
    write_exr(good, {"Y": depth_like()}, "zip")
    for name, data in [("trunc.exr", good.read_bytes()[:-100]), ("garbage.exr", b"not an exr file")]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError) as exc:
            read_exr(tmp_path / name)
        assert str(tmp_path / name) in str(exc.value) and "\n" not in str(exc.value)


# ---------------------------------------------------------------- PNG

def _images():
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[:48, :64]
    smooth = ((xx * 3 + yy * 2) % 256).astype(np.uint8)
    noise = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    return {"gray": smooth, "rgb": np.dstack([smooth, noise, smooth[::-1]]),
            "rgba": np.dstack([noise, smooth, smooth[::-1], noise[::-1]])}


def _png_filters(path) -> list[int]:
    buf, pos, idat, ihdr = path.read_bytes(), 8, b"", None
    while pos < len(buf):
        length, kind = struct.unpack_from(">I4s", buf, pos)
        ihdr = buf[pos + 8:pos + 8 + length] if kind == b"IHDR" else ihdr
        idat += buf[pos + 8:pos + 8 + length] if kind == b"IDAT" else b""
        pos += 12 + length
    h = struct.unpack(">I", ihdr[4:8])[0]
    return np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, -1)[:, 0].tolist()


def _bgr(img):
    return img if img.ndim == 2 else img[..., [2, 1, 0, 3][:img.shape[2]]]


@pytest.mark.parametrize("kind", ["gray", "rgb", "rgba"])
def test_png_round_trip_and_opencv_reads_ours(tmp_path, kind, cv2):
    img = _images()[kind]
    p = tmp_path / f"{kind}.png"
    write_png(p, img)
    back = read_png(p)
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, img)
    np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), _bgr(img))


def test_png_writer_uses_sub_and_up(tmp_path):
    img = np.zeros((40, 50), np.uint8)
    img[:20] = np.arange(50) * 5  # same row repeated: "Up" gives zeros
    img[20:] = np.arange(20, 40)[:, None] * 6  # constant rows: "Sub" gives zeros
    write_png(tmp_path / "f.png", img)
    assert _png_filters(tmp_path / "f.png") == [1] + [2] * 19 + [1] * 20  # row 0: Sub beats "Up" (= raw)
    np.testing.assert_array_equal(read_png(tmp_path / "f.png"), img)


def test_png_bool_mask(tmp_path, cv2):
    mask = _images()["gray"] > 100
    write_png(tmp_path / "m.png", mask)
    np.testing.assert_array_equal(read_png(tmp_path / "m.png"), mask.astype(np.uint8) * 255)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED), mask * 255)


@pytest.mark.parametrize("level", [0, 1, 9])
@pytest.mark.parametrize("kind", ["gray", "rgb", "rgba"])
def test_read_png_of_opencv_files(tmp_path, cv2, kind, level):
    img = _images()[kind]
    p = tmp_path / f"{kind}{level}.png"
    assert cv2.imwrite(str(p), _bgr(img), [cv2.IMWRITE_PNG_COMPRESSION, level])
    np.testing.assert_array_equal(read_png(p), img)


def _filter_rows(img: np.ndarray, types) -> bytes:
    """Reference PNG filtering of an (H, W, C) uint8 image, row r with filter types[r % len]."""
    h, w, c = img.shape
    x = img.astype(np.int32).reshape(h, w * c)
    up = np.vstack([np.zeros((1, w * c), np.int32), x[:-1]])
    left = np.hstack([np.zeros((h, c), np.int32), x[:, :-c]])
    ul = np.hstack([np.zeros((h, c), np.int32), up[:, :-c]])
    p = left + up - ul
    pa, pb, pc = abs(p - left), abs(p - up), abs(p - ul)
    paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
    preds = [np.zeros_like(x), left, up, (left + up) // 2, paeth]
    t = np.array([types[r % len(types)] for r in range(h)])
    rows = (x - np.choose(t[:, None], preds)) % 256
    return np.hstack([t[:, None], rows]).astype(np.uint8).tobytes()


def _png_bytes(w, h, depth, ctype, interlace, idat: bytes) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, interlace)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(idat)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("kind", ["gray", "rgb", "rgba"])
def test_read_png_all_five_filters(tmp_path, cv2, kind):
    img = _images()[kind]
    img3 = img[:, :, None] if img.ndim == 2 else img
    h, w, c = img3.shape
    p = tmp_path / "filters.png"
    p.write_bytes(_png_bytes(w, h, 8, {1: 0, 3: 2, 4: 6}[c], 0, _filter_rows(img3, [0, 1, 2, 3, 4, 4, 3])))
    assert set(_png_filters(p)) == {0, 1, 2, 3, 4}
    np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), _bgr(img))  # the test's encoder
    np.testing.assert_array_equal(read_png(p), img)


def test_read_png_1024_rgb_paeth(tmp_path, cv2):
    yy, xx = np.mgrid[:1024, :1024]
    img = np.dstack([(xx * 3 + yy) % 256, (yy * 7) % 256, (xx ^ yy) % 256]).astype(np.uint8)
    p = tmp_path / "big.png"
    cv2.imwrite(str(p), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert set(_png_filters(p)) & {3, 4}  # exercises the slow (Average/Paeth) path
    np.testing.assert_array_equal(read_png(p), img)


def test_read_png_errors_name_the_file(tmp_path, cv2):
    p16 = tmp_path / "deep16.png"
    assert cv2.imwrite(str(p16), np.full((8, 9), 1000, np.uint16))
    with pytest.raises(ValueError, match="16-bit") as exc:
        read_png(p16)
    assert str(p16) in str(exc.value) and "\n" not in str(exc.value)
    for name, args, word in [("pal.png", (8, 2, 8, 3, 0), "palette"), ("lace.png", (8, 2, 8, 0, 1), "interlaced")]:
        q = tmp_path / name
        q.write_bytes(_png_bytes(*args, bytes(2 * 9)))
        with pytest.raises(ValueError, match=word) as exc:
            read_png(q)
        assert str(q) in str(exc.value)
    bad = tmp_path / "crc.png"
    write_png(bad, np.zeros((4, 4), np.uint8))
    data = bytearray(bad.read_bytes())
    data[30] ^= 0xFF  # in the IHDR chunk's CRC
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError) as exc:
        read_png(bad)
    assert str(bad) in str(exc.value)
