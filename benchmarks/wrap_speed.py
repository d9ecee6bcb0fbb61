"""Wrap speed: realy_build.wrap vs trimesh.registration.nricp_amberg, 20k-vertex template onto a >= 150k-vertex scan.

Acceptance item: wrap the HIFI3D template (20,481 vertices) onto a scan of at least 150k vertices
in <= 30 s on this 2-core machine; in the same run, trimesh's ``nricp_amberg`` on the same input
with the same number of stiffness stages; report both times and both wrap errors. Goal: >= 10x
faster at equal or lower wrap error.

What it measures, in one run:

1. The input: a synthetic subject (``realy-build synth --template hifi3d -n 1 --seed 5 --density 4
   --noise-mm 0.05``) under ``WORK/bench``, whose ground truth S_L (template topology) is known.
   The scan is ``ground_truth/1/scan.obj`` (density 4 gives 167,360 vertices; the density is raised
   until the scan has ``--min-scan-vertices``). Scan landmarks: the subject's 85 keypoints
   (``REALY_HIFI3D_keypoints/1.obj``) plus seeded Gaussian noise of ``--landmark-noise-mm`` (1 mm)
   per coordinate, converted to scan units with the subject's metrical scale (``metrical_scale.txt``
   line 1, mm per unit). Template masks: ``WORK/bench/template_masks``; the facial region is
   ``realy_build.template_masks.face_part_mask`` with the default 12 mm margin (``FACE_MARGIN_MM``),
   as ``realy-build wrap``.
   The bench folder is reused by later runs with the same options (``--fresh`` rebuilds it).
2. Ours: ``realy_build.wrap.wrap`` (its thin-plate pre-warp, then the schedule ``WRAP_STAGES``,
   5 stages x 5 steps), wall clock with the inputs already in memory; it includes the spike
   removal and its own wrap-error computation. Run ``--repeat`` times (default 2); ``seconds`` is their mean.
3. Baseline: ``trimesh.registration.nricp_amberg`` (Amberg's optimal-step NICP with a fresh
   ``scipy.sparse.linalg.spsolve`` each iteration), whole template as the source, the scan mesh as
   the target (closest points on faces), in a fresh process (``--baseline-timeout`` can stop it).
   Same coordinates as wrap.py (centred on the template's bounding box and divided by its diagonal,
   mapped back afterwards), same landmarks (template vertex = the keypoint triangle's corner with the
   largest barycentric weight, as wrap.py's ``_landmark_vertices``, with the same noisy targets),
   ``distance_threshold`` = wrap.py's 10 mm rejection distance, gamma = 1, and the same stages
   ``[stiffness, landmark weight, normal weight, max iterations]`` with WRAP_STAGES' landmark
   weights and max iterations, the normal weight ``--baseline-normal-weight`` (0.5, trimesh's
   default) and ``eps`` = ``--baseline-eps`` (default -inf: every stage runs its 5 iterations, 25 in
   all, as ours does; ``--baseline-eps=0`` ends a stage as soon as trimesh's weighted error stops
   decreasing, 25-28 iterations here). Stiffness, two variants (``--baseline-variants``):

   * ``same``: WRAP_STAGES' stiffness values as they are. trimesh weights every edge row of the
     stiffness term by 1 / edge length and lists each interior edge twice (``mesh.edges``), so this
     is about 240x stiffer per average edge than wrap.py's unweighted incidence matrix.
   * ``edge-matched``: stiffness x mean edge length / sqrt(2) (normalised units), so that an edge of
     average length carries wrap.py's stiffness.

   Only ``baseline seconds`` = the ``nricp_amberg`` call is timed (converting to trimesh meshes and
   computing its wrap error afterwards are not). One change to trimesh is needed: its
   ``proximity.closest_point`` raises ``MemoryError`` ("candidate faces exceeds _MEMORY_LIMIT", 45M
   candidates) for this input, because the back-of-head vertices lie 100-200 mm from the face scan
   and their search boxes contain most of the scan. The benchmark therefore patches
   ``trimesh.proximity.closest_point`` (``--baseline-closest``):

   * ``culled`` (default): a point whose nearest scan vertex is farther than distance_threshold +
     the scan's longest edge cannot be within the threshold (weight 0 in nricp_amberg), so it gets
     that vertex instead of a surface query; the others go through trimesh's own closest_point in
     chunks of 2,000 points. nricp_amberg's result is unchanged by this; it only makes the
     baseline faster.
   * ``chunked``: trimesh's closest_point for all points in chunks (exact stock behaviour without
     the memory limit; about 80 s per iteration here).

4. For both results: the wrap error (``realy_build.wrap.wrap_error``, the same function as wrap's own
   report: scan-to-S_L distances over the facial region, mm: mean, median, p95), the landmark error
   (landmark vertices to the noisy scan landmarks, as wrap's report), the keypoint error (the
   template's barycentric keypoints on the result vs the noise-free ground-truth keypoints) and
   the vertex error (mean distance to the ground-truth S_L over the template's facial-region
   vertices, same topology), all in mm.

Timings are wall clock on a possibly shared machine: the 1-minute load average is recorded before
and after every method (``os.getloadavg()``).

Usage::

    .venv/bin/python benchmarks/wrap_speed.py [--out results.json] [--work DIR] [--realy-data DIR]
        [--repeat N] [--baseline-variants same,edge-matched] [--baseline-timeout SEC] [--no-baseline]

Needs REALY's public data folder (HIFI3D.obj, HIFI3D.txt); default ../shared/anchors/realy_data
relative to the repository root (exit code 2 when missing).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import machine_info  # noqa: E402
from realy_build.synth import has_default_shape_model  # noqa: E402
from realy_build.template_masks import FACE_MARGIN_MM  # noqa: E402
from realy_build.wrap import WRAP_STAGES, WrapOptions, _landmark_vertices, wrap, wrap_error  # noqa: E402

SUBJECT = "1"
VARIANTS = ("same", "edge-matched")


def load_avg() -> float:
    return round(os.getloadavg()[0], 2)


# ------------------------------------------------------------------------------------ inputs


def _synth_matches(bench: Path, density: int, seed: int, noise_mm: float) -> bool:
    try:
        meta = json.loads((bench / "synth.json").read_text())
    except (OSError, ValueError):
        return False
    o = meta.get("options", {})
    return (has_default_shape_model(bench) and meta.get("template") == "hifi3d" and meta.get("seed") == seed
            and meta.get("n_subjects") == 1 and o.get("density") == density and o.get("noise_mm") == noise_mm
            and o.get("holes") == 0)


def build_bench(work: Path, realy_data: Path, density: int, seed: int, noise_mm: float, min_scan: int,
                fresh: bool) -> tuple[Path, int, int]:
    """The synthetic subject; returns (bench folder, density used, scan vertex count)."""
    from realy_build.cli import main as build_main
    from realy_build.core.obj import read_obj

    bench = work / "bench"
    while True:
        if fresh or not _synth_matches(bench, density, seed, noise_mm):
            if bench.exists():
                shutil.rmtree(bench)
            argv = ["synth", "--template", "hifi3d", "--realy-data", str(realy_data), "--out", str(bench), "-n", "1",
                    "--seed", str(seed), "--density", str(density), "--noise-mm", repr(noise_mm), "--quiet"]
            print("building the input: realy-build " + " ".join(argv), flush=True)
            rc = build_main(argv)
            if rc:
                raise SystemExit(f"wrap_speed: realy-build synth failed (exit code {rc})")
        else:
            print(f"reusing the input in {bench} (density {density}, seed {seed})", flush=True)
        n_scan = read_obj(bench / "ground_truth" / SUBJECT / "scan.obj").n_vertices
        if n_scan >= min_scan:
            return bench, density, n_scan
        print(f"scan has {n_scan} vertices < {min_scan}: raising the density to {density + 1}", flush=True)
        density += 1
        fresh = True


def load_inputs(bench: Path, realy_data: Path, noise_mm: float, seed: int) -> dict:
    from realy_build.core.keypoints import read_points
    from realy_build.core.mesh import read_mesh
    from realy_build.data import load_template_inputs
    from realy_build.template_masks import face_part_mask

    inputs = load_template_inputs("hifi3d", None, realy_data, bench / "template_masks")
    gt_dir = bench / "ground_truth" / SUBJECT
    scan = read_mesh(gt_dir / "scan.obj", SUBJECT)
    truth = read_mesh(gt_dir / "retopo.obj", SUBJECT)
    keypoints_true = read_points(bench / "REALY_HIFI3D_keypoints" / f"{SUBJECT}.obj", SUBJECT)
    mm_per_unit = float(np.loadtxt(bench / "metrical_scale.txt", ndmin=1)[0])
    rng = np.random.default_rng(seed)
    landmarks = keypoints_true + rng.normal(0.0, noise_mm, keypoints_true.shape) / mm_per_unit
    facial_faces = face_part_mask(inputs.mesh, inputs.masks, inputs.mm_per_unit, FACE_MARGIN_MM)
    if truth.n_vertices != inputs.mesh.n_vertices:
        raise SystemExit("wrap_speed: the ground-truth S_L is not in the template's topology")
    return {"inputs": inputs, "scan": scan, "truth": truth, "keypoints_true": keypoints_true, "landmarks": landmarks,
            "mm_per_unit": mm_per_unit, "facial_faces": facial_faces}


def accuracy(d: dict, vertices: np.ndarray) -> dict:
    """Wrap error, landmark, keypoint and ground-truth vertex errors of a result in the template topology."""
    tpl = d["inputs"].mesh
    mpu = d["mm_per_unit"]
    err = wrap_error(d["scan"], tpl.copy(vertices), d["facial_faces"], mpu)
    lmk_v = _landmark_vertices(tpl, d["inputs"].keypoint_def, d["inputs"].keypoints)
    lmk = np.linalg.norm(vertices[lmk_v] - d["landmarks"], axis=1) * mpu
    kp = np.linalg.norm(d["inputs"].keypoint_def.evaluate(vertices, tpl.faces) - d["keypoints_true"], axis=1) * mpu
    facial_v = np.zeros(tpl.n_vertices, dtype=bool)
    facial_v[tpl.faces[d["facial_faces"]].ravel()] = True
    ve = np.linalg.norm(vertices[facial_v] - d["truth"].vertices[facial_v], axis=1) * mpu
    return {"wrap_error_mm": err["wrap_error_mm"], "wrap_error_median_mm": err["median_mm"],
            "wrap_error_p95_mm": err["p95_mm"], "wrap_error_rms_mm": err["rms_mm"], "wrap_error_max_mm": err["max_mm"],
            "wrap_error_scan_vertices": err["n_scan_vertices"],
            "landmark_error_mm": {"mean": float(lmk.mean()), "max": float(lmk.max())},
            "keypoint_error_vs_truth_mm": {"mean": float(kp.mean()), "max": float(kp.max())},
            "vertex_error_vs_truth_mm": {"mean": float(ve.mean()), "median": float(np.median(ve)),
                                         "p95": float(np.quantile(ve, 0.95)), "max": float(ve.max()),
                                         "n_vertices": int(facial_v.sum())}}


# -------------------------------------------------------------------------------------- ours


def run_ours(d: dict, repeat: int, args) -> dict:
    inp = d["inputs"]
    runs, result = [], None
    for k in range(repeat):
        l0 = load_avg()
        t0 = time.perf_counter()
        result = wrap(d["scan"], inp.mesh, inp.keypoint_def, inp.keypoints, d["landmarks"], d["facial_faces"],
                      WrapOptions(mm_per_unit=d["mm_per_unit"]), subject=SUBJECT)
        dt = time.perf_counter() - t0
        runs.append({"seconds": dt, "report_seconds": result.report["seconds"], "load_avg_1min": [l0, load_avg()]})
        print(f"ours run {k + 1}/{repeat}: {dt:.2f} s (wrap error {result.report['wrap_error_mm']:.4f} mm; "
              f"load {l0:.2f} -> {load_avg():.2f})", flush=True)
    r = result.report
    save_mesh(d, args, "ours", result.retopo.vertices)
    return {"method": "realy_build.wrap.wrap (WRAP_STAGES)", "seconds": float(np.mean([x["seconds"] for x in runs])),
            "runs": runs, "nicp_steps": r["nicp"]["steps"], "factorizations": r["nicp"]["factorizations"],
            "cg_iterations": r["nicp"]["cg_iterations"], "spikes": r["spike_removal"]["spikes"],
            "report_wrap_error_mm": r["wrap_error_mm"], **accuracy(d, result.retopo.vertices)}


# ---------------------------------------------------------------------------------- baseline


def baseline_steps(variant: str, mean_edge: float, normal_weight: float) -> list[list[float]]:
    k = 1.0 if variant == "same" else mean_edge / np.sqrt(2.0)
    return [[float(s.stiffness * k), float(s.landmark_weight), float(normal_weight), int(s.max_steps)]
            for s in WRAP_STAGES]


def _patch_closest_point(mode: str, threshold: float, log: list, t_start: list):
    """Replace trimesh.proximity.closest_point (see the module docstring); every call is one
    nricp_amberg iteration, logged with its time."""
    import trimesh.proximity as prox

    original = prox.closest_point
    cache: dict = {}

    def exact(mesh, points, chunk=2000):
        out = [np.empty((len(points), 3)), np.empty(len(points)), np.empty(len(points), dtype=np.int64)]
        start = 0
        while start < len(points):
            stop = min(start + chunk, len(points))
            try:
                c, dist, tid = original(mesh, points[start:stop])
            except MemoryError:
                if chunk == 1:
                    raise
                chunk = max(1, chunk // 4)
                continue
            out[0][start:stop], out[1][start:stop], out[2][start:stop] = c, dist, tid
            start = stop
        return tuple(out)

    def patched(mesh, points):
        t0 = time.perf_counter()
        points = np.asarray(points, dtype=np.float64)
        if mode == "chunked":
            res = exact(mesh, points)
            n_exact = len(points)
        else:
            key = id(mesh)
            if key not in cache:
                e = mesh.vertices[mesh.edges_unique]
                vf = np.empty(len(mesh.vertices), dtype=np.int64)
                vf[mesh.faces.ravel()] = np.repeat(np.arange(len(mesh.faces)), 3)
                cache[key] = (float(np.linalg.norm(e[:, 0] - e[:, 1], axis=1).max()), vf)
            longest, vertex_face = cache[key]
            dv, iv = mesh.kdtree.query(points)
            near = dv - longest <= threshold  # the others are farther than the threshold from the surface
            res = [mesh.vertices[iv].copy(), dv.copy(), vertex_face[iv].copy()]
            if near.any():
                c, dist, tid = exact(mesh, points[near])
                res[0][near], res[1][near], res[2][near] = c, dist, tid
            res = tuple(res)
            n_exact = int(near.sum())
        now = time.perf_counter()
        log.append({"t_start": t0 - t_start[0], "query_s": now - t0, "exact_points": n_exact})
        print(f"  baseline iteration {len(log)}: starts at {t0 - t_start[0]:.1f} s, closest points {now - t0:.1f} s "
              f"({n_exact} points queried exactly), load {load_avg():.2f}", flush=True)
        return res

    prox.closest_point = patched


def baseline_child(payload: dict, out_q) -> None:
    """Runs in a fresh process: one nricp_amberg call on the normalised input."""
    import trimesh
    from trimesh.registration import nricp_amberg

    src = trimesh.Trimesh(payload["tv"], payload["tf"], process=False)
    tgt = trimesh.Trimesh(payload["sv"], payload["sf"], process=False)
    assert abs(src.scale - 1.0) < 1e-9, src.scale  # nricp_amberg re-normalises by this: a no-op scale
    log: list = []
    t_start = [0.0]
    _patch_closest_point(payload["closest"], payload["distance_threshold"], log, t_start)
    l0 = load_avg()
    t_start[0] = time.perf_counter()
    result = nricp_amberg(src, tgt, source_landmarks=payload["landmarks"], target_positions=payload["targets"],
                          steps=payload["steps"], eps=payload["eps"], gamma=1,
                          distance_threshold=payload["distance_threshold"], return_records=False, use_faces=True,
                          use_vertex_normals=True, neighbors_count=8)
    dt = time.perf_counter() - t_start[0]
    out_q.put({"vertices": np.asarray(result), "seconds": dt, "iterations": len(log), "log": log,
               "load_avg_1min": [l0, load_avg()]})


def run_baseline(d: dict, variant: str, args) -> dict:
    tpl = d["inputs"].mesh
    lo, hi = tpl.vertices.min(axis=0), tpl.vertices.max(axis=0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    tv = (tpl.vertices - centre) / size
    ue = np.unique(np.sort(np.concatenate([tpl.faces[:, [0, 1]], tpl.faces[:, [1, 2]], tpl.faces[:, [2, 0]]]), axis=1),
                   axis=0)
    mean_edge = float(np.linalg.norm(tv[ue[:, 0]] - tv[ue[:, 1]], axis=1).mean())
    steps = baseline_steps(variant, mean_edge, args.baseline_normal_weight)
    lmk = _landmark_vertices(tpl, d["inputs"].keypoint_def, d["inputs"].keypoints)
    thr = WrapOptions().reject_distance_mm / d["mm_per_unit"] / size
    payload = {"tv": tv, "tf": tpl.faces, "sv": (d["scan"].vertices - centre) / size, "sf": d["scan"].faces,
               "landmarks": lmk, "targets": (d["landmarks"] - centre) / size, "steps": steps, "eps": args.baseline_eps,
               "distance_threshold": thr, "closest": args.baseline_closest}
    call = (f"trimesh.registration.nricp_amberg(source_mesh=Trimesh(template, process=False), "
            f"target_geometry=Trimesh(scan, process=False), source_landmarks=<{lmk.size} vertex indices>, "
            f"target_positions=<{lmk.size} noisy landmarks>, steps={steps}, eps={args.baseline_eps}, gamma=1, "
            f"distance_threshold={thr:.6g}, return_records=False, use_faces=True, use_vertex_normals=True, "
            f"neighbors_count=8)  # coordinates: (x - {np.round(centre, 6).tolist()}) / {size:.6g}")
    print(f"baseline ({variant}): {call}", flush=True)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=baseline_child, args=(payload, q), daemon=True)
    proc.start()
    timeout = args.baseline_timeout if args.baseline_timeout > 0 else None
    try:
        res = q.get(timeout=timeout)
    except queue.Empty:
        proc.terminate()
        proc.join()
        print(f"baseline ({variant}): stopped after the {args.baseline_timeout:.0f} s timeout", flush=True)
        return {"method": f"trimesh nricp_amberg ({variant})", "variant": variant, "timed_out": True,
                "seconds": None, "timeout_s": args.baseline_timeout, "call": call, "steps": steps}
    proc.join()
    vertices = res.pop("vertices") * size + centre
    print(f"baseline ({variant}): {res['seconds']:.1f} s, {res['iterations']} iterations", flush=True)
    save_mesh(d, args, f"baseline_{variant}", vertices)
    return {"method": f"trimesh nricp_amberg ({variant})", "variant": variant, "timed_out": False, **res,
            "call": call, "steps": steps, "stiffness_factor": steps[0][0] / WRAP_STAGES[0].stiffness,
            "mean_edge_normalised": mean_edge, "closest_point_patch": args.baseline_closest,
            **accuracy(d, vertices)}


# -------------------------------------------------------------------------------------- main


def code_state() -> dict:
    """What was measured: the git commit, whether realy_build/ differs from it, and the hashes of
    the wrap code as imported (other work may edit the files while a benchmark runs)."""
    import hashlib
    import subprocess

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    files = ("realy_build/wrap.py", "realy_build/core/nicp.py", "realy_build/core/geometry.py",
             "realy_build/core/sparse_solve.py")
    return {"commit": git("rev-parse", "HEAD"), "realy_build_changes": git("status", "--short", "realy_build"),
            "sha256": {f: hashlib.sha256((ROOT / f).read_bytes()).hexdigest()[:16] for f in files}}


def save_mesh(d: dict, args, name: str, vertices: np.ndarray) -> None:
    if args.save_meshes:
        from realy_build.core.obj import write_obj

        path = args.work / "results" / f"{name}.obj"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_obj(path, d["inputs"].mesh.copy(vertices), precision=8)
        print(f"wrote {path}", flush=True)


def _finite(x):
    """Strict JSON: non-finite floats (an eps of -inf, a NaN error) as strings."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def table(rows: list[dict]) -> str:
    head = (f"{'method':34s} {'s':>8s} {'wrap mean':>9s} {'median':>7s} {'p95':>7s} {'vertex':>7s} "
            f"{'lmk':>6s} {'kp-gt':>6s}  (mm)")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.get("timed_out"):
            lines.append(f"{r['method']:34s} {'>' + str(int(r['timeout_s'])):>8s}  timed out")
            continue
        lines.append(f"{r['method']:34s} {r['seconds']:8.1f} {r['wrap_error_mm']:9.4f} "
                     f"{r['wrap_error_median_mm']:7.4f} {r['wrap_error_p95_mm']:7.4f} "
                     f"{r['vertex_error_vs_truth_mm']['mean']:7.4f} "
                     f"{r['landmark_error_mm']['mean']:6.3f} {r['keypoint_error_vs_truth_mm']['mean']:6.3f}")
    return "\n".join(lines)


def add_input_arguments(ap: argparse.ArgumentParser) -> None:
    """The synthetic subject's options (also used by benchmarks/wrap_rbf_check.py)."""
    ap.add_argument("--realy-data", type=Path, default=ROOT.parent / "shared" / "anchors" / "realy_data",
                    help="REALY's public data folder with HIFI3D.obj/.txt (default: ../shared/anchors/realy_data)")
    ap.add_argument("--density", type=int, default=4, help="synth scan density (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=5,
                    help="synth seed, also seeds the landmark noise (default: %(default)s)")
    ap.add_argument("--noise-mm", type=float, default=0.05, help="synth scan noise (default: %(default)s)")
    ap.add_argument("--landmark-noise-mm", type=float, default=1.0,
                    help="Gaussian noise per landmark coordinate, mm (default: %(default)s)")
    ap.add_argument("--min-scan-vertices", type=int, default=150_000,
                    help="raise the density until the scan has this many vertices (default: %(default)s)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_wrap_speed"),
                    help="work folder for the synthetic input (default: %(default)s)")
    add_input_arguments(ap)
    ap.add_argument("--fresh", action="store_true", help="rebuild the synthetic input even if it exists")
    ap.add_argument("--repeat", type=int, default=2, help="runs of ours (default: %(default)s)")
    ap.add_argument("--no-baseline", action="store_true", help="time ours only")
    ap.add_argument("--save-meshes", action="store_true",
                    help="write each method's result as WORK/results/<method>.obj (template topology)")
    ap.add_argument("--baseline-variants", default=",".join(VARIANTS),
                    help="comma list of stiffness variants: same, edge-matched (default: %(default)s)")
    ap.add_argument("--baseline-normal-weight", type=float, default=0.5,
                    help="wn of every stage (default: %(default)s)")
    ap.add_argument("--baseline-eps", type=float, default=float("-inf"),
                    help="nricp_amberg eps: a stage ends when the error decreases by no more than this "
                         "(default: -inf, every stage runs its max iterations as ours does; --baseline-eps=0 "
                         "ends a stage when the error stops decreasing)")
    ap.add_argument("--baseline-closest", choices=("culled", "chunked"), default="culled",
                    help="how trimesh.proximity.closest_point is patched (default: %(default)s)")
    ap.add_argument("--baseline-timeout", type=float, default=0.0,
                    help="stop a baseline run after this many seconds (default: 0 = no limit)")
    args = ap.parse_args(argv)
    variants = [v.strip() for v in args.baseline_variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"unknown baseline variant(s) {bad}; choose from {VARIANTS}")
    if not (args.realy_data / "HIFI3D.obj").is_file() or not (args.realy_data / "HIFI3D.txt").is_file():
        print(f"wrap_speed: REALY data folder with HIFI3D.obj and HIFI3D.txt not found at {args.realy_data}; "
              "pass --realy-data DIR", file=sys.stderr)
        return 2

    machine = machine_info(("numpy", "scipy", "trimesh", "libigl", "cholespy", "rtree"))
    code = code_state()
    print(f"machine: {machine['cpu_count']} cpus, {machine['cpu_model']}, load {machine['load_avg_at_start']}",
          flush=True)
    bench, density, n_scan = build_bench(args.work, args.realy_data, args.density, args.seed, args.noise_mm,
                                         args.min_scan_vertices, args.fresh)
    d = load_inputs(bench, args.realy_data, args.landmark_noise_mm, args.seed)
    tpl = d["inputs"].mesh
    print(f"template {tpl.n_vertices} vertices / {tpl.n_faces} faces; scan {d['scan'].n_vertices} vertices / "
          f"{d['scan'].n_faces} faces; {len(d['landmarks'])} landmarks (+{args.landmark_noise_mm} mm noise); "
          f"{d['mm_per_unit']:.4f} mm per unit", flush=True)

    ours = run_ours(d, args.repeat, args)
    rows = [ours]
    baselines = []
    if not args.no_baseline:
        for v in variants:
            baselines.append(run_baseline(d, v, args))
            rows.append(baselines[-1])
    comparisons = {}
    for b in baselines:
        if b.get("timed_out"):
            comparisons[b["variant"]] = {"ratio_baseline_over_ours": f"> {b['timeout_s'] / ours['seconds']:.1f}"}
            continue
        comparisons[b["variant"]] = {
            "ratio_baseline_over_ours": b["seconds"] / ours["seconds"],
            "ours_wrap_error_equal_or_lower": bool(ours["wrap_error_mm"] <= b["wrap_error_mm"]),
            "ours_vertex_error_equal_or_lower": bool(ours["vertex_error_vs_truth_mm"]["mean"]
                                                     <= b["vertex_error_vs_truth_mm"]["mean"]),
            "goal_10x_at_equal_or_lower_error": bool(b["seconds"] / ours["seconds"] >= 10
                                                     and ours["wrap_error_mm"] <= b["wrap_error_mm"])}
    print()
    print(table(rows))
    print(f"\nscan vertices {n_scan} (density {density}); ours {ours['seconds']:.1f} s "
          f"({'meets' if ours['seconds'] <= 30 else 'misses'} the 30 s target)")
    for v, c in comparisons.items():
        r = c["ratio_baseline_over_ours"]
        if isinstance(r, str):
            print(f"baseline {v}: ratio {r}")
        else:
            print(f"baseline {v}: ratio {r:.1f}x; ours wrap error equal or lower: "
                  f"{c['ours_wrap_error_equal_or_lower']}; goal (>= 10x at equal or lower error): "
                  f"{c['goal_10x_at_equal_or_lower_error']}")
    machine["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    print(f"load average at start {machine['load_avg_at_start']}, at end {machine['load_avg_at_end']}")
    if args.out:
        result = {"acceptance": "20k-vertex template onto a >= 150k-vertex scan in <= 30 s; >= 10x faster than "
                                "trimesh nricp_amberg (same input, same number of stiffness stages) at equal or "
                                "lower wrap error",
                  "machine": machine, "code": code, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                  "input": {"bench": str(bench), "density": density, "seed": args.seed, "scan_noise_mm": args.noise_mm,
                            "landmark_noise_mm_per_coordinate": args.landmark_noise_mm,
                            "template_vertices": tpl.n_vertices, "template_faces": tpl.n_faces,
                            "scan_vertices": d["scan"].n_vertices, "scan_faces": d["scan"].n_faces,
                            "landmarks": int(len(d["landmarks"])), "mm_per_unit": d["mm_per_unit"],
                            "facial_faces": int(d["facial_faces"].sum()), "face_margin_mm": FACE_MARGIN_MM},
                  "wrap_stages": [[s.stiffness, s.landmark_weight, s.epsilon, s.max_steps] for s in WRAP_STAGES],
                  "ours": ours, "baselines": baselines, "comparisons": comparisons,
                  "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(_finite(result), indent=1, allow_nan=False) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
