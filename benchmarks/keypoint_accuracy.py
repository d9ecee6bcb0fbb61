"""How far a benchmark built from raw scans puts its keypoints from the truth, and how honest the
reported uncertainty is.

Synthetic part: ``realy-build synth`` (HIFI3D, --subjects, --seed, --density) gives raw scans in
random frames and scales, untextured, with their exact truth. ``realy-build run --shaded --stages
align,wrap,masks`` builds a benchmark from them (the shipping pipeline: "after"). From the same
alignments, in this process, the wrap is run again

* "before": without the shape-prior fit (``WrapOptions(shape_prior=False)``: the wrap of issue 16,
  the landmark-guided NICP alone);
* "floor": the shipping wrap, with the detector's points at their exact places on the true S_L
  (the calibrated MediaPipe points evaluated on the true S_L) instead of where the detector put them.

Errors: the 52 keypoints the evaluation uses (gICP's 7 and every region's rICP set), taken to the
raw scan's frame, in mm (the raw scan's units times its mm per unit). Uncertainty: the pipeline's
``work/<id>/wrap/keypoint_uncertainty.json`` against the errors of "after": Spearman's rho over all
subjects and keypoints, and the share of the error above 0.5 mm (sum of ``error - 0.5`` over the
keypoints above it) that the keypoints listed for a check hold.

Real part (--james): menpo3d's textured head scan james in a seeded random pose, built textured
and --shaded (an untextured real scan); its first 68 keypoints against james.ljson's ground-truth
landmarks: median and worst per group (brows, nose base, eyes, mouth; the jaw and the nose ridge
left out of the overall median, as annotation conventions differ most there), and the seven gICP
keypoints, before and after. Beside that point-to-point median, the same with the points inside a
contour treated as sliding semi-landmarks (Bookstein 1997; as in geometric morphometrics): each
brow, the nose base, each eye and each lip contour is the annotation's polyline, and a point on it
that no geometry fixes counts by its distance to that polyline. The corners, the ends and the
midline points (``FIXED``) still count point to point. It separates "found the contour" from "spaced
along it as this annotator spaced it".

--ablation N: on the first N subjects also the steps between (``ABLATION``): issue 16's wrap with
the exact landmarks, with landmark-free NICP stages added, the shape prior without its 6 mm scale,
with the landmarks at 2 mm, without the eye margin.

Usage:
  .venv/bin/python benchmarks/keypoint_accuracy.py [--subjects 8] [--seed 1] [--density 2] [--james]
      [--ablation N] [--james-only] [--work /tmp/realy_keypoint_accuracy] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine_info, write_results  # noqa: E402

BIN = ROOT / ".venv" / "bin"
REALY_DATA = ROOT.parent / "shared" / "anchors" / "realy_data"
MENPO = ROOT.parent / "shared" / "anchors" / "menpo3d_data"
GROUPS = {"brows": range(17, 27), "nose base": range(31, 36), "eyes": range(36, 48), "mouth": range(48, 68)}
GICP = (36, 39, 42, 45, 33, 48, 54)
REAL_KEPT = [i for i in range(68) if i not in range(0, 17) and i not in range(27, 31)]  # no jaw, no nose ridge
#: the annotation's contours (iBUG-68 indices, closed or open) and the points on them the geometry fixes
CONTOURS = ((range(17, 22), False), (range(22, 27), False), (range(31, 36), False), (range(36, 42), True),
            (range(42, 48), True), (range(48, 60), True), (range(60, 68), True))
FIXED = (17, 21, 22, 26, 31, 33, 35, 36, 39, 42, 45, 48, 51, 54, 57, 60, 62, 64, 66)
OVER_MM = 0.5


def semi_landmark_distances(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per iBUG-68 point: the distance to ``truth``'s contour polyline for the points inside a
    contour (``CONTOURS``), to ``truth``'s point for the ``FIXED`` ones and the rest."""
    out = np.linalg.norm(estimate - truth, axis=1)
    for idx, closed in CONTOURS:
        idx = list(idx)
        a = truth[idx]
        b = np.roll(a, -1, axis=0) if closed else a[1:]
        a = a if closed else a[:-1]
        ab = b - a
        for k in idx:
            if k in FIXED:
                continue
            t = np.clip(np.einsum("sd,sd->s", estimate[k] - a, ab) / np.einsum("sd,sd->s", ab, ab), 0.0, 1.0)
            out[k] = float(np.min(np.linalg.norm(estimate[k] - (a + t[:, None] * ab), axis=1)))
    return out


def _run(cmd: list[str]) -> None:
    r = subprocess.run(cmd, cwd=str(ROOT), capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")


def build(scans: Path, bench: Path, units: Path | None, shaded: bool) -> float:
    t0 = time.perf_counter()
    cmd = [str(BIN / "realy-build"), "run", "--scans", str(scans), "--realy-data", str(REALY_DATA), "--out", str(bench),
           "--stages", "align,wrap,masks", "--workers", "2", "--quiet"]
    if units is not None:
        cmd += ["--scan-unit-mm", str(units)]
    if shaded:
        cmd.append("--shaded")
    _run(cmd)
    return time.perf_counter() - t0


def to_raw(points: np.ndarray, alignment: dict) -> np.ndarray:
    """Aligned-frame points back to the raw scan's frame (aligned = s R x + t)."""
    return ((points - np.array(alignment["t"])) / alignment["scale"]) @ np.array(alignment["R"])


#: --ablation: the steps from the wrap of issue 16 to the shipped one, each on the same alignments
ABLATION = ("before", "before, exact landmarks", "before + NICP without landmarks", "prior 50/25/12 mm",
            "prior + landmarks 2 mm", "prior without the eye margin", "prior, the mouth at 3 mm", "after")


def variant_options(wopts, variant: str):
    """The wrap options of ``variant`` (``ABLATION``, "floor") from the shipping ones."""
    from realy_build.core.nicp import NicpStage
    from realy_build.core.shape_prior import PriorOptions
    from realy_build.wrap import WRAP_STAGES

    if variant.startswith("before"):  # issue 16's wrap: all of WRAP_STAGES at the pipeline's landmark weight
        weight = wopts.stages[0].landmark_weight
        wopts = replace(wopts, shape_prior=False, stages=tuple(replace(s, landmark_weight=weight) for s in WRAP_STAGES))
        if variant == "before + NICP without landmarks":
            free = tuple(NicpStage(stiffness=a, landmark_weight=0.0, epsilon=1e-9, max_steps=4)
                         for a in (2.0, 1.0, 0.5, 0.25, 0.1))
            wopts = replace(wopts, stages=wopts.stages + free)
    elif variant == "prior 50/25/12 mm":
        wopts = replace(wopts, prior=PriorOptions(scales_mm=(50.0, 25.0, 12.0), amplitudes_mm=(1.0, 1.0, 1.0)))
    elif variant == "prior + landmarks 2 mm":
        wopts = replace(wopts, prior_landmark_sd_mm=2.0)
    elif variant == "prior, the mouth at 3 mm":
        wopts = replace(wopts, prior_fine_regions=())
    elif variant == "prior without the eye margin":
        wopts = replace(wopts, prior_eye_margin_mm=0.0)
    return wopts


def rewrap(options, sid: str, variant: str, exact: np.ndarray | None = None) -> np.ndarray:
    """The scan keypoints (aligned frame) of the wrap ``variant`` on subject ``sid``'s alignment;
    "floor" and "... exact landmarks" take the detector's points at their ``exact`` places."""
    from realy_build.core.geometry import SurfaceQuery
    from realy_build.pipeline_tasks import worker_state, wrap_inputs
    from realy_build.wrap import make_prior, wrap

    state = worker_state()
    inputs, facial = state.template(options)
    w = wrap_inputs(options, sid)
    wopts = variant_options(w.options, variant)
    landmarks = exact[w.use] if variant in ("floor", "before, exact landmarks") else w.landmarks
    prior = make_prior(inputs.mesh, facial, inputs.mm_per_unit, wopts.prior) if wopts.shape_prior else None
    res = wrap(w.scan, inputs.mesh, None, w.sources, landmarks, facial, wopts, subject=sid, warn=lambda m: None,
               prior=prior, template_mm_per_unit=inputs.mm_per_unit, masks=inputs.masks)
    kp = inputs.keypoint_def.evaluate(res.retopo.vertices, res.retopo.faces)
    return SurfaceQuery(w.scan.vertices, w.scan.faces).closest(kp).points


def synthetic(args, work: Path) -> dict:
    from realy_build.align import AlignSettings, calibrate
    from realy_build.core.keypoints import read_points
    from realy_build.core.obj import read_obj
    from realy_build.pipeline_tasks import PipelineOptions, evaluated_keypoints, worker_state

    truth = work / "truth"
    if not (truth / "synth.json").is_file():
        _run([str(BIN / "realy-build"), "synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out",
              str(truth), "-n", str(args.subjects), "--seed", str(args.seed), "--density", str(args.density),
              "--quiet"])
    scans, units = work / "scans", work / "units.txt"
    shutil.rmtree(scans, ignore_errors=True)
    scans.mkdir(parents=True)
    lines = []
    for k in range(1, args.subjects + 1):
        shutil.copy(truth / "ground_truth" / str(k) / "scan_raw.obj", scans / f"s{k:03d}.obj")
        t = json.loads((truth / "ground_truth" / str(k) / "transform.json").read_text())
        lines.append(f"s{k:03d} {t['mm_per_unit'] / t['s']!r}")
    units.write_text("\n".join(lines) + "\n")
    bench = work / "bench"
    shutil.rmtree(bench, ignore_errors=True)
    seconds = build(scans, bench, units, shaded=True)

    options = PipelineOptions(bench=str(bench), realy_data=str(REALY_DATA), shaded=True)
    state = worker_state()
    inputs, _ = state.template(options)
    det = state.detector("mediapipe")
    calib, _ = calibrate(inputs.template, det, AlignSettings(shaded=True))
    ev = list(evaluated_keypoints())
    subjects = json.loads((bench / "subjects.json").read_text())["subjects"]
    errs = {"before": [], "after": [], "floor": []}
    unc, checks = [], []
    for row in subjects:
        sid = row["id"]
        k = int(Path(row["scan"]).stem[1:])
        t = json.loads((truth / "ground_truth" / str(k) / "transform.json").read_text())
        raw_mm = t["mm_per_unit"] / t["s"]
        R, tt, s = np.array(t["R"]), np.array(t["t"]), t["s"]
        gt_raw = s * read_points(truth / "REALY_HIFI3D_keypoints" / f"{k}.obj") @ R.T + tt
        al = json.loads((bench / "work" / sid / "align" / "alignment.json").read_text())
        retopo = read_obj(truth / "ground_truth" / str(k) / "retopo.obj")
        exact_raw = s * calib.evaluate(retopo.vertices, retopo.faces) @ R.T + tt
        exact_al = al["scale"] * exact_raw @ np.array(al["R"]).T + np.array(al["t"])
        kps = {"after": read_points(bench / "REALY_HIFI3D_keypoints" / f"{sid}.obj"),
               "before": rewrap(options, sid, "before"), "floor": rewrap(options, sid, "floor", exact_al)}
        if int(sid) <= args.ablation:
            for name in ABLATION:
                if name not in kps:
                    kps[name] = rewrap(options, sid, name, exact_al)
        for name, kp in kps.items():
            errs.setdefault(name, []).append(np.linalg.norm(to_raw(kp, al) - gt_raw, axis=1)[ev] * raw_mm)
        u = json.loads((bench / "work" / sid / "wrap" / "keypoint_uncertainty.json").read_text())
        unc.append(np.asarray(u["uncertainty_mm"])[ev])
        checks.append([ev.index(c) for c in u["check"] if c in ev])
        print(f"  subject {sid}: median before {np.median(errs['before'][-1]):.3f}, after "
              f"{np.median(errs['after'][-1]):.3f}, floor {np.median(errs['floor'][-1]):.3f} mm", flush=True)
    out = {"subjects": len(subjects), "density": args.density, "seed": args.seed, "build_seconds": round(seconds, 1)}
    if args.ablation:
        n = min(args.ablation, len(subjects))
        out["ablation"] = {"subjects": n, **{name: {"median_mm": float(np.median(np.array(errs[name][:n]))),
                                                    "p95_mm": float(np.quantile(np.array(errs[name][:n]), 0.95))}
                                             for name in ABLATION}}
    for name, e in list(errs.items()):
        if name not in ("before", "after", "floor"):
            continue
        a = np.array(e)
        out[name] = {"median_mm": float(np.median(a)), "p95_mm": float(np.quantile(a, 0.95)),
                     "max_mm": float(a.max()), "median_per_subject_mm": np.median(a, axis=1).round(4).tolist(),
                     "per_keypoint_mean_mm": dict(zip(map(str, ev), a.mean(axis=0).round(4).tolist()))}
    from scipy.stats import spearmanr

    e, u = np.array(errs["after"]), np.array(unc)
    listed = np.zeros_like(e, dtype=bool)
    for i, c in enumerate(checks):
        listed[i, c] = True
    over = np.maximum(e - OVER_MM, 0.0)
    out["uncertainty"] = {
        "spearman": float(spearmanr(u.ravel(), e.ravel()).correlation),
        "listed_share_of_error_above_mm": OVER_MM,
        "listed_share": float(over[listed].sum() / over.sum()) if over.sum() > 0 else None,
        "keypoints_above": int((e > OVER_MM).sum()), "of_them_listed": int(((e > OVER_MM) & listed).sum()),
        "listed_per_subject": float(listed.sum(axis=1).mean()),
        "rms_uncertainty_mm": float(np.sqrt((u ** 2).mean())), "rms_error_mm": float(np.sqrt((e ** 2).mean()))}
    return out


def james(work: Path, seed: int) -> dict:
    from realy_build.align import write_posed_copy
    from realy_build.core.keypoints import read_ljson, read_points
    from realy_build.core.transforms import random_pose
    from realy_build.pipeline_tasks import PipelineOptions, worker_state

    gt = read_ljson(MENPO / "james.ljson")
    applied = random_pose(np.random.default_rng([seed, 5]))
    scans = work / "james_scans"
    shutil.rmtree(scans, ignore_errors=True)
    write_posed_copy(MENPO / "james.obj", applied, scans / "james.obj")
    units = work / "james_units.txt"
    units.write_text(f"james {1.0 / applied.scale!r}\n")
    gt_raw = applied.apply(gt)
    out = {}
    for kind, shaded in (("textured", False), ("shaded", True)):
        bench = work / f"james_{kind}"
        shutil.rmtree(bench, ignore_errors=True)
        build(scans, bench, units, shaded)
        al = json.loads((bench / "work" / "1" / "align" / "alignment.json").read_text())
        options = PipelineOptions(bench=str(bench), realy_data=str(REALY_DATA), shaded=shaded)
        worker_state().template(options)
        for when, kp in (("before", rewrap(options, "1", "before")),
                         ("after", read_points(bench / "REALY_HIFI3D_keypoints" / "1.obj"))):
            est = to_raw(kp, al)[:68]
            d = np.linalg.norm(est - gt_raw, axis=1) / applied.scale  # raw units -> mm
            semi = semi_landmark_distances(est, gt_raw) / applied.scale
            out[f"{kind} {when}"] = {
                "median_mm (no jaw, no nose ridge)": float(np.median(d[REAL_KEPT])),
                "semi_landmark_median_mm": float(np.median(semi[REAL_KEPT])),
                "fixed_points_median_mm": float(np.median(d[list(FIXED)])),
                **{g: {"median_mm": float(np.median(d[list(r)])), "worst_mm": float(d[list(r)].max()),
                       "worst_keypoint": int(list(r)[int(np.argmax(d[list(r)]))])} for g, r in GROUPS.items()},
                "gicp_mm": {str(k): float(d[k]) for k in GICP}}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--subjects", type=int, default=8)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--density", type=int, default=2)
    p.add_argument("--james", action="store_true", help="also the real scan james, textured and shaded")
    p.add_argument("--ablation", type=int, default=0, metavar="N",
                   help="also the wrap's steps from issue 16's to the shipped one, on the first N subjects")
    p.add_argument("--james-only", action="store_true", help="only the real scan james (no synthetic part)")
    p.add_argument("--work", type=Path, default=Path("/tmp/realy_keypoint_accuracy"))
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = {"machine": machine_info(("numpy", "scipy", "bpy", "mediapipe"))}
    if not args.james_only:
        result["synthetic"] = synthetic(args, args.work)
    if args.james or args.james_only:
        result["james"] = james(args.work, args.seed)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    if "synthetic" in result:
        print_synthetic(result["synthetic"])
    for name, r in result.get("james", {}).items():
        groups = ", ".join(f"{g} {r[g]['median_mm']:.2f}/{r[g]['worst_mm']:.2f}" for g in GROUPS)
        gicp = " ".join(f"{k}:{v:.1f}" for k, v in r["gicp_mm"].items())
        print(f"james {name}: median {r['median_mm (no jaw, no nose ridge)']:.2f} mm (semi-landmarks "
              f"{r['semi_landmark_median_mm']:.2f}, the fixed points {r['fixed_points_median_mm']:.2f}); "
              f"median/worst {groups}; gICP {gicp}")
    write_results(args.out, result)
    return 0


def print_synthetic(syn: dict) -> None:
    print(f"\nSynthetic raw scans ({syn['subjects']} subjects, density {syn['density']}, seed {syn['seed']}): the 52 "
          "evaluated keypoints in the raw frame, mm")
    print("| wrap | median | p95 | max | median per subject |\n|---|---:|---:|---:|---|")
    for name in ("before", "after", "floor"):
        r = syn[name]
        print(f"| {name} | {r['median_mm']:.3f} | {r['p95_mm']:.3f} | {r['max_mm']:.3f} | "
              f"{', '.join(f'{x:.3f}' for x in r['median_per_subject_mm'])} |")
    if "ablation" in syn:
        print(f"\nFrom the wrap of issue 16 to the shipped one, the first {syn['ablation']['subjects']} subjects:")
        print("| wrap | median | p95 |\n|---|---:|---:|")
        for name in ABLATION:
            r = syn["ablation"][name]
            print(f"| {name} | {r['median_mm']:.3f} | {r['p95_mm']:.3f} |")
    u = syn["uncertainty"]
    share = "-" if u["listed_share"] is None else f"{100 * u['listed_share']:.0f} %"
    print(f"\nUncertainty: Spearman {u['spearman']:.3f}; listed keypoints hold {share} of the error above "
          f"{OVER_MM} mm ({u['of_them_listed']} of the {u['keypoints_above']} keypoints above it); "
          f"{u['listed_per_subject']:.1f} listed per subject; RMS uncertainty {u['rms_uncertainty_mm']:.3f} mm, "
          f"RMS error {u['rms_error_mm']:.3f} mm")


if __name__ == "__main__":
    sys.exit(main())
