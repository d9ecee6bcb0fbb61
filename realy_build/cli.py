"""realy-build: build REALY-style benchmarks, one subcommand per stage.

Each subcommand is a pair of plain functions in :data:`SUBCOMMANDS`: ``add_arguments(parser)`` and
``run(args) -> exit code``. Adding a stage (align, wrap, masks, render) is one more entry.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

from .core.errors import InputError

EXIT_OK = 0
EXIT_INPUT_ERROR = 2


# ------------------------------------------------------------------------------------- synth

SYNTH_DESCRIPTION = """\
Make a synthetic REALY benchmark whose ground truth is known exactly.

For each subject (ids 1..N) the template is deformed by a seeded smooth shape variation (global
anisotropic scale and low-frequency deformation, plus Gaussian bumps for nose, lips, brows,
cheeks, chin, jaw) into S_L (template topology). The scan S_H is the face part of S_L subdivided
(each triangle into DENSITY^2, new vertices jittered within S_L's surface), with optional noise
along the normal and holes.

Written under ROOT (aligned frame, REALY layout):
  REALY_HIFI3D_keypoints/<id>.obj        keypoints of S_L ('v x y z' rows; 85, or 68 for 68-point templates)
  REALY_scan_region/<id>/{nose,mouth,forehead,cheek}.obj   region crops of the scan
  metrical_scale.txt                      mm per scan unit, one line per subject (at least 2 lines)
  ground_truth/<id>/retopo.obj            S_L with the template's UVs
  ground_truth/<id>/scan.obj              the whole scan S_H (aligned frame)
  ground_truth/<id>/scan_raw.obj          the scan in a random frame: raw = s R x + t ...
  ground_truth/<id>/transform.json        ... with s, R, t recorded
  ground_truth/<id>/regions.npz           per region: <r>_scan_vertices, <r>_tri, <r>_bary,
                                          <r>_template_vertices; whole scan: scan_tri, scan_bary
  template_masks.png, template_masks/     the template's region masks (figure and data)
  synth.json                              options, seed, template, per-subject summary (written last)
The same seed gives byte-identical files.
"""


def add_synth_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--template", default="hifi3d",
                   help="'hifi3d' (REALY's template, needs --realy-data), 'menpo3d' (fetched from PyPI into a "
                        "cache) or a path to an OBJ/PLY template (default: %(default)s)")
    p.add_argument("--template-keypoints", type=Path, metavar="FILE",
                   help="keypoints of the template: REALY barycentric JSON, vertex indices, or x y z rows "
                        "(default: the template's own)")
    p.add_argument("--realy-data", type=Path, metavar="DIR",
                   help="REALY's public data/ folder (HIFI3D.obj, HIFI3D.txt), for --template hifi3d")
    p.add_argument("--masks", type=Path, metavar="DIR",
                   help="template region masks written by the masks stage (default: generate them)")
    p.add_argument("--out", type=Path, required=True, metavar="ROOT", help="benchmark folder to write")
    p.add_argument("-n", "--subjects", type=int, default=10, metavar="N",
                   help="number of subjects (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default: %(default)s)")
    p.add_argument("--noise-mm", type=float, default=0.0, metavar="X",
                   help="Gaussian scan noise along the normal, standard deviation in mm (default: %(default)s)")
    p.add_argument("--holes", type=int, default=0, metavar="K",
                   help="random disk-shaped holes per scan (default: %(default)s)")
    p.add_argument("--density", type=int, default=3, metavar="D",
                   help="split each face edge into D segments: ~D^2 x the template's face vertices "
                        "(default: %(default)s, about 9x)")
    p.add_argument("--predictions", type=Path, metavar="DIR",
                   help="also write sample predictions <id>.obj (S_L with a smooth ~1.5 mm error, in the "
                        "template topology, each in a random frame) into DIR, for a demo evaluation")
    p.add_argument("--prediction-kind", choices=("perturbed", "mean", "exact"), default="perturbed",
                   help="kind of sample prediction (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run_synth(args: argparse.Namespace) -> int:
    from .core.mesh_io import write_text_atomic
    from .synth import SYNTH_JSON, SynthOptions, generate_benchmark, load_synth_inputs, make_sample_predictions
    from .template_masks import plot_template_masks, save_template_masks

    t0 = time.perf_counter()
    inputs = load_synth_inputs(args.template, args.template_keypoints, args.realy_data, args.masks)
    options = SynthOptions(density=args.density, noise_mm=args.noise_mm, holes=args.holes,
                           mm_per_unit=inputs.units_mm)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_template_masks(inputs.masks, out / "template_masks")
    plot_template_masks(inputs.mesh, inputs.masks, out / "template_masks.png", inputs.keypoints)
    truths = generate_benchmark(inputs.mesh, inputs.keypoint_def, inputs.masks, out, args.subjects, args.seed,
                                options, template_name=inputs.name, progress=not args.quiet)
    if args.predictions is not None:
        preds = make_sample_predictions(truths, inputs.mesh, args.predictions, kind=args.prediction_kind,
                                        seed=args.seed)
        meta_path = out / SYNTH_JSON
        meta = json.loads(meta_path.read_text())
        meta["predictions"] = {
            "folder": str(args.predictions), "kind": args.prediction_kind,
            "subjects": [{"id": p.subject_id, "file": p.path.name, "error_mm": p.error_mm,
                          "transform": p.transform.to_json()} for p in preds],
        }
        write_text_atomic(meta_path, json.dumps(meta, indent=2) + "\n")
    dt = time.perf_counter() - t0
    print(f"wrote {len(truths)} subject(s) to {out} in {dt:.1f} s"
          + (f"; predictions in {args.predictions}" if args.predictions is not None else ""))
    return EXIT_OK


# -------------------------------------------------------------------------------------- wrap

WRAP_DESCRIPTION = """\
Wrap the template onto an aligned scan (S_H) to get S_L: the scan in the template's topology,
with the template's vertex order and UVs (realy_build/wrap.py). Landmark-guided non-rigid ICP
(Amberg; the stiffness schedule as data in wrap.WRAP_STAGES) fits the template's facial region
to the scan, rejecting correspondences that are far, whose normals disagree, or that land on the
scan's boundary; the rest of the head follows smoothly. Laplacian editing then removes spikes.

Scan landmarks: one 'x y z' row per template keypoint, in the template keypoints' order (.txt,
.npy, or an OBJ of 'v' rows such as REALY_HIFI3D_keypoints/<id>.obj); NaN rows are left out
with a warning. Units: --mm-per-unit converts scan units to mm (REALY's metrical scale for
normalised scans; 1 for scans in mm).

Written in OUT: retopo.obj and wrap_report.json (wrap_error_mm = mean scan-to-S_L distance over
the facial region, also RMS/median/p95; landmark error; per-step residuals; spikes removed;
'flagged' when the wrap error exceeds --flag-threshold-mm). Exit code 3 when flagged.
"""


def _add_template_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--template", default="hifi3d",
                   help="'hifi3d' (needs --realy-data), 'menpo3d' or a template OBJ/PLY (default: %(default)s)")
    p.add_argument("--template-keypoints", type=Path, metavar="FILE",
                   help="the template's keypoints: REALY barycentric JSON or vertex indices (default: its own)")
    p.add_argument("--realy-data", type=Path, metavar="DIR", help="REALY's public data/ folder, for 'hifi3d'")
    p.add_argument("--template-masks", type=Path, metavar="DIR",
                   help="the template's region masks (default: generated from its keypoints)")


def add_wrap_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scan", type=Path, required=True, help="the aligned scan S_H (OBJ or PLY)")
    _add_template_arguments(p)
    p.add_argument("--scan-landmarks", type=Path, required=True, metavar="FILE",
                   help="3D landmarks on the scan, one 'x y z' row per template keypoint")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--subject", default=None, help="subject id for messages and the report (default: scan stem)")
    p.add_argument("--mm-per-unit", type=float, default=1.0, metavar="X",
                   help="millimetres per scan unit (default: %(default)s)")
    p.add_argument("--flag-threshold-mm", type=float, default=0.2, metavar="X",
                   help="flag subjects whose wrap error exceeds this (default: %(default)s, the paper's cut)")
    p.add_argument("--face-margin-mm", type=float, default=12.0, metavar="X",
                   help="the fitted facial region: the four regions plus this margin (default: %(default)s)")


def _facial_faces(inputs, margin_mm: float):
    import numpy as np

    from .synth import face_part, mm_per_unit_from_keypoints

    mpu = inputs.units_mm or mm_per_unit_from_keypoints(inputs.keypoints)
    out = np.zeros(inputs.mesh.n_faces, dtype=bool)
    out[face_part(inputs.mesh, inputs.masks, margin_mm / mpu)] = True
    return out


def run_wrap(args: argparse.Namespace) -> int:
    from .core.keypoints import read_points
    from .data import read_mesh
    from .synth import load_synth_inputs
    from .wrap import WrapOptions, wrap, write_wrap_outputs

    subject = args.subject or Path(args.scan).stem
    inputs = load_synth_inputs(args.template, args.template_keypoints, args.realy_data, args.template_masks)
    scan = read_mesh(args.scan, subject)
    landmarks = read_points(args.scan_landmarks, subject)
    options = WrapOptions(mm_per_unit=args.mm_per_unit, flag_threshold_mm=args.flag_threshold_mm)
    result = wrap(scan, inputs.mesh, inputs.keypoint_def, inputs.keypoints, landmarks,
                  _facial_faces(inputs, args.face_margin_mm), options, subject=subject,
                  landmarks_path=args.scan_landmarks)
    result.report["template"] = inputs.name
    result.report["facial_region"] = ("template masks from " + str(args.template_masks) if args.template_masks
                                      else "generated automatically from the template's keypoints "
                                           "(realy_build.template_masks)")
    write_wrap_outputs(result, Path(args.out))
    r = result.report
    print(f"wrap {subject}: wrap error {r['wrap_error_mm']:.4f} mm (median {r['median_mm']:.4f}, p95 "
          f"{r['p95_mm']:.4f}) over {r['n_scan_vertices']} scan vertices; landmarks {r['landmark_error_mm']['mean']:.2f} mm;"
          f" {r['spike_removal']['spikes']} spike(s), {r['spike_removal']['moved']} vertices moved; {r['seconds']:.1f} s"
          + ("; FLAGGED" if r["flagged"] else "") + f" -> {args.out}")
    return 3 if r["flagged"] else EXIT_OK


# ------------------------------------------------------------------------------------- align

ALIGN_DESCRIPTION = """\
Rescale and pose raw scans S_H into the template's frame (realy_build/align.py): starting from
the scan's own landmarks (--init-landmarks) or from an automatic start that copes with any
orientation (24 views along the scan's principal axes, the best detection wins; 48 diagonal
views more if none finds a face), repeat: render a frontal image under the current transform
(Cycles, the 'preview' preset at --resolution), detect 2D landmarks (--detector), lift them onto
the scan by ray casting, re-solve scale, rotation and translation to the template's 3D points
(Umeyama, reflection-safe, outliers rejected), until the change is below the tolerances.

MediaPipe's 478 points are related to the template by a calibration made once per template
(the template rendered and detected itself; cached under ~/.cache/realy-suite/calibration, or
$REALY_CACHE) unless --calibration gives a mapping; dlib's 68 points are the template's iBUG-68
keypoints. Silhouette points (jaw, face oval) are left out of the solve.

Written in OUT (one scan) or OUT/<subject>/ (several): aligned.obj with its material and
texture (aligned = scale * R @ x + t for every scan vertex x; inputs untouched), alignment.json
(scale, R, t, metrical_scale = scan-unit-mm / scale = mm per aligned unit, the 2D and lifted 3D
landmarks, per-iteration residuals and changes), frontal.png (the last frontal render, landmarks
drawn: green used, red rejected). A subject that fails (no face from any orientation, no
convergence, an implausible fit, bad input) gets a one-line error and nothing written; the
others go on. Exit code 1 when any subject failed, 2 for a bad argument.
"""


def add_align_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scan", type=Path, required=True, nargs="+", metavar="SCAN",
                   help="raw scan(s): OBJ with MTL + texture (or PLY with vertex colours; any mesh with --shaded)")
    _add_template_arguments(p)
    p.set_defaults(template="menpo3d")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--init-landmarks", type=Path, metavar="FILE",
                   help="the scan's own 3D landmarks for the start ('x y z' rows or .ljson; 68 iBUG or the "
                        "template's keypoint count); with several scans, FILE may contain {subject}")
    p.add_argument("--detector", choices=("mediapipe", "dlib"), default="mediapipe",
                   help="2D landmark detector (default: %(default)s)")
    p.add_argument("--calibration", type=Path, metavar="FILE",
                   help="MediaPipe-to-template mapping (JSON faces/bary or one vertex index per line) instead of "
                        "the automatic calibration")
    p.add_argument("--shaded", action="store_true", help="render without the texture (plain skin shading)")
    p.add_argument("--resolution", type=int, default=512, metavar="PX",
                   help="side of the frontal image (default: %(default)s)")
    p.add_argument("--max-iterations", type=int, default=10, metavar="N", help="(default: %(default)s)")
    p.add_argument("--tol-rotation-deg", type=float, default=0.2, metavar="X", help="(default: %(default)s)")
    p.add_argument("--tol-translation-mm", type=float, default=0.3, metavar="X", help="(default: %(default)s)")
    p.add_argument("--tol-scale", type=float, default=0.003, metavar="X",
                   help="relative change of the scale (default: %(default)s)")
    p.add_argument("--scan-unit-mm", type=float, default=1.0, metavar="X",
                   help="millimetres per unit of the raw scan (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no per-iteration lines")


def run_align(args: argparse.Namespace) -> int:
    from .align import AlignmentError, AlignSettings, main_log, run
    from .data import load_template
    from .landmarks import DetectorUnavailable, get_detector

    checks = [(args.resolution >= 64, "--resolution must be at least 64"),
              (args.max_iterations >= 1, "--max-iterations must be at least 1"),
              (args.scan_unit_mm > 0, "--scan-unit-mm must be positive"),
              (min(args.tol_rotation_deg, args.tol_translation_mm, args.tol_scale) > 0, "tolerances must be positive")]
    for ok, msg in checks:
        if not ok:
            print(f"realy-build align: error: {msg}", file=sys.stderr)
            return EXIT_INPUT_ERROR
    template = load_template(args.template, args.realy_data, args.template_keypoints)
    settings = AlignSettings(detector=args.detector, resolution=args.resolution, max_iterations=args.max_iterations,
                             tol_rotation_deg=args.tol_rotation_deg, tol_translation_mm=args.tol_translation_mm,
                             tol_scale=args.tol_scale, shaded=args.shaded, scan_unit_mm=args.scan_unit_mm)
    try:
        detector = get_detector(args.detector)
    except DetectorUnavailable as exc:
        print(f"realy-build align: error: {exc}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    scans = list(args.scan)
    failed = []
    try:
        for k, scan in enumerate(scans, 1):
            subject = Path(scan).stem
            out = Path(args.out) if len(scans) == 1 else Path(args.out) / subject
            init = None
            if args.init_landmarks is not None:
                init = Path(str(args.init_landmarks).replace("{subject}", subject))
            log = (lambda msg: None) if args.quiet else main_log(subject)
            try:
                doc = run(scan, template, out, settings, init, args.calibration, subject, log, detector)
            except (InputError, AlignmentError) as exc:
                print(f"realy-build align: [{k}/{len(scans)}] FAILED {exc.line()}", file=sys.stderr, flush=True)
                failed.append(subject)
                continue
            last = doc["iterations"][-1]
            print(f"align [{k}/{len(scans)}] {subject}: scale {doc['scale']:.6g}, metrical scale "
                  f"{doc['metrical_scale']:.6g} mm/unit, {len(doc['iterations'])} iterations, median landmark residual "
                  f"{last['median_residual_mm']:.2f} mm ({last['inliers']} inliers), {doc['seconds']:.1f} s -> {out}",
                  flush=True)
    finally:
        detector.close()
    if len(scans) > 1 or failed:
        print(f"align: {len(scans) - len(failed)} of {len(scans)} aligned" +
              (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    return 1 if failed else EXIT_OK


# ------------------------------------------------------------------------------------- masks

MASKS_DESCRIPTION = """\
Carry the template's region masks and keypoints from S_L (retopo.obj, template topology) to the
scan S_H and write the official REALY layout for one subject under ROOT (realy_build/masks.py,
the paper's five steps: closest scan triangles of S_L's region plus one ring; scan vertices
whose closest S_L point lies in the region; minus the cavity pseudo-faces; a disk of radius
0.7 x (outer-eye distance + nose length) at the nose tip; the largest connected piece):
  REALY_HIFI3D_keypoints/<id>.obj                 the template keypoints, on the scan
  REALY_scan_region/<id>/{nose,mouth,forehead,cheek}.obj
  REALY_scan_region/<id>/<region>_vertices.txt, <region>_faces.txt   0-based scan indices
  REALY_scan_region/<id>/transfer.json            vertex counts after each step
"""


def add_masks_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scan", type=Path, required=True, help="the aligned scan S_H")
    p.add_argument("--retopo", type=Path, required=True, help="S_L from the wrap stage (template topology)")
    _add_template_arguments(p)
    p.add_argument("--subject", required=True, help="subject id (names the output files)")
    p.add_argument("--out", type=Path, required=True, metavar="ROOT", help="benchmark root folder")


def run_masks(args: argparse.Namespace) -> int:
    from .data import read_mesh
    from .masks import transfer, write_subject
    from .synth import load_synth_inputs

    inputs = load_synth_inputs(args.template, args.template_keypoints, args.realy_data, args.template_masks)
    scan = read_mesh(args.scan, args.subject)
    retopo = read_mesh(args.retopo, args.subject)
    if retopo.n_vertices != inputs.mesh.n_vertices or retopo.n_faces != inputs.mesh.n_faces:
        from .core.errors import InputError as _E

        raise _E(f"S_L has {retopo.n_vertices} vertices / {retopo.n_faces} faces, the template "
                 f"{inputs.mesh.n_vertices} / {inputs.mesh.n_faces}: not the template's topology", args.retopo,
                 args.subject)
    result = transfer(scan, retopo, inputs.masks, inputs.keypoint_def.evaluate(retopo.vertices, retopo.faces),
                      args.subject)
    write_subject(Path(args.out), args.subject, scan, result)
    counts = ", ".join(f"{r} {v.size}" for r, v in result.region_vertices.items())
    print(f"masks {args.subject}: {counts} scan vertices -> {args.out}")
    return EXIT_OK


# -------------------------------------------------------------------------------------- demo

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


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: %(default)s)")
    p.add_argument("--realy-data", type=Path, metavar="DIR", default=None,
                   help="REALY's public data/ folder: use the HIFI3D template (default: $REALY_DATA, else menpo3d)")
    p.add_argument("-n", "--subjects", type=int, default=3, metavar="N", help="subjects (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--density", type=int, default=None, metavar="D",
                   help="scan density: each template edge split into D (default: 2 for HIFI3D, 1 for the "
                        "denser menpo3d template)")
    p.add_argument("--workers", type=int, default=2, help="subjects evaluated in parallel (default: %(default)s)")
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
        from .render import main as render_main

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
    settings = AlignSettings(scan_unit_mm=1.0 / applied.scale)  # james is in mm; the raw copy is scaled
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
          f"{doc['metrical_scale']:.6g} mm/unit), {len(doc['iterations'])} iterations, median landmark residual "
          f"{last['median_residual_mm']:.2f} mm, {doc['seconds']:.0f} s -> {out / 'align' / 'james'}", flush=True)
    return doc, applied


def _wrap_sample(out: Path, aligned=None) -> int:
    """Wrap menpo3d's template onto its real head scan (james) and carry the region masks and
    keypoints to the scan. ``aligned``: the result of :func:`_align_sample` (the scan as the
    alignment stage posed it); without it, james aligned by its ground-truth landmarks."""
    import numpy as np

    from .core.transforms import Similarity, umeyama
    from .data import menpo3d_data_dir, read_ljson, read_mesh
    from .masks import transfer, write_subject
    from .synth import load_synth_inputs
    from .template_masks import save_template_masks
    from .wrap import WrapOptions, plot_wrap_heatmap, wrap, write_wrap_outputs

    folder = menpo3d_data_dir()
    inputs = load_synth_inputs("menpo3d", None, None, None)
    james = read_mesh(folder / "james.obj", "james")
    landmarks = read_ljson(folder / "james.ljson", "james")
    if aligned is not None:
        doc, applied = aligned
        print("\n== wrapping the menpo3d template onto the sample scan james (as the align stage posed it)",
              flush=True)
        rec = Similarity(doc["scale"], np.array(doc["R"]), np.array(doc["t"]))
        align = rec.compose(applied)  # james (mm) -> the template's frame, through the raw pose
        source = "realy-build align from a random pose (align/james/alignment.json)"
        mm_per_unit = float(doc["metrical_scale"])
    else:
        print("\n== wrapping the menpo3d template onto the sample scan james (aligned by its landmarks)", flush=True)
        align = umeyama(landmarks, inputs.keypoints, with_scale=True)  # james (mm) -> the template's frame
        source = "james.ljson ground-truth landmarks onto template.ljson"
        mm_per_unit = 1.0 / align.scale
    # the wrap's landmark term: james' own 68 landmarks (a dataset's sparse keypoints), carried along
    scan = james.copy(align.apply(james.vertices))
    facial = _facial_faces(inputs, 12.0)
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
    from .core.mesh_io import write_obj, write_text_atomic

    obj = folder / f"{name}.obj"
    write_obj(obj, mesh, precision=8)
    rows = [[int(t), float(w[0]), float(w[1])] for t, w in zip(keypoint_def.triangles, keypoint_def.weights)]
    write_text_atomic(obj.with_suffix(".txt"), json.dumps(rows))
    return obj, obj.with_suffix(".txt")


def run_demo(args: argparse.Namespace) -> int:
    import os

    from eval.cli import main as eval_main

    from .synth import SynthOptions, generate_benchmark, load_synth_inputs, make_sample_predictions
    from .template_masks import plot_template_masks, save_template_masks

    t0 = time.perf_counter()
    realy_data = args.realy_data or (Path(os.environ["REALY_DATA"]) if os.environ.get("REALY_DATA") else None)
    template = "hifi3d" if realy_data is not None else "menpo3d"
    print(f"demo: template {template}" + (f" from {realy_data}" if realy_data else " (menpo3d 0.8.6 data, cached)"))
    inputs = load_synth_inputs(template, None, realy_data, None)
    mesh = inputs.mesh
    if inputs.units_mm is not None:  # menpo3d: micrometres -> REALY's normalised units
        mesh = mesh.copy(mesh.vertices * (inputs.units_mm / DEMO_MM_PER_UNIT))
    out = Path(args.out)
    bench = out / "benchmark"
    save_template_masks(inputs.masks, bench / "template_masks")
    plot_template_masks(mesh, inputs.masks, bench / "template_masks.png",
                        inputs.keypoint_def.evaluate(mesh.vertices, mesh.faces))
    density = args.density or (2 if template == "hifi3d" else 1)
    options = SynthOptions(density=density, mm_per_unit=DEMO_MM_PER_UNIT if inputs.units_mm else None)
    truths = generate_benchmark(mesh, inputs.keypoint_def, inputs.masks, bench, args.subjects, args.seed, options,
                                template_name=inputs.name, progress=not args.quiet)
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
    if not args.no_render:
        codes["render"] = _render_sample(args, out / "render" / "james")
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


# -------------------------------------------------------------------------------------- main

AddArguments = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]

#: subcommand -> (add_arguments, run, one-line help, description shown by ``COMMAND --help``)
SUBCOMMANDS: dict[str, tuple[AddArguments, Run, str, str]] = {
    "synth": (add_synth_arguments, run_synth, "make a synthetic benchmark with exact ground truth", SYNTH_DESCRIPTION),
    "align": (add_align_arguments, run_align, "rescale and pose raw scans into the template's frame (landmarks)",
              ALIGN_DESCRIPTION),
    "wrap": (add_wrap_arguments, run_wrap, "wrap the template onto an aligned scan (S_L)", WRAP_DESCRIPTION),
    "masks": (add_masks_arguments, run_masks, "carry region masks and keypoints from S_L to the scan",
              MASKS_DESCRIPTION),
    "demo": (add_demo_arguments, run_demo, "the main job on a built-in default: synth, evaluation, rendering, wrapping", DEMO_DESCRIPTION),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="realy-build", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (add_arguments, run, summary, description) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=summary, description=description,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args))
    except InputError as exc:
        print(f"realy-build {args.command}: error: {exc.line()}", file=sys.stderr)
        return EXIT_INPUT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
