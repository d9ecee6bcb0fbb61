"""``realy-build run``: raw scans to a REALY benchmark, end to end, on a real Dask cluster.

One synthetic benchmark B (``realy-build synth``, HIFI3D, 5 subjects) gives the raw scans (its
``scan_raw.obj``: random frames and scales, no texture: ``--shaded``) and the truth. The pipeline
builds B' from them on a LocalCluster of two workers (module fixture ``built``); the tests check
B' against the truth, rerun it (nothing to do; a new render config re-renders only), kill runs
with SIGKILL in each stage, run it on a ``dask scheduler`` with two ``dask worker`` processes
(one killed mid-run), and feed it bad scans. Renders are small (128 px, 16 samples without
denoising or adaptive sampling: Cycles is then bit-deterministic, so reruns are compared byte for
byte); the REALY resolution is the benchmark's (benchmarks/pipeline_speed.py).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REALY_DATA = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "realy_data"
N = 5
SEED = 0
RENDER = ["image.width=128", "image.height=128", "camera.fx=312.5", "camera.fy=312.5", "camera.cx=64.0",
          "camera.cy=64.0", "cycles.samples=16", "cycles.adaptive_sampling=false", "cycles.denoise=false",
          "output.crop_size=64"]
REGIONS = ("nose", "mouth", "forehead", "cheek")

pytestmark = pytest.mark.slow


def _need():
    if not (REALY_DATA / "HIFI3D.obj").is_file():
        pytest.skip(f"reference data not found at {REALY_DATA}")
    for mod in ("bpy", "mediapipe", "distributed"):
        pytest.importorskip(mod)


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "realy_build.cli", *args]


def run_args(scans: Path, out: Path, units: Path, *extra: str) -> list[str]:
    sets = sum((["--render-set", s] for s in RENDER), [])
    return _cmd("run", "--scans", str(scans), "--realy-data", str(REALY_DATA), "--out", str(out), "--shaded",
                "--scan-unit-mm", str(units), "--quiet", *sets, *extra)


def _run(cmd: list[str], timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=str(ROOT), capture_output=True, text=True, timeout=timeout)


#: two runs' numbers agree this well (relative to a file's largest coordinate). The alignment's
#: 10th-digit wobble (below) starts the wrap's fits on slightly different paths, and each stops once
#: a step is below its tolerance (the shape-prior fit: 0.01 mm), so two runs of one scan end within
#: about that of each other: S_L 0.0005 mm apart at the median vertex, 0.0126 mm at the worst
#: (6e-5 relative), the keypoints 0.005 mm. Three times that worst case:
TOLERANCE = 3e-4
#: the share of a region's vertex indices (or counts) a borderline vertex may change between two runs
INDEX_SHARE = 0.002


def _numbers_close(a, b, rel: float) -> float:
    """The largest relative difference of two parsed JSON documents of the same shape."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b)
        return max([_numbers_close(a[k], b[k], rel) for k in a] or [0.0])
    if isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b)
        return max([_numbers_close(x, y, rel) for x, y in zip(a, b)] or [0.0])
    if isinstance(a, float) or isinstance(b, float):
        d = abs(a - b) / max(abs(a), abs(b), 1e-12)
        assert d <= rel, (a, b)
        return d
    if type(a) is int and type(b) is int:
        # a count of region vertices (transfer.json's steps) moves with a borderline vertex, as the
        # index lists do (same_benchmark); small counts (steps, iterations) must agree exactly
        assert abs(a - b) <= INDEX_SHARE * max(abs(a), abs(b)), (a, b)
        return 0.0
    assert a == b
    return 0.0


def same_benchmark(a: Path, b: Path, ids) -> dict:
    """Benchmark ``b``'s subjects ``ids`` against ``a``'s. Cycles is not bit-deterministic here: the
    alignment's denoised frontal renders move its transform in the 10th digit from one run to
    another, and the depth EXRs differ by float32 rounding in a few pixels. So: every file has
    the same name, index lists (region vertices and faces) within 0.2 % (a borderline vertex), the
    depth masks identical, images within one grey level, every number (OBJ coordinates, JSON,
    depth) within :data:`TOLERANCE` relative. Returns
    the counts of identical and differing files and the largest differences."""
    from realy_build.core import exr
    from realy_build.core.png import read_png

    ta, tb = _tree(a, ids=ids), _tree(b, ids=ids)
    assert sorted(ta) == sorted(tb) and ta
    stats = {"files": len(ta), "identical": 0, "differing": [], "max_rel": 0.0, "max_grey": 0}
    for rel in ta:
        if ta[rel] == tb[rel]:
            stats["identical"] += 1
            continue
        stats["differing"].append(rel)
        pa, pb = a / rel, b / rel
        if rel.endswith(".exr"):
            za, zb = exr.read_exr(pa)["Y"].astype(np.float64), exr.read_exr(pb)["Y"].astype(np.float64)
            assert np.array_equal(za > 0, zb > 0), f"{rel}: the depth masks differ"
            d = float((np.abs(za - zb) / np.maximum(np.abs(za), 1e-30)).max())
        elif rel.endswith(".png"):
            grey = int(np.abs(read_png(pa).astype(int) - read_png(pb).astype(int)).max())
            assert grey <= 1, f"{rel}: {grey} grey levels apart"
            stats["max_grey"] = max(stats["max_grey"], grey)
            d = 0.0
        elif rel.endswith(".json"):
            d = _numbers_close(json.loads(pa.read_text()), json.loads(pb.read_text()), TOLERANCE)
        elif rel.endswith(".txt"):  # region vertex / face indices: a borderline vertex may change sides
            ia, ib = set(pa.read_text().split()), set(pb.read_text().split())
            assert len(ia ^ ib) <= INDEX_SHARE * len(ia), f"{rel}: {len(ia ^ ib)} of {len(ia)} indices differ"
            stats["index_changes"] = stats.get("index_changes", 0) + len(ia ^ ib)
            d = 0.0
        elif rel.endswith(".obj"):
            la, lb = pa.read_text().splitlines(), pb.read_text().splitlines()
            va = np.array([[float(t) for t in x.split()[1:]] for x in la if x.startswith("v ")])
            vb = np.array([[float(t) for t in x.split()[1:]] for x in lb if x.startswith("v ")])
            if va.shape == vb.shape and [x for x in la if x[:2] != "v "] == [x for x in lb if x[:2] != "v "]:
                d = float(np.abs(va - vb).max() / np.abs(va).max())
            else:  # a region that gained or lost a borderline vertex (counted above)
                assert abs(len(va) - len(vb)) <= INDEX_SHARE * len(va), rel
                d = 0.0
        else:
            raise AssertionError(f"{rel} differs")
        assert d <= TOLERANCE, (rel, d)
        stats["max_rel"] = max(stats["max_rel"], d)
    stats["differing"] = len(stats["differing"])
    return stats


def _tree(root: Path, subdirs=("REALY_HIFI3D_keypoints", "REALY_scan_region", "REALY_image"), ids=None) -> dict:
    """Relative path -> SHA-256 of every file of the benchmark proper (not work/ or report/)."""
    out = {}
    for sub in subdirs:
        for p in sorted((root / sub).rglob("*")):
            if p.is_file():
                rel = p.relative_to(root)
                sid = rel.parts[1].split(".")[0]
                if ids is None or sid in ids:
                    out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


#: the prediction sets, graded in quality: S_L with a smooth error of 0.5, 1 and 2 mm, and the mean face
METHODS = ("err0.5", "err1.0", "err2.0", "mean")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """B (the generator's benchmark), the raw scans s1..s5 and their units, the four prediction sets,
    and H (the generator's true S_L and scan through the masks stage)."""
    _need()
    from realy_build.core.mesh import read_mesh
    from realy_build.data import load_template_inputs
    from realy_build.masks import transfer, write_subject
    from realy_build.synth import make_sample_predictions, read_truths

    root = tmp_path_factory.mktemp("pipeline")
    B = root / "B"
    r = _run(_cmd("synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(B), "-n", str(N),
                  "--density", "1", "--seed", str(SEED), "--quiet"))
    assert r.returncode == 0, r.stderr
    scans = root / "scans"
    scans.mkdir()
    lines = []
    for k in range(1, N + 1):
        shutil.copy(B / "ground_truth" / str(k) / "scan_raw.obj", scans / f"s{k}.obj")
        t = json.loads((B / "ground_truth" / str(k) / "transform.json").read_text())
        lines.append(f"s{k} {t['mm_per_unit'] / t['s']!r}")
    units = root / "units.txt"
    units.write_text("\n".join(lines) + "\n")
    inputs = load_template_inputs("hifi3d", None, REALY_DATA, None)
    truths = read_truths(B)
    for name in METHODS:
        options = {"kind": "mean"} if name == "mean" else {"kind": "perturbed", "error_mm": float(name[3:])}
        make_sample_predictions(truths, inputs.mesh, root / name, seed=SEED + 1, **options)
    # H: the generator's truth (scan, S_L) through the masks stage, as the pipeline cuts B'
    H = root / "H"
    for k in range(1, N + 1):
        scan = read_mesh(B / "ground_truth" / str(k) / "scan.obj")
        retopo = read_mesh(B / "ground_truth" / str(k) / "retopo.obj")
        res = transfer(scan, retopo, inputs.masks, inputs.keypoint_def.evaluate(retopo.vertices, retopo.faces), str(k))
        write_subject(H, str(k), scan, res)
    shutil.copy(B / "metrical_scale.txt", H / "metrical_scale.txt")
    return {"root": root, "B": B, "H": H, "scans": scans, "units": units, **{m: root / m for m in METHODS}}


@pytest.fixture(scope="module")
def built(data):
    bench = data["root"] / "bench"
    t0 = time.perf_counter()
    r = _run(run_args(data["scans"], bench, data["units"], "--workers", "2"))
    seconds = time.perf_counter() - t0
    assert r.returncode == 0, r.stdout + r.stderr
    return {"bench": bench, "run": r, "seconds": seconds, "tree": _tree(bench)}


# --------------------------------------------------------------------------- the benchmark


def test_the_benchmark_has_reality_s_layout(data, built):
    from realy_build.core.keypoints import read_points
    from realy_build.core.png import read_png
    from realy_build.pipeline_tasks import scan_digest

    bench = built["bench"]
    assert f"{N} of {N} built" in built["run"].stdout
    subjects = json.loads((bench / "subjects.json").read_text())["subjects"]
    assert [(s["id"], Path(s["scan"]).name) for s in subjects] == [(str(k), f"s{k}.obj") for k in range(1, N + 1)]
    for s in subjects:
        assert s["sha256"] == scan_digest(s["scan"])
    scales = (bench / "metrical_scale.txt").read_text().split()
    assert len(scales) == N and all(float(x) > 0 for x in scales)
    for k in range(1, N + 1):
        assert read_points(bench / "REALY_HIFI3D_keypoints" / f"{k}.obj").shape == (85, 3)
        for r in REGIONS:
            assert (bench / "REALY_scan_region" / str(k) / f"{r}.obj").stat().st_size > 10000
        img = bench / "REALY_image" / str(k)
        views = json.loads((img / "views.json").read_text())
        assert len(views["views"]) == 5 and "seconds" not in json.dumps(views)  # run times are not benchmark data
        for v in views["views"]:
            assert read_png(img / v["rgb"]).shape == (128, 128, 3)
            for f in ("depth", "mask", "camera", "light"):
                assert (img / v[f]).is_file()
        crops = json.loads((img / "crop64" / "views.json").read_text())["views"]
        assert len(crops) == 5 and read_png(img / "crop64" / crops[0]["rgb"]).shape == (64, 64, 3)
        for stage, files in (("align", ("alignment.json", "aligned.obj", "frontal.png")),
                             ("wrap", ("retopo.obj", "wrap_report.json", "wrap_heatmap.png")),
                             ("masks", ("regions.png",)), ("render", ("views.json",))):
            for f in files:
                assert (bench / "work" / str(k) / stage / f).is_file(), (k, stage, f)
    summary = json.loads((bench / "report" / "summary.json").read_text())
    assert summary["counts"] == {"subjects": N, "built": N, "failed": 0, "missing": 0}
    assert all(s["wrap"]["wrap_error_mm"] < 0.1 for s in summary["subjects"])  # the paper: 0.047-0.108 mm


def _evaluate(bench: Path, predictions: Path, save: Path) -> dict:
    r = _run([str(Path(sys.executable).parent / "realy-eval"),
             "--REALY_HIFI3D_keypoints", str(bench / "REALY_HIFI3D_keypoints"),
             "--REALY_scan_region", str(bench / "REALY_scan_region"), "--scale_path", str(bench / "metrical_scale.txt"),
             "--prediction", str(predictions), "--template_dir", str(REALY_DATA), "--save", str(save), "--no_plots",
             "--no_error_maps", "--quiet"])
    assert r.returncode == 0, r.stdout + r.stderr
    return {k: v["mean"] for k, v in json.loads((save / "summary.json").read_text())["regions"].items()}


@pytest.fixture(scope="module")
def evaluations(data, built):
    """Regional means (mm) of every method on B (the truth) and B' (built from the raw scans), and
    of two methods on H (the truth's S_L through the masks stage)."""
    out = {}
    for kind in METHODS:
        benches = [("B", data["B"]), ("Bp", built["bench"])]
        if kind in ("err1.0", "mean"):
            benches.append(("H", data["H"]))
        for name, bench in benches:
            out[kind, name] = _evaluate(bench, data[kind], data["root"] / f"eval_{name}_{kind}")
    return out


def test_the_masks_stage_on_the_true_s_l_gives_the_generator_s_benchmark(data, evaluations):
    """One region cut: the masks stage on the exact S_L cuts what the generator cut (IoU >= 0.99 per
    region and subject) and evaluates to the generator's regional means within 2 %."""
    ious = []
    for k in range(1, N + 1):
        with np.load(data["B"] / "ground_truth" / str(k) / "regions.npz") as z:
            for r in REGIONS:
                a = set(z[f"{r}_scan_vertices"].tolist())
                b = set(np.loadtxt(data["H"] / "REALY_scan_region" / str(k) / f"{r}_vertices.txt", dtype=int).tolist())
                ious.append(len(a & b) / len(a | b))
    print(f"region cut, masks stage on the true S_L against the generator's: IoU {min(ious):.4f} at worst")
    assert min(ious) >= 0.99
    for kind in ("err1.0", "mean"):
        for r in REGIONS:
            b, h = evaluations[kind, "B"][r], evaluations[kind, "H"][r]
            assert abs(h - b) <= 0.02 * b, (kind, r, b, h)


def test_evaluation_on_the_built_benchmark_agrees_with_the_truth(evaluations):
    """The contract: per method and region, the built benchmark's mean is within max(10 %, 0.05 mm)
    of the truth's, and the methods are ranked as the truth ranks them in every region (Kendall's
    tau 1 over the pairs whose truth means differ by more than 10 %)."""
    from realy_eval.agreement import ranking_agreement, within

    truth = {k: evaluations[k, "B"] for k in METHODS}
    built = {k: evaluations[k, "Bp"] for k in METHODS}
    worst = 0.0
    for kind in METHODS:
        for r in REGIONS:
            t, b = truth[kind][r], built[kind][r]
            worst = max(worst, abs(b - t) / t)
            print(f"{kind:7s} {r:8s} truth {t:.4f} built {b:.4f} ({100 * (b - t) / t:+.1f} %)"
                  f"{'' if within(t, b) else '  OUTSIDE'}")
    rankings = ranking_agreement(truth, built, REGIONS)
    for rk in rankings:
        print(f"{rk.region:8s} truth {' < '.join(rk.truth_order)}; built {' < '.join(rk.built_order)}; "
              f"tau {rk.tau:.2f} over {rk.pairs} pairs")
    print(f"largest relative difference {100 * worst:.1f} %")
    assert all(within(truth[k][r], built[k][r]) for k in METHODS for r in REGIONS)
    assert all(rk.tau == 1.0 and rk.pairs >= 4 for rk in rankings)


def _keypoint_errors(data, built) -> np.ndarray:
    """(subject, evaluated keypoint) distances in mm between B''s keypoints and the truth's, both
    taken to the raw scan's frame."""
    from realy_build.core.keypoints import read_points
    from realy_build.pipeline_tasks import evaluated_keypoints

    bench, B = built["bench"], data["B"]
    out = []
    for k in range(1, N + 1):
        t = json.loads((B / "ground_truth" / str(k) / "transform.json").read_text())
        a = json.loads((bench / "work" / str(k) / "align" / "alignment.json").read_text())
        kp = read_points(bench / "REALY_HIFI3D_keypoints" / f"{k}.obj")
        kp_raw = ((kp - np.array(a["t"])) / a["scale"]) @ np.array(a["R"])
        gt = read_points(B / "REALY_HIFI3D_keypoints" / f"{k}.obj")
        gt_raw = t["s"] * gt @ np.array(t["R"]).T + np.array(t["t"])
        out.append(np.linalg.norm(kp_raw - gt_raw, axis=1)[list(evaluated_keypoints())] * t["mm_per_unit"] / t["s"])
    return np.array(out)


def test_metrical_scale_against_the_raw_scans(data, built):
    """A distance on B' times its metrical scale is the raw scan's distance in mm (0.1 %)."""
    from realy_build.core.mesh import read_mesh

    bench, B = built["bench"], data["B"]
    scales = [float(x) for x in (bench / "metrical_scale.txt").read_text().split()]
    worst = []
    for k in range(1, N + 1):
        t = json.loads((B / "ground_truth" / str(k) / "transform.json").read_text())
        raw_mm = t["mm_per_unit"] / t["s"]
        raw = read_mesh(B / "ground_truth" / str(k) / "scan_raw.obj").vertices
        nose = read_mesh(bench / "REALY_scan_region" / str(k) / "nose.obj").vertices
        idx = np.loadtxt(bench / "REALY_scan_region" / str(k) / "nose_vertices.txt", dtype=int)
        rng = np.random.default_rng(k)
        i, j = rng.integers(0, len(idx), 200), rng.integers(0, len(idx), 200)
        keep = i != j
        d_b = np.linalg.norm(nose[i] - nose[j], axis=1)[keep] * scales[k - 1]
        d_raw = np.linalg.norm(raw[idx[i]] - raw[idx[j]], axis=1)[keep] * raw_mm
        worst.append(float(np.max(np.abs(d_b / d_raw - 1))))
    print(f"distances x metrical scale against the raw scan's mm: largest relative difference {max(worst):.2e}")
    assert max(worst) < 1e-3


def test_keypoints_against_the_truth(data, built):
    """The 52 keypoints the evaluation uses, in the raw scan's frame: <= 0.2 mm median and <= 0.6 mm
    at the 95th percentile from the truth over all subjects (benchmarks/keypoint_accuracy.py has the
    figures on more subjects, with the wrap before the shape prior and the exact-landmark floor)."""
    e = _keypoint_errors(data, built)
    print(f"keypoints to the truth: median {np.median(e):.3f} mm, p95 {np.quantile(e, 0.95):.3f} mm; median per "
          f"subject {np.round(np.median(e, axis=1), 3)}")
    assert np.median(e) <= 0.2 and np.quantile(e, 0.95) <= 0.6


def test_the_keypoint_uncertainty_is_honest(data, built):
    """Each subject's keypoint uncertainty (work/<id>/wrap/keypoint_uncertainty.json, also in the
    summary) ranks its keypoints like their actual errors (Spearman >= 0.5 over subjects and the
    evaluated keypoints), and the keypoints listed for a check hold most of the error above 0.5 mm."""
    from scipy.stats import spearmanr

    from realy_build.pipeline_tasks import evaluated_keypoints

    e = _keypoint_errors(data, built)
    ev = list(evaluated_keypoints())
    summary = {s["id"]: s for s in json.loads((built["bench"] / "report" / "summary.json").read_text())["subjects"]}
    u, listed = [], np.zeros_like(e, dtype=bool)
    for k in range(1, N + 1):
        doc = json.loads((built["bench"] / "work" / str(k) / "wrap" / "keypoint_uncertainty.json").read_text())
        assert summary[str(k)]["keypoints"]["uncertainty_mm"] == doc["uncertainty_mm"]
        assert summary[str(k)]["keypoints"]["check"] == doc["check"] and set(doc["check"]) <= set(ev)
        u.append(np.asarray(doc["uncertainty_mm"])[ev])
        listed[k - 1, [ev.index(c) for c in doc["check"]]] = True
    rho = spearmanr(np.ravel(u), e.ravel()).correlation
    over = np.maximum(e - 0.5, 0.0)
    share = over[listed].sum() / over.sum() if over.sum() > 0 else 1.0
    print(f"uncertainty against error: Spearman {rho:.3f}; listed: {listed.sum(axis=1).tolist()} keypoints per "
          f"subject, holding {100 * share:.0f} % of the error above 0.5 mm ({int((e > 0.5).sum())} keypoints above)")
    assert rho >= 0.5 and share > 0.5


# ----------------------------------------------------------------------------------- reruns


def test_a_second_run_does_no_work(data, built):
    bench = built["bench"]
    before = {p: p.stat().st_mtime_ns for p in (bench / "work").rglob("stamp.json")}
    t0 = time.perf_counter()
    r = _run(run_args(data["scans"], bench, data["units"], "--workers", "2"))
    seconds = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr
    assert "0 task(s) run" in r.stdout and f"{N} of {N} built" in r.stdout
    assert {p: p.stat().st_mtime_ns for p in (bench / "work").rglob("stamp.json")} == before
    assert _tree(bench) == built["tree"]
    print(f"no-op rerun: {seconds:.2f} s for {N} subjects")
    assert seconds < 5.0


def test_a_new_render_config_rerenders_and_does_not_rewrap(data, built, tmp_path):
    bench = tmp_path / "bench"
    shutil.copytree(built["bench"], bench, symlinks=True)
    stamps = {s: {k: (bench / "work" / str(k) / s / "stamp.json").read_text() for k in range(1, N + 1)}
              for s in ("align", "wrap", "masks", "render")}
    r = _run(run_args(data["scans"], bench, data["units"], "--workers", "2", "--render-set", "cycles.samples=8"))
    assert r.returncode == 0, r.stderr
    assert f"{N} task(s) run" in r.stdout
    for s in ("align", "wrap", "masks"):
        assert {k: (bench / "work" / str(k) / s / "stamp.json").read_text() for k in range(1, N + 1)} == stamps[s]
    for k in range(1, N + 1):
        assert (bench / "work" / str(k) / "render" / "stamp.json").read_text() != stamps["render"][k]
    new = _tree(bench)
    changed = {p for p in new if new[p] != built["tree"][p]}
    assert changed and all(p.startswith("REALY_image/") for p in changed)


def _wait(pred, proc: subprocess.Popen, what: str, timeout: float = 240.0) -> None:
    t0 = time.monotonic()
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (exit {proc.returncode}) before {what}: {proc.stderr.read()[-2000:]}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _kill_group(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)


def _no_half_subject(bench: Path) -> None:
    """Every subject in the benchmark (its keypoint file) has all of its files."""
    for kp in (bench / "REALY_HIFI3D_keypoints").glob("*.obj"):
        sid = kp.stem
        assert all((bench / "REALY_scan_region" / sid / f"{r}.obj").is_file() for r in REGIONS)
        assert (bench / "REALY_image" / sid / "views.json").is_file()
    for sub in ("REALY_HIFI3D_keypoints", "REALY_scan_region", "REALY_image"):
        if (bench / sub).is_dir():
            assert not [p for p in (bench / sub).iterdir() if p.name.startswith(".") and "partial" in p.name
                        and not _alive(p)]


def _alive(p: Path) -> bool:
    from realy_build.core.fileio import pid_alive

    try:
        return pid_alive(int(p.name.rsplit("-", 1)[1].split(".")[0]))
    except ValueError:
        return False


def test_sigkill_in_each_stage_then_a_rerun_equals_an_uninterrupted_run(data, built, tmp_path):
    """The run (client and workers) is killed with SIGKILL while each stage of subject 1 runs;
    each rerun goes on from what was finished, and the last one ends with the same benchmark
    files, byte for byte, as the uninterrupted run of the same scan."""
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(data["scans"] / "s1.obj", scans / "s1.obj")
    bench = tmp_path / "bench"
    work = bench / "work" / "1"

    def running(stage):
        return lambda: any(work.glob(f".{stage}.running-*"))

    def stamp(stage):
        return (work / stage / "stamp.json").is_file()

    killed = []
    for stage, extra in (("align", ()), ("render", ("--stages", "align,render")), ("wrap", ("--stages", "align,wrap")),
                         ("masks", ())):
        proc = subprocess.Popen(run_args(scans, bench, data["units"], "--workers", "1", *extra), cwd=str(ROOT),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            _wait(running(stage), proc, f"{stage} to start")
            time.sleep({"align": 1.0, "render": 0.3, "wrap": 1.0, "masks": 0.2}[stage])
            assert not stamp(stage), f"{stage} finished before the kill"
        finally:
            _kill_group(proc)
        killed.append(stage)
        _no_half_subject(bench)
    r = _run(run_args(scans, bench, data["units"], "--workers", "1"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert killed == ["align", "render", "wrap", "masks"]
    stats = same_benchmark(built["bench"], bench, {"1"})
    print(f"after 4 kills against the uninterrupted run: {stats}")


# ------------------------------------------------------------------------------ distributed


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_on_a_dask_scheduler_with_a_worker_killed_mid_run(data, built, tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1; one worker is killed once
    the first alignment is done: the run still completes, with the LocalCluster run's files."""
    dask = Path(sys.executable).parent / "dask"
    if not dask.is_file():
        pytest.skip("the dask command line is not installed")
    scans = tmp_path / "scans"
    scans.mkdir()
    for k in (1, 2):
        shutil.copy(data["scans"] / f"s{k}.obj", scans / f"s{k}.obj")
    bench = tmp_path / "bench"
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = []

    def start(*args):
        p = subprocess.Popen([str(dask), *args], cwd=str(tmp_path), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        procs.append(p)
        return p

    try:
        start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")
        workers = [start("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard") for _ in range(2)]
        from distributed import Client

        with Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=60)
        run = subprocess.Popen(run_args(scans, bench, data["units"], "--scheduler", address), cwd=str(ROOT),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        procs.append(run)
        _wait(lambda: any((bench / "work").glob("*/align/stamp.json")) if (bench / "work").is_dir() else False, run,
              "the first alignment")
        os.killpg(workers[0].pid, signal.SIGKILL)
        out, err = run.communicate(timeout=600)
        assert run.returncode == 0, out + err
        assert "2 of 2 built" in out
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(30)
    stats = same_benchmark(built["bench"], bench, {"1", "2"})
    print(f"dask scheduler run, one worker killed, against the LocalCluster run: {stats}")


# ------------------------------------------------------------------------------- bad scans


def test_bad_scans_fail_alone_with_one_line_each(data, tmp_path):
    """Empty, no face, two heads, no texture (without --shaded), a landmark file of the wrong size:
    each is its subject's one-line failure; the good scan is built; no input is touched."""
    from realy_build.core.mesh import Mesh, read_mesh
    from realy_build.core.ply import write_ply

    scans, lms = tmp_path / "scans", tmp_path / "landmarks"
    scans.mkdir()
    lms.mkdir()
    good = read_mesh(data["scans"] / "s1.obj")
    skin = np.tile(np.array([[204, 153, 128]], np.uint8), (good.n_vertices, 1))
    write_ply(scans / "a_good.ply", good, vertex_colors_u8=skin)
    (scans / "b_empty.obj").write_text("# nothing\n")
    sphere_v = np.random.default_rng(0).normal(size=(2000, 3))
    sphere_v /= np.linalg.norm(sphere_v, axis=1, keepdims=True)
    from scipy.spatial import ConvexHull

    hull = ConvexHull(sphere_v)
    sv = sphere_v * 80.0
    write_ply(scans / "c_noface.ply", Mesh(sv, hull.simplices.astype(np.int64)),
              vertex_colors_u8=np.tile(skin[:1], (len(sv), 1)))
    ext = np.ptp(good.vertices, axis=0).max()
    two = Mesh(np.vstack([good.vertices, good.vertices + [2 * ext, 0, 0]]),
               np.vstack([good.faces, good.faces + good.n_vertices]))
    write_ply(scans / "d_twoheads.ply", two, vertex_colors_u8=np.vstack([skin, skin]))
    shutil.copy(data["scans"] / "s1.obj", scans / "e_untextured.obj")
    write_ply(scans / "f_badlandmarks.ply", good, vertex_colors_u8=skin)
    np.savetxt(lms / "f_badlandmarks.txt", good.vertices[:10])
    units = tmp_path / "units.txt"
    mm = data["units"].read_text().split()[1]
    units.write_text("".join(f"{p.stem} {mm}\n" for p in scans.iterdir()))
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in [*scans.iterdir(), *lms.iterdir()]}
    bench = tmp_path / "bench"
    cmd = _cmd("run", "--scans", str(scans), "--realy-data", str(REALY_DATA), "--out", str(bench),
               "--scan-unit-mm", str(units), "--scan-landmarks", str(lms), "--stages", "align,wrap,masks", "--quiet")
    r = _run(cmd)
    assert r.returncode == 1
    assert "1 of 6 built; failed: 2, 3, 4, 5, 6" in r.stdout
    lines = [ln for ln in r.stderr.splitlines() if "FAILED" in ln]
    assert len(lines) == 5, r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    expect = {"2": ("b_empty.obj", "no vertices"), "3": ("c_noface.ply", "no face"),
              "4": ("d_twoheads.ply", "connected pieces"), "5": ("e_untextured.obj", "--shaded"),
              "6": ("f_badlandmarks", "landmark count")}
    for sid, (name, words) in expect.items():
        line = next(ln for ln in lines if f"subject {sid}:" in ln)
        assert name in line and words in line, line
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in before} == before
    assert sorted(p.name for p in (bench / "REALY_HIFI3D_keypoints").iterdir()) == ["1.obj"]
    assert (bench / "metrical_scale.txt").read_text().split()[1:] == ["nan"] * 5
    summary = json.loads((bench / "report" / "summary.json").read_text())
    assert [s["status"] for s in summary["subjects"]] == ["built"] + ["failed"] * 5


def test_a_partial_scan_is_built_only_with_a_flag_and_realy_eval_says_so(data, tmp_path):
    """A scan whose chin is cut off (below the middle of the lower lip and the chin) fails with the
    covered fraction of each short region; with --allow-partial it is built and flagged (without
    redoing the alignment or the wrap), transfer.json records the coverage, and realy-eval names
    the partial regions on the subject's line."""
    from realy_build.core.face import face_frame
    from realy_build.core.keypoints import read_points
    from realy_build.core.obj import read_obj, write_obj

    gt = data["B"] / "ground_truth" / "2"
    raw, aligned = read_obj(gt / "scan_raw.obj"), read_obj(gt / "scan.obj")
    kp = read_points(data["B"] / "REALY_HIFI3D_keypoints" / "2.obj")
    frame = face_frame(kp)
    y, k = frame.to_canonical(aligned.vertices)[:, 1], frame.to_canonical(kp)[:, 1]
    part, _ = raw.submesh((y > (k[8] + k[57]) / 2)[raw.faces].all(axis=1))
    scans = tmp_path / "scans"
    scans.mkdir()
    write_obj(scans / "s2.obj", part)
    bench = tmp_path / "bench"
    r = _run(run_args(scans, bench, data["units"], "--stages", "align,wrap,masks", "--workers", "1"))
    assert r.returncode == 1 and "0 of 1 built" in r.stdout
    line = next(ln for ln in r.stderr.splitlines() if "FAILED" in ln)
    assert "subject 1:" in line and "s2.obj" in line and "partial scan: cheek" in line and "--allow-partial" in line
    assert "Traceback" not in r.stderr and not (bench / "REALY_HIFI3D_keypoints" / "1.obj").exists()
    stamps = {s: (bench / "work" / "1" / s / "stamp.json").read_text() for s in ("align", "wrap")}
    r = _run(run_args(scans, bench, data["units"], "--stages", "align,wrap,masks", "--workers", "1", "--allow-partial"))
    assert r.returncode == 0 and "1 of 1 built; 1 task(s) run" in r.stdout, r.stdout + r.stderr
    assert {s: (bench / "work" / "1" / s / "stamp.json").read_text() for s in stamps} == stamps
    doc = json.loads((bench / "REALY_scan_region" / "1" / "transfer.json").read_text())
    assert doc["partial"] and 0.5 < doc["coverage"]["cheek"] < 0.95 and doc["coverage"]["nose"] > 0.95
    summary = json.loads((bench / "report" / "summary.json").read_text())["subjects"][0]
    assert any(f.startswith("partial scan: cheek") for f in summary["flags"])
    pred = tmp_path / "pred"
    pred.mkdir()
    shutil.copy(REALY_DATA / "HIFI3D.obj", pred / "1.obj")
    r = _run([str(Path(sys.executable).parent / "realy-eval"), "--REALY_HIFI3D_keypoints",
              str(bench / "REALY_HIFI3D_keypoints"), "--REALY_scan_region", str(bench / "REALY_scan_region"),
              "--scale_path", str(bench / "metrical_scale.txt"), "--prediction", str(pred), "--template_dir",
              str(REALY_DATA), "--save", str(tmp_path / "eval"), "--no_plots", "--no_error_maps", "--quiet"])
    assert r.returncode == 0, r.stderr
    assert "realy-eval: subject 1: partial scan: cheek" in r.stderr
    assert "subject 1: partial scan: cheek" in (tmp_path / "eval" / "summary.txt").read_text()
    res = json.loads((tmp_path / "eval" / "results.json").read_text())["subjects"][0]
    assert res["status"] == "ok" and res["message"].startswith("partial scan: cheek")


# ---------------------------------------------------------------------------------- report


def test_the_report_opens_in_chromium(built, tmp_path):
    from test_pipeline_report import open_in_browser

    index = built["bench"] / "report" / "index.html"
    shot = tmp_path / "report.png"
    errors, failed, broken, n_images = open_in_browser(index, shot)
    if os.environ.get("REALY_REPORT_SCREENSHOT"):
        shutil.copy(shot, os.environ["REALY_REPORT_SCREENSHOT"])
    assert errors == [] and failed == [] and broken == []
    assert n_images == 1 + 3 * N  # the wrap-error histogram and three thumbnails per subject
