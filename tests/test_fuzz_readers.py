"""Property-based fuzzing of the readers (Hypothesis): random bytes and mutated valid files either
parse to valid arrays (finite, the right shapes, indices in range) or raise the project's
:class:`InputError` with a one-line message naming the file. Nothing else may escape and no input
may hang a reader (each example runs under an alarm).

Readers: OBJ meshes, PLY meshes (ascii and binary), keypoint files in every format (REALY
barycentric JSON, vertex indices, ``x y z`` rows, ``.npy``, ``.ljson``, OBJ ``v`` rows), metrical
scales, template-masks folders and the render TOML. Examples are derandomised (the same on every
run) and bounded so that the file runs in well under 30 s.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import json
import math
import os
import shutil
import signal
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

from realy_build.core.errors import InputError
from realy_build.core.keypoints import (
    WEIGHT_TOLERANCE,
    BarycentricKeypoints,
    read_keypoint_definition,
    read_ljson,
    read_points,
)
from realy_build.core.mesh import MAX_COORDINATE, Mesh
from realy_build.core.obj import read_obj
from realy_build.core.ply import read_ply
from realy_build.core.scales import MAX_MM_PER_UNIT, parse_scales
from realy_build.template_masks import TemplateMasks, load_template_masks, save_template_masks

#: Examples per reader and strategy (random bytes / mutated valid files; OBJ and PLY get twice the
#: mutated ones). REALY_FUZZ_SCALE=k runs k times as many; REALY_FUZZ_RANDOM=1 draws new examples
#: each run instead of the derandomised, fixed ones (for a longer hunt on a developer's machine).
SCALE = float(os.environ.get("REALY_FUZZ_SCALE", "1"))
N_RANDOM = max(1, int(100 * SCALE))
N_MUTATED = max(1, int(300 * SCALE))
HANG_SECONDS = 5  # an example taking this long is a hang (Hypothesis' deadline reports slow ones)

# Hypothesis keeps a cache beside the tests (.hypothesis/): a temporary folder instead, so a test run
# leaves nothing in the tree (no example database either: database=None).
_HOME = tempfile.mkdtemp(prefix="realy-hypothesis-")
atexit.register(shutil.rmtree, _HOME, ignore_errors=True)
set_hypothesis_home_dir(_HOME)

FUZZ = settings(derandomize=os.environ.get("REALY_FUZZ_RANDOM", "0") in ("", "0"), database=None, deadline=2000,
                print_blob=False, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


class Hang(BaseException):
    """A reader ran for HANG_SECONDS on one input."""


@contextlib.contextmanager
def alarm(seconds: float = HANG_SECONDS):
    def ring(signum, frame):
        raise Hang(f"a reader ran for more than {seconds} s on one input")

    old = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(read, path: Path, named: Path | None = None):
    """``read(path)``, or None for an :class:`InputError` whose message is one non-empty line naming
    ``named`` (default: ``path``). Any other exception propagates and fails the property."""
    with alarm():
        try:
            return read(path)
        except InputError as exc:
            msg = str(exc)
            assert msg.strip() and "\n" not in msg and "\r" not in msg, repr(msg)
            assert str(named or path) in msg, msg
            assert exc.problem.strip(), msg
            return None


# ------------------------------------------------------------------------------------ mutations

SPECIAL = [b"nan", b"NaN", b"inf", b"-inf", b"1e30", b"-1e30", b"1e400", b"1e-320", b"99999999999999999999",
           b"2147483648", b"-1", b"0", b"-0", b"5", b"-3", b"1.5", b"x", b"", b"\xff\xfe", b"null", b"[]", b"{}",
           b'"a"', b"true", b"1_0", b"\xef\xbb\xbf", b"#", b"/", b"//", b"\t", b"\r", b"\x00", b"\\"]


@st.composite
def mutated(draw, seeds: list[bytes], extra_lines: list[bytes] = ()):
    """A valid file changed by 1-4 mutations: byte flips, truncation, line duplication, deletion
    or swap, a byte order mark, tabs, CRLF, a token replaced by NaN/1e30/a huge int/..., an extra
    line, random bytes inserted."""
    data = draw(st.sampled_from(seeds))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "cut", "dup", "del", "swap", "bom", "tabs", "crlf", "token", "token",
                                   "token", "line", "insert"]))
        lines = data.split(b"\n")
        if op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data = data[:i] + bytes([data[i] ^ draw(st.integers(1, 255))]) + data[i + 1:]
        elif op == "cut":
            data = data[:draw(st.integers(0, len(data)))]
        elif op in ("dup", "del", "swap") and lines:
            i, j = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines) - 1))
            if op == "dup":
                lines.insert(j, lines[i])
            elif op == "del":
                del lines[i]
            else:
                lines[i], lines[j] = lines[j], lines[i]
            data = b"\n".join(lines)
        elif op == "bom":
            data = b"\xef\xbb\xbf" + data
        elif op == "tabs":
            data = data.replace(b" ", b"\t", draw(st.integers(1, 50)))
        elif op == "crlf":
            data = data.replace(b"\n", b"\r\n")
        elif op == "token" and lines:
            i = draw(st.integers(0, len(lines) - 1))
            toks = lines[i].replace(b",", b" , ").split(b" ")
            k = draw(st.integers(0, len(toks) - 1))
            toks[k] = draw(st.sampled_from(SPECIAL))
            lines[i] = b" ".join(toks).replace(b" , ", b",")
            data = b"\n".join(lines)
        elif op == "line":
            extra = draw(st.sampled_from(list(extra_lines) or SPECIAL))
            lines.insert(draw(st.integers(0, len(lines))), extra)
            data = b"\n".join(lines)
        elif op == "insert":
            i = draw(st.integers(0, len(data)))
            data = data[:i] + draw(st.binary(max_size=8)) + data[i:]
    return data


def inputs(seeds: list[bytes], extra_lines: list[bytes] = ()):
    return mutated(seeds, extra_lines)


RANDOM = st.binary(max_size=300)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def write(folder: Path, name: str, data: bytes) -> Path:
    path = folder / name
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------- properties

def assert_mesh(m: Mesh) -> None:
    v, f = m.vertices, m.faces
    assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3 and v.shape[0] > 0
    assert np.isfinite(v).all() and np.abs(v).max() <= MAX_COORDINATE
    assert f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3 and f.shape[0] > 0
    assert f.min() >= 0 and f.max() < v.shape[0]
    if m.uv is not None:
        assert m.uv.ndim == 2 and m.uv.shape[1] == 2 and np.isfinite(m.uv).all()
    if m.face_uv is not None:
        assert m.uv is not None and m.face_uv.shape == f.shape
        assert m.face_uv.min() >= 0 and m.face_uv.max() < m.uv.shape[0]
    if m.vertex_colors is not None:
        c = m.vertex_colors
        assert c.shape == v.shape and np.isfinite(c).all() and c.min() >= 0 and c.max() <= 1


def assert_points(p: np.ndarray, count: int | None = None) -> None:
    assert p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 3 and p.shape[0] > 0
    assert np.isfinite(p).all() and np.abs(p).max() <= MAX_COORDINATE
    assert count is None or p.shape[0] == count


# ----------------------------------------------------------------------------------------- OBJ

OBJ_SEEDS = [
    b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n",
    b"# colours, relative indices\nv 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\nv 1 1 1 9 9 9\n"
    b"f -4 -3 -2\nf 2 4 3\n",
    b"mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0.5\nvn 0 0 1\nf 1//1 2//1 3//1\nf 2//1 4//1 3//1\n",
    b"v 0 0 0\r\nv 2 0 0\r\nv 2 2 0\r\nv 0 2 0\r\nv 1 1 1\r\nvt 0 0\r\nvt 1 1\r\n"
    b"f 1/1/1 2/2/1 5/1/1\r\nf 2/1/1 3/2/1 5/2/1\r\nf 3 4 5\r\nf 4 1 5\r\n",
]
OBJ_LINES = [b"f 1 2", b"f 0 1 2", b"f -9 1 2", b"f 1/9 2/1 3/1", b"v 1 2", b"v 1e30 0 0", b"vt x y", b"vn 1",
             b"f 1//x 2//1 3//1", b"f 1/1/1/1 2 3", b"v nan 0 0", b"f 99999999999999999999 1 2", b"\x00", b"g x",
             b"v 1 2 3 4 5", b"f", b"v"]


@settings(FUZZ, max_examples=N_RANDOM)
@given(data=RANDOM)
def test_obj_random_bytes(folder, data):
    m = outcome(read_obj, write(folder, "r.obj", data))
    if m is not None:
        assert_mesh(m)


@settings(FUZZ, max_examples=N_MUTATED * 2)
@given(data=inputs(OBJ_SEEDS, OBJ_LINES), strict=st.booleans())
def test_obj_mutated(folder, data, strict):
    m = outcome(lambda p: read_obj(p, "7", allow_degenerate=not strict), write(folder, "m.obj", data))
    if m is not None:
        assert_mesh(m)


# ----------------------------------------------------------------------------------------- PLY

_PLY_HEAD = ("ply\nformat {fmt} 1.0\ncomment fuzz\nelement vertex 4\nproperty float x\nproperty float y\n"
             "property float z\n{colour}element face 2\nproperty list uchar int vertex_indices\nend_header\n")


def _ply_seeds() -> list[bytes]:
    ascii_ply = _PLY_HEAD.format(fmt="ascii", colour="") + "0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n4 0 2 3 1\n"
    head = _PLY_HEAD.format(fmt="binary_little_endian", colour="property uchar red\nproperty uchar green\n"
                            "property uchar blue\n").encode()
    vert = np.zeros(4, dtype=[("p", "<f4", (3,)), ("c", "u1", (3,))])
    vert["p"] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    vert["c"] = 200
    faces = b"".join(np.array([3], "u1").tobytes() + np.array(f, "<i4").tobytes() for f in ([0, 1, 2], [0, 2, 3]))
    return [ascii_ply.encode(), head + vert.tobytes() + faces]


PLY_LINES = [b"element vertex 99999999999999", b"element face -1", b"property list float int vertex_indices",
             b"property double", b"format binary_big_endian 1.0", b"end_header", b"3 0 1 9", b"2 0 1",
             b"element vertex 4", b"property float x"]


@settings(FUZZ, max_examples=N_RANDOM)
@given(data=st.one_of(RANDOM, st.binary(max_size=200).map(lambda b: b"ply\nformat ascii 1.0\n" + b)))
def test_ply_random_bytes(folder, data):
    m = outcome(read_ply, write(folder, "r.ply", data))
    if m is not None:
        assert_mesh(m)


@settings(FUZZ, max_examples=N_MUTATED * 2)
@given(data=inputs(_ply_seeds(), PLY_LINES))
def test_ply_mutated(folder, data):
    m = outcome(read_ply, write(folder, "m.ply", data))
    if m is not None:
        assert_mesh(m)


# ----------------------------------------------------------------------------------- keypoints

FACES = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 2]])
N_VERTICES = 6  # vertex 5 is used by no face


def assert_definition(kp: BarycentricKeypoints) -> None:
    assert len(kp) > 0 and kp.triangles.dtype == np.int64 and kp.weights.shape == (len(kp), 3)
    assert kp.triangles.min() >= 0 and kp.triangles.max() < FACES.shape[0]
    w = kp.weights
    assert np.isfinite(w).all() and w.min() >= -WEIGHT_TOLERANCE and w.max() <= 1 + WEIGHT_TOLERANCE
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)
    assert np.isfinite(kp.evaluate(np.arange(N_VERTICES * 3, dtype=float).reshape(-1, 3), FACES)).all()


DEFINITION_SEEDS = [
    b"[[0, 0.2, 0.3], [1, 1, 0], [2, 0, 1], [0, 0.10474348068237305, 1.024285097628308e-06]]",
    b"[[2,0.44385766983032227,0.5561425685882568],[1,1.0000014025717974,-1.4025717973709106e-06]]\n",
    b"0\n1\n4\n",
    b"3\r\n2\r\n# a comment\r\n1.000000000000000000e+00\r\n",
]


def _read_definition(path: Path):
    return read_keypoint_definition(path, FACES, "7", n_vertices=N_VERTICES)


@settings(FUZZ, max_examples=N_RANDOM)
@given(data=st.one_of(RANDOM, st.binary(max_size=100).map(lambda b: b"[[" + b)))
def test_keypoint_definition_random_bytes(folder, data):
    kp = outcome(_read_definition, write(folder, "r.txt", data))
    if kp is not None:
        assert_definition(kp)


@settings(FUZZ, max_examples=N_MUTATED)
@given(data=inputs(DEFINITION_SEEDS, [b"[[0, 5, -3]]", b"[0, 0.2, 0.3],", b"5", b"-1", b"[[9, 0.1, 0.1]]",
                                      b"[[" * 3000, b"[[1e400, 0, 0]]"]))
def test_keypoint_definition_mutated(folder, data):
    kp = outcome(_read_definition, write(folder, "m.txt", data))
    if kp is not None:
        assert_definition(kp)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


POINT_SEEDS = {
    ".txt": [b"1 2 3\n4 5 6\n7 8 9\n", b"# x y z\n1.5,2,3\r\n4\t5\t6\n-7e1 8 9\n"],
    ".obj": [b"v 1 2 3\nv 4 5 6\nv 7 8 9\nf 1 2 3\n", b"v 1 2 3 0.5 0.5 0.5\nv 4 5 6 1 1 1\n"],
    ".npy": [_npy(np.arange(9.0).reshape(3, 3)), _npy(np.arange(12, dtype=np.float32).reshape(4, 3))],
}


@settings(FUZZ, max_examples=N_MUTATED)
@given(suffix=st.sampled_from(sorted(POINT_SEEDS)), data=st.data())
def test_keypoint_points_mutated(folder, suffix, data):
    raw = data.draw(st.one_of(RANDOM, inputs(POINT_SEEDS[suffix], [b"1 2", b"v 1 2", b"nan nan nan",
                                                                   b"1e30 0 0", b"{'descr': '|O'}"])))
    pts = outcome(lambda p: read_points(p, "7"), write(folder, "m" + suffix, raw))
    if pts is not None:
        assert_points(pts)


def _ljson_seed() -> bytes:
    pts = (np.arange(68 * 3, dtype=float).reshape(68, 3) / 7).tolist()
    groups = [("chin", 0, 17), ("leyebrow", 17, 22), ("reyebrow", 22, 27), ("nose", 27, 36), ("leye", 36, 42),
              ("reye", 42, 48), ("mouth", 48, 68)]
    labels = [{"label": name, "mask": list(range(a, b))} for name, a, b in groups]
    return json.dumps({"version": 2, "labels": labels, "landmarks": {"points": pts}}).encode()


@settings(FUZZ, max_examples=N_MUTATED)
@given(data=st.one_of(RANDOM, inputs([_ljson_seed()], [b'"mask": [1e400]', b"null", b'{"groups": 5}'])))
def test_ljson_mutated(folder, data):
    pts = outcome(lambda p: read_ljson(p, "7"), write(folder, "m.ljson", data))
    if pts is not None:
        assert_points(pts, 68)


# ------------------------------------------------------------------------------ metrical scales

@settings(FUZZ, max_examples=N_MUTATED)
@given(data=st.one_of(RANDOM, inputs([b"8.754\n8.516\n9.42\n", b"\xef\xbb\xbf10\r\n\r\n7.5\r\n",
                                      b"8.754063999999999623e+00\n"], [b"", b"1 2", b"-1", b"0", b"nan", b"abc"])))
def test_scales(folder, data):
    path = folder / "metrical_scale.txt"
    with alarm():
        try:
            scales = parse_scales(data, path)
        except InputError as exc:
            assert str(exc).strip() and "\n" not in str(exc) and str(path) in str(exc)
            return
        for k in range(0, len(scales) + 2):
            try:
                value = scales.of(k, str(k))
            except InputError as exc:
                msg = str(exc)
                assert msg.startswith(f"subject {k}: ") and str(path) in msg and "\n" not in msg
                continue
            assert 1 <= k <= len(scales)
            assert isinstance(value, float) and math.isfinite(value) and 0 < value <= MAX_MM_PER_UNIT


# ----------------------------------------------------------------------------- masks folders

def _masks() -> TemplateMasks:
    return TemplateMasks({"nose": np.array([0, 1]), "mouth": np.array([1, 2]), "forehead": np.array([2, 3, 4]),
                           "cheek": np.array([0, 5])},
                          {"eyeballs": np.array([], dtype=np.int64), "nostrils": np.array([1]),
                           "mouth_cavity": np.array([2])}, n_vertices=N_VERTICES)


@pytest.fixture(scope="module")
def masks_seed(tmp_path_factory) -> dict[str, bytes]:
    d = tmp_path_factory.mktemp("masks_seed")
    save_template_masks(_masks(), d)
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@settings(FUZZ, max_examples=N_MUTATED)
@given(data=st.data())
def test_masks_folder_mutated(folder, masks_seed, data):
    d = folder / "template_masks"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    files = dict(masks_seed)
    names = sorted(files)
    for name in data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=3, unique=True)):
        action = data.draw(st.sampled_from(["mutate", "mutate", "mutate", "delete", "random"]))
        if action == "delete":
            del files[name]
        elif action == "random":
            files[name] = data.draw(RANDOM)
        else:
            files[name] = data.draw(inputs([files[name]], [b"99", b"-1", b"1.5", b'"../x.txt"', b'"n_vertices": 5,']))
    for name, raw in files.items():
        (d / name).write_bytes(raw)
    with alarm():
        try:
            masks = load_template_masks(d, n_vertices=N_VERTICES)
        except InputError as exc:
            msg = str(exc)
            assert msg.strip() and "\n" not in msg and str(d) in msg, msg
            return
    assert {"nose", "mouth", "forehead", "cheek"} <= set(masks.regions)
    for idx in [*masks.regions.values(), *masks.cavities.values()]:
        assert idx.dtype == np.int64 and idx.ndim == 1
        assert idx.size == 0 or (idx.min() >= 0 and idx.max() < N_VERTICES)
    assert all(idx.size for idx in masks.regions.values())


# --------------------------------------------------------------------------------- render TOML

CONFIG_DIR = Path(__file__).resolve().parents[1] / "render_configs"


def _numbers_of(cfg: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _numbers_of(v, key + ".")
        elif isinstance(v, list):
            out += [(f"{key}[{i}]", x) for i, x in enumerate(v) if isinstance(x, (int, float))]
            out += [p for i, x in enumerate(v) if isinstance(x, dict) for p in _numbers_of(x, f"{key}[{i}].")]
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((key, v))
    return out


TOML_LINES = [b"fx = nan", b"cx = inf", b"samples = -4", b'forward = ["a", "b", "c"]', b"width = 1e400",
              b"fill = 0", b"[camera]", b"extends = \"realy.toml\"", b"extends = \"m.toml\"", b"up = [0, 0, 0]",
              b"width = 99999999999999999999", b"mm_per_unit = -10", b"seed = 1.5", b"[[light_presets.x.lights]]"]


@settings(FUZZ, max_examples=N_MUTATED)
@given(data=st.one_of(RANDOM, inputs([(CONFIG_DIR / "realy.toml").read_bytes()], TOML_LINES)))
def test_render_config_mutated(folder, data):
    """Hardened by the render-config work of issue 13: every numeric key finite, typed and in range."""
    from realy_build.render_config import load_config

    cfg = outcome(load_config, write(folder, "m.toml", data), named=folder)  # or the file it extends
    if cfg is None:
        return
    assert isinstance(cfg, dict)
    for key, value in _numbers_of(cfg):
        assert math.isfinite(value), f"{key} = {value!r} was accepted"
    cam = cfg["camera"]
    assert cam["fx"] > 0 and cam["fy"] > 0 and cfg["image"]["width"] > 0 and cfg["image"]["height"] > 0
    for key in ("forward", "up"):
        assert len(cam[key]) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in cam[key])
        assert any(cam[key])


# ------------------------------------------------------------------------- the seeds themselves

def test_seeds_are_valid_files(folder, masks_seed):
    """Every mutated example starts from a file that reads: the properties see both outcomes."""
    for i, seed in enumerate(OBJ_SEEDS):
        assert_mesh(read_obj(write(folder, f"seed{i}.obj", seed), allow_degenerate=False))
    for i, seed in enumerate(_ply_seeds()):
        m = read_ply(write(folder, f"seed{i}.ply", seed))
        assert_mesh(m)
        assert m.n_faces == (3 if i == 0 else 2)
    for i, seed in enumerate(DEFINITION_SEEDS):
        assert_definition(_read_definition(write(folder, f"seed{i}.txt", seed)))
    for suffix, seeds in POINT_SEEDS.items():
        for i, seed in enumerate(seeds):
            assert_points(read_points(write(folder, f"seed{i}{suffix}", seed)))
    assert_points(read_ljson(write(folder, "seed.ljson", _ljson_seed())), 68)
    d = folder / "seed_masks"
    d.mkdir()
    for name, raw in masks_seed.items():
        (d / name).write_bytes(raw)
    assert load_template_masks(d, n_vertices=N_VERTICES).regions["forehead"].tolist() == [2, 3, 4]
    from realy_build.render_config import load_config

    assert load_config(write(folder, "seed.toml", (CONFIG_DIR / "realy.toml").read_bytes()))["camera"]["fx"] > 0
