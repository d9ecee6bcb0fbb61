"""Pose invariance of the alignment stage: james aligned from many random poses.

    .venv/bin/python benchmarks/align_pose_study.py [--study textured|shaded|dlib|all] [--poses N]
                                                    [--fresh] [--out results.json]

The studies that tests/test_align.py ran in full until issue 12 (the tests now run the first 3
poses of each, with the same limits): menpo3d's textured head scan ``james`` (with its 68
ground-truth 3D landmarks) put in seeded random poses (``random_pose``: scale 0.5-2x, any
rotation, translations up to 500 mm) and aligned to menpo3d's template from scratch (automatic
start), with

=========  =======================================  =====  ====  ==============
study      settings                                 poses  seed  must converge
=========  =======================================  =====  ====  ==============
textured   MediaPipe, the scan's texture            20     20    19 of 20
shaded     MediaPipe, texture removed (shaded)      20     21    19 of 20
dlib       dlib 68 points, texture                  5      22    5 of 5
=========  =======================================  =====  ====  ==============

Figures (as the tests print them): james' ground-truth landmarks mapped through (the applied
transform, then the recovered one) land in the template's frame; their spread across runs, and
their distance to a plain similarity fit of the same landmarks to the template's 68 (the
*reference*), in james' millimetres. Limits (``limit_failures``): median spread <= 1.5 mm, max
<= 3 mm, rotations within 1 degree of each other, median distance to the reference <= 5 mm and
rotation <= 5 degrees in every run, and the number of converged runs. Exit code 1 when a limit
is not met.

The runs of a study share one detector and one Blender scene (``AlignSession``; ``--fresh``: a
new scene and detector per run, as before issue 12; same transforms).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from realy_build import align as A  # noqa: E402
from realy_build.core.transforms import random_pose, rotation_angle_deg, umeyama  # noqa: E402


@dataclass(frozen=True)
class Study:
    label: str  # as printed
    settings: dict = field(default_factory=dict)  # AlignSettings keywords
    poses: int = 20
    seed: int = 0
    converge_fraction: float = 0.95  # at least ceil(fraction * poses) runs must converge

    def align_settings(self) -> A.AlignSettings:
        return A.AlignSettings(**self.settings)

    def min_converged(self, poses: int | None = None) -> int:
        return math.ceil(self.converge_fraction * (poses or self.poses) - 1e-9)


STUDIES = {
    "textured": Study("james, textured, mediapipe", {}, 20, 20, 0.95),
    "shaded": Study("james, shaded, mediapipe", {"shaded": True}, 20, 21, 0.95),
    "dlib": Study("james, textured, dlib", {"detector": "dlib"}, 5, 22, 1.0),
}


@dataclass
class Inputs:
    data: Path  # menpo3d data folder (james.obj + texture, james.ljson, template.ply/.ljson)
    template: object
    landmarks: np.ndarray  # james' 68 ground-truth landmarks, scan frame
    reference: object  # Similarity: plain fit of those landmarks to the template's 68


def find_data() -> Path:
    shared = ROOT.parent / "shared" / "anchors" / "menpo3d_data"
    if (shared / "james.obj").is_file():
        return shared
    from realy_build.data import menpo3d_data_dir

    return menpo3d_data_dir()


def load_inputs(data: Path | None = None, template=None) -> Inputs:
    from realy_build.core.keypoints import read_ljson
    from realy_build.data import load_template

    data = Path(data) if data is not None else find_data()
    if template is None:
        template = load_template(str(data / "template.ply"), keypoints=data / "template.ljson")
    gt = read_ljson(data / "james.ljson")
    return Inputs(data, template, gt, umeyama(gt, template.keypoints[:68], with_scale=True))


def pose_study(inputs: Inputs, work: Path, n: int, settings: A.AlignSettings, seed: int,
               session: A.AlignSession | None = None, fresh: bool = False, log=None) -> tuple[dict, list[dict]]:
    """Align ``n`` randomly posed copies of james; returns the summary (spread, agreement with the
    reference, convergence) and the per-run figures. The runs share ``session`` (or one made here
    and closed at the end); ``fresh=True``: a new scene and detector per run instead."""
    from realy_build.core.obj import read_obj

    gt, reference = inputs.landmarks, inputs.reference
    rng = np.random.default_rng(seed)
    runs, failures, composites = [], [], []
    own = session is None and not fresh
    if own:
        session = A.AlignSession(settings)
    try:
        for k in range(n):
            T_app = random_pose(rng)
            path = A.write_posed_copy(inputs.data / "james.obj", T_app, Path(work) / f"pose{k:02d}" / "james.obj")
            try:
                res = A.align_scan(read_obj(path), path, inputs.template, settings, subject=f"james-{k:02d}",
                                   session=None if fresh else session)
            except A.AlignmentError as exc:
                failures.append(str(exc))
                if log:
                    log(f"run {k}: FAILED {exc}")
                continue
            C = res.transform.compose(T_app)  # james (original frame) -> template frame
            composites.append(C)
            d_ref = np.linalg.norm(C.apply(gt) - reference.apply(gt), axis=1) / reference.scale
            runs.append({"run": k, "applied_scale": T_app.scale, "iterations": len(res.iterations),
                         "renders": res.renders, "seconds": res.seconds,
                         "median_to_reference_mm": float(np.median(d_ref)),
                         "rotation_to_reference_deg": rotation_angle_deg(C.R @ reference.R.T)})
            if log:
                log(f"run {k}: {len(res.iterations)} iterations, {res.renders} renders, {res.seconds:.1f} s, "
                    f"{runs[-1]['median_to_reference_mm']:.2f} mm from the reference")
    finally:
        if own:
            session.close()
    if not composites:
        return {"converged": 0, "of": n, "failures": failures}, runs
    pts = np.stack([C.apply(gt) for C in composites])
    spread = np.linalg.norm(pts - pts.mean(axis=0), axis=2) / reference.scale
    rot_pairs = [rotation_angle_deg(a.R @ b.R.T) for i, a in enumerate(composites) for b in composites[i + 1:]]
    summary = {"converged": len(composites), "of": n, "failures": failures,
               "spread_median_mm": float(np.median(spread)), "spread_max_mm": float(spread.max()),
               "max_rotation_between_runs_deg": float(max(rot_pairs)) if rot_pairs else 0.0,
               "max_median_to_reference_mm": max(r["median_to_reference_mm"] for r in runs),
               "max_rotation_to_reference_deg": max(r["rotation_to_reference_deg"] for r in runs),
               "mean_seconds": float(np.mean([r["seconds"] for r in runs])),
               "mean_iterations": float(np.mean([r["iterations"] for r in runs]))}
    return summary, runs


def report(label: str, summary: dict) -> None:
    """Print the figures (one JSON line) and the failures' reasons."""
    print(f"{label}: " + json.dumps({k: v for k, v in summary.items() if k != "failures"}), flush=True)
    for f in summary["failures"]:
        print("  failure:", f, flush=True)


def limit_failures(summary: dict, min_converged: int) -> list[str]:
    """The limits not met: pose invariance (median spread <= 1.5 mm, max <= 3 mm, rotations within
    1 degree of each other), agreement with the plain landmark fit (<= 5 mm, <= 5 degrees), and
    how many runs converged."""
    out = []
    if summary["converged"] < min_converged:
        out.append(f"converged {summary['converged']} of {summary['of']} < {min_converged}")
    if not summary["converged"]:
        return out
    checks = [("spread_median_mm", 1.5), ("spread_max_mm", 3.0), ("max_rotation_between_runs_deg", 1.0),
              ("max_median_to_reference_mm", 5.0), ("max_rotation_to_reference_deg", 5.0)]
    out += [f"{key} {summary[key]:.3f} > {limit}" for key, limit in checks if not summary[key] <= limit]
    return out


def main() -> int:
    from benchmarks._machine import machine_info, write_results

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", choices=(*STUDIES, "all"), default="all")
    ap.add_argument("--poses", type=int, default=None, help="poses per study (default: the study's, 20 or 5)")
    ap.add_argument("--fresh", action="store_true", help="a new Blender scene and detector per run (no sharing)")
    ap.add_argument("--verbose", action="store_true", help="a line per run")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = ap.parse_args()

    machine = machine_info(("bpy", "mediapipe", "dlib-bin"))
    inputs = load_inputs()
    names = list(STUDIES) if args.study == "all" else [args.study]
    work = Path(tempfile.mkdtemp(prefix="realy_align_pose_study_"))
    results, ok_all = {}, True
    try:
        for name in names:
            st = STUDIES[name]
            n = args.poses or st.poses
            settings = st.align_settings()
            with A.AlignSession(settings) as session:
                A.template_targets(inputs.template, session.detector, settings, log=print)  # calibration, cached
                t0 = time.perf_counter()
                summary, runs = pose_study(inputs, work / name, n, settings, st.seed, session=session,
                                           fresh=args.fresh, log=print if args.verbose else None)
                wall = time.perf_counter() - t0
                scenes = session.scenes_built
            label = f"{st.label}, {n} random poses"
            report(label, summary)
            bad = limit_failures(summary, st.min_converged(n))
            ok_all &= not bad
            how = "fresh scenes" if args.fresh else f"{scenes} scene(s) built"
            print(f"{name}: {wall:.1f} s for {n} poses ({how}); limits (at least {st.min_converged(n)} converged): "
                  + ("met" if not bad else "NOT met: " + "; ".join(bad)), flush=True)
            results[name] = {"label": label, "summary": summary, "runs": runs, "wall_s": round(wall, 1),
                             "scenes_built": None if args.fresh else scenes, "min_converged": st.min_converged(n),
                             "limit_failures": bad}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    write_results(args.out, {"benchmark": "align_pose_study", "fresh": args.fresh,
                             "machine": {**machine, "load_avg_at_end": [round(x, 2) for x in os.getloadavg()]},
                             "studies": results, "limits_met": ok_all})
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
