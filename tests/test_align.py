"""Scan alignment (realy_build/align.py) and the landmark detectors (realy_build/landmarks.py).

The accuracy tests use the real textured head scan of menpo3d (james, millimetres, with 68
ground-truth 3D landmarks) and menpo3d's template, rendered with real Blender (the bpy wheel) and
detected with the real detectors and their bundled weights. Geometry-only parts run without them.

Figures: james' ground-truth landmarks, mapped through (the applied transform, then the recovered
one), land in the template's frame; their spread across runs and their distance to a plain
similarity fit of the same landmarks to the template's 68 are converted to james' millimetres
with that fit's scale.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from realy_build import align as A
from realy_build.core.camera import intrinsics, look_at
from realy_build.core.errors import InputError
from realy_build.core.face import mm_per_unit_from_keypoints
from realy_build.core.geometry import SurfaceQuery
from realy_build.core.mesh import Mesh
from realy_build.core.obj import read_obj, write_obj
from realy_build.core.transforms import Similarity, random_pose, random_rotation, rotation_angle_deg, umeyama


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


needs_bpy = pytest.mark.skipif(not _have("bpy"), reason="needs the bpy wheel (pip install bpy==5.0.1)")
needs_mediapipe = pytest.mark.skipif(not _have("mediapipe"), reason="needs mediapipe==0.10.21 (scripts/setup.sh)")
needs_dlib = pytest.mark.skipif(not (_have("dlib") and _have("face_recognition_models")),
                                reason="needs dlib-bin and face-recognition-models")


# ------------------------------------------------------------------------------------ fixtures

@pytest.fixture(scope="module")
def template(menpo_dir):
    from realy_build.data import load_template

    return load_template(str(menpo_dir / "template.ply"), keypoints=menpo_dir / "template.ljson")


@pytest.fixture(scope="module")
def james(menpo_dir):
    from realy_build.core.keypoints import read_ljson

    return read_obj(menpo_dir / "james.obj"), read_ljson(menpo_dir / "james.ljson")


@pytest.fixture(scope="module")
def reference(james, template):
    """The plain similarity fit of james' 68 ground-truth landmarks to the template's 68."""
    return umeyama(james[1], template.keypoints[:68], with_scale=True)


def _pose_study_module():
    """benchmarks/align_pose_study.py: the pose studies (20 poses there, the first few here)."""
    import importlib.util
    import sys

    name = "realy_align_pose_study"
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[1] / "benchmarks" / "align_pose_study.py"
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


@pytest.fixture(scope="module")
def mp_session():
    """One MediaPipe detector and one Blender preview scene for this module's alignments."""
    with A.AlignSession(A.AlignSettings()) as session:
        yield session


def _pose_study(menpo_dir, james, template, reference, tmp_path, n: int, settings: A.AlignSettings, seed: int,
                session: A.AlignSession | None = None):
    """Align ``n`` randomly posed copies of james (those of the benchmark's study with this seed, in
    one shared session); returns the summary (spread, agreement with the reference) and per-run figures."""
    ps = _pose_study_module()
    inputs = ps.Inputs(menpo_dir, template, james[1], reference)
    return ps.pose_study(inputs, tmp_path, n, settings, seed, session=session)


# ------------------------------------------------------------------------------ no rendering

def test_robust_similarity_recovers_a_transform_despite_outliers():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(200, 3)) * 50
    T = Similarity(1.7, random_rotation(rng), rng.normal(size=3) * 100)
    dst = T.apply(src) + rng.normal(size=src.shape) * 0.1
    bad = rng.choice(200, 40, replace=False)
    dst[bad] += rng.normal(size=(40, 3)) * 80  # 20 % gross outliers
    fit = A.robust_similarity(src, dst, np.ones(200, bool), k=3.0)
    assert abs(fit.transform.scale / T.scale - 1) < 2e-3
    assert rotation_angle_deg(fit.transform.R @ T.R.T) < 0.05
    assert not fit.inliers[bad].any() or fit.inliers[bad].mean() < 0.1
    assert fit.inliers.sum() >= 155
    plain = umeyama(src, dst)
    assert rotation_angle_deg(plain.R @ T.R.T) > 5 * rotation_angle_deg(fit.transform.R @ T.R.T)


def test_robust_similarity_is_reflection_safe():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(30, 3))
    fit = A.robust_similarity(src, src * np.array([-1.0, 1.0, 1.0]), np.ones(30, bool))
    assert np.linalg.det(fit.transform.R) == pytest.approx(1.0)


def test_camera_in_scan_sees_the_scan_as_the_template_camera_sees_it_aligned():
    rng = np.random.default_rng(5)
    K = intrinsics(1250.0, 1250.0, 255.5, 255.5)
    tcam = look_at(K, 512, 512, np.array([0.0, 0.0, 900.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    T = random_pose(rng)  # scan -> template
    x = rng.normal(size=(50, 3)) * 40
    scan_pts = T.inverse().apply(x)
    uv_t, z_t = tcam.project(x)
    uv_s, z_s = A.camera_in_scan(tcam, T).project(scan_pts)
    np.testing.assert_allclose(uv_s, uv_t, atol=1e-8)
    np.testing.assert_allclose(z_s * T.scale, z_t, rtol=1e-10)


def test_lift_hits_the_surface_and_falls_back_off_the_silhouette():
    # a 200 x 200 square at z = 0, seen from z = 500
    v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    K = intrinsics(500.0, 500.0, 255.5, 255.5)
    cam = look_at(K, 512, 512, np.array([10.0, -5.0, 500.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]))
    truth = np.array([[20.0, 30.0, 0.0], [-70.0, 55.0, 0.0], [99.0, -99.0, 0.0]])
    uv, _ = cam.project(truth)
    outside = np.array([[150.0, 0.0, 0.0]])  # beyond the square's right edge
    uv_out, _ = cam.project(outside)
    lifted = A.lift(cam, np.vstack([uv, uv_out]), SurfaceQuery(v, f))
    np.testing.assert_allclose(lifted.points[:3], truth, atol=1e-6)
    assert lifted.hit.tolist() == [True, True, True, False]
    assert lifted.points[3, 0] == pytest.approx(100.0, abs=1e-6)  # the nearest surface point, on the edge
    np.testing.assert_allclose(lifted.bary.sum(axis=1), 1.0, atol=1e-9)


def test_candidate_views_cover_every_orientation():
    """Whatever the scan's pose, one of the 24 candidate cameras looks at the face within 55 degrees
    with the image's up within 45 degrees of the face's up (the set turns with the principal axes)."""
    rng = np.random.default_rng(6)
    base = rng.normal(size=(4000, 3)) * np.array([60.0, 90.0, 75.0])  # an anisotropic blob: distinct axes
    face_dir, face_up = np.array([0.3, -0.2, 0.93]), np.array([0.1, 0.97, 0.2])
    face_dir /= np.linalg.norm(face_dir)
    face_up -= face_dir * (face_up @ face_dir)
    face_up /= np.linalg.norm(face_up)
    worst = 0.0
    for _ in range(30):
        R = random_rotation(rng)
        cams = A.candidate_cameras(base @ R.T, A.AlignSettings())
        assert len(cams) == 24
        fd, fu = R @ face_dir, R @ face_up
        best = 180.0
        for c in cams:
            view = -c.R[2]  # from the scan towards the camera
            up = -c.R[1]
            a = np.degrees(np.arccos(np.clip(view @ fd, -1, 1)))
            b = np.degrees(np.arccos(np.clip(up @ fu, -1, 1)))
            if b <= 45.0 + 1e-6:
                best = min(best, a)
        worst = max(worst, best)
    print(f"candidate views: worst viewing angle from the face over 30 poses {worst:.1f} deg")
    assert worst <= 55.0


def test_bad_input_is_refused_before_anything_is_rendered(tmp_path, template):
    ok_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    cases = {
        "empty": (Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), "empty"),
        "nan": (Mesh(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]])), "non-finite"),
        "untextured": (Mesh(ok_v, np.array([[0, 1, 2]])), "no texture"),
    }
    for name, (mesh, words) in cases.items():
        with pytest.raises(InputError) as err:
            A.align_scan(mesh, tmp_path / f"{name}.obj", template, A.AlignSettings(), subject=name)
        assert words in err.value.line() and name in err.value.line()


def test_cli_refuses_bad_input_with_one_line_and_writes_nothing(tmp_path, menpo_dir):
    from realy_build.cli import main

    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    lm = tmp_path / "five.txt"
    lm.write_text("\n".join("1 2 3" for _ in range(5)))
    shutil.copyfile(menpo_dir / "james.obj", tmp_path / "james.obj")
    for f in ("james.obj.mtl", "james.jpg"):
        shutil.copyfile(menpo_dir / f, tmp_path / f)
    (tmp_path / "nouv.obj").write_text("mtllib james.obj.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    runs = [(["--scan", str(tmp_path / "flat.obj")], "no texture"),
            (["--scan", str(tmp_path / "nouv.obj")], "no UV coordinates"),
            (["--scan", str(tmp_path / "nan.obj")], "NaN"),
            (["--scan", str(tmp_path / "empty.obj")], "empty"),
            (["--scan", str(tmp_path / "james.obj"), "--init-landmarks", str(lm)], "wrong landmark count")]
    for extra, words in runs:
        out = tmp_path / "out"
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["align", *extra, "--template", str(menpo_dir / "template.ply"),
                         "--template-keypoints", str(menpo_dir / "template.ljson"), "--out", str(out), "--quiet"])
        lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("realy-build align")]
        assert code == 1, err.getvalue()
        assert len(lines) == 1 and "FAILED" in lines[0] and words in lines[0], err.getvalue()
        assert Path(extra[1]).stem in lines[0]
        assert not out.exists() or not any(out.iterdir())


def test_a_missing_detector_says_what_to_install(monkeypatch):
    import sys

    from realy_build.landmarks import DetectorUnavailable, get_detector

    for name, module, words in (("mediapipe", "mediapipe", "mediapipe==0.10.21"), ("dlib", "dlib", "dlib-bin")):
        monkeypatch.setitem(sys.modules, module, None)  # import fails as if not installed
        with pytest.raises(DetectorUnavailable) as err:
            get_detector(name)
        assert "pip install" in str(err.value) and words in str(err.value)
    with pytest.raises(ValueError):
        get_detector("facexlib")


# ---------------------------------------------------------------------------------- detectors

def _frontal_james(james, template, reference, size=512, shaded=False):
    """James rendered by the alignment's frontal camera under the reference fit."""
    from realy_build.rendering.scene import PreviewScene

    mesh, gt = james
    settings = A.AlignSettings(resolution=size)
    tcam = A.template_camera(template.keypoints, settings)
    cam = A.camera_in_scan(tcam.camera, reference)
    with PreviewScene(mesh, Path(mesh.path), A._render_cfg(settings, size), shaded=shaded) as scene:
        image = scene.render(cam)
    return image, cam


@needs_bpy
@needs_dlib
@pytest.mark.slow
def test_dlib_finds_james_landmarks_on_a_real_render(james, template, reference):
    from realy_build.landmarks import get_detector

    image, cam = _frontal_james(james, template, reference)
    det = get_detector("dlib")
    found = det.detect(image)
    assert found is not None and found.n == 68
    truth, _ = cam.project(james[1])
    inner = slice(17, 68)
    iod = np.linalg.norm(truth[45] - truth[36])
    nme = float(np.mean(np.linalg.norm(found.points[inner] - truth[inner], axis=1)) / iod)
    print(f"dlib on james' frontal render: inner-point NME {nme:.3f} (inter-ocular), score {found.score:.2f}")
    assert nme < 0.12
    assert found.score > 0.0


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_mediapipe_calibration_puts_its_points_where_the_template_keypoints_are(template, tmp_path):
    """MediaPipe's outer eye corners (33, 263) and mouth corners (61, 291) land on the template within
    a few millimetres of the template's iBUG keypoints 36, 45, 48, 54. (Not the nose tip: menpo3d's
    template puts its iBUG 30 about 20 mm up the nose from the tip, where MediaPipe's point 1 is.)"""
    from realy_build.landmarks import get_detector

    det = get_detector("mediapipe")
    kdef, source = A.calibrate(template, det, A.AlignSettings(), cache_dir=tmp_path)
    pts = kdef.evaluate(template.mesh.vertices, template.mesh.faces)
    mm = template.mm_per_unit or mm_per_unit_from_keypoints(template.keypoints)  # REALY's normalised units
    pairs = {33: 36, 263: 45, 61: 48, 291: 54}
    errs = {m: float(np.linalg.norm(pts[m] - template.keypoints[i]) * mm) for m, i in pairs.items()}
    print("mediapipe calibration vs template keypoints (mm): " + ", ".join(f"{m}->{pairs[m]} {e:.1f}"
                                                                           for m, e in errs.items()))
    assert max(errs.values()) < 5.0
    assert len(kdef) == 478
    cached = list((tmp_path / "calibration").glob("mediapipe-*.json"))
    assert len(cached) == 1
    again, source2 = A.calibrate(template, det, A.AlignSettings(), cache_dir=tmp_path)
    assert source2.startswith("calibration ") and np.array_equal(again.triangles, kdef.triangles)
    # the same file is what the later tests would make in the run's cache (tests/conftest.py): given
    # to them, which saves them the calibration's renders (~8 s)
    from realy_build.data import cache_root

    shared = cache_root(None) / "calibration" / cached[0].name
    if not shared.exists():
        shared.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cached[0], shared)


# -------------------------------------------------------------------------------- accuracy

def _check_pose_study(label: str, summary: dict, min_converged: int) -> None:
    """Print the figures, then the issue's limits: pose invariance (median spread <= 1.5 mm, max
    <= 3 mm, rotations within 1 degree of each other), agreement with the plain landmark fit
    (<= 5 mm, <= 5 degrees), and how many runs converged (failures say why): the limits of
    benchmarks/align_pose_study.py (``limit_failures``), which runs the full studies."""
    ps = _pose_study_module()
    ps.report(label, summary)
    bad = ps.limit_failures(summary, min_converged)
    assert not bad, f"{label}: {'; '.join(bad)}"


# The studies of benchmarks/align_pose_study.py (20, 20 and 5 poses; BENCHMARKS.md) on their first
# first 3 poses (~10 s each), with the same limits (the share of runs that must converge: 19 of 20 -> all
# of 3). The studies' other poses are in the benchmark only (the suite must run in <= 10 min, issue 12).
POSES_IN_TESTS = {"textured": 3, "shaded": 3, "dlib": 3}


def _run_study(name, menpo_dir, james, template, reference, tmp_path, session=None):
    st = _pose_study_module().STUDIES[name]
    n = POSES_IN_TESTS[name]
    summary, _ = _pose_study(menpo_dir, james, template, reference, tmp_path, n, st.align_settings(), st.seed,
                             session)
    _check_pose_study(f"{st.label}, {n} of the benchmark's {st.poses} random poses", summary, st.min_converged(n))


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_init_landmarks_start_reaches_the_same_alignment(menpo_dir, james, template, reference, tmp_path, mp_session):
    """Starting from the scan's own (here: ground-truth) landmarks instead of the automatic start."""
    _, gt = james
    T_app = random_pose(np.random.default_rng(30))
    path = A.write_posed_copy(menpo_dir / "james.obj", T_app, tmp_path / "posed" / "james.obj")
    auto = A.align_scan(read_obj(path), path, template, A.AlignSettings(), session=mp_session)
    given = A.align_scan(read_obj(path), path, template, A.AlignSettings(), init_landmarks=T_app.apply(gt),
                         session=mp_session)
    assert given.start["kind"] == "landmarks" and auto.start["kind"] == "automatic"
    assert given.renders < auto.renders  # no candidate views
    a, b = auto.transform.compose(T_app), given.transform.compose(T_app)
    d = np.linalg.norm(a.apply(gt) - b.apply(gt), axis=1) / reference.scale
    print(f"init landmarks vs automatic start: landmark distance median {np.median(d):.2f} mm, max {d.max():.2f} mm,"
          f" rotation {rotation_angle_deg(a.R @ b.R.T):.2f} deg; renders {given.renders} vs {auto.renders}")
    assert np.median(d) <= 1.5 and d.max() <= 3.0


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_synthetic_subjects_recover_their_known_transform(tmp_path, mp_session):
    """Subjects of the foundation generator (menpo3d template, face-only scans without texture,
    hence shaded): scan_raw.obj = raw(scan.obj) with raw known; the recovered transform composed
    with raw should be the identity up to the subject's shape difference from the template."""
    from realy_build.data import load_template_inputs
    from realy_build.synth import SynthOptions, generate_benchmark

    try:
        inputs = load_template_inputs("menpo3d", None, None, None)
    except Exception as exc:  # pragma: no cover - offline
        pytest.skip(f"menpo3d data unavailable ({exc})")
    mesh = inputs.mesh  # the micrometres in REALY's normalised space
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        truths = generate_benchmark(mesh, inputs.keypoint_def, inputs.masks, tmp_path / "bench", 3, 7,
                                    SynthOptions(density=1, mm_per_unit=inputs.known_mm_per_unit),
                                    template_name="menpo3d", progress=False)
    tpl = inputs.template
    rows = []
    for t in truths:
        gt_dir = tmp_path / "bench" / "ground_truth" / t.subject_id
        info = json.loads((gt_dir / "transform.json").read_text())
        raw = Similarity(info["s"], np.array(info["R"]), np.array(info["t"]))
        ms = info["mm_per_unit"]
        res = A.align_scan(read_obj(gt_dir / "scan_raw.obj"), gt_dir / "scan_raw.obj", tpl,
                           A.AlignSettings(shaded=True, scan_mm_per_unit=ms / raw.scale), subject=t.subject_id,
                           session=mp_session)
        C = res.transform.compose(raw)  # aligned (truth) -> template frame: should be ~identity
        kp = inputs.keypoint_def.evaluate(read_obj(gt_dir / "retopo.obj").vertices, mesh.faces)
        d = np.linalg.norm(C.apply(kp) - kp, axis=1) * ms
        rows.append((t.subject_id, float(np.median(d)), rotation_angle_deg(C.R), abs(C.scale - 1),
                     abs(res.mm_per_unit / ms - 1)))
        print(f"synthetic {t.subject_id}: keypoints moved median {np.median(d):.2f} mm, "
              f"rotation {rows[-1][2]:.2f} deg, scale off {rows[-1][3]:.4f}, metrical scale off {rows[-1][4]:.4f}, "
              f"{len(res.iterations)} iterations")
    for _, dmed, rot, ds, dms in rows:
        assert dmed <= 5.0 and rot <= 5.0 and ds <= 0.05 and dms <= 0.05


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_cli_writes_the_contract_and_leaves_the_input_alone(menpo_dir, tmp_path):
    from realy_build.cli import main

    path = A.write_posed_copy(menpo_dir / "james.obj", random_pose(np.random.default_rng(31)),
                              tmp_path / "in" / "james.obj")
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in path.parent.iterdir()}
    bad = tmp_path / "in" / "flat.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    before[bad.name] = hashlib.sha256(bad.read_bytes()).hexdigest()
    out = tmp_path / "out"
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        code = main(["align", "--scan", str(bad), str(path), "--template", str(menpo_dir / "template.ply"),
                     "--template-keypoints", str(menpo_dir / "template.ljson"), "--out", str(out), "--quiet"])
    assert code == 1  # one of the two failed ...
    assert "FAILED" in err.getvalue() and "flat" in err.getvalue()
    assert "1 of 2 aligned; failed: flat" in std.getvalue()
    assert not (out / "flat").exists()
    sub = out / "james"  # ... the other went on
    doc = json.loads((sub / "alignment.json").read_text())
    T = Similarity(doc["scale"], np.array(doc["R"]), np.array(doc["t"]))
    src = read_obj(path)
    aligned = read_obj(sub / "aligned.obj")
    np.testing.assert_allclose(aligned.vertices, T.apply(src.vertices), atol=1e-5 * np.abs(aligned.vertices).max())
    assert aligned.face_uv is not None and (sub / aligned.mtllib).is_file() and (sub / "james.jpg").is_file()
    assert doc["mm_per_unit"] == pytest.approx(1.0 / doc["scale"])
    assert len(doc["landmarks_2d"]) == len(doc["landmarks_3d_scan"]) == 478
    assert doc["converged"] and len(doc["iterations"]) >= 2
    assert all("median_residual_mm" in it for it in doc["iterations"])
    from realy_build.core import png

    img = png.read_png(sub / "frontal.png")
    assert img.shape == (512, 512, 3) and img.max() > 100
    assert not [p for p in sub.iterdir() if p.name.startswith(".")]
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in path.parent.iterdir()}
    assert after == before


@needs_bpy
@needs_mediapipe
@pytest.mark.slow
def test_no_face_from_any_orientation_fails_clearly(tmp_path, template, mp_session):
    """A box: no candidate view shows a face, all 72 are tried. An egg: MediaPipe's detector scores
    a candidate view 0.66 (faces: 0.77+), so the loop starts, but its frontal render is refused."""
    import trimesh

    shapes = {"box": trimesh.creation.box((150.0, 200.0, 170.0)),
              "egg": trimesh.creation.icosphere(subdivisions=4, radius=100.0)}
    lines = {}
    for name, tm in shapes.items():
        v = np.asarray(tm.vertices) * (np.array([0.8, 1.0, 0.9]) if name == "egg" else 1.0)
        write_obj(tmp_path / f"{name}.obj", Mesh(v, np.asarray(tm.faces, np.int64)))
        with pytest.raises(A.AlignmentError) as err:
            A.align_scan(read_obj(tmp_path / f"{name}.obj"), tmp_path / f"{name}.obj", template,
                         A.AlignSettings(shaded=True), subject=name, session=mp_session)
        lines[name] = err.value.line()
        print(f"no face ({name}):", lines[name])
    assert "no face found by mediapipe from any of 72 candidate orientations" in lines["box"] and "box" in lines["box"]
    assert "frontal render" in lines["egg"] and "egg" in lines["egg"]


@pytest.mark.slow
def test_shaded_alignment_of_an_obj_whose_material_is_missing(tmp_path):
    """REALY's FLAME.obj names a template.mtl it does not ship: --shaded never reads the material,
    so the alignment goes on and aligned.obj has no material line (it used to fail on copying it)."""
    import os

    from realy_build.cli import main as build_main
    from realy_build.core.keypoints import format_points, read_keypoint_definition

    data = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "realy_data"
    if not (data / "FLAME.obj").is_file():
        if os.environ.get("REALY_REQUIRE_DATA") == "1":
            pytest.fail(f"anchor data missing: {data}")
        pytest.skip("REALY anchor data not present")
    if not (_have("bpy") and _have("mediapipe")):
        pytest.skip("needs bpy and mediapipe")
    mesh = read_obj(data / "FLAME.obj")
    assert mesh.mtllib == "template.mtl" and not (data / "template.mtl").exists()
    kp = read_keypoint_definition(data / "FLAME.txt", mesh.faces).evaluate(mesh.vertices, mesh.faces)
    (tmp_path / "init.txt").write_text(format_points(kp))
    out = tmp_path / "out"
    assert build_main(["align", "--scan", str(data / "FLAME.obj"), "--shaded", "--template", "hifi3d",
                       "--realy-data", str(data), "--init-landmarks", str(tmp_path / "init.txt"), "--out", str(out),
                       "--quiet"]) == 0
    text = (out / "aligned.obj").read_text()
    assert "mtllib" not in text and not (out / "aligned.mtl").exists()
    doc = json.loads((out / "alignment.json").read_text())
    assert doc["converged"] and 0.5 < doc["scale"] < 2.0
