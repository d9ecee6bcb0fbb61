"""``realy-build demo``: the main job on a built-in default. It runs every stage once on built-in
data (a synthetic benchmark and its evaluation, the sample scan rendered, aligned from a random pose,
wrapped and cut into regions) and prints the tables."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .core import guard
from .core.errors import UsageError

DEMO_DESCRIPTION = """\
The main job on a built-in default: build a REALY benchmark from raw scans with the whole
pipeline (realy-build run, on a local Dask cluster), then evaluate sample predictions on it
region by region with realy-eval (printed tables and plots), beside their evaluation on the exact
ground truth.

Template: REALY's HIFI3D when --realy-data points at REALY's public data/ folder (or REALY_DATA
is set); otherwise the menpo3d mean face (68 keypoints), fetched once from PyPI into a cache.
The menpo3d template is in micrometres; like every template it is used in REALY's normalised
space (about 9.7 mm per unit, as HIFI3D), where the evaluation's thresholds were tuned.

The raw scans: N synthetic scans of the template (realy-build synth: each in a random frame and
scale, untextured) and the sample scan james (menpo3d's textured head scan, in millimetres) in a
seeded random pose and scale. Written under OUT:
  truth/                the synthetic subjects' exact benchmark and ground truth (realy-build synth)
  scans/, scans_units.txt   the raw scans (subject_01.obj ..., zz_james.obj) and their mm per unit
  benchmark/            the benchmark realy-build run built from scans/ (--shaded: landmarks are
                        detected on shaded renders): REALY_HIFI3D_keypoints/, REALY_scan_region/,
                        REALY_image/ (five views, crops), metrical_scale.txt, subjects.json, work/
                        (every stage's outputs), report/index.html (the quality report)
  topology/             the template as a prediction topology: <name>.obj + <name>.txt (menpo3d)
  predictions/err0.5, err1.0, err2.0   S_L plus a smooth ~0.5, 1.0, 2.0 mm error, each in a random frame
  predictions/mean      the template itself (a "mean face" method)
  eval_<method>/        realy-eval on benchmark/ (REALY_error.txt, results, plots, error maps)
  eval_truth_<method>/  the same predictions on truth/, for comparison
The table at the end puts each method's regional means on both side by side, then ranks the
methods per region on each benchmark and says whether the two rankings agree.
"""

#: The demo's methods: graded in quality, so that a benchmark must rank them (name, what, options of
#: make_sample_predictions): S_L with a smooth random error of 0.5, 1.0 and 2.0 mm, and the template
PREDICTION_SETS = (
    ("err0.5", "S_L plus a smooth ~0.5 mm error", {"kind": "perturbed", "error_mm": 0.5}),
    ("err1.0", "S_L plus a smooth ~1.0 mm error", {"kind": "perturbed", "error_mm": 1.0}),
    ("err2.0", "S_L plus a smooth ~2.0 mm error", {"kind": "perturbed", "error_mm": 2.0}),
    ("mean", "the template (a mean face)", {"kind": "mean"}),
)


def side_by_side(truth: dict[str, dict[str, float]], built: dict[str, dict[str, float]]) -> str:
    """The demo's table: each method's regional means (mm) on the built benchmark and on the exact
    truth, the difference where it is outside max(10 %, 0.05 mm), then each region's ranking of the
    methods on both and whether they agree (Kendall's tau over the pairs the truth separates by
    more than 10 %)."""
    from realy_eval.agreement import MIN_RELATIVE_GAP, ranking_agreement, within

    from .core.layout import REGIONS

    cols = (*REGIONS, "all")
    lines = ["", "== the same predictions on the built benchmark and on the exact truth (mean mm per region; "
                 "* outside max(10 %, 0.05 mm) of the truth)",
             f"{'method':10s} {'benchmark':10s} " + " ".join(f"{r:>9s}" for r in cols)]
    outside = 0
    for kind in truth:
        for which, m in (("built", built[kind]), ("truth", truth[kind])):
            cells = []
            for r in cols:
                bad = which == "built" and not within(truth[kind][r], m[r])
                outside += bad
                cells.append(f"{m[r]:8.3f}" + ("*" if bad else " "))
            lines.append(f"{kind:10s} {which:10s} " + " ".join(cells))
    lines.append(f"\n== ranking of the methods, best first (pairs whose truth means differ by more than "
                 f"{100 * MIN_RELATIVE_GAP:.0f} % compared)")
    rankings = ranking_agreement(truth, built, cols)
    for rk in rankings:
        verdict = "agree" if rk.agree else f"DISAGREE ({rk.discordant} of {rk.pairs} pairs)"
        lines.append(f"{rk.region:9s} built: {' < '.join(rk.built_order)}")
        lines.append(f"{'':9s} truth: {' < '.join(rk.truth_order)}   tau {rk.tau:.2f} over {rk.pairs} pairs: {verdict}")
    agree = all(rk.agree for rk in rankings)
    lines.append(f"\nverdict: the built benchmark ranks the methods {'as' if agree else 'NOT as'} the truth does in "
                 f"every region; {outside} of {len(truth) * len(cols)} means outside max(10 %, 0.05 mm)")
    return "\n".join(lines) + "\n"


#: exit codes of a step that was stopped (Ctrl-C, SIGTERM): the demo stops too
STOPPED = (130, 143)


#: the most evaluation workers the demo starts
MAX_WORKERS = 256


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    from .synth.options import MAX_DENSITY, MAX_SUBJECTS

    p.add_argument("--out", type=guard.path_type, default=Path("out/demo"), help="output folder (default: %(default)s)")
    p.add_argument("--realy-data", type=guard.path_type, metavar="DIR", default=None,
                   help="REALY's public data/ folder: use the HIFI3D template (default: $REALY_DATA, else menpo3d)")
    p.add_argument("-n", "--subjects", type=guard.number_type(integer=True, minimum=1, maximum=MAX_SUBJECTS), default=3,
                   metavar="N", help="synthetic raw scans (default: %(default)s)")
    p.add_argument("--seed", type=guard.number_type(integer=True, minimum=0), default=0,
                   help="random seed, 0 or more (default: %(default)s)")
    p.add_argument("--density", type=guard.number_type(integer=True, minimum=1, maximum=MAX_DENSITY), default=None,
                   metavar="D", help="scan density: each template edge split into D (default: 2 for HIFI3D, 1 for the "
                                     "denser menpo3d template)")
    p.add_argument("--workers", type=guard.number_type(integer=True, minimum=1, maximum=MAX_WORKERS), default=2,
                   help="Dask workers of the pipeline, and subjects evaluated in parallel (default: %(default)s)")
    p.add_argument("--render-config", default="realy", metavar="PRESET",
                   help="render preset or TOML for the benchmark's views (default: %(default)s)")
    p.add_argument("--render-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a render config key, e.g. --render-set cycles.samples=8 (repeatable)")
    p.add_argument("--no-render", action="store_true", help="build the benchmark without its rendered views")
    p.add_argument("--no-pipeline", action="store_true",
                   help="skip building a benchmark from raw scans: evaluate the predictions on the exact truth only")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _raw_scans(out: Path, truth: Path, truths, seed: int) -> tuple[Path, Path]:
    """The demo's raw scans: the synthetic subjects' ``scan_raw.obj`` and james in a random pose,
    with a units file (mm per raw unit of each)."""
    import shutil

    import numpy as np

    from .align import write_posed_copy
    from .core.fileio import write_text_atomic
    from .core.transforms import random_pose
    from .data import menpo3d_data_dir

    scans = out / "scans"
    shutil.rmtree(scans, ignore_errors=True)
    scans.mkdir(parents=True)
    lines = []
    for t in truths:
        gt = truth / "ground_truth" / str(t.subject_id)
        name = f"subject_{int(t.subject_id):02d}"
        shutil.copyfile(gt / "scan_raw.obj", scans / f"{name}.obj")
        doc = json.loads((gt / "transform.json").read_text())
        lines.append(f"{name} {doc['mm_per_unit'] / doc['s']!r}")
    applied = random_pose(np.random.default_rng([seed, 5]))
    write_posed_copy(menpo3d_data_dir() / "james.obj", applied, scans / "zz_james.obj")
    lines.append(f"zz_james {1.0 / applied.scale!r}")  # james is in mm; the raw copy is scaled
    units = out / "scans_units.txt"
    write_text_atomic(units, "\n".join(lines) + "\n")
    return scans, units


def _write_topology(mesh, keypoint_def, folder: Path, name: str) -> tuple[Path, Path]:
    """The template as a prediction topology: OBJ plus a REALY barycentric keypoint file."""
    from .core.fileio import write_text_atomic
    from .core.obj import write_obj

    obj = folder / f"{name}.obj"
    write_obj(obj, mesh, precision=8)
    rows = [[int(t), float(w[0]), float(w[1])] for t, w in zip(keypoint_def.triangles, keypoint_def.weights)]
    write_text_atomic(obj.with_suffix(".txt"), json.dumps(rows))
    return obj, obj.with_suffix(".txt")


def run_demo(args: argparse.Namespace) -> int:
    import importlib.util
    import os

    from realy_eval.cli import main as eval_main

    from .data import load_template_inputs, template_input_paths
    from .synth import SynthOptions, check_benchmark_root, generate_benchmark, make_sample_predictions
    from .template_masks import plot_template_masks, save_template_masks

    t0 = time.perf_counter()
    realy_data = args.realy_data or (Path(os.environ["REALY_DATA"]) if os.environ.get("REALY_DATA") else None)
    template = "hifi3d" if realy_data is not None else "menpo3d"
    out = Path(os.path.abspath(args.out))
    if out == out.parent:
        raise UsageError("--out is the root of the file system; choose a folder of its own", args.out)
    guard.check_output_dir(args.out, "--out", inputs=template_input_paths(template, None, realy_data, None))
    truth = out / "truth"
    check_benchmark_root(truth, "--out's truth/")
    print(f"demo: template {template}" + (f" from {realy_data}" if realy_data else " (menpo3d 0.8.6 data, cached)"))
    inputs = load_template_inputs(template, None, realy_data, None)
    mesh = inputs.mesh  # in REALY's normalised space (realy_build.data.in_realy_space)
    density = args.density or (2 if template == "hifi3d" else 1)
    options = SynthOptions(density=density, mm_per_unit=inputs.known_mm_per_unit)

    def masks_files(stage: Path, truths) -> None:
        save_template_masks(inputs.masks, stage / "template_masks")
        plot_template_masks(mesh, inputs.masks, stage / "template_masks.png",
                            inputs.keypoint_def.evaluate(mesh.vertices, mesh.faces))

    print(f"\n== {args.subjects} synthetic subject(s) with exact ground truth (realy-build synth)", flush=True)
    truths = generate_benchmark(mesh, inputs.keypoint_def, inputs.masks, truth, args.subjects, args.seed, options,
                                template_name=inputs.name, progress=not args.quiet, extra_outputs=masks_files)
    name = "HIFI3D" if template == "hifi3d" else "menpo3d_template"
    if template == "hifi3d":
        topo_obj = realy_data / "HIFI3D.obj"
    else:
        topo_obj, _ = _write_topology(mesh, inputs.keypoint_def, out / "topology", name)
    codes = {}
    bench = out / "benchmark"
    benches = [("truth", truth)]
    if not args.no_pipeline:
        if importlib.util.find_spec("bpy") is None:
            print("demo: the pipeline renders in-process and needs the bpy wheel (pip install bpy==5.0.1): "
                  "evaluating on the exact truth only")
        else:
            from .cli import main as build_main

            scans, units = _raw_scans(out, truth, truths, args.seed)
            print(f"\n== realy-build run: {len(truths) + 1} raw scans (the synthetic subjects and james, each in a "
                  f"random pose) -> {bench}", flush=True)
            run_args = ["run", "--scans", str(scans), "--template", template, "--out", str(bench), "--shaded",
                        "--scan-unit-mm", str(units), "--workers", str(args.workers), "--config", args.render_config,
                        "--seed", str(args.seed), *sum((["--render-set", x] for x in args.render_set), [])]
            if realy_data is not None:
                run_args += ["--realy-data", str(realy_data)]
            if args.no_render:
                run_args += ["--stages", "align,wrap,masks"]
            if args.quiet:
                run_args.append("--quiet")
            codes["run"] = build_main(run_args)
            if codes["run"] in STOPPED:
                return codes["run"]
            benches.insert(0, ("built", bench))
    means = {}
    for kind, what, options in PREDICTION_SETS:
        pred_dir = out / "predictions" / kind
        make_sample_predictions(truths, mesh, pred_dir, seed=args.seed, **options)
        for which, root in benches:
            where = "benchmark built from the raw scans" if which == "built" else "exact truth"
            print(f"\n== method '{kind}' on the {where}: {what}", flush=True)
            save = out / (f"eval_{kind}" if which == "built" or len(benches) == 1 else f"eval_truth_{kind}")
            eval_args = ["--REALY_HIFI3D_keypoints", str(root / "REALY_HIFI3D_keypoints"),
                         "--REALY_scan_region", str(root / "REALY_scan_region"), "--prediction", str(pred_dir),
                         "--template_topology", str(topo_obj), "--scale_path", str(root / "metrical_scale.txt"),
                         "--save", str(save), "--workers", str(args.workers)]
            codes[f"eval {which} {kind}"] = eval_main(eval_args + (["--quiet"] if args.quiet else []))
            if codes[f"eval {which} {kind}"] in STOPPED:
                return codes[f"eval {which} {kind}"]
            try:
                means[kind, which] = json.loads((save / "summary.json").read_text())["regions"]
            except (OSError, ValueError, KeyError):
                pass
    from .core.layout import REGIONS

    kinds = [k for k, _, _ in PREDICTION_SETS]
    if len(benches) == 2 and all((k, w) in means for k in kinds for w in ("built", "truth")):
        print(side_by_side({k: {r: means[k, "truth"][r]["mean"] for r in (*REGIONS, "all")} for k in kinds},
                           {k: {r: means[k, "built"][r]["mean"] for r in (*REGIONS, "all")} for k in kinds}), end="")
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; outputs under {out}: "
          + ("benchmark/ (the REALY layout built from scans/; report/index.html), " if len(benches) == 2 else "")
          + "eval_<method>/ for the methods " + ", ".join(k for k, _, _ in PREDICTION_SETS)
          + " (REALY_error.txt, results.json/.csv, summary.txt, per_region_errors.png, error_histogram.png, "
            "error_maps/), truth/ (the exact ground truth, template_masks.png)")
    return max(codes.values())
