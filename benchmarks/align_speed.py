"""Seconds per scan for the alignment stage, from a random pose to convergence.

    .venv/bin/python benchmarks/align_speed.py [--runs 5] [--detector mediapipe] [--shaded]
                                               [--baseline-runs 1] [--batch 4] [--batch-rounds 2]
                                               [--out results.json]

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

Batch (``--batch N``, same run): N other posed copies aligned one after the other, as a batch, in
three ways (BATCH_MODES): a new detector and Blender scene per scan ("fresh"), one detector and a
new scene per scan ("shared_detector", the CLI before issue 12), one detector and one scene with
the mesh swapped per scan ("shared": ``AlignSession``, the CLI now); ``--batch-rounds`` times each,
the order of the modes reversed every other round. Wall clock per batch (detector and scene
creation included), speed-ups, and the largest relative difference of the transforms from the
fresh ones.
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
from realy_build.core.obj import read_obj  # noqa: E402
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


BATCH_MODES = {
    "fresh": "a new detector and a new Blender scene per scan (align_scan(...) alone; the tests before issue 12)",
    "shared_detector": "one detector, a new Blender scene per scan (the CLI's batch before issue 12)",
    "shared": "one detector and one Blender scene, the mesh swapped per scan (AlignSession; the CLI's batch now)",
}


def time_setup(settings: A.AlignSettings, data: Path, reps: int = 5) -> dict:
    """What sharing saves per scan, measured alone: a new Blender preview scene with james vs
    swapping james into the existing one (``replace_mesh``), and a new detector (made and closed)."""
    from realy_build.render import PreviewScene

    mesh = read_obj(data / "james.obj")
    cfg = A._render_cfg(settings, settings.resolution)
    scene = PreviewScene(mesh, data / "james.obj", cfg, shaded=settings.shaded)  # warm-up (Blender's first scene)
    new, swap, det = [], [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        scene = PreviewScene(mesh, data / "james.obj", cfg, shaded=settings.shaded)
        new.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        scene.replace_mesh(mesh, data / "james.obj", shaded=settings.shaded)
        swap.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        get_detector(settings.detector).close()
        det.append(time.perf_counter() - t0)
    scene.close()
    r = {"reps": reps, "new_scene_s": round(float(np.median(new)), 3),
         "replace_mesh_s": round(float(np.median(swap)), 3), "new_detector_s": round(float(np.median(det)), 3)}
    r["saved_per_scan_s"] = round(r["new_scene_s"] - r["replace_mesh_s"] + r["new_detector_s"], 3)
    print(f"set-up per scan (median of {reps}): new scene {r['new_scene_s']} s, mesh swap {r['replace_mesh_s']} s, "
          f"new {settings.detector} detector {r['new_detector_s']} s", flush=True)
    return r


def time_batches(n: int, rounds: int, settings: A.AlignSettings, template, data: Path, work: Path,
                 seed: int) -> dict:
    """The same ``n`` posed scans aligned as a batch in each of BATCH_MODES, ``rounds`` times, the
    order of the modes reversed every other round (fresh, shared_detector, shared, then back)."""
    rng = np.random.default_rng(seed + 1000)
    paths = [A.write_posed_copy(data / "james.obj", random_pose(rng), work / f"batch-{k}" / "james.obj")
             for k in range(n)]
    modes = list(BATCH_MODES)
    out = {m: {"batch_seconds": [], "scan_seconds": [], "transforms": None, "failed": 0} for m in modes}
    for r in range(rounds):
        for mode in (modes if r % 2 == 0 else modes[::-1]):
            t0 = time.perf_counter()
            detector = get_detector(settings.detector) if mode == "shared_detector" else None
            session = A.AlignSession(settings) if mode == "shared" else None
            secs, transforms = [], []
            try:
                for k, path in enumerate(paths):
                    t1 = time.perf_counter()
                    try:
                        res = A.align_scan(read_obj(path), path, template, settings, detector=detector,
                                           subject=f"batch-{k}", session=session)
                        transforms.append(res.transform)
                    except A.AlignmentError as exc:
                        out[mode]["failed"] += 1
                        transforms.append(None)
                        print(f"batch {mode} scan {k}: FAILED {exc.line()}", flush=True)
                    secs.append(round(time.perf_counter() - t1, 2))
            finally:
                if session is not None:
                    session.close()
                if detector is not None:
                    detector.close()
            total = time.perf_counter() - t0
            out[mode]["batch_seconds"].append(round(total, 2))
            out[mode]["scan_seconds"].append(secs)
            out[mode]["transforms"] = out[mode]["transforms"] or transforms
            print(f"batch round {r} {mode}: {total:.1f} s for {n} scans ({', '.join(f'{s:.1f}' for s in secs)})",
                  flush=True)
    ref = out["fresh"]["transforms"]
    summary = {"scans": n, "rounds": rounds, "modes": BATCH_MODES}
    for mode in modes:
        o = out[mode]
        diffs = [max(abs(T.scale / F.scale - 1), float(np.abs(T.R - F.R).max()),
                     float(np.abs(T.t - F.t).max() / max(np.abs(F.t).max(), 1e-300)))
                 for T, F in zip(o["transforms"], ref) if T is not None and F is not None]
        summary[mode] = {"batch_seconds": o["batch_seconds"],
                         "mean_batch_s": round(float(np.mean(o["batch_seconds"])), 2),
                         "mean_s_per_scan": round(float(np.mean(o["batch_seconds"])) / n, 2),
                         "scan_seconds": o["scan_seconds"], "failed": o["failed"],
                         "max_relative_transform_difference_vs_fresh": max(diffs) if diffs else None}
    for mode in ("shared_detector", "shared"):
        summary[f"speedup_{mode}_vs_fresh"] = round(summary["fresh"]["mean_batch_s"] / summary[mode]["mean_batch_s"], 3)
    summary["speedup_shared_vs_shared_detector"] = round(summary["shared_detector"]["mean_batch_s"]
                                                         / summary["shared"]["mean_batch_s"], 3)
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="random poses timed with the alignment's settings (default 5)")
    ap.add_argument("--baseline-runs", type=int, default=1,
                    help="random poses timed with REALY-view render settings (default 1; 0 skips)")
    ap.add_argument("--detector", default="mediapipe", choices=("mediapipe", "dlib"))
    ap.add_argument("--shaded", action="store_true", help="render without the texture")
    ap.add_argument("--batch", type=int, default=4,
                    help="scans of the batch timed fresh vs shared (one detector and Blender scene; default 4, "
                         "0 skips)")
    ap.add_argument("--batch-rounds", type=int, default=2,
                    help="times each batch mode is run, the order reversed every other round (default 2)")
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
            base_settings = A.AlignSettings(detector=args.detector, shaded=args.shaded,
                                            resolution=realy["image"]["width"],
                                            candidate_resolution=realy["image"]["width"],
                                            candidate_samples=realy["cycles"]["samples"], candidate_denoise=True,
                                            render_config="realy", samples=realy["cycles"]["samples"],
                                            render_overrides=())
            base = time_runs("baseline", args.baseline_runs, base_settings, template, detector, data, work,
                             args.seed)
        batch = None
        if args.batch:
            batch = time_batches(args.batch, args.batch_rounds, settings, template, data, work, args.seed)
            batch["setup"] = time_setup(settings, data)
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
        "batch": batch,
    }
    bok = [r for r in base if r["ok"]]
    if bok:
        summary["baseline_mean_s_per_scan"] = round(float(np.mean([r["seconds"] for r in bok])), 2)
        summary["speedup_vs_baseline"] = round(summary["baseline_mean_s_per_scan"] / mean_s, 2)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("runs", "baseline_runs")}, indent=1))
    if runs:
        print(f"\nalignment: {mean_s:.1f} s per scan (max {summary['max_s_per_scan']}), {summary['mean_iterations']} "
              f"iterations, {summary['mean_renders']} renders, {summary['converged']} converged; target <= "
              f"{TARGET_S:g} s {'met' if summary['target_met'] else 'NOT met'}"
              + (f"; baseline {summary['baseline_mean_s_per_scan']:.1f} s ({summary['speedup_vs_baseline']}x)"
                 if bok else ""))
    if batch:
        print(f"batch of {batch['scans']} scans ({batch['rounds']} rounds): "
              + ", ".join(f"{m} {batch[m]['mean_batch_s']:.1f} s ({batch[m]['mean_s_per_scan']:.2f} s/scan)"
                          for m in BATCH_MODES)
              + f"; shared vs fresh {batch['speedup_shared_vs_fresh']}x, vs shared detector only "
                f"{batch['speedup_shared_vs_shared_detector']}x; max relative transform difference shared vs fresh "
                f"{batch['shared']['max_relative_transform_difference_vs_fresh']}; set-up saved per scan "
                f"{batch['setup']['saved_per_scan_s']} s")
    write_results(args.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
