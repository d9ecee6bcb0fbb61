"""Template sources: PLY/ljson readers, the menpo3d data fetch, load_template."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

from realy_build import data
from realy_build.core.errors import InputError
from realy_build.core.face import mm_per_unit_from_keypoints
from realy_build.core.keypoints import read_ljson
from realy_build.core.mesh import Mesh
from realy_build.core.obj import read_obj
from realy_build.core.ply import read_ply, write_ply
from realy_build.data import MENPO3D_FILES, REALY_UNIT_MM, load_template, load_template_inputs, menpo3d_data_dir

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"


@pytest.fixture
def menpo_dir() -> Path:
    d = ANCHORS / "menpo3d_data"
    if not (d / "template.ply").is_file():
        pytest.skip("shared anchors (menpo3d_data) not available")
    return d


@pytest.fixture
def realy_dir() -> Path:
    d = ANCHORS / "realy_data"
    if not (d / "HIFI3D.obj").is_file():
        pytest.skip("shared anchors (realy_data) not available")
    return d


# ------------------------------------------------------------------------------------------ PLY

def test_read_ply_menpo3d_template_counts(menpo_dir):
    mesh = read_ply(menpo_dir / "template.ply")
    assert mesh.n_vertices == 53_349
    assert mesh.n_faces == 106_111
    assert mesh.vertex_colors is not None and mesh.vertex_colors.shape == (53_349, 3)
    assert 0.0 <= mesh.vertex_colors.min() and mesh.vertex_colors.max() <= 1.0
    assert mesh.faces.min() == 0 and mesh.faces.max() == 53_348


def test_read_ply_ascii_quads_and_binary_roundtrip(tmp_path):
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\ncomment x\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0\n1 0 0 0 255 0\n1 1 0 0 0 255\n0 1 0 255 255 255\n2 0 0 0 0 0\n4 0 1 2 3\n3 1 4 2\n")
    m = read_ply(tmp_path / "q.ply")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])  # quad fan split first
    np.testing.assert_allclose(m.vertex_colors[1], [0, 1, 0])
    write_ply(tmp_path / "b.ply", m)
    b = read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(b.faces, m.faces)
    np.testing.assert_allclose(b.vertices, m.vertices)


def test_read_ply_quads_split_like_obj(tmp_path):
    """Uniform quads triangulate polygon by polygon, as the OBJ reader (and REALY's files) do."""
    header = ("ply\nformat ascii 1.0\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\n"
              "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
    verts = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 0 0\n2 1 0\n"
    (tmp_path / "q.ply").write_text(header + verts + "4 0 1 2 3\n4 1 4 5 2\n")
    (tmp_path / "q.obj").write_text("".join(f"v {r}\n" for r in verts.splitlines()) + "f 1 2 3 4\nf 2 5 6 3\n")
    expected = read_obj(tmp_path / "q.obj").faces
    np.testing.assert_array_equal(read_ply(tmp_path / "q.ply").faces, expected)
    # the same quads in a binary file (read as one array)
    body = np.array([[float(x) for x in r.split()] for r in verts.splitlines()], dtype="<f4").tobytes()
    body += b"".join(np.array([4], "u1").tobytes() + np.array(q, "<i4").tobytes() for q in ([0, 1, 2, 3], [1, 4, 5, 2]))
    (tmp_path / "b.ply").write_bytes(header.replace("ascii", "binary_little_endian").encode() + body)
    np.testing.assert_array_equal(read_ply(tmp_path / "b.ply").faces, expected)


def test_read_ply_errors(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_ply(tmp_path / "missing.ply")
    (tmp_path / "bad.ply").write_text("hello\n")
    with pytest.raises(InputError, match="not a PLY"):
        read_ply(tmp_path / "bad.ply")
    (tmp_path / "be.ply").write_text("ply\nformat binary_big_endian 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(InputError, match="unsupported PLY format"):
        read_ply(tmp_path / "be.ply")
    (tmp_path / "range.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(InputError, match="references vertex 8"):
        read_ply(tmp_path / "range.ply")


# ---------------------------------------------------------------------------------------- ljson

def test_read_ljson_template_ibug_order(menpo_dir):
    pts = read_ljson(menpo_dir / "template.ljson")
    assert pts.shape == (68, 3)
    raw = np.asarray(json.loads((menpo_dir / "template.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"])
    np.testing.assert_array_equal(pts, raw)  # template.ljson is already in iBUG order
    _check_ibug_layout(pts)


def test_read_ljson_grouped_james_reordered(menpo_dir):
    pts = read_ljson(menpo_dir / "james.ljson")
    assert pts.shape == (68, 3)
    raw = np.asarray(json.loads((menpo_dir / "james.ljson").read_text())["groups"]["LJSON"]["landmarks"]["points"])
    assert not np.array_equal(pts, raw)  # grouped file: order rebuilt from the label masks
    np.testing.assert_array_equal(pts[36:42], raw[17:23])  # leye group -> iBUG 36-41
    np.testing.assert_array_equal(pts[17:22], raw[29:34])  # leyebrow group -> iBUG 17-21
    _check_ibug_layout(pts)


def _check_ibug_layout(pts):
    """iBUG semantics in the face's own frame: 36/45 on opposite sides, 0-16 jaw left to right, 8 lowest."""
    x = pts[45] - pts[36]
    x /= np.linalg.norm(x)
    up = 0.5 * (pts[36] + pts[45]) - pts[8]
    y = up - x * (up @ x)
    y /= np.linalg.norm(y)
    mid = 0.5 * (pts[36] + pts[45])
    px = (pts - mid) @ x
    py = (pts - mid) @ y
    assert px[36] < 0 < px[45]
    assert px[0] < 0 < px[16] and px[39] < 0 < px[42] and px[48] < 0 < px[54]
    assert px[17] < px[21] < px[22] < px[26]
    assert py[8] == py[:17].min() and py[8] == py.min()  # chin is the lowest point
    assert py[19] > py[37] > py[30] > py[33] > py[51] > py[57] > py[8]
    # same side: brow 17-21, eye 36-41 and jaw 0-7 all on the side of 36
    assert (px[17:22] < 0).all() and (px[36:42] < 0).all() and (px[0:8] < 0).all()


def test_read_ljson_errors(tmp_path):
    (tmp_path / "a.ljson").write_text("{}")
    with pytest.raises(InputError, match="not a menpo ljson"):
        read_ljson(tmp_path / "a.ljson")
    doc = {"groups": {"LJSON": {"labels": [], "landmarks": {"points": [[0, 0, 0]] * 10}}}}
    (tmp_path / "b.ljson").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="expected 68"):
        read_ljson(tmp_path / "b.ljson")


# ------------------------------------------------------------------------------- menpo3d fetch

def test_menpo3d_data_dir_env_override(menpo_dir, monkeypatch):
    monkeypatch.setenv("REALY_MENPO3D_DATA", str(menpo_dir))
    assert menpo3d_data_dir() == menpo_dir


def test_menpo3d_data_dir_env_incomplete(tmp_path, monkeypatch):
    monkeypatch.setenv("REALY_MENPO3D_DATA", str(tmp_path))
    with pytest.raises(InputError, match="lacks template.ply"):
        menpo3d_data_dir()


def _synthetic_sdist(path: Path) -> dict[str, bytes]:
    files = {name: f"content of {name}\n".encode() for name in MENPO3D_FILES}
    with tarfile.open(path, "w:gz") as tar:
        def add(name, payload, kind=tarfile.REGTYPE, link=""):
            info = tarfile.TarInfo(name)
            info.type, info.linkname, info.size = kind, link, len(payload)
            tar.addfile(info, io.BytesIO(payload) if kind == tarfile.REGTYPE else None)
        for name, payload in files.items():
            add(f"menpo3d-0.8.6/menpo3d/data/{name}", payload)
        add("menpo3d-0.8.6/LICENSE.txt", b"BSD\n")
        add("menpo3d-0.8.6/setup.py", b"raise SystemExit\n")
        add("menpo3d-0.8.6/menpo3d/data/../../../evil.txt", b"escape\n")  # path traversal: skipped
        add("/abs/menpo3d/data/abs.txt", b"abs\n")
        add("menpo3d-0.8.6/menpo3d/data/link.ply", b"", tarfile.SYMTYPE, "/etc/passwd")
        add("menpo3d-0.8.6/menpo3d/data/sub/deeper.txt", b"deep\n")
    return files


def test_menpo3d_fetch_extracts_tarball(tmp_path, monkeypatch):
    monkeypatch.delenv("REALY_MENPO3D_DATA", raising=False)
    calls = []

    def fake_pip_download(dest: Path) -> Path:  # only the network step is mocked
        calls.append(dest)
        dest.mkdir(parents=True, exist_ok=True)
        tarball = dest / "menpo3d-0.8.6.tar.gz"
        fake_pip_download.files = _synthetic_sdist(tarball)
        monkeypatch.setattr(data, "MENPO3D_SHA256", _sha256(tarball))  # the pin, for this fake package
        return tarball

    monkeypatch.setattr(data, "_pip_download", fake_pip_download)
    cache = tmp_path / "cache"
    out = menpo3d_data_dir(cache)
    assert out == cache / "menpo3d-0.8.6" / "data"
    assert sorted(p.name for p in out.iterdir()) == sorted([*MENPO3D_FILES, "LICENSE.txt"])
    for name, payload in fake_pip_download.files.items():
        assert (out / name).read_bytes() == payload
    assert not any(p.is_symlink() for p in out.iterdir())
    assert not (tmp_path / "evil.txt").exists() and not list(cache.glob(".menpo3d-*"))  # temp dir cleaned
    assert menpo3d_data_dir(cache) == out and len(calls) == 1  # cached: no second download


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_fetch_error_says_what_to_do(exc: InputError, cache: Path) -> None:
    msg = str(exc)
    final = cache / "menpo3d-0.8.6" / "data"
    assert "\n" not in msg
    assert f"not cached at {final}" in msg and "menpo3d-0.8.6.tar.gz failed" in msg  # what failed, where
    assert f"into {final}" in msg and "REALY_MENPO3D_DATA" in msg and data.MENPO3D_SHA256 in msg  # by hand
    assert not final.exists() and not list(cache.glob(".menpo3d-*"))  # nothing half-written


def test_menpo3d_fetch_failure_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.delenv("REALY_MENPO3D_DATA", raising=False)
    monkeypatch.setattr(data.sys, "executable", str(tmp_path / "no-python"))
    with pytest.raises(InputError, match="could not run") as err:
        menpo3d_data_dir(tmp_path / "cache")
    _assert_fetch_error_says_what_to_do(err.value, tmp_path / "cache")


def test_menpo3d_fetch_offline_says_what_to_do(tmp_path, monkeypatch):
    """The real ``pip download``, with pip pointed at an index nobody serves (offline, not cached)."""
    import os

    monkeypatch.delenv("REALY_MENPO3D_DATA", raising=False)
    for name in [k for k in os.environ if k.startswith("PIP_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("PIP_CONFIG_FILE", os.devnull)  # no pip.conf: no local indexes or find-links
    monkeypatch.setenv("PIP_INDEX_URL", "http://127.0.0.1:9/simple")  # discard port: connection refused
    monkeypatch.setenv("PIP_RETRIES", "0")
    monkeypatch.setenv("PIP_NO_CACHE_DIR", "1")
    with pytest.raises(InputError, match=r"pip download menpo3d==0\.8\.6 failed") as err:
        menpo3d_data_dir(tmp_path / "cache")
    _assert_fetch_error_says_what_to_do(err.value, tmp_path / "cache")


def test_menpo3d_extract_refuses_a_tampered_tarball(tmp_path):
    good = tmp_path / "menpo3d-0.8.6.tar.gz"
    files = _synthetic_sdist(good)
    pinned = _sha256(good)
    data._extract_menpo3d_data(good, tmp_path / "ok", sha256=pinned)  # the pinned file extracts
    assert (tmp_path / "ok" / "template.ply").read_bytes() == files["template.ply"]
    tampered = tmp_path / "tampered" / "menpo3d-0.8.6.tar.gz"
    tampered.parent.mkdir()
    raw = bytearray(good.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    tampered.write_bytes(bytes(raw))
    got = _sha256(tampered)
    with pytest.raises(InputError) as err:
        data._extract_menpo3d_data(tampered, tmp_path / "bad", sha256=pinned)
    msg = str(err.value)
    assert str(tampered) in msg and f"expected {pinned}" in msg and f"got {got}" in msg
    assert not (tmp_path / "bad").exists()  # refused before extracting anything
    # by default the pin is the real package's hash: a package with other content is refused too
    with pytest.raises(InputError, match=f"expected {data.MENPO3D_SHA256}, got {pinned}"):
        data._extract_menpo3d_data(good, tmp_path / "bad")


@pytest.mark.slow
def test_menpo3d_real_fetch_into_a_temp_cache(tmp_path, monkeypatch):
    """Downloads the pinned sdist with pip (skipped when pip cannot reach an index)."""
    monkeypatch.delenv("REALY_MENPO3D_DATA", raising=False)
    cache = tmp_path / "cache"
    try:
        out = menpo3d_data_dir(cache)
    except InputError as exc:
        if "pip download menpo3d==0.8.6 failed (exit code" in str(exc):
            pytest.skip(f"no network for pip: {exc.problem[:300]}")
        raise
    assert out == cache / "menpo3d-0.8.6" / "data" and not list(cache.glob(".menpo3d-*"))
    assert set(MENPO3D_FILES) <= {p.name for p in out.iterdir()}
    mesh = read_ply(out / "template.ply")
    assert mesh.n_vertices == 53_349 and read_ljson(out / "template.ljson").shape == (68, 3)
    anchors = ANCHORS / "menpo3d_data"
    for name in MENPO3D_FILES:  # the same bytes as the shared reference copy
        if (anchors / name).is_file():
            assert (out / name).read_bytes() == (anchors / name).read_bytes(), name


@pytest.mark.slow
def test_menpo3d_real_fetch_refuses_another_hash(tmp_path, monkeypatch):
    """pip's hash-checking mode refuses the real sdist under a wrong pin, before building it."""
    monkeypatch.delenv("REALY_MENPO3D_DATA", raising=False)
    wrong = "0" * 64
    monkeypatch.setattr(data, "MENPO3D_SHA256", wrong)
    try:
        menpo3d_data_dir(tmp_path / "cache")
    except InputError as exc:
        if "pip download menpo3d==0.8.6 failed (exit code" in str(exc):
            pytest.skip(f"no network for pip: {exc.problem[:300]}")
        msg = str(exc)
        assert msg.startswith("menpo3d-0.8.6.tar.gz: sha256 mismatch") and f"expected {wrong}" in msg, msg
        assert "got 96ad2c8b55b74e026cdc190cf6b1564ad7c8e6c53976cf897d6a1bf4940f084a" in msg, msg
    else:
        pytest.fail("a wrong pin was accepted")
    assert not (tmp_path / "cache" / "menpo3d-0.8.6").exists()


# ------------------------------------------------------------------------------- load_template

def test_load_menpo3d_template(menpo_dir, monkeypatch):
    monkeypatch.setenv("REALY_MENPO3D_DATA", str(menpo_dir))
    t = load_template("menpo3d")
    assert t.name == "menpo3d" and t.mesh.n_vertices == 53_349 and t.keypoints.shape == (68, 3)
    eye_mm = np.linalg.norm(t.keypoints[45] - t.keypoints[36]) * t.mm_per_unit
    assert 80 < eye_mm < 100  # outer eye corners of an adult face, in mm
    assert len(t.keypoint_def) == 68
    on_surface = t.keypoint_def.evaluate(t.mesh.vertices, t.mesh.faces)
    dist_mm = np.linalg.norm(on_surface - t.keypoints, axis=1) * t.mm_per_unit
    assert np.median(dist_mm) < 2.0 and dist_mm.max() < 10.0  # landmarks lie on/near the surface


def test_every_template_is_used_in_realy_space(menpo_dir, monkeypatch, tmp_path, realy_dir):
    """menpo3d's micrometres and HIFI3D written in millimetres both come in with their outer eye
    corners at REALY's 9.71 mm per unit, shape and keypoints unchanged, menpo3d's known units kept;
    loaded by name or from its files, menpo3d is the same mesh; HIFI3D itself is left as it is."""
    monkeypatch.setenv("REALY_MENPO3D_DATA", str(menpo_dir))
    raw = read_ply(menpo_dir / "template.ply")
    t = load_template("menpo3d")
    assert mm_per_unit_from_keypoints(t.keypoints) == pytest.approx(REALY_UNIT_MM, rel=1e-12)
    assert t.rescaled == pytest.approx(90.0 / 87_292.0 / REALY_UNIT_MM, rel=1e-4)  # template.ljson's eye corners
    np.testing.assert_allclose(t.mesh.vertices, raw.vertices * t.rescaled, rtol=1e-12)
    eye_mm = np.linalg.norm(t.keypoints[45] - t.keypoints[36]) * t.mm_per_unit
    assert eye_mm == pytest.approx(87.292, abs=0.01)  # its 87,292 micrometres, still
    np.testing.assert_allclose(t.keypoint_def.evaluate(t.mesh.vertices, t.mesh.faces),
                               t.keypoint_def.evaluate(raw.vertices, raw.faces) * t.rescaled, rtol=1e-9)
    f = load_template(menpo_dir / "template.ply", keypoints=menpo_dir / "template.ljson")
    assert np.array_equal(f.mesh.vertices, t.mesh.vertices) and f.mm_per_unit is None
    h = load_template("hifi3d", realy_data=realy_dir)
    assert h.rescaled == 1.0 and 0.5 < mm_per_unit_from_keypoints(h.keypoints) / REALY_UNIT_MM < 2.0
    write_ply(tmp_path / "mm.ply", Mesh(h.mesh.vertices * REALY_UNIT_MM, h.mesh.faces))
    np.savetxt(tmp_path / "mm.txt", h.keypoints * REALY_UNIT_MM)
    m = load_template(tmp_path / "mm.ply", keypoints=tmp_path / "mm.txt")
    assert m.mm_per_unit is None and mm_per_unit_from_keypoints(m.keypoints) == pytest.approx(REALY_UNIT_MM, rel=1e-12)
    k = mm_per_unit_from_keypoints(h.keypoints) / REALY_UNIT_MM  # HIFI3D's own frame to within its estimate
    np.testing.assert_allclose(m.mesh.vertices, h.mesh.vertices * k, rtol=1e-6, atol=1e-6)  # PLY's float32
    # a named template's keypoints given as points are read in the file's own units
    np.savetxt(tmp_path / "menpo_kp.txt", read_ljson(menpo_dir / "template.ljson"))  # micrometres
    o = load_template_inputs("menpo3d", tmp_path / "menpo_kp.txt")
    np.testing.assert_allclose(o.keypoints, load_template_inputs("menpo3d").keypoints, atol=1e-6)


def test_load_hifi3d_template(realy_dir):
    t = load_template("hifi3d", realy_data=realy_dir)
    assert t.mesh.n_vertices == 20_481 and t.mesh.n_faces == 40_832
    assert t.keypoints.shape == (85, 3) and t.mm_per_unit is None
    _check_ibug_layout(t.keypoints)
    with pytest.raises(InputError, match="realy_data"):
        load_template("hifi3d")


def test_load_template_from_paths(tmp_path, realy_dir):
    t = load_template("hifi3d", realy_data=realy_dir)
    # OBJ + barycentric file
    t2 = load_template(realy_dir / "HIFI3D.obj", keypoints=realy_dir / "HIFI3D.txt")
    np.testing.assert_allclose(t2.keypoints, t.keypoints)
    # PLY + x y z rows
    write_ply(tmp_path / "tpl.ply", Mesh(t.mesh.vertices, t.mesh.faces))
    np.savetxt(tmp_path / "kp.txt", t.keypoints[:68])
    t3 = load_template(tmp_path / "tpl.ply", keypoints=tmp_path / "kp.txt")
    assert t3.keypoints.shape == (68, 3) and len(t3.keypoint_def) == 68
    np.testing.assert_allclose(t3.keypoint_def.evaluate(t3.mesh.vertices, t3.mesh.faces), t.keypoints[:68], atol=1e-4)
    # vertex indices
    idx = np.arange(0, 680, 10)
    np.savetxt(tmp_path / "idx.txt", idx, fmt="%d")
    t4 = load_template(tmp_path / "tpl.ply", keypoints=tmp_path / "idx.txt")
    # (these 68 'keypoints' put the eye corners anywhere: the template is rescaled by their estimate)
    np.testing.assert_allclose(t4.keypoints, t.mesh.vertices[idx] * t4.rescaled, atol=1e-5)
    np.savetxt(tmp_path / "bad_idx.txt", [1, 2, 10**7], fmt="%d")
    with pytest.raises(InputError, match="out of range"):
        load_template(tmp_path / "tpl.ply", keypoints=tmp_path / "bad_idx.txt")
    with pytest.raises(InputError, match="template not found"):
        load_template(tmp_path / "nope.obj")
