"""Seconds per subject of the evaluation (gICP + 4 regions of rICP and bICP), three topologies.

Builds a synthetic benchmark from the HIFI3D template (scan regions of at least 50k vertices in
total per subject), makes predictions in HIFI3D (20k vertices), BFM09 (53k) and FLAME (5k)
topology, and times per subject, in one run:

* ours: ``realy_eval.pipeline.evaluate_subject`` with the default backend (libigl AABB closest points,
  one factorisation reused as CG preconditioner across NICP steps), reading the inputs included;
* the straightforward baseline: the same pipeline with trimesh ``nearest.on_surface`` and a fresh
  ``scipy.sparse.linalg.spsolve`` at every NICP step, as the REALY code works;
* the batch throughput of ``realy-eval --workers 2`` (both cores) on the same subjects.

Needs REALY's public data folder for the topologies (default: ../shared/anchors/realy_data).
Usage: python benchmarks/eval_speed.py [--subjects 4] [--baseline-subjects 1] [--out FILE]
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
from realy_eval.pipeline import BASELINE, FAST, evaluate_subject, load_ground_truth, load_topology  # noqa: E402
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
        if out.is_dir() and len(list(out.glob("*.obj"))) == n:
            continue
        mean = read_obj(realy_data / f"{topo}.obj")
        for sid in range(1, n + 1):  # the topology's mean shape in a random frame
            move = Similarity(float(rng.uniform(0.5, 2.0)), random_rotation(rng), rng.uniform(-50, 50, 3))
            write_obj(out / f"{sid}.obj", mean.copy(move.apply(mean.vertices)))
    return bench


def time_subject(bench: Path, pred_dir: Path, sid: int, topology, backend) -> dict:
    protocol = PROTOCOLS["realy"]
    t0 = time.perf_counter()
    scales = read_scales(bench / "metrical_scale.txt")
    pred = read_obj(pred_dir / f"{sid}.obj")
    gt = load_ground_truth(sid, bench / "REALY_HIFI3D_keypoints", bench / "REALY_scan_region", scales, protocol)
    res = evaluate_subject(pred.vertices, topology, gt, protocol, backend=backend)
    return {"seconds": time.perf_counter() - t0, "errors_mm": res.errors_mm,
            "scan_region_vertices": {r: int(gt.regions[r].vertices.shape[0]) for r in REGIONS}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realy-data", type=Path, default=ROOT.parent / "shared" / "anchors" / "realy_data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_eval_speed"))
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--baseline-subjects", type=int, default=1, help="the baseline is slow: time this many")
    ap.add_argument("--density", type=int, default=3)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    if not (args.realy_data / "HIFI3D.obj").is_file():
        print(f"eval_speed: REALY data folder not found at {args.realy_data}; pass --realy-data", file=sys.stderr)
        return 2
    bench = build_inputs(args.work, args.realy_data, args.subjects, args.density, args.seed)
    results = {"machine": machine_info(("numpy", "scipy", "libigl", "cholespy")),
               "subjects": args.subjects, "density": args.density, "topologies": {}}
    for name in TOPOLOGIES:
        topo = load_topology(name, args.realy_data)
        pred_dir = args.work / f"pred_{name}"
        ours = [time_subject(bench, pred_dir, sid, topo, FAST) for sid in range(1, args.subjects + 1)]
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
            "baseline_mean_s": float(np.mean([b["seconds"] for b in base])),
            "speedup_same_subjects": float(np.sum([b["seconds"] for b in base]) / np.sum(same)),
            "batch_workers2_s_per_subject": batch,
            "max_rel_diff_baseline_vs_ours": float(max(abs(b["errors_mm"][r] - ours[i]["errors_mm"][r])
                                                       / ours[i]["errors_mm"][r]
                                                       for i, b in enumerate(base) for r in REGIONS)),
        }
        results["topologies"][name] = entry
        print(f"{name:7s} pred {entry['prediction_vertices']:6d} v, "
              f"scan regions {entry['scan_region_vertices_per_subject']}"
              f" v: ours {entry['ours_mean_s']:.1f} s/subject (1 process), {batch:.1f} s/subject (--workers 2);"
              f" baseline {entry['baseline_mean_s']:.1f} s/subject; speed-up x{entry['speedup_same_subjects']:.1f};"
              f" max |rel diff| {entry['max_rel_diff_baseline_vs_ours']:.1e}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
