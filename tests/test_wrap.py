"""Wrapping the template onto scans and carrying the region masks to them, against exact ground
truth: synthetic subjects (HIFI3D template, shape variation, scans 9x denser than the template,
0.05 mm noise, scan landmarks with 0.5 mm noise), then the evaluation on the layout written.

Landmark accuracy matters for the regions: the distance term cannot see sliding along the
surface, so the landmarks (through the thin-plate pre-warp) place the template tangentially
(BENCHMARKS.md, "Wrapping")."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.errors import InputError
from realy_build.core.keypoints import read_points
from realy_build.core.layout import REGIONS
from realy_build.core.mesh import Mesh
from realy_build.core.obj import read_obj, write_obj
from realy_build.masks import NOSE_TIP, disk_radius, transfer, write_subject
from realy_build.wrap import WrapOptions, remove_spikes, thin_plate_warp, wrap

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
N_SUBJECTS = 5
LANDMARK_NOISE_MM = 0.5


def _inputs(bench: Path):
    from realy_build.data import load_template_inputs
    from realy_build.template_masks import face_part_mask

    inputs = load_template_inputs("hifi3d", None, REALY_DATA, bench / "template_masks")
    return inputs, face_part_mask(inputs.mesh, inputs.masks, inputs.mm_per_unit)


def _synth(root: Path, n: int, density: int, noise: float, seed: int, holes: int = 0) -> Path:
    from realy_build.cli import main

    args = ["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(root), "-n", str(n),
            "--seed", str(seed), "--density", str(density), "--noise-mm", str(noise), "--quiet"]
    if holes:
        args += ["--holes", str(holes)]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(args) == 0
    return root


@pytest.fixture(scope="module")
def wrapped(tmp_path_factory):
    """Five subjects wrapped and transferred; the layout written under ``layout``."""
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")
    root = tmp_path_factory.mktemp("wrap")
    bench = _synth(root / "bench", N_SUBJECTS, 3, 0.05, 21)
    inputs, facial = _inputs(bench)
    scales = np.loadtxt(bench / "metrical_scale.txt")
    rng = np.random.default_rng(0)
    layout = root / "layout"
    subjects = []
    for i in range(1, N_SUBJECTS + 1):
        sid = str(i)
        gt_dir = bench / "ground_truth" / sid
        scan = read_obj(gt_dir / "scan.obj")
        lm = read_points(bench / "REALY_HIFI3D_keypoints" / f"{sid}.obj")
        noisy = lm + rng.normal(0, LANDMARK_NOISE_MM / scales[i - 1], lm.shape)
        res = wrap(scan, inputs.mesh, inputs.keypoint_def, inputs.keypoints, noisy, facial,
                   WrapOptions(mm_per_unit=float(scales[i - 1])), subject=sid)
        kp = inputs.keypoint_def.evaluate(res.retopo.vertices, res.retopo.faces)
        tr = transfer(scan, res.retopo, inputs.masks, kp, sid)
        write_subject(layout, sid, scan, tr)
        subjects.append({"id": sid, "scan": scan, "wrap": res, "transfer": tr, "gt": read_obj(gt_dir / "retopo.obj"),
                         "regions": np.load(gt_dir / "regions.npz"), "scale": float(scales[i - 1]), "keypoints": lm})
    shutil.copy(bench / "metrical_scale.txt", layout / "metrical_scale.txt")
    return {"bench": bench, "layout": layout, "subjects": subjects, "inputs": inputs, "facial": facial}


@pytest.mark.slow
def test_wrap_error_median_within_the_papers_mean(wrapped):
    errors = [s["wrap"].report["wrap_error_mm"] for s in wrapped["subjects"]]
    facial_v = np.unique(wrapped["inputs"].mesh.faces[wrapped["facial"]])
    vertex = [float((np.linalg.norm(s["wrap"].retopo.vertices - s["gt"].vertices, axis=1)[facial_v]).mean()
                    * s["scale"]) for s in wrapped["subjects"]]
    print(f"\nwrap error mm per subject: {np.round(errors, 4).tolist()}; mean vertex error vs ground-truth S_L "
          f"(facial region) mm: {np.round(vertex, 3).tolist()}")
    assert np.median(errors) <= 0.07
    assert all(not s["wrap"].report["flagged"] for s in wrapped["subjects"])
    # surface-accurate; along the surface the vertices are placed by the landmarks
    assert max(vertex) < 0.6
    # the template keeps its topology, vertex order and UVs
    s = wrapped["subjects"][0]["wrap"].retopo
    assert np.array_equal(s.faces, wrapped["inputs"].mesh.faces) and s.uv is not None


def _ious(wrapped) -> np.ndarray:
    """(subjects, regions) IoU of the transferred regions against the ground truth."""
    ious = []
    for s in wrapped["subjects"]:
        scan, tr, gt_kp = s["scan"], s["transfer"], s["keypoints"]
        for r in REGIONS:
            gt = s["regions"][f"{r}_scan_vertices"]
            # the REALY region is cropped to the nose-tip disk (step 4): so is the ground truth
            gt = gt[np.linalg.norm(scan.vertices[gt] - gt_kp[NOSE_TIP], axis=1) <= disk_radius(gt_kp)]
            ours = tr.region_vertices[r]
            inter = np.intersect1d(gt, ours).size
            ious.append(inter / (gt.size + ours.size - inter))
    return np.array(ious).reshape(len(wrapped["subjects"]), len(REGIONS))


@pytest.mark.slow
@pytest.mark.parametrize("region", REGIONS)
def test_transferred_regions_match_the_ground_truth(wrapped, region):
    ious = _ious(wrapped)[:, REGIONS.index(region)]
    print(f"\n{region} IoU per subject: {np.round(ious, 4).tolist()}")
    assert ious.min() >= 0.95


@pytest.mark.slow
def test_keypoints_transferred_to_the_scan(wrapped):
    err = np.concatenate([np.linalg.norm(s["transfer"].keypoints - s["keypoints"], axis=1) * s["scale"]
                          for s in wrapped["subjects"]])
    on = err[err < 5.0]
    print(f"\nkeypoint transfer error mm: median {np.median(err):.3f}, mean {on.mean():.3f} over the {on.size} of "
          f"{err.size} keypoints on the scan (the rest are jaw points beyond the scan's edge)")
    assert np.median(err) < 1.0 and on.size >= 0.8 * err.size


@pytest.mark.slow
def test_layout_files_are_the_official_layout(wrapped):
    layout = wrapped["layout"]
    for s in wrapped["subjects"]:
        d = layout / "REALY_scan_region" / s["id"]
        for r in REGIONS:
            mesh = read_obj(d / f"{r}.obj")
            idx = np.loadtxt(d / f"{r}_vertices.txt", dtype=np.int64)
            assert mesh.n_vertices == idx.size and np.allclose(mesh.vertices, s["scan"].vertices[idx])
        assert read_points(layout / "REALY_HIFI3D_keypoints" / f"{s['id']}.obj").shape == (85, 3)


@pytest.mark.slow
def test_evaluation_of_s_l_on_the_written_layout(wrapped, tmp_path):
    """Evaluating S_L itself on the layout written gives < 0.1 mm per region."""
    from realy_eval.cli import main as eval_main

    layout = wrapped["layout"]
    preds = tmp_path / "pred"
    preds.mkdir()
    for s in wrapped["subjects"]:
        write_obj(preds / f"{s['id']}.obj", s["wrap"].retopo)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = eval_main(["--REALY_HIFI3D_keypoints", str(layout / "REALY_HIFI3D_keypoints"),
                          "--REALY_scan_region", str(layout / "REALY_scan_region"), "--prediction", str(preds),
                          "--template_topology", "HIFI3D", "--template_dir", str(REALY_DATA),
                          "--scale_path", str(layout / "metrical_scale.txt"), "--save", str(tmp_path / "out"),
                          "--workers", "2", "--quiet", "--no_plots", "--no_error_maps"])
    assert code == 0
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    worst = {r: max(subj["errors_mm"][r] for subj in results["subjects"]) for r in REGIONS}
    print(f"\nevaluation of S_L on the written layout, worst subject per region (mm): {worst}")
    assert max(worst.values()) < 0.1


def test_thin_plate_warp_interpolates_and_keeps_affine_maps():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    pts = rng.normal(size=(50, 3))
    A, t = np.eye(3) + 0.2 * rng.normal(size=(3, 3)), rng.normal(size=3)
    out, at_src = thin_plate_warp(src, src @ A.T + t, [pts, src])
    np.testing.assert_allclose(out, pts @ A.T + t, atol=1e-9)  # an affine map is reproduced everywhere
    bent = src + 0.1 * rng.normal(size=src.shape)
    np.testing.assert_allclose(thin_plate_warp(src, bent, [src])[0], bent, atol=1e-9)  # interpolates
    # smoothing approximates: between interpolation and the best affine map (its limit)
    H = np.c_[np.ones(len(src)), src]
    affine_residual = np.linalg.norm(H @ np.linalg.lstsq(H, bent, rcond=None)[0] - bent)
    smooth = thin_plate_warp(src, bent, [src], smoothing=1.0)[0]
    assert 1e-3 < np.linalg.norm(smooth - bent) < affine_residual


def _thin_plate_reference(src, dst, pts, smoothing):
    """The 3D thin-plate spline solved directly: f(x) = sum_j c_j |x - src_j| + a_0 + a^T x with
    (|r_ij| - smoothing I) c + P a = dst and P^T c = 0 (P = [1, src]), by numpy.linalg.solve."""
    m = len(src)
    K = np.sqrt(((src[:, None, :] - src[None, :, :]) ** 2).sum(-1)) - smoothing * np.eye(m)
    P = np.hstack([np.ones((m, 1)), src])
    system = np.block([[K, P], [P.T, np.zeros((4, 4))]])
    coef = np.linalg.solve(system, np.vstack([dst, np.zeros((4, 3))]))
    c, a = coef[:m], coef[m:]
    # the smoothing spline misses the data by smoothing * c (the normal equations, checked here)
    np.testing.assert_allclose(np.sqrt(((src[:, None] - src[None]) ** 2).sum(-1)) @ c + P @ a, dst + smoothing * c,
                               atol=1e-10)
    r = np.sqrt(((pts[:, None, :] - src[None, :, :]) ** 2).sum(-1))
    return r @ c + np.hstack([np.ones((len(pts), 1)), pts]) @ a


@pytest.mark.parametrize("smoothing", [0.0, 3e-3, 0.5])
def test_thin_plate_warp_matches_a_direct_solve(smoothing):
    """Against an independent solve of the spline's linear system, on the wrap's kind of input (85
    keypoints in a unit-size box, the default smoothing among others): a different kernel, sign
    or scale of the smoothing, or a missing affine part would all show."""
    rng = np.random.default_rng(11)
    src = rng.uniform(-0.3, 0.3, size=(85, 3))
    dst = src @ (np.eye(3) + 0.05 * rng.normal(size=(3, 3))).T + 0.02 * rng.normal(size=src.shape)
    pts = rng.uniform(-0.5, 0.5, size=(400, 3))
    out, at_src = thin_plate_warp(src, dst, [pts, src], smoothing)
    np.testing.assert_allclose(out, _thin_plate_reference(src, dst, pts, smoothing), rtol=0, atol=1e-11)
    np.testing.assert_allclose(at_src, _thin_plate_reference(src, dst, src, smoothing), rtol=0, atol=1e-11)
    if smoothing:  # and the smoothing matters at this scale: the opposite sign is far off
        flipped = _thin_plate_reference(src, dst, pts, -smoothing)
        assert np.abs(out - flipped).max() > 1e-4


def test_spike_removal_restores_displaced_vertices():
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")
    tpl = read_obj(REALY_DATA / "HIFI3D.obj")
    from realy_build.core.geometry import vertex_normals

    rng = np.random.default_rng(1)
    spikes = rng.choice(np.flatnonzero(tpl.vertices[:, 2] > np.quantile(tpl.vertices[:, 2], 0.7)), 6, replace=False)
    bent = tpl.vertices.copy()
    bent[spikes] += vertex_normals(tpl.vertices, tpl.faces)[spikes] * 0.3  # ~3 mm spikes
    fixed, info = remove_spikes(bent, tpl.faces, tpl.vertices, threshold=0.5, rings=2)
    assert info["spikes"] == 6 and info["moved"] >= 6
    assert np.linalg.norm(fixed - tpl.vertices, axis=1)[spikes].max() < 0.02  # back to < 0.2 mm
    moved = np.linalg.norm(fixed - bent, axis=1) > 0
    assert moved.sum() <= info["region_vertices"] < 200  # only the spikes and their two rings were re-solved
    clean, info2 = remove_spikes(tpl.vertices, tpl.faces, tpl.vertices, threshold=0.5)
    assert info2["spikes"] == 0 and np.array_equal(clean, tpl.vertices)


# ------------------------------------------------------------------------------- bad input

@pytest.fixture(scope="module")
def small_bench(tmp_path_factory):
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")
    bench = _synth(tmp_path_factory.mktemp("wrap_bad") / "bench", 1, 2, 0.0, 4, holes=3)
    inputs, facial = _inputs(bench)
    scan = read_obj(bench / "ground_truth" / "1" / "scan.obj")
    lm = read_points(bench / "REALY_HIFI3D_keypoints" / "1.obj")
    return {"bench": bench, "inputs": inputs, "facial": facial, "scan": scan, "lm": lm,
            "scale": float(np.loadtxt(bench / "metrical_scale.txt")[0]),
            "gt": read_obj(bench / "ground_truth" / "1" / "retopo.obj")}


def _wrap(sb, scan=None, lm=None):
    warnings: list[str] = []
    res = wrap(scan if scan is not None else sb["scan"], sb["inputs"].mesh, sb["inputs"].keypoint_def,
               sb["inputs"].keypoints, sb["lm"] if lm is None else lm, sb["facial"],
               WrapOptions(mm_per_unit=sb["scale"]), subject="1", warn=warnings.append)
    return res, warnings


@pytest.mark.slow
@pytest.mark.parametrize("case", ["holes", "several pieces", "flipped normals", "NaN landmarks"])
def test_awkward_scans_warn_and_still_wrap(small_bench, case):
    sb = small_bench
    scan, lm = sb["scan"], sb["lm"]
    if case == "several pieces":  # a stray patch of scan 100 mm in front of the face
        patch = scan.faces[:200]
        used, inv = np.unique(patch, return_inverse=True)
        stray = scan.vertices[used] + [0.0, 0.0, 100.0 / sb["scale"]]
        scan = Mesh(np.r_[scan.vertices, stray], np.r_[scan.faces, inv.reshape(-1, 3) + scan.n_vertices])
    elif case == "flipped normals":
        scan = Mesh(scan.vertices, scan.faces[:, ::-1].copy())
    elif case == "NaN landmarks":
        lm = lm.copy()
        lm[[3, 40, 70]] = np.nan
    res, warnings = _wrap(sb, scan, lm)
    # this subject's outer eye corner (row 36) lies on the eye opening's rim: always left out, and said
    edge = [w for w in warnings if "edge of a hole or of the scan (rows [36])" in w]
    others = [w for w in warnings if w not in edge]
    assert len(edge) == 1 and res.report["landmarks"]["dropped_at_scan_edge"] == [36], warnings
    expect = {"holes": None, "several pieces": "connected pieces", "flipped normals": "flipped normals",
              "NaN landmarks": "missing or NaN (rows [3, 40, 70])"}[case]
    if expect is None:
        assert others == []
    else:
        assert len(others) == 1 and expect in others[0], warnings
    assert res.report["wrap_error_mm"] < 0.05, res.report["wrap_error_mm"]  # noise-free scan: a close fit
    facial_v = np.unique(sb["inputs"].mesh.faces[sb["facial"]])
    err = np.linalg.norm(res.retopo.vertices - sb["gt"].vertices, axis=1)[facial_v] * sb["scale"]
    assert np.quantile(err, 0.99) < 2.0  # no vertex dragged into a hole or onto the stray patch


@pytest.mark.slow
def test_a_landmark_over_a_hole_is_dropped_with_a_warning(small_bench):
    """Keypoint 33 (below the nose) with the scan cut away around it: the landmark lands on the
    hole's rim, so it is left out (and said), and the wrap still fits."""
    sb = small_bench
    scan, lm = sb["scan"], sb["lm"]
    centres = scan.vertices[scan.faces].mean(axis=1)
    cut = np.linalg.norm(centres - lm[33], axis=1) < 1.5 / sb["scale"]
    holed = Mesh(scan.vertices, scan.faces[~cut])
    res, warnings = _wrap(sb, holed, lm)
    assert any("edge of a hole or of the scan (rows [33, 36])" in w for w in warnings), warnings  # 36: see above
    assert res.report["landmarks"]["dropped_at_scan_edge"] == [33, 36]
    assert res.report["landmark_error_mm"]["n"] == 83
    assert res.report["wrap_error_mm"] < 0.05


def test_landmark_problems_are_one_line_errors(small_bench):
    sb = small_bench
    with pytest.raises(InputError, match="68 scan landmarks but the template has 85 keypoints"):
        _wrap(sb, lm=sb["lm"][:68])
    bad = np.full_like(sb["lm"], np.nan)
    with pytest.raises(InputError, match="only 0 finite scan landmarks"):
        _wrap(sb, lm=bad)


def test_cli_wrap_and_masks(small_bench, tmp_path, capsys):
    from realy_build.cli import main

    sb = small_bench
    b = sb["bench"]
    common = ["--realy-data", str(REALY_DATA), "--template-masks", str(b / "template_masks")]
    lm_file = tmp_path / "lm.txt"
    np.savetxt(lm_file, sb["lm"][:68])
    code = main(["wrap", "--scan", str(b / "ground_truth/1/scan.obj"), *common, "--scan-landmarks", str(lm_file),
                 "--out", str(tmp_path / "w"), "--subject", "1"])
    assert code == 2 and "realy-build wrap: error: subject 1: " in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
    code = main(["wrap", "--scan", str(b / "ground_truth/1/scan.obj"), *common,
                 "--scan-landmarks", str(b / "REALY_HIFI3D_keypoints/1.obj"), "--out", str(tmp_path / "w"),
                 "--subject", "1", "--mm-per-unit", str(sb["scale"])])
    assert code == 0
    report = json.loads((tmp_path / "w" / "wrap_report.json").read_text())
    assert report["wrap_error_mm"] < 0.05 and "template masks from" in report["facial_region"]
    code = main(["masks", "--scan", str(b / "ground_truth/1/scan.obj"), "--retopo", str(tmp_path / "w/retopo.obj"),
                 *common, "--subject", "1", "--out", str(tmp_path / "layout")])
    assert code == 0
    assert sorted(p.name for p in (tmp_path / "layout/REALY_scan_region/1").glob("*.obj")) == \
        ["cheek.obj", "forehead.obj", "mouth.obj", "nose.obj"]


def test_the_mouth_is_sampled_finer_but_no_finer_than_the_scan():
    """The shape-prior fit samples the template's mouth region every 2 mm (3 mm elsewhere), and on a
    scan with coarser triangles at their size, up to the 3 mm of the rest (BENCHMARKS.md "The demo's
    table": the demo's menpo3d benchmark 3 -> 0 of 20 means outside the bound)."""
    from realy_build.core.shape_prior import FitOptions, grid_sample
    from realy_build.wrap import fine_spacing

    fit = FitOptions()
    assert (fit.sample_spacing_mm, fit.fine_spacing_mm) == (3.0, 2.0)
    assert WrapOptions().prior_fine_regions == ("mouth",)
    # the synthetic scans (0.86-1.3 mm triangles), a scan between, james (4.4 mm)
    assert [fine_spacing(e, fit) for e in (0.86, 1.3, 2.5, 4.4)] == [2.0, 2.0, 2.5, 3.0]
    # at 2 mm a surface gets (3/2)^2 as many samples as at 3 mm
    g = np.stack(np.meshgrid(np.arange(0, 60, 0.25), np.arange(0, 60, 0.25)), -1).reshape(-1, 2)
    pts = np.column_stack([g, np.zeros(len(g))])
    ratio = grid_sample(pts, 2.0).size / grid_sample(pts, 3.0).size
    assert 2.2 < ratio < 2.3
