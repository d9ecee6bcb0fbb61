"""The evaluation pipeline on synthetic subjects whose answer is known."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from realy_build.core.transforms import Similarity, random_rotation
from realy_eval.pipeline import BASELINE, FAST, evaluate_subject, gicp, load_ground_truth, load_topology
from realy_eval.protocol import PAPER, REALY, REGIONS, SEVEN_KEYPOINTS

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip("reference data ../shared/anchors not present")
    from realy_build.cli import main

    root = tmp_path_factory.mktemp("pipeline_bench")
    assert main(["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(root), "-n", "2",
                 "--seed", "21", "--density", "1", "--quiet"]) == 0
    return root


@pytest.fixture(scope="module")
def topology():
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip("reference data ../shared/anchors not present")
    return load_topology("HIFI3D", REALY_DATA)


def _gt(bench, sid, protocol=REALY):
    scales = np.loadtxt(bench / "metrical_scale.txt", ndmin=1)
    return load_ground_truth(sid, bench / "REALY_HIFI3D_keypoints", bench / "REALY_scan_region", scales, protocol)


def _retopo(bench, sid):
    from realy_build.core.obj import read_obj

    return read_obj(bench / "ground_truth" / str(sid) / "retopo.obj").vertices


def test_exact_prediction_in_a_random_frame_scores_near_zero(bench, topology):
    rng = np.random.default_rng(0)
    move = Similarity(1.7, random_rotation(rng), rng.normal(0, 30, 3))
    pred = move.apply(_retopo(bench, 1))
    for protocol in (REALY, PAPER):
        res = evaluate_subject(pred, topology, _gt(bench, 1, protocol), protocol)
        for r in REGIONS:
            # the scan lies on S_L: only float32 rounding and NICP smoothing remain
            assert res.regions[r].error_mm < 0.02, (protocol.name, r, res.regions[r].error_mm)
            assert res.regions[r].gicp_h2p_mm < 0.02


def test_gicp_undoes_a_similarity(bench, topology):
    rng = np.random.default_rng(1)
    move = Similarity(0.6, random_rotation(rng), rng.normal(0, 50, 3))
    v = _retopo(bench, 2)
    kp = topology.keypoints.evaluate(move.apply(v), topology.mesh.faces)
    gt = _gt(bench, 2, PAPER)
    est = gicp(kp, gt.keypoints, PAPER)
    np.testing.assert_allclose(est.apply(move.apply(v)), v, atol=2e-5)  # keypoint files carry 6 decimals
    # the REALY solve (L1 scale) is exact for exact correspondences too
    est_realy = gicp(kp, gt.keypoints, REALY)
    assert est_realy.scale == pytest.approx(1 / 0.6, rel=1e-5)
    assert len(SEVEN_KEYPOINTS) == 7


def test_other_subject_scores_worse_and_ricp_improves_on_gicp(bench, topology):
    res = evaluate_subject(_retopo(bench, 2), topology, _gt(bench, 1), REALY)
    for r in REGIONS:
        rr = res.regions[r]
        assert rr.error_mm > 0.2  # two different synthetic faces
        assert rr.ricp_h2p_mm <= rr.gicp_h2p_mm + 1e-9  # rigid ICP only lowers the scan->prediction distance
        assert rr.error_mm < 10.0
        assert rr.vertex_error_mm.shape == (_gt(bench, 1).regions[r].vertices.shape[0],)
        assert rr.error_mm == pytest.approx(rr.vertex_error_mm.mean())


def test_protocols_differ_but_agree_roughly(bench, topology):
    pred = _retopo(bench, 2)
    a = evaluate_subject(pred, topology, _gt(bench, 1, REALY), REALY).errors_mm
    b = evaluate_subject(pred, topology, _gt(bench, 1, PAPER), PAPER).errors_mm
    assert any(abs(a[r] - b[r]) > 1e-4 for r in REGIONS)
    # the same order of magnitude: two different faces, and the paper's protocol (Umeyama scale, last
    # rICP step applied, bICP to the surface) scores them 1.02-1.53x the realy protocol on these two
    # subjects (forehead the most), so the bound is a factor of two either way
    for r in REGIONS:
        assert 0.5 < b[r] / a[r] < 2.0, (r, a[r], b[r])


@pytest.mark.slow
def test_baseline_backend_gives_the_same_numbers(bench, topology):
    pred = _retopo(bench, 2)
    gt = _gt(bench, 1)
    fast = evaluate_subject(pred, topology, gt, REALY, backend=FAST).errors_mm
    slow = evaluate_subject(pred, topology, gt, REALY, backend=BASELINE).errors_mm
    for r in REGIONS:
        assert slow[r] == pytest.approx(fast[r], rel=1e-4)


def test_regions_in_parallel_give_the_same_numbers_bit_for_bit(bench, topology):
    """A RegionPool (the largest region here, the others in forked processes, each region read where
    it runs) gives exactly the serial numbers, vertex errors included, and fills the lazy regions."""
    from realy_eval.pipeline import RegionFiles, RegionPool

    pred = _retopo(bench, 2)
    scales = np.loadtxt(bench / "metrical_scale.txt", ndmin=1)
    serial = evaluate_subject(pred, topology, _gt(bench, 1), REALY)
    gt = load_ground_truth(1, bench / "REALY_HIFI3D_keypoints", bench / "REALY_scan_region", scales, REALY, lazy=True)
    assert isinstance(gt.regions, RegionFiles) and len(gt.regions) == 0  # nothing read yet
    with RegionPool(3) as pool:
        par = evaluate_subject(pred, topology, gt, REALY, pool=pool)
        again = evaluate_subject(pred, topology, gt, REALY, pool=pool)  # the pool is reused
    assert sorted(gt.regions) == sorted(REGIONS)  # the regions read by the other processes came back
    for r in REGIONS:
        a, b = serial.regions[r], par.regions[r]
        assert a.error_mm == b.error_mm == again.regions[r].error_mm
        assert a.nicp_steps == b.nicp_steps and a.ricp_iterations == b.ricp_iterations
        np.testing.assert_array_equal(a.vertex_error_mm, b.vertex_error_mm)
        np.testing.assert_array_equal(gt.regions[r].vertices, serial.regions[r].scan_region.vertices)


def test_a_bad_region_read_in_a_region_process_is_the_subjects_one_line_error(bench, topology, tmp_path):
    """A region file that turns out unreadable where it is read (a region process) comes back as the
    same InputError, naming the subject and the file, not as a crashed pool."""
    import shutil

    from realy_build.core.errors import InputError
    from realy_eval.pipeline import RegionPool

    regions = tmp_path / "regions"
    shutil.copytree(bench / "REALY_scan_region", regions)
    (regions / "1" / "nose.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")  # face refers to a vertex not there
    scales = np.loadtxt(bench / "metrical_scale.txt", ndmin=1)
    gt = load_ground_truth(1, bench / "REALY_HIFI3D_keypoints", regions, scales, REALY, subject="s1", lazy=True)
    with RegionPool(2) as pool:
        with pytest.raises(InputError) as exc:
            evaluate_subject(_retopo(bench, 1), topology, gt, REALY, pool=pool)
        line = exc.value.line()
        assert line.startswith("subject s1: ") and "nose.obj" in line and line.count("subject") == 1
        ok = evaluate_subject(_retopo(bench, 1), topology, _gt(bench, 1), REALY, pool=pool)  # pool still works
    assert all(np.isfinite(ok.regions[r].error_mm) for r in REGIONS)
