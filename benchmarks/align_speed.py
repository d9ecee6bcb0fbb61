"""Seconds per scan for the alignment stage, from a random pose to convergence.

    .venv/bin/python benchmarks/align_speed.py [--runs 5] [--detector mediapipe] [--shaded]
                                               [--baseline-runs 1] [--out results.json]

The scan is menpo3d's textured head scan ``james`` (6,393 vertices, 12,228 triangles, a
2,048 x 2,048 JPEG), put in a seeded random pose (scale 0.5-2x, any rotation, translations up to
500 mm) per run and aligned to menpo3d's template from scratch (automatic start: 24 candidate
views, then the render -> detect -> lift -> solve loop). Each run is timed end to end inside one
process (Blender's scene set-up, candidate views, the loop; the per-template calibration is done
once before the timed runs and cached, as for any batch).

Baseline, measured in the same run: the same alignment with every image rendered the way the
render stage renders a REALY view (render_configs/realy.toml: 1024 x 1024, its sampler and
denoiser) instead of the alignment's preview settings (320 px candidates with 8 samples and no
denoising, 512 px frontal images with 4 samples and OpenImageDenoise FAST).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import machine_info, write_results  # noqa: E402
from realy_build import align as A  # noqa: E402
from realy_build.core.mesh_io import read_obj  # noqa: E402
from realy_build.core.transforms import random_pose  # noqa: E402
from realy_build.data import load_template, menpo3d_data_dir  # noqa: E402
from realy_build.landmarks import get_detector  # noqa: E402

TARGET_S = 60.0


def find_data() -> Path:
    shared = ROOT.parent / "shared" / "anchors" / "menpo3d_data"
    return shared if (shared / "james.obj").is_file() else menpo3d_data_dir()


def time_runs(label: str, n: int, settings: A.AlignSettings, template, detector, data: Path, work: Path,
              seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        T = random_pose(rng)
        path = A.write_posed_copy(data / "james.obj", T, work / f"{label}-{k}" / "james.obj")
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        try:
            res = A.align_scan(read_obj(path), path, template, settings, detector=detector, subject=f"james-{k}")
            ok, its, renders, why = True, len(res.iterations), res.renders, None
        except A.AlignmentError as exc:
            ok, its, renders, why = False, None, None, exc.line()
        wall = time.perf_counter() - t0
        rec = {"run": k, "ok": ok, "seconds": round(wall, 2), "cpu_seconds": round(time.process_time() - cpu0, 2),
               "iterations": its, "renders": renders, "applied_scale": round(T.scale, 4), "error": why}
        out.append(rec)
        print(f"{label} run {k}: {'ok' if ok else 'FAILED'} {wall:.1f} s, iterations {its}, renders {renders}"
              + (f" ({why})" if why else ""), flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="random poses timed with the alignment's settings (default 5)")
    ap.add_argument("--baseline-runs", type=int, default=1,
                    help="random poses timed with REALY-view render settings (default 1; 0 skips)")
    ap.add_argument("--detector", default="mediapipe", choices=("mediapipe", "dlib"))
    ap.add_argument("--shaded", action="store_true", help="render without the texture")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = ap.parse_args()

    machine = machine_info()
    data = find_data()
    template = load_template(str(data / "template.ply"), keypoints=data / "template.ljson")
    detector = get_detector(args.detector)
    settings = A.AlignSettings(detector=args.detector, shaded=args.shaded)
    work = Path(tempfile.mkdtemp(prefix="realy_align_speed_"))
    try:
        t0 = time.perf_counter()
        A.template_targets(template, detector, settings, log=print)  # calibration: once per template, cached
        calib_s = time.perf_counter() - t0
        runs = time_runs("align", args.runs, settings, template, detector, data, work, args.seed)
        base = []
        if args.baseline_runs:
            from realy_build.render_config import load_config

            realy = load_config("realy")
            base_settings = A.AlignSettings(detector=args.detector, shaded=args.shaded, resolution=realy["image"]["width"],
                                            candidate_resolution=realy["image"]["width"],
                                            candidate_samples=realy["cycles"]["samples"], candidate_denoise=True,
                                            render_config="realy", samples=realy["cycles"]["samples"],
                                            render_overrides=())
            base = time_runs("baseline", args.baseline_runs, base_settings, template, detector, data, work,
                             args.seed)
    finally:
        detector.close()
        shutil.rmtree(work, ignore_errors=True)
    ok = [r for r in runs if r["ok"]]
    mean_s = float(np.mean([r["seconds"] for r in ok])) if ok else float("nan")
    summary = {
        "benchmark": "align_speed", "scan": "menpo3d james (6,393 vertices, 12,228 triangles, textured)",
        "detector": args.detector, "shaded": args.shaded,
        "machine": {**machine, "load_avg_at_end": [round(x, 2) for x in os.getloadavg()]},
        "calibration_s_once": round(calib_s, 1), "runs": runs, "baseline_runs": base,
        "mean_s_per_scan": round(mean_s, 2), "max_s_per_scan": max((r["seconds"] for r in ok), default=None),
        "mean_iterations": round(float(np.mean([r["iterations"] for r in ok])), 2) if ok else None,
        "mean_renders": round(float(np.mean([r["renders"] for r in ok])), 1) if ok else None,
        "converged": f"{len(ok)}/{len(runs)}", "target_s": TARGET_S,
        "target_met": bool(ok and max(r["seconds"] for r in ok) <= TARGET_S),
    }
    bok = [r for r in base if r["ok"]]
    if bok:
        summary["baseline_mean_s_per_scan"] = round(float(np.mean([r["seconds"] for r in bok])), 2)
        summary["speedup_vs_baseline"] = round(summary["baseline_mean_s_per_scan"] / mean_s, 2)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("runs", "baseline_runs")}, indent=1))
    print(f"\nalignment: {mean_s:.1f} s per scan (max {summary['max_s_per_scan']}), {summary['mean_iterations']} "
          f"iterations, {summary['mean_renders']} renders, {summary['converged']} converged; target <= {TARGET_S:g} s "
          f"{'met' if summary['target_met'] else 'NOT met'}"
          + (f"; baseline {summary['baseline_mean_s_per_scan']:.1f} s ({summary['speedup_vs_baseline']}x)"
             if bok else ""))
    write_results(args.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
