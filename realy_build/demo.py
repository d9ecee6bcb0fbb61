"""``realy-build demo``: the main job on a built-in default. It runs every stage once on built-in
data (a synthetic benchmark and its evaluation, the sample scan rendered, aligned from a random pose,
wrapped and cut into regions) and prints the tables."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .core import guard
from .core.errors import InputError, UsageError

DEMO_DESCRIPTION = """\
The main job on a built-in default: build a small synthetic REALY benchmark, make predictions
of two kinds, and evaluate them region by region with realy-eval (printed tables and plots).

Template: REALY's HIFI3D when --realy-data points at REALY's public data/ folder (or REALY_DATA
is set); otherwise the menpo3d mean face (68 keypoints), fetched once from PyPI into a cache.
The menpo3d template is in micrometres; the demo rescales it to REALY's normalised space
(about 9.7 mm per unit, as HIFI3D), where the evaluation's thresholds were tuned.

Written under OUT:
  benchmark/            the synthetic REALY layout and its exact ground truth (realy-build synth)
  topology/             the template as a prediction topology: <name>.obj + <name>.txt
  predictions/perturbed S_L plus a smooth ~1.5 mm error, each in a random frame
  predictions/mean      the template itself (a "mean face" method)
  eval_perturbed/, eval_mean/   realy-eval outputs: REALY_error.txt, results, plots, error maps
  render/james/         the five REALY views of the sample scan (menpo3d's textured head "james",
                        millimetres, y up): RGB, depth EXR, mask, cameras, lights, views.json and
                        crop512/ (realy_build/render.py with render_configs/realy.toml)
  align/raw/            james in a seeded random pose and scale (a "raw scan")
  align/james/          realy-build align of that raw scan to the menpo3d template from scratch:
                        aligned.obj (+ texture), alignment.json, frontal.png (landmarks drawn)
  wrap/james/           the menpo3d template wrapped onto the aligned james (its own 68 landmarks
                        carried through the transforms guide the wrap): retopo.obj,
                        wrap_report.json, wrap_heatmap.png
  wrap/layout/          james's REALY layout: keypoints and the four scan regions (masks stage)
"""

#: mm per unit of REALY's normalised scan space for the HIFI3D template (from its outer eye corners)
DEMO_MM_PER_UNIT = 9.71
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
                   metavar="N", help="subjects (default: %(default)s)")
    p.add_argument("--seed", type=guard.number_type(integer=True, minimum=0), default=0,
                   help="random seed, 0 or more (default: %(default)s)")
    p.add_argument("--density", type=guard.number_type(integer=True, minimum=1, maximum=MAX_DENSITY), default=None,
                   metavar="D", help="scan density: each template edge split into D (default: 2 for HIFI3D, 1 for the "
                                     "denser menpo3d template)")
    p.add_argument("--workers", type=guard.number_type(integer=True, minimum=1, maximum=MAX_WORKERS), default=2,
                   help="subjects evaluated in parallel (default: %(default)s)")
    p.add_argument("--render-config", default="realy", metavar="PRESET",
                   help="render preset or TOML for the sample scan's views (default: %(default)s)")
    p.add_argument("--render-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a render config key, e.g. --render-set cycles.samples=8 (repeatable)")
    p.add_argument("--no-render", action="store_true", help="skip rendering the sample scan")
    p.add_argument("--no-align", action="store_true",
                   help="skip aligning the sample scan from a random pose (the wrap then uses its landmarks)")
    p.add_argument("--no-wrap", action="store_true", help="skip wrapping the template onto the sample scan")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _render_sample(args: argparse.Namespace, out: Path) -> int:
    """Render the five views of menpo3d's textured head scan, in this process (bpy wheel) or,
    without the wheel, with a ``blender`` binary."""
    import importlib.util
    import shutil
    import subprocess

    from .data import menpo3d_data_dir

    scan = menpo3d_data_dir() / "james.obj"
    sets = list(args.render_set)
    print(f"\n== rendering the sample scan {scan.name} ({args.render_config} preset)", flush=True)
    if importlib.util.find_spec("bpy") is not None:
        from .rendering.cli import main as render_main

        return render_main(["--mesh", str(scan), "--config", args.render_config, "--out", str(out),
                            "--seed", str(args.seed), *sum((["--set", x] for x in sets), [])]
                           + (["--quiet"] if args.quiet else []))
    blender = shutil.which("blender")
    if blender is None:
        print("demo: no bpy module and no blender binary: skipping the rendering (pip install bpy==5.0.1)")
        return 0
    cmd = [blender, "-b", "--factory-startup", "-P", str(Path(__file__).with_name("render.py")), "--",
           "--mesh", str(scan), "--config", args.render_config, "--out", str(out), "--seed", str(args.seed),
           *sum((["--set", x] for x in sets), [])]
    return subprocess.run(cmd, stdout=subprocess.DEVNULL).returncode


def _align_sample(args: argparse.Namespace, out: Path):
    """Put menpo3d's textured head scan (james) in a seeded random pose and scale, then align it to
    the menpo3d template from scratch (automatic start, MediaPipe). Returns (alignment document,
    applied similarity) or None when the alignment could not run or failed."""
    import importlib.util

    import numpy as np

    from .align import AlignmentError, AlignSettings, run, write_posed_copy
    from .core.transforms import random_pose
    from .data import load_template, menpo3d_data_dir
    from .landmarks import DetectorUnavailable

    print("\n== aligning the sample scan james from a random pose (render -> detect -> lift -> solve)", flush=True)
    if importlib.util.find_spec("bpy") is None:
        print("demo: align skipped: it renders in-process and needs the bpy wheel (pip install bpy==5.0.1)")
        return None
    folder = menpo3d_data_dir()
    rng = np.random.default_rng([args.seed, 5])
    applied = random_pose(rng)
    raw = write_posed_copy(folder / "james.obj", applied, out / "align" / "raw" / "james.obj")
    settings = AlignSettings(scan_mm_per_unit=1.0 / applied.scale)  # james is in mm; the raw copy is scaled
    log = (lambda msg: None) if args.quiet else (lambda msg: print(f"align james: {msg}", flush=True))
    try:
        doc = run(raw, load_template("menpo3d"), out / "align" / "james", settings, None, None,
                  "james", log)
    except (DetectorUnavailable, AlignmentError, InputError) as exc:
        line = exc.line() if hasattr(exc, "line") else str(exc)
        print(f"demo: align failed: {line}", file=sys.stderr)
        return None
    last = doc["iterations"][-1]
    print(f"align james: applied scale {applied.scale:.3f}, recovered scale {doc['scale']:.6g} (metrical scale "
          f"{doc['mm_per_unit']:.6g} mm/unit), {len(doc['iterations'])} iterations, median landmark residual "
          f"{last['median_residual_mm']:.2f} mm, {doc['seconds']:.0f} s -> {out / 'align' / 'james'}", flush=True)
    return doc, applied


def _wrap_sample(out: Path, aligned=None) -> int:
    """Wrap menpo3d's template onto its real head scan (james) and carry the region masks and
    keypoints to the scan. ``aligned``: the result of :func:`_align_sample` (the scan as the
    alignment stage posed it); without it, james aligned by its ground-truth landmarks."""
    import numpy as np

    from .core.keypoints import read_ljson
    from .core.mesh import read_mesh
    from .core.transforms import Similarity, umeyama
    from .data import load_template_inputs, menpo3d_data_dir
    from .masks import transfer, write_subject
    from .template_masks import face_part_mask, save_template_masks
    from .wrap import WrapOptions, plot_wrap_heatmap, wrap, write_wrap_outputs

    folder = menpo3d_data_dir()
    inputs = load_template_inputs("menpo3d", None, None, None)
    james = read_mesh(folder / "james.obj", "james")
    landmarks = read_ljson(folder / "james.ljson", "james")
    if aligned is not None:
        doc, applied = aligned
        print("\n== wrapping the menpo3d template onto the sample scan james (as the align stage posed it)",
              flush=True)
        rec = Similarity(doc["scale"], np.array(doc["R"]), np.array(doc["t"]))
        align = rec.compose(applied)  # james (mm) -> the template's frame, through the raw pose
        source = "realy-build align from a random pose (align/james/alignment.json)"
        mm_per_unit = float(doc["mm_per_unit"])
    else:
        print("\n== wrapping the menpo3d template onto the sample scan james (aligned by its landmarks)", flush=True)
        align = umeyama(landmarks, inputs.keypoints, with_scale=True)  # james (mm) -> the template's frame
        source = "james.ljson ground-truth landmarks onto template.ljson"
        mm_per_unit = 1.0 / align.scale
    # the wrap's landmark term: james' own 68 landmarks (a dataset's sparse keypoints), carried along
    scan = james.copy(align.apply(james.vertices))
    facial = face_part_mask(inputs.mesh, inputs.masks, inputs.mm_per_unit)
    result = wrap(scan, inputs.mesh, inputs.keypoint_def, inputs.keypoints, align.apply(landmarks), facial,
                  WrapOptions(mm_per_unit=mm_per_unit), subject="james")
    result.report["alignment"] = {"s": float(align.scale), **align.to_json(), "from": source}
    wrap_dir = out / "wrap" / "james"
    write_wrap_outputs(result, wrap_dir)
    retopo_kp = inputs.keypoint_def.evaluate(result.retopo.vertices, result.retopo.faces)
    plot_wrap_heatmap(scan, result.retopo, facial, retopo_kp, mm_per_unit, wrap_dir / "wrap_heatmap.png", "james: ")
    save_template_masks(inputs.masks, out / "wrap" / "template_masks")
    tr = transfer(scan, result.retopo, inputs.masks, retopo_kp, "james")
    write_subject(out / "wrap" / "layout", "james", scan, tr)
    r = result.report
    print(f"wrap james: wrap error {r['wrap_error_mm']:.3f} mm (median {r['median_mm']:.3f}) over "
          f"{r['n_scan_vertices']} scan vertices, {r['seconds']:.0f} s; regions on the scan: "
          + ", ".join(f"{k} {v.size}" for k, v in tr.region_vertices.items()) + f" vertices -> {out / 'wrap'}")
    return 3 if r["flagged"] else 0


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
    bench = out / "benchmark"
    check_benchmark_root(bench, "--out's benchmark/")
    print(f"demo: template {template}" + (f" from {realy_data}" if realy_data else " (menpo3d 0.8.6 data, cached)"))
    inputs = load_template_inputs(template, None, realy_data, None)
    mesh = inputs.mesh
    if inputs.known_mm_per_unit is not None:  # menpo3d: micrometres -> REALY's normalised units
        mesh = mesh.copy(mesh.vertices * (inputs.known_mm_per_unit / DEMO_MM_PER_UNIT))
    density = args.density or (2 if template == "hifi3d" else 1)
    options = SynthOptions(density=density, mm_per_unit=DEMO_MM_PER_UNIT if inputs.known_mm_per_unit else None)

    def masks_files(stage: Path, truths) -> None:
        save_template_masks(inputs.masks, stage / "template_masks")
        plot_template_masks(mesh, inputs.masks, stage / "template_masks.png",
                            inputs.keypoint_def.evaluate(mesh.vertices, mesh.faces))

    truths = generate_benchmark(mesh, inputs.keypoint_def, inputs.masks, bench, args.subjects, args.seed, options,
                                template_name=inputs.name, progress=not args.quiet, extra_outputs=masks_files)
    name = "HIFI3D" if template == "hifi3d" else "menpo3d_template"
    if template == "hifi3d":
        topo_obj = realy_data / "HIFI3D.obj"
    else:
        topo_obj, _ = _write_topology(mesh, inputs.keypoint_def, out / "topology", name)
    codes = {}
    for kind in ("perturbed", "mean"):
        pred_dir = out / "predictions" / kind
        make_sample_predictions(truths, mesh, pred_dir, kind=kind, seed=args.seed)
        print(f"\n== method '{kind}': " + ("S_L plus a smooth ~1.5 mm error" if kind == "perturbed"
                                          else "the template (a mean face)"), flush=True)
        eval_args = ["--REALY_HIFI3D_keypoints", str(bench / "REALY_HIFI3D_keypoints"),
                     "--REALY_scan_region", str(bench / "REALY_scan_region"), "--prediction", str(pred_dir),
                     "--template_topology", str(topo_obj), "--scale_path", str(bench / "metrical_scale.txt"),
                     "--save", str(out / f"eval_{kind}"), "--workers", str(args.workers)]
        codes[kind] = eval_main(eval_args + (["--quiet"] if args.quiet else []))
        if codes[kind] in STOPPED:
            return codes[kind]
    if not args.no_render:
        codes["render"] = _render_sample(args, out / "render" / "james")
        if codes["render"] in STOPPED:
            return codes["render"]
    aligned = None
    if not args.no_align:
        aligned = _align_sample(args, out)
        codes["align"] = 0 if aligned is not None else 1
    if not args.no_wrap:
        codes["wrap"] = _wrap_sample(out, aligned)
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; outputs under {out}: "
          f"eval_perturbed/ and eval_mean/ (REALY_error.txt, results.json/.csv, summary.txt, "
          f"per_region_errors.png, error_histogram.png, error_maps/), benchmark/template_masks.png"
          + ("" if args.no_render else ", render/james/ (views.json, view_NN_*.png/.exr/.json, crop512/)")
          + ("" if args.no_align else ", align/james/ (aligned.obj, alignment.json, frontal.png)")
          + ("" if args.no_wrap else ", wrap/ (james: retopo.obj, wrap_report.json, wrap_heatmap.png; layout/)"))
    return max(codes.values())
