"""``realy-eval keypoints``: REALY's 85 keypoints and a face mask for any topology.

The slow tests run the real command (Blender renders, MediaPipe, the wrap) on REALY's FLAME
template as it is shipped and on HIFI3D itself, and read what it writes with the official
format's rules (``json`` rows, the fan split of the OBJ's faces in file order, REALY's weight
convention) -- code written here independently of the suite's readers. The fast ones cover the
mesh checks and the bad-input paths.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from realy_build.core.errors import InputError
from realy_build.core.mesh import Mesh
from realy_build.template_keypoints import EVALUATED, format_face_mask, mesh_problems, write_outputs

ROOT = Path(__file__).resolve().parents[1]
REALY_DATA = ROOT.parent / "shared" / "anchors" / "realy_data"


def _need_data():
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        if os.environ.get("REALY_REQUIRE_DATA") == "1":
            pytest.fail(f"anchor data missing: {REALY_DATA}")
        pytest.skip("REALY anchor data not present")


def _need_pipeline():
    """The real command: the anchors, Blender (bpy) and MediaPipe."""
    _need_data()
    pytest.importorskip("bpy")
    pytest.importorskip("mediapipe")


def _run(argv) -> int:
    from realy_build.cli import realy_eval

    try:
        return realy_eval(["keypoints", *map(str, argv)])
    except SystemExit as exc:  # argparse: --help, or an unusable argument
        return exc.code


def _obj_fan(obj: Path) -> tuple[np.ndarray, np.ndarray]:
    """An OBJ's vertices and triangles as REALY's files count them (anchors/README.md): every
    ``f`` line in file order, a polygon (0, 1, ..., k) split into (0, 1, 2), (0, 2, 3), ..."""
    verts, tris = [], []
    for line in obj.read_text().splitlines():
        parts = line.split()
        if parts[:1] == ["v"]:
            verts.append([float(x) for x in parts[1:4]])
        elif parts[:1] == ["f"]:
            idx = [int(p.split("/")[0]) - 1 for p in parts[1:]]
            tris += [(idx[0], idx[i], idx[i + 1]) for i in range(1, len(idx) - 1)]
    return np.array(verts), np.array(tris)


def official_points(obj: Path, txt: Path) -> np.ndarray:
    """REALY's reading of a keypoint file, written out here: ``json`` rows ``[t, b1, b2]`` of
    integer triangles on the fan-split faces, point = b1*v0 + b2*v1 + (1-b1-b2)*v2."""
    verts, tris = _obj_fan(obj)
    rows = json.loads(txt.read_text())
    assert isinstance(rows, list) and all(len(r) == 3 for r in rows)
    assert all(isinstance(r[0], int) and all(isinstance(x, (int, float)) for x in r[1:]) for r in rows)
    t = np.array([r[0] for r in rows])
    b = np.array([[r[1], r[2]] for r in rows])
    assert t.min() >= 0 and t.max() < len(tris)
    assert (b >= 0).all() and (b.sum(1) <= 1 + 1e-12).all()
    corners = verts[tris[t]]
    return b[:, :1] * corners[:, 0] + b[:, 1:] * corners[:, 1] + (1 - b.sum(1, keepdims=True)) * corners[:, 2]


def official_mask(path: Path, n_vertices: int) -> np.ndarray:
    """REALY's --template_mask rule: 0/1 per vertex, comma-separated."""
    values = [int(v) for v in path.read_text().strip().split(",")]
    assert len(values) == n_vertices and set(values) <= {0, 1}
    return np.array(values)


# ------------------------------------------------------------------------------ the real command


@pytest.fixture(scope="module")
def flame_run(tmp_path_factory):
    _need_pipeline()
    out = tmp_path_factory.mktemp("kp_flame")
    files = {k: out / f"FLAME{s}" for k, s in (("txt", ".txt"), ("mask", "_mask.txt"), ("png", ".png"),
                                               ("json", ".json"))}
    code = _run(["--template", REALY_DATA / "FLAME.obj", "--template_dir", REALY_DATA, "--out", files["txt"],
                 "--face-mask", files["mask"], "--plot", files["png"], "--report", files["json"], "--quiet"])
    return SimpleNamespace(code=code, out=out, **files)


@pytest.mark.slow
def test_flame_as_shipped_gets_keypoints_near_the_official_ones(flame_run):
    """FLAME.obj as REALY ships it (its MTL is missing, three pieces): the written file reads with
    the official rules and lands near REALY's own FLAME.txt (mm by the 90 mm eye-corner rule)."""
    assert flame_run.code == 0
    auto = official_points(REALY_DATA / "FLAME.obj", flame_run.txt)
    ref = official_points(REALY_DATA / "FLAME.obj", REALY_DATA / "FLAME.txt")
    assert auto.shape == (85, 3)
    mm = 90.0 / np.linalg.norm(ref[36] - ref[45])
    d = np.linalg.norm(auto - ref, axis=1)[list(EVALUATED)] * mm
    # measured: median 2.0 mm, max 8.1 (keypoints 7 and 9, where FLAME's own file places the jaw
    # 7.5 mm nearer the chin than HIFI3D's does); a wrong correspondence is tens of mm off
    assert np.median(d) < 2.6, np.median(d)
    assert np.percentile(d, 90) < 5.0
    # the gICP 7 (eye corners, nose tip, mouth corners) are the evaluation's anchor
    gicp = np.linalg.norm(auto - ref, axis=1)[[36, 39, 42, 45, 33, 48, 54]] * mm
    assert gicp.max() < 4.0, gicp


@pytest.mark.slow
def test_flame_face_mask_report_and_figure(flame_run):
    from realy_build.core.obj import read_obj
    from realy_eval.pipeline import load_topology

    assert flame_run.code == 0
    mesh = read_obj(REALY_DATA / "FLAME.obj")
    mask = official_mask(flame_run.mask, mesh.n_vertices)
    ref = official_points(REALY_DATA / "FLAME.obj", REALY_DATA / "FLAME.txt")
    # the face is in, the back of the head and the eyeballs (separate pieces) are out
    from realy_build.core.geometry import connected_components

    _, labels = connected_components(mesh.faces, mesh.n_vertices)
    big = np.bincount(labels).argmax()
    assert mask[labels != big].sum() == 0
    nose = np.linalg.norm(mesh.vertices - ref[30], axis=1).argmin()
    chin = np.linalg.norm(mesh.vertices - ref[8], axis=1).argmin()
    assert mask[nose] == 1 and mask[chin] == 1
    behind = mesh.vertices[:, 2] < np.percentile(mesh.vertices[:, 2], 20)  # FLAME faces +z
    assert mask[behind].sum() == 0
    assert 0.15 < mask.mean() < 0.6
    # the suite's evaluation takes the pair as a topology with a template mask
    data = flame_run.out / "data"
    data.mkdir(exist_ok=True)
    (data / "FLAME.obj").write_bytes((REALY_DATA / "FLAME.obj").read_bytes())
    (data / "FLAME.txt").write_bytes(flame_run.txt.read_bytes())
    topo = load_topology("FLAME", data, flame_run.mask)
    assert topo.mask_faces.any() and not topo.mask_faces.all()
    rep = json.loads(flame_run.json.read_text())
    assert len(rep["keypoints"]) == 85
    assert rep["wrap"]["wrap_error_mm"] < 0.2
    assert rep["face_mask"]["vertices"] == int(mask.sum())
    k = rep["keypoints"][30]
    assert k["name"] and len(k["weights"]) == 3 and abs(sum(k["weights"]) - 1) < 1e-9
    assert not any(rep["keypoints"][j]["on_silhouette"] for j in (30, 33, 36, 45, 48, 54))  # they face the view
    assert any(rep["keypoints"][j]["on_silhouette"] for j in range(0, 4))  # the jaw's ends do not
    assert set(rep["seconds"]) >= {"align", "detect", "wrap", "total"}
    from PIL import Image

    with Image.open(flame_run.png) as im:
        assert im.size[0] > 1500 and im.size[1] > 600


@pytest.fixture(scope="module")
def hifi_run(tmp_path_factory):
    """HIFI3D run as if it were a new topology, with a hole 12 mm across cut where its nose tip is."""
    _need_pipeline()
    from realy_build.core.obj import read_obj, write_obj

    out = tmp_path_factory.mktemp("kp_hifi")
    mesh = read_obj(REALY_DATA / "HIFI3D.obj")
    ref = official_points(REALY_DATA / "HIFI3D.obj", REALY_DATA / "HIFI3D.txt")
    mm = 90.0 / np.linalg.norm(ref[36] - ref[45])
    keep = np.linalg.norm(mesh.vertices[mesh.faces].mean(axis=1) - ref[30], axis=1) * mm > 6.0
    write_obj(out / "holed.obj", Mesh(mesh.vertices, mesh.faces[keep]))
    code = _run(["--template", out / "holed.obj", "--template_dir", REALY_DATA, "--out", out / "holed.txt",
                 "--report", out / "holed.json"])
    return SimpleNamespace(code=code, out=out, keep=np.flatnonzero(keep), ref=ref, mm=mm)


@pytest.mark.slow
def test_hifi3d_onto_itself_gives_back_its_own_keypoints_and_names_those_at_a_hole(hifi_run):
    """The reference topology run as if it were new: away from the hole, wrapping HIFI3D onto
    itself must give back REALY's HIFI3D.txt (to a fraction of a millimetre); the keypoint at the
    hole is carried onto its edge, and the warning and the report name it."""
    assert hifi_run.code == 0
    holed_v, holed_t = _obj_fan(hifi_run.out / "holed.obj")
    rows = json.loads((hifi_run.out / "holed.txt").read_text())
    t = np.array([r[0] for r in rows])
    b = np.array([[r[1], r[2]] for r in rows])
    corners = holed_v[holed_t[t]]
    auto = b[:, :1] * corners[:, 0] + b[:, 1:] * corners[:, 1] + (1 - b.sum(1, keepdims=True)) * corners[:, 2]
    d = np.linalg.norm(auto - hifi_run.ref, axis=1) * hifi_run.mm
    rep = json.loads((hifi_run.out / "holed.json").read_text())
    bad = set(rep["summary"]["unreliable"])
    assert 30 in bad and any("edge of a hole" in r for r in rep["keypoints"][30]["unreliable"])
    assert any("30 (" in w for w in rep["warnings"] if "may be unreliable" in w), rep["warnings"]
    assert not bad & {36, 39, 42, 45, 48, 54}  # far from the hole: not flagged
    away = np.linalg.norm(hifi_run.ref - hifi_run.ref[30], axis=1) * hifi_run.mm > 25.0  # off the holed nose
    fine = [k for k in EVALUATED if k not in bad and away[k]]
    assert len(fine) >= 40
    # measured: median 0.62 mm, max 2.9 (intact HIFI3D: 0.10 / 0.86 mm; the hole moves the alignment a
    # little); a wrong correspondence is tens of millimetres off
    assert np.median(d[fine]) < 1.0, np.median(d[fine])
    assert d[fine].max() < 4.0, d[fine].max()


# ------------------------------------------------------------------------------- fast: checks


def _grid(n=12, offset=(0.0, 0.0, 0.0)) -> Mesh:
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.c_[xs.ravel(), ys.ravel(), np.zeros(n * n)] + offset
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return Mesh(v, np.array(f))


def test_mesh_checks_name_the_problem():
    with pytest.raises(InputError, match="empty"):
        mesh_problems(Mesh(np.zeros((0, 3)), np.zeros((0, 3), int)), "x.obj", "x")
    bad = _grid()
    bad.vertices[3] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        mesh_problems(bad, "x.obj", "x")
    with pytest.raises(InputError, match="only 8 triangles"):
        mesh_problems(_grid(3), "x.obj", "x")
    flat = _grid()
    with pytest.raises(InputError, match="degenerate"):
        mesh_problems(Mesh(np.zeros_like(flat.vertices), flat.faces), "x.obj", "x")
    a, b = _grid(), _grid(5, (3.0, 0, 0))
    two = Mesh(np.r_[a.vertices, b.vertices], np.r_[a.faces, b.faces + a.n_vertices])
    piece, warnings = mesh_problems(two, "x.obj", "x")
    assert piece.sum() == a.n_faces and not piece[a.n_faces:].any()
    assert any("2 connected pieces" in w for w in warnings)
    nm = _grid()
    extra = np.array([[0, 1, nm.n_vertices]])  # a third triangle on the edge (0, 1)
    nm = Mesh(np.r_[nm.vertices, [[0.5, 0.0, 1.0]]], np.r_[nm.faces, extra, [[1, 0, nm.n_vertices]]])
    _, warnings = mesh_problems(nm, "x.obj", "x")
    assert any("non-manifold" in w for w in warnings)


def test_face_mask_format_is_one_comma_separated_line():
    text = format_face_mask(np.array([1, 0, 0, 1]))
    assert text == "1,0,0,1\n"


def test_outputs_are_all_or_nothing(tmp_path, monkeypatch):
    """A failure while writing the last output leaves none of them behind (and no temporary file)."""
    import realy_build.template_keypoints as tk
    from realy_build.core.keypoints import BarycentricKeypoints

    res = SimpleNamespace(keypoints=BarycentricKeypoints(np.array([0, 1]), np.array([[1.0, 0, 0], [0, 1.0, 0]])),
                          face_mask=np.array([1, 0, 1]), report={"a": 1})

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(tk, "plot_keypoints", broken)
    with pytest.raises(OSError):
        write_outputs(res, tmp_path / "k.txt", tmp_path / "m.txt", tmp_path / "p.png", tmp_path / "r.json")
    assert sorted(os.listdir(tmp_path)) == []
    monkeypatch.setattr(tk, "plot_keypoints", lambda result, path, title: Path(path).write_bytes(b"png"))
    written = write_outputs(res, tmp_path / "k.txt", tmp_path / "m.txt", tmp_path / "p.png", tmp_path / "r.json")
    assert len(written) == 4 and sorted(os.listdir(tmp_path)) == ["k.txt", "m.txt", "p.png", "r.json"]
    assert json.loads((tmp_path / "k.txt").read_text()) == [[0, 1.0, 0.0], [1, 0.0, 1.0]]


# ---------------------------------------------------------------------------- fast: bad input


@pytest.mark.parametrize("case", ["missing template", "out is the template", "same file twice", "no HIFI3D",
                                  "bad number", "out in a file"])
def test_bad_arguments_are_one_line_and_write_nothing(tmp_path, capsys, case):
    _need_data()
    tpl = tmp_path / "MY.obj"
    tpl.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    data = REALY_DATA
    args = {"--template": tpl, "--template_dir": data, "--out": tmp_path / "MY.txt"}
    extra = []
    if case == "missing template":
        args["--template"] = tmp_path / "nope.obj"
    elif case == "out is the template":
        args["--out"] = tpl
    elif case == "same file twice":
        extra = ["--face-mask", tmp_path / "MY.txt"]
    elif case == "no HIFI3D":
        args["--template_dir"] = tmp_path
    elif case == "bad number":
        extra = ["--mask-distance-mm", "-1"]
    elif case == "out in a file":
        args["--out"] = tpl / "MY.txt"
    before = sorted(os.listdir(tmp_path))
    argv = [x for kv in args.items() for x in kv] + extra
    assert _run(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "realy-eval keypoints" in err[0] and "Traceback" not in err[0], err
    assert sorted(os.listdir(tmp_path)) == before


def test_a_mesh_too_small_to_be_a_face_is_one_line(tmp_path, capsys):
    """A single triangle (bad input that passes the argument checks): one line naming the file."""
    _need_data()
    tpl = tmp_path / "MY.obj"
    tpl.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert _run(["--template", tpl, "--template_dir", REALY_DATA, "--out", tmp_path / "MY.txt"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MY.obj" in err[0] and "triangles" in err[0]
    assert sorted(os.listdir(tmp_path)) == ["MY.obj"]


def test_help_explains_the_command(capsys):
    assert _run(["--help"]) == 0
    out = capsys.readouterr().out
    for word in ("--template_dir", "--face-mask", "--init-landmarks", "barycentric", "Auto-place", "unreliable"):
        assert word in out


def test_no_face_found_is_exit_1_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    """When the alignment finds no face (the real search is tests/test_align.py's
    test_no_face_from_any_orientation_fails_clearly): exit 1, one line with the hint, nothing
    written."""
    _need_data()
    pytest.importorskip("mediapipe")
    import realy_build.align as align
    from realy_build.core.obj import write_obj

    def no_face(scan, path, *a, **k):
        raise align.AlignmentError("no face found by mediapipe from any of 72 candidate orientations", path, "ball")

    monkeypatch.setattr(align, "align_scan", no_face)
    write_obj(tmp_path / "ball.obj", _grid(20))
    code = _run(["--template", tmp_path / "ball.obj", "--template_dir", REALY_DATA, "--out", tmp_path / "ball.txt",
                 "--plot", tmp_path / "ball.png", "--face-mask", tmp_path / "m.txt", "--quiet"])
    assert code == 1
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if "realy-eval keypoints" in ln]
    assert len(err) == 1 and "ball" in err[0] and "crop the mesh" in err[0] and "nothing written" in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["ball.obj"]


def test_init_landmarks_of_the_wrong_count_are_one_line(tmp_path, capsys):
    """--init-landmarks is checked against HIFI3D's keypoints (68 or 85 rows) before any render."""
    _need_data()
    from realy_build.core.obj import write_obj

    write_obj(tmp_path / "MY.obj", _grid(20))
    (tmp_path / "init.txt").write_text("0 0 0\n" * 10)
    assert _run(["--template", tmp_path / "MY.obj", "--template_dir", REALY_DATA, "--out", tmp_path / "MY.txt",
                 "--init-landmarks", tmp_path / "init.txt"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "init.txt" in err[0] and "wrong landmark count" in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["MY.obj", "init.txt"]
