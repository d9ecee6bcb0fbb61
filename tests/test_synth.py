"""Synthetic benchmark generation (realy_build.synth) and the ``realy-build synth`` CLI."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.geometry import SurfaceQuery, connected_components
from realy_build.core.keypoints import read_barycentric, read_points
from realy_build.core.obj import read_obj

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
REGIONS = ("nose", "mouth", "forehead", "cheek")
N_SUBJECTS = 2
DENSITY = 3  # 9 triangles per template triangle: the smallest split with >= 5x vertices

pytestmark = pytest.mark.skipif(not (REALY_DATA / "HIFI3D.obj").is_file(),
                                reason=f"reference data not found at {REALY_DATA}")


@pytest.fixture(scope="module")
def hifi3d():
    from realy_build.data import load_template_inputs

    return load_template_inputs("hifi3d", realy_data=REALY_DATA)


@pytest.fixture(scope="module")
def bench(hifi3d, tmp_path_factory):
    from realy_build.synth import SynthOptions, generate_benchmark

    root = tmp_path_factory.mktemp("synth_a")
    truths = generate_benchmark(hifi3d.mesh, hifi3d.keypoint_def, hifi3d.masks, root, N_SUBJECTS, seed=7,
                                options=SynthOptions(density=DENSITY), template_name="hifi3d")
    return root, truths


@cache
def _obj(path: Path):
    """Read an OBJ once per test session (the tests only read meshes, never change them)."""
    return read_obj(path)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_files_exist_and_parse(bench):
    root, truths = bench
    assert [t.subject_id for t in truths] == ["1", "2"]
    scales = np.loadtxt(root / "metrical_scale.txt")
    assert scales.shape == (N_SUBJECTS,)
    assert np.allclose(scales, [t.mm_per_unit for t in truths])
    assert np.all((scales > 8.0) & (scales < 11.0))  # ~9.7 mm/unit x [0.9, 1.1]
    meta = json.loads((root / "synth.json").read_text())
    assert meta["seed"] == 7 and meta["n_subjects"] == N_SUBJECTS and meta["template"] == "hifi3d"
    for sid in ("1", "2"):
        kp = read_points(root / "REALY_HIFI3D_keypoints" / f"{sid}.obj", expected=(85,))
        assert kp.shape == (85, 3)
        for name in [f"REALY_scan_region/{sid}/{r}.obj" for r in REGIONS] + [
                f"ground_truth/{sid}/{f}" for f in ("retopo.obj", "scan.obj", "scan_raw.obj", "transform.json",
                                                    "regions.npz")]:
            assert (root / name).stat().st_size > 0, name
    for sid in ("1",):  # parse one subject fully (the other tests read the rest)
        for region in REGIONS:
            mesh = _obj(root / "REALY_scan_region" / sid / f"{region}.obj")
            assert mesh.n_faces > 1000
            assert connected_components(mesh.faces, mesh.n_vertices)[0] == 1
        gt = root / "ground_truth" / sid
        retopo = _obj(gt / "retopo.obj")
        assert retopo.n_vertices == 20481 and retopo.n_faces == 40832
        assert retopo.uv is not None and retopo.face_uv is not None
        _obj(gt / "scan.obj")
        with np.load(gt / "regions.npz") as z:
            for region in REGIONS:
                for key in ("scan_vertices", "tri", "bary", "template_vertices"):
                    assert f"{region}_{key}" in z.files
    assert not list(root.rglob("*.part"))  # nothing half-written left behind


def test_keypoints_are_those_of_retopo(bench, hifi3d):
    root, _ = bench
    kdef = read_barycentric(REALY_DATA / "HIFI3D.txt")
    retopo = _obj(root / "ground_truth" / "1" / "retopo.obj")
    kp = read_points(root / "REALY_HIFI3D_keypoints" / "1.obj")
    assert np.abs(kp - kdef.evaluate(retopo.vertices, retopo.faces)).max() < 1e-5


def test_scan_regions_lie_on_retopo_with_known_correspondence(bench):
    root, _ = bench
    for sid in ("1",):
        gt = root / "ground_truth" / sid
        retopo = _obj(gt / "retopo.obj")
        scan = _obj(gt / "scan.obj")
        query = SurfaceQuery(retopo.vertices, retopo.faces)
        with np.load(gt / "regions.npz") as z:
            arrays = {k: z[k] for k in z.files}
        # the whole scan lies on S_L and its (tri, bary) reproduce it
        foot = np.einsum("vc,vcd->vd", arrays["scan_bary"], retopo.vertices[retopo.faces[arrays["scan_tri"]]])
        assert np.abs(foot - scan.vertices).max() < 1e-9
        for region in REGIONS:
            mesh = _obj(root / "REALY_scan_region" / sid / f"{region}.obj")
            idx = arrays[f"{region}_scan_vertices"]
            assert idx.shape == (mesh.n_vertices,)
            assert np.array_equal(mesh.vertices, scan.vertices[idx])
            assert query.closest(mesh.vertices).distances.max() < 1e-9
            tri, bary = arrays[f"{region}_tri"], arrays[f"{region}_bary"]
            assert np.allclose(bary.sum(axis=1), 1.0) and bary.min() >= -1e-12
            pos = np.einsum("vc,vcd->vd", bary, retopo.vertices[retopo.faces[tri]])
            assert np.abs(pos - mesh.vertices).max() < 1e-9
            # every source triangle lies in the template region
            inside = np.zeros(retopo.n_vertices, dtype=bool)
            inside[arrays[f"{region}_template_vertices"]] = True
            assert inside[retopo.faces[tri]].all()


def test_scan_density_and_raw_transform(bench):
    root, truths = bench
    meta = json.loads((root / "synth.json").read_text())
    n_face = meta["template_face_vertices"]
    assert n_face > 5000
    for t in truths[:1]:
        gt = root / "ground_truth" / t.subject_id
        scan = _obj(gt / "scan.obj")
        assert scan.n_vertices >= 5 * n_face
        raw = read_obj(gt / "scan_raw.obj")
        tf = json.loads((gt / "transform.json").read_text())
        s, R, tv = tf["s"], np.array(tf["R"]), np.array(tf["t"])
        assert tf["scale"] == s  # also readable with realy_build.core.transforms.Similarity.from_json
        assert 0.5 <= s <= 2.0 and np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) > 0
        assert np.linalg.norm(tv) * tf["mm_per_unit"] <= 500.0 + 1e-6
        assert np.abs(s * scan.vertices @ R.T + tv - raw.vertices).max() < 1e-6
        assert np.array_equal(raw.faces, scan.faces)


def test_retopo_is_a_plausible_smooth_deformation(bench, hifi3d):
    _, truths = bench
    tpl = hifi3d.mesh
    for t in truths:
        d_mm = np.linalg.norm(t.retopo.vertices - tpl.vertices, axis=1) * t.mm_per_unit
        assert 0.5 < np.median(d_mm) < 10.0 and d_mm.max() < 25.0
        v0, v1, f = tpl.vertices, t.retopo.vertices, tpl.faces
        n0 = np.cross(v0[f[:, 1]] - v0[f[:, 0]], v0[f[:, 2]] - v0[f[:, 0]])
        n1 = np.cross(v1[f[:, 1]] - v1[f[:, 0]], v1[f[:, 2]] - v1[f[:, 0]])
        cos = (n0 * n1).sum(1) / np.maximum(np.linalg.norm(n0, axis=1) * np.linalg.norm(n1, axis=1), 1e-30)
        assert cos.min() > 0.9  # no flipped or spiky triangles


def test_a_benchmark_knows_its_shape_model(bench, tmp_path):
    from realy_build.synth import has_default_shape_model

    root = bench[0]
    assert has_default_shape_model(root)
    meta = json.loads((root / "synth.json").read_text())
    meta["options"]["bumps"][3]["amplitude_sd_mm"] += 0.5  # as written by a generator with other lip spreads
    old = tmp_path / "old"
    old.mkdir()
    (old / "synth.json").write_text(json.dumps(meta))
    assert not has_default_shape_model(old) and not has_default_shape_model(tmp_path / "missing")


#: sha256 of `realy-build synth --template hifi3d -n 2 --seed 5 --density 1 --predictions P`, as made by
#: the suite before the issue-12 restructuring (commit dc77e08): the data files must stay byte-identical
#: (the JSON files changed on purpose: key names and "made_by").
PINNED_SYNTH_SHA256 = {
    "metrical_scale.txt": "dcf53fdf678c94e533aacb509503b7984b6bddb8de5a981f7ba710acfe330ead",
    "REALY_HIFI3D_keypoints/1.obj": "d1963ceb182f81d8de8cbdff415d32949b5cab1d372bc3e7748491479c7fce88",
    "REALY_HIFI3D_keypoints/2.obj": "36d5d769afa42124e7211eb8166b1c677444bec62842ada63ec6fb721c88c784",
    "REALY_scan_region/1/cheek.obj": "c512c2679a62efba09ff7348955d3181237016feb4b37075732327ef57baec6e",
    "REALY_scan_region/1/forehead.obj": "88cee1351f04704a341b79397c439673659cea92c2b6f37e411fe5ffb0a60f79",
    "REALY_scan_region/1/mouth.obj": "317f8ab68ac448d066e0770257023c0194e6bf9f9003126d8c2d887771932561",
    "REALY_scan_region/1/nose.obj": "0d19eed7d28f6c8031c67e1b409f81a51fb2219f067cc6bd8f3bd5e5185ede24",
    "REALY_scan_region/2/nose.obj": "ac494765fcd41d9fada2b0f62b4c748bdafcbc3cd1d13be246d6c2a0ba932932",
    "ground_truth/1/scan.obj": "7df7232783e8e904820f3d30160d87d519d902735a2fbef728b92aad2dcbc5ad",
    "ground_truth/1/scan_raw.obj": "ba4d775b1bb32a264604acee38a43d0e0a70d0b07c27dd000d106998bae55545",
    "ground_truth/1/retopo.obj": "01241cedfd175fde6944aef661053b5ec1cd146231c24f8e40e090e22984c744",
    "ground_truth/1/regions.npz": "2e58b90bc85103aa649ec47b5c31c343e2f2ac50a0383cb0247de7f89e814e08",
    "template_masks/cheek.txt": "0f5ed333f66da7f1dad06b3331f8a438d729cc3ba58cce84402b2661f00b1f10",
    "template_masks/forehead.txt": "42b9e0d3340e60631d2ce4376e37321be110cc5f9f5851015a0f79304d294925",
    "template_masks/mouth.txt": "ddd2a758f09920b455e1d50508bf9bd54cd1b398f9f6ceaaa05c3c1b71e914bc",
    "template_masks/nose.txt": "25981ba6593c07b7db118bca8cbc21f62c9a118729d2cdebb3a2b9a2983eda66",
    "template_masks/nostrils.txt": "804473c5879d4d28858e3dfc57815b3c9e032d3fca22f6b9ae23c0cffc0e83ea",
    "predictions/1.obj": "18371e4846816f7c17553e978ebd22850719de3b6b7e810e71594ba89dc1a576",
    "predictions/2.obj": "ed5d468e7aa03b495ce1c5376bc7a409f022d0f409a38fe06021884568436210",
}


def test_synth_cli_output_is_byte_identical_to_the_pinned_version(tmp_path):
    """Behaviour kept through restructurings: the same command gives the same bytes as before."""
    import contextlib
    import hashlib
    import io

    from realy_build.cli import main

    out = tmp_path / "bench"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(out), "-n", "2",
                     "--seed", "5", "--density", "1", "--predictions", str(out / "predictions"), "--quiet"])
    assert code == 0
    got = {name: hashlib.sha256((out / name).read_bytes()).hexdigest() for name in PINNED_SYNTH_SHA256}
    assert [n for n in got if got[n] != PINNED_SYNTH_SHA256[n]] == []
    meta = json.loads((out / "synth.json").read_text())
    assert meta["made_by"]["realy_suite"] and "mm_per_unit" in meta["subjects"][0]


def test_same_seed_same_bytes_different_seed_differs(hifi3d, tmp_path):
    from realy_build.synth import SynthOptions, generate_benchmark

    opts = SynthOptions(density=2, noise_mm=0.1, holes=1)
    runs = {}
    for name, seed in (("a", 11), ("b", 11), ("c", 12)):
        generate_benchmark(hifi3d.mesh, hifi3d.keypoint_def, hifi3d.masks, tmp_path / name, 1, seed=seed,
                           options=opts, template_name="hifi3d")
        runs[name] = _tree_bytes(tmp_path / name)
    a, b, c = runs["a"], runs["b"], runs["c"]
    assert sorted(a) == sorted(b) == sorted(c)
    assert [k for k in a if a[k] != b[k]] == []
    for key in ("ground_truth/1/retopo.obj", "ground_truth/1/scan.obj", "ground_truth/1/regions.npz",
                "REALY_HIFI3D_keypoints/1.obj", "REALY_scan_region/1/nose.obj", "metrical_scale.txt"):
        assert c[key] != a[key]
    # one subject still gives an array-shaped metrical_scale.txt (the official code indexes it)
    assert len(a["metrical_scale.txt"].split()) == 2


def test_rerun_with_fewer_subjects_removes_the_others(hifi3d, tmp_path):
    from realy_build.synth import SynthOptions, generate_benchmark

    opts = SynthOptions(density=1)
    generate_benchmark(hifi3d.mesh, hifi3d.keypoint_def, hifi3d.masks, tmp_path, 2, seed=1, options=opts)
    generate_benchmark(hifi3d.mesh, hifi3d.keypoint_def, hifi3d.masks, tmp_path, 1, seed=1, options=opts)
    assert [p.name for p in (tmp_path / "ground_truth").iterdir()] == ["1"]
    assert [p.name for p in (tmp_path / "REALY_scan_region").iterdir()] == ["1"]
    assert [p.name for p in (tmp_path / "REALY_HIFI3D_keypoints").iterdir()] == ["1.obj"]
    assert json.loads((tmp_path / "synth.json").read_text())["metrical_scale_padding_lines"] == 1


def test_noise_and_holes(hifi3d, tmp_path):
    from realy_build.synth import SynthOptions, generate_benchmark

    noise_mm = 0.3
    opts = SynthOptions(density=2, noise_mm=noise_mm, holes=4, hole_radius_mm=(6.0, 8.0))
    (t,) = generate_benchmark(hifi3d.mesh, hifi3d.keypoint_def, hifi3d.masks, tmp_path, 1, seed=3, options=opts)
    gt = tmp_path / "ground_truth" / "1"
    retopo, scan = read_obj(gt / "retopo.obj"), read_obj(gt / "scan.obj")
    with np.load(gt / "regions.npz") as z:
        foot = np.einsum("vc,vcd->vd", z["scan_bary"], retopo.vertices[retopo.faces[z["scan_tri"]]])
    offset_mm = np.linalg.norm(scan.vertices - foot, axis=1) * t.mm_per_unit
    rms = float(np.sqrt(np.mean(offset_mm ** 2)))
    assert 0.9 * noise_mm < rms < 1.1 * noise_mm
    meta = json.loads((tmp_path / "synth.json").read_text())
    full_faces = meta["template_face_triangles"] * opts.density ** 2
    assert scan.n_faces < full_faces - 100  # holes removed faces
    for region in REGIONS:
        mesh = read_obj(tmp_path / "REALY_scan_region" / "1" / f"{region}.obj")
        assert connected_components(mesh.faces, mesh.n_vertices)[0] == 1


def test_region_swap(bench, hifi3d):
    from realy_build.core.geometry import ring_distance
    from realy_build.synth import make_region_swap_prediction

    _, (a, b) = bench
    rings = 2
    for region in REGIONS:
        swapped = make_region_swap_prediction(a.retopo, b.retopo, hifi3d.masks, region, blend_rings=rings)
        assert np.array_equal(swapped.faces, a.retopo.faces)
        dist = ring_distance(a.retopo.faces, a.retopo.n_vertices, hifi3d.masks.regions[region], rings)
        inside, outside, blend = dist == 0, dist > rings, (dist > 0) & (dist <= rings)
        assert np.array_equal(swapped.vertices[inside], b.retopo.vertices[inside])
        assert np.array_equal(swapped.vertices[outside], a.retopo.vertices[outside])
        # blend ring vertices lie between A and B
        va, vb, vs = a.retopo.vertices[blend], b.retopo.vertices[blend], swapped.vertices[blend]
        w = ((vs - va) * (vb - va)).sum(1) / np.maximum(((vb - va) ** 2).sum(1), 1e-30)
        assert np.all((w > 0) & (w < 1))
        # aligned: B's region moved rigidly onto A's, its shape (all pairwise distances) kept
        aligned = make_region_swap_prediction(a.retopo, b.retopo, hifi3d.masks, region, align=True)
        idx = np.asarray(hifi3d.masks.regions[region])[::7]
        d_b = np.linalg.norm(b.retopo.vertices[idx, None] - b.retopo.vertices[None, idx], axis=2)
        d_s = np.linalg.norm(aligned.vertices[idx, None] - aligned.vertices[None, idx], axis=2)
        np.testing.assert_allclose(d_s, d_b, atol=1e-9)
        gap = np.linalg.norm(aligned.vertices[inside] - a.retopo.vertices[inside], axis=1).mean()
        assert gap < np.linalg.norm(swapped.vertices[inside] - a.retopo.vertices[inside], axis=1).mean()


def test_sample_predictions(bench, hifi3d, tmp_path):
    from realy_build.synth import make_sample_predictions

    _, truths = bench
    preds = make_sample_predictions(truths, hifi3d.mesh, tmp_path / "exact", kind="exact", seed=1)
    for p, t in zip(preds, truths):
        mesh = read_obj(p.path)
        assert p.path.name == f"{t.subject_id}.obj" and mesh.n_vertices == 20481
        assert np.abs(p.transform.inverse().apply(mesh.vertices) - t.retopo.vertices).max() < 1e-4
    preds = make_sample_predictions(truths, hifi3d.mesh, tmp_path / "perturbed", kind="perturbed", error_mm=1.5,
                                    seed=1)
    for p, t in zip(preds, truths):
        back = p.transform.inverse().apply(read_obj(p.path).vertices)
        err_mm = np.linalg.norm(back - t.retopo.vertices, axis=1) * t.mm_per_unit
        assert 0.05 < np.median(err_mm) < 6.0


def test_cli_end_to_end(hifi3d, tmp_path, capsys):
    from realy_build.cli import main
    from realy_build.template_masks import save_template_masks

    save_template_masks(hifi3d.masks, tmp_path / "masks")  # --masks: skips generating them again
    root = tmp_path / "bench"
    rc = main(["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--masks", str(tmp_path / "masks"),
               "--out", str(root), "-n", "1",
               "--seed", "5", "--density", "2", "--predictions", str(tmp_path / "pred"), "--quiet"])
    assert rc == 0
    assert (root / "template_masks.png").stat().st_size > 1000
    assert (root / "template_masks" / "masks.json").is_file()
    assert len(list((root / "REALY_scan_region").glob("*/*.obj"))) == 4
    assert sorted(p.name for p in (tmp_path / "pred").glob("*.obj")) == ["1.obj"]
    meta = json.loads((root / "synth.json").read_text())
    assert meta["options"]["density"] == 2 and len(meta["predictions"]["subjects"]) == 1
    assert "wrote 1 subject(s)" in capsys.readouterr().out

    rc = main(["synth", "--template", "hifi3d", "--out", str(tmp_path / "x"), "-n", "1"])  # no --realy-data
    assert rc == 2
    assert "realy_data" in capsys.readouterr().err


def test_cli_help_lists_outputs(capsys):
    from realy_build.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["synth", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for what in ("REALY_scan_region", "metrical_scale.txt", "regions.npz", "--density", "--predictions"):
        assert what in out


@pytest.mark.parametrize("noise_mm, holes", [(0.0, 0), (0.3, 3)])
def test_the_masks_stage_on_the_true_s_l_cuts_the_generator_s_regions(hifi3d, tmp_path, noise_mm, holes):
    """One region cut: ``realy-build masks`` given a subject's exact S_L and scan writes the very
    region files the generator wrote (same vertices, same triangles), with noise and holes too; and the
    cut is the paper's, with its disk: on the noise-free scan the forehead loses what lies beyond
    the disk at the nose tip (steps 1-3 alone are the scan faces whose source triangle is a region
    triangle)."""
    import contextlib
    import io

    from realy_build.cli import main
    from realy_build.core.region_cut import disk_radius
    from realy_build.synth import SynthOptions, generate_benchmark

    opts = SynthOptions(density=2, noise_mm=noise_mm, holes=holes)
    generate_benchmark(hifi3d.mesh, hifi3d.keypoint_def, hifi3d.masks, tmp_path / "B", 1, seed=11, options=opts)
    gt = tmp_path / "B" / "ground_truth" / "1"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["masks", "--scan", str(gt / "scan.obj"), "--retopo", str(gt / "retopo.obj"), "--realy-data",
                     str(REALY_DATA), "--subject", "1", "--out", str(tmp_path / "H")])
    assert code == 0
    with np.load(gt / "regions.npz") as z:
        for region in REGIONS:
            mine = np.loadtxt(tmp_path / "H" / "REALY_scan_region" / "1" / f"{region}_vertices.txt", dtype=np.int64)
            assert np.array_equal(np.sort(z[f"{region}_scan_vertices"]), mine), region
            a = read_obj(tmp_path / "H" / "REALY_scan_region" / "1" / f"{region}.obj")
            b = read_obj(tmp_path / "B" / "REALY_scan_region" / "1" / f"{region}.obj")  # (10 decimals, H's 8)
            assert np.array_equal(a.faces, b.faces) and np.abs(a.vertices - b.vertices).max() < 1e-8
    if noise_mm == 0 and holes == 0:
        retopo, scan = read_obj(gt / "retopo.obj"), read_obj(gt / "scan.obj")
        kp = hifi3d.keypoint_def.evaluate(retopo.vertices, retopo.faces)
        forehead = read_obj(tmp_path / "B" / "REALY_scan_region" / "1" / "forehead.obj")
        reach = np.linalg.norm(forehead.vertices - kp[30], axis=1).max()
        r = disk_radius(kp)
        assert 0.97 * r < reach <= r  # the forehead reaches the disk's edge, and no farther
        beyond = np.linalg.norm(scan.vertices - kp[30], axis=1) > r
        assert beyond.sum() > 100  # the scan goes on past it: the disk did cut


def test_region_coverage_tells_a_cut_off_scan_from_the_holes_a_face_scan_has(bench, hifi3d):
    """A whole synthetic scan covers every region; one with the nostril and mouth openings cut away
    (as real scans and other templates' synthetic scans have them) still does, for S_L beside a hole
    lies on the scan; one with the face's left half cut away covers about half of each region, for
    S_L past the cut lies beyond the scan's rim."""
    from realy_build.core.face import face_frame
    from realy_build.core.region_cut import MIN_REGION_COVERAGE, region_coverage

    root, truths = bench
    gt = root / "ground_truth" / "1"
    scan, retopo = read_obj(gt / "scan.obj"), read_obj(gt / "retopo.obj")
    kp = hifi3d.keypoint_def.evaluate(retopo.vertices, retopo.faces)
    mm = float(np.loadtxt(root / "metrical_scale.txt", ndmin=1)[0])

    def coverage(face_mask):
        part, _ = scan.submesh(face_mask)
        return region_coverage(part, SurfaceQuery(part.vertices, part.faces), retopo, hifi3d.masks, kp, mm)

    whole = coverage(np.ones(scan.n_faces, dtype=bool))
    assert min(whole.values()) > 0.995, whole
    # only the scan under the four regions: every region's border is now the scan's rim
    regions = np.zeros(retopo.n_faces, dtype=bool)
    for name in REGIONS:
        regions |= hifi3d.masks.region_faces(name)
    on_retopo = SurfaceQuery(retopo.vertices, retopo.faces).closest(scan.vertices[scan.faces].mean(axis=1))
    cut = coverage(regions[on_retopo.faces])
    assert min(cut.values()) > 0.995, cut  # (counting S_L at the rim as uncovered: nose 0.992 on the whole scan)
    # one side of the face
    x = face_frame(kp).to_canonical(scan.vertices)[:, 0]
    half = coverage((x < 0)[scan.faces].all(axis=1))
    assert all(0.4 < c < 0.6 for c in half.values()), half  # measured 0.48-0.50
    assert max(half.values()) < MIN_REGION_COVERAGE
