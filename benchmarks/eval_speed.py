"""Seconds per subject of the evaluation (gICP + 4 regions of rICP and bICP), three topologies.

Builds a synthetic benchmark from the HIFI3D template (scan regions of at least 50k vertices in
total per subject), makes predictions in HIFI3D (20k vertices), BFM09 (53k) and FLAME (5k)
topology, and times per subject, in one run:

* ours: ``realy_eval.pipeline.evaluate_subject`` with the default backend (libigl AABB closest points,
  one factorisation reused as CG preconditioner across NICP steps), reading the inputs included;
* the straightforward baseline: the same pipeline with trimesh ``nearest.on_surface`` and a fresh
  ``scipy.sparse.linalg.spsolve`` at every NICP step, as the REALY code works;
* ours using both cores for one subject: ``RegionPool(2)`` (the four regions in two processes)
  and ``RegionPool(3)`` (three, realy-eval's default on 2 cores);
* the batch throughput of ``realy-eval --workers 2`` (both cores) on the same subjects.

``--large``: one subject the size of a real REALY scan (density 4: ~134k scan-region vertices),
HIFI3D predictions; ours in one process and on both cores, each in a fresh process whose peak
memory (max RSS of it and its region process) is recorded, then the public REALY code on the same
files (--official-root, as benchmarks/compare_official.py runs it), and a profile of where our
time goes per region.

Needs REALY's public data folder for the topologies (default: ../shared/anchors/realy_data).
Usage: python benchmarks/eval_speed.py [--subjects 4] [--baseline-subjects 1] [--out FILE]
       python benchmarks/eval_speed.py --large [--official-root /tmp/official/REALY] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import machine_info  # noqa: E402
from realy_build.core.obj import read_obj, write_obj  # noqa: E402
from realy_build.core.scales import read_scales  # noqa: E402
from realy_build.core.transforms import Similarity, random_rotation  # noqa: E402
from realy_build.synth import has_default_shape_model  # noqa: E402
from realy_eval.pipeline import BASELINE, FAST, RegionPool, evaluate_subject, load_ground_truth, load_topology  # noqa: E402
from realy_eval.protocol import PROTOCOLS, REGIONS  # noqa: E402

TOPOLOGIES = ("HIFI3D", "BFM09", "FLAME")


def build_inputs(work: Path, realy_data: Path, n: int, density: int, seed: int) -> Path:
    bench = work / "bench"
    if not has_default_shape_model(bench):
        from realy_build.cli import main as build_main

        rc = build_main(["synth", "--template", "hifi3d", "--realy-data", str(realy_data), "--out", str(bench),
                         "-n", str(n), "--seed", str(seed), "--density", str(density),
                         "--predictions", str(work / "pred_HIFI3D"), "--quiet"])
        if rc:
            raise SystemExit(f"synth failed ({rc})")
    rng = np.random.default_rng(seed)
    for topo in TOPOLOGIES[1:]:
        out = work / f"pred_{topo}"
        if not (out.is_dir() and len(list(out.glob("*.obj"))) == n):
            write_mean_shapes(out, realy_data / f"{topo}.obj", n, rng)
    return bench


def write_mean_shapes(out: Path, mean_obj: Path, n: int, rng) -> None:
    """Predictions ``out/1.obj .. n.obj``: the topology's mean shape, each in a random frame."""
    mean = read_obj(mean_obj)
    for sid in range(1, n + 1):
        move = Similarity(float(rng.uniform(0.5, 2.0)), random_rotation(rng), rng.uniform(-50, 50, 3))
        write_obj(out / f"{sid}.obj", mean.copy(move.apply(mean.vertices)))


def time_subject(bench: Path, pred_dir: Path, sid: int, topology, backend, pool=None) -> dict:
    protocol = PROTOCOLS["realy"]
    t0 = time.perf_counter()
    scales = read_scales(bench / "metrical_scale.txt")
    pred = read_obj(pred_dir / f"{sid}.obj")
    gt = load_ground_truth(sid, bench / "REALY_HIFI3D_keypoints", bench / "REALY_scan_region", scales, protocol,
                           lazy=True)  # as realy-eval does: each region read where it is evaluated
    res = evaluate_subject(pred.vertices, topology, gt, protocol, backend=backend, pool=pool)
    return {"seconds": time.perf_counter() - t0, "errors_mm": res.errors_mm,
            "scan_region_vertices": {r: int(gt.regions[r].vertices.shape[0]) for r in REGIONS}}


def _one(args) -> int:
    """A fresh process timing one subject (``--_one WORK:SID:PROCESSES``): prints JSON with the peak
    memory of this process and of its region processes."""
    import resource

    work, sid, procs, pred = args._one.split(":")
    topo = load_topology("HIFI3D", args.realy_data)
    bench, pred_dir = Path(work) / "bench", Path(work) / pred
    if int(procs) > 1:
        with RegionPool(int(procs)) as pool:
            r = time_subject(bench, pred_dir, int(sid), topo, FAST, pool)
    else:
        r = time_subject(bench, pred_dir, int(sid), topo, FAST)
    r["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    r["region_process_max_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps(r))
    return 0


def _profile_regions(bench: Path, pred_dir: Path, topo, sid: int) -> dict:
    """Seconds per region and, inside bICP, in factorisations, solves and everything else."""
    import realy_build.core.sparse_solve as ss
    import realy_eval.pipeline as pipeline

    spent = {"factor": 0.0, "solve": 0.0, "ricp": 0.0, "nicp": 0.0}

    def timed(name, fn):
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t
        return wrapper

    orig = ss._Symbolic.factor, ss._Symbolic.solve, pipeline.ricp, pipeline.nicp
    ss._Symbolic.factor, ss._Symbolic.solve = timed("factor", orig[0]), timed("solve", orig[1])
    pipeline.ricp, pipeline.nicp = timed("ricp", orig[2]), timed("nicp", orig[3])
    out = {}
    try:
        for r in REGIONS:
            spent.update(factor=0.0, solve=0.0, ricp=0.0, nicp=0.0)
            t0 = time.perf_counter()
            protocol = PROTOCOLS["realy"]
            gt = load_ground_truth(sid, bench / "REALY_HIFI3D_keypoints", bench / "REALY_scan_region",
                                   read_scales(bench / "metrical_scale.txt"), protocol)
            t_read = time.perf_counter() - t0
            res = evaluate_subject(read_obj(pred_dir / f"{sid}.obj").vertices, topo, gt, protocol, regions=(r,))
            out[r] = {"vertices": int(gt.regions[r].vertices.shape[0]), "read_all_s": round(t_read, 3),
                      "region_s": round(time.perf_counter() - t0 - t_read, 3),
                      "ricp_s": round(spent["ricp"], 3), "bicp_nicp_s": round(spent["nicp"], 3),
                      "factorisations_s": round(spent["factor"], 3), "solves_s": round(spent["solve"], 3),
                      "nicp_steps": res.regions[r].nicp_steps, "ricp_iterations": res.regions[r].ricp_iterations}
    finally:
        ss._Symbolic.factor, ss._Symbolic.solve, pipeline.ricp, pipeline.nicp = orig
    return out


def large(args) -> int:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import compare_official as co
    import parity_case as pc

    work = args.work.parent / (args.work.name + "_large")
    bench = build_inputs(work, args.realy_data, 1, 4, args.seed)
    pred_dir = work / "pred_mean"  # the HIFI3D mean face in a random frame, as the issue measured
    if not (pred_dir / "1.obj").is_file():
        write_mean_shapes(pred_dir, args.realy_data / "HIFI3D.obj", 1, np.random.default_rng(args.seed))
    results = {"machine": machine_info(("numpy", "scipy", "libigl", "cholespy", "cvxopt", "pymetis")),
               "case": f"1 subject, HIFI3D template, density 4, seed {args.seed}; HIFI3D mean-face prediction"}
    for label, procs in (("one_process", 1), ("both_cores", 2), ("three_processes", 3)):
        runs = []
        for _ in range(args.repeats):
            out = subprocess.run([sys.executable, __file__, "--realy-data", str(args.realy_data),
                                  "--_one", f"{work}:1:{procs}:{pred_dir.name}"],
                                 check=True, capture_output=True, text=True, cwd=ROOT)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        results[label] = {"seconds": [r["seconds"] for r in runs], "best_s": min(r["seconds"] for r in runs),
                          "max_rss_mb": max(r["max_rss_mb"] for r in runs),
                          "region_process_max_rss_mb": max(r["region_process_max_rss_mb"] for r in runs),
                          "errors_mm": runs[0]["errors_mm"], "scan_region_vertices": runs[0]["scan_region_vertices"]}
        print(f"ours, {label}: {', '.join(f'{x:.2f}' for x in results[label]['seconds'])} s; peak RSS "
              f"{results[label]['max_rss_mb']:.0f} MB (region process {results[label]['region_process_max_rss_mb']:.0f}"
              " MB)", flush=True)
    results["regions"] = _profile_regions(bench, pred_dir, load_topology("HIFI3D", args.realy_data), 1)
    print("per region:", json.dumps(results["regions"]), flush=True)
    why = co.official_missing(args.official_root, args.official_python)
    if why:
        print(f"official: skipped: {why}")
    else:
        off = co.run_official("HIFI3D", bench, pred_dir, args.official_root, args.official_python, work / "official",
                              {"1": pc.subject_fingerprint(bench, pred_dir / "1.obj", "1")}, reuse=False)
        results["official"] = off
        ours = results["one_process"]["errors_mm"]
        rel = max(abs(ours[r] - off["errors_mm"]["1"][r]) / off["errors_mm"]["1"][r] for r in REGIONS)
        results["official_vs_ours_max_rel"] = rel
        print(f"official: {off['wall_seconds']:.1f} s (wall, interpreter start included); x"
              f"{off['wall_seconds'] / results['one_process']['best_s']:.1f} one process, "
              f"x{off['wall_seconds'] / results['both_cores']['best_s']:.1f} both cores (2 processes), "
              f"x{off['wall_seconds'] / results['three_processes']['best_s']:.1f} (3 processes, the default); "
              f"max |rel diff| {rel:.1e}")
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realy-data", type=Path, default=ROOT.parent / "shared" / "anchors" / "realy_data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_eval_speed"))
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--baseline-subjects", type=int, default=1, help="the baseline is slow: time this many")
    ap.add_argument("--density", type=int, default=3)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--large", action="store_true", help="the one-subject case of real size, against the official code")
    ap.add_argument("--repeats", type=int, default=2, help="--large: runs of each of ours")
    ap.add_argument("--official-root", type=Path, default=Path("/tmp/official/REALY"))
    ap.add_argument("--official-python", type=Path, default=Path("/tmp/official/venv/bin/python"))
    ap.add_argument("--_one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._one:
        return _one(args)
    if not (args.realy_data / "HIFI3D.obj").is_file():
        print(f"eval_speed: REALY data folder not found at {args.realy_data}; pass --realy-data", file=sys.stderr)
        return 2
    if args.large:
        return large(args)
    bench = build_inputs(args.work, args.realy_data, args.subjects, args.density, args.seed)
    results = {"machine": machine_info(("numpy", "scipy", "libigl", "cholespy")),
               "subjects": args.subjects, "density": args.density, "topologies": {}}
    for name in TOPOLOGIES:
        topo = load_topology(name, args.realy_data)
        pred_dir = args.work / f"pred_{name}"
        ours = [time_subject(bench, pred_dir, sid, topo, FAST) for sid in range(1, args.subjects + 1)]
        with RegionPool(2) as pool:
            both = [time_subject(bench, pred_dir, sid, topo, FAST, pool) for sid in range(1, args.subjects + 1)]
        with RegionPool(3) as pool:  # realy-eval's default on 2 cores
            three = [time_subject(bench, pred_dir, sid, topo, FAST, pool) for sid in range(1, args.subjects + 1)]
        base = [time_subject(bench, pred_dir, sid, topo, BASELINE) for sid in range(1, args.baseline_subjects + 1)]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "realy_eval.cli",
                        "--REALY_HIFI3D_keypoints", str(bench / "REALY_HIFI3D_keypoints"),
                        "--REALY_scan_region", str(bench / "REALY_scan_region"), "--prediction", str(pred_dir),
                        "--template_topology", name, "--template_dir", str(args.realy_data),
                        "--scale_path", str(bench / "metrical_scale.txt"), "--save", str(args.work / f"out_{name}"),
                        "--workers", "2", "--quiet", "--no_plots"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        batch = (time.perf_counter() - t0) / args.subjects
        same = [ours[i]["seconds"] for i in range(len(base))]
        entry = {
            "prediction_vertices": topo.mesh.n_vertices,
            "scan_region_vertices_per_subject": [sum(o["scan_region_vertices"].values()) for o in ours],
            "ours_seconds": [o["seconds"] for o in ours], "baseline_seconds": [b["seconds"] for b in base],
            "ours_mean_s": float(np.mean([o["seconds"] for o in ours])),
            "both_cores_seconds": [b["seconds"] for b in both],
            "both_cores_mean_s": float(np.mean([b["seconds"] for b in both])),
            "both_cores_same_numbers": all(b["errors_mm"] == o["errors_mm"] for b, o in zip(both, ours)),
            "three_processes_seconds": [b["seconds"] for b in three],
            "three_processes_mean_s": float(np.mean([b["seconds"] for b in three])),
            "three_processes_same_numbers": all(b["errors_mm"] == o["errors_mm"] for b, o in zip(three, ours)),
            "baseline_mean_s": float(np.mean([b["seconds"] for b in base])) if base else None,
            "speedup_same_subjects": float(np.sum([b["seconds"] for b in base]) / np.sum(same)) if base else None,
            "batch_workers2_s_per_subject": batch,
            "max_rel_diff_baseline_vs_ours": float(max((abs(b["errors_mm"][r] - ours[i]["errors_mm"][r])
                                                       / ours[i]["errors_mm"][r]
                                                       for i, b in enumerate(base) for r in REGIONS), default=0.0)),
        }
        results["topologies"][name] = entry
        print(f"{name:7s} pred {entry['prediction_vertices']:6d} v, "
              f"scan regions {entry['scan_region_vertices_per_subject']}"
              f" v: ours {entry['ours_mean_s']:.1f} s/subject (1 process),"
              f" {entry['both_cores_mean_s']:.1f} s (2 processes), {entry['three_processes_mean_s']:.1f} s (3),"
              f" same numbers: {entry['both_cores_same_numbers'] and entry['three_processes_same_numbers']},"
              f" {batch:.1f} s/subject (--workers 2);"
              f" baseline {entry['baseline_mean_s'] or float('nan'):.1f} s/subject;"
              f" speed-up x{entry['speedup_same_subjects'] or float('nan'):.1f};"
              f" max |rel diff| {entry['max_rel_diff_baseline_vs_ours']:.1e}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
