"""realy-build: build REALY-style benchmarks, one subcommand per stage (synth, align, wrap, masks)
and the main job (demo, in :mod:`realy_build.demo`).

Each subcommand is a pair of plain functions in :data:`SUBCOMMANDS`: ``add_arguments(parser)`` and
``run(args) -> exit code``. Adding a subcommand is one more entry. Rendering has its own entry point,
``realy-render`` (:mod:`realy_build.render`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .core.console import configure_logging
from .core.errors import InputError
from .demo import DEMO_DESCRIPTION, add_demo_arguments, run_demo
from .template_masks import FACE_MARGIN_MM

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
    from .synth import SynthOptions

    d = SynthOptions()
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
    p.add_argument("--noise-mm", type=float, default=d.noise_mm, metavar="X",
                   help="Gaussian scan noise along the normal, standard deviation in mm (default: %(default)s)")
    p.add_argument("--holes", type=int, default=d.holes, metavar="K",
                   help="random disk-shaped holes per scan (default: %(default)s)")
    p.add_argument("--density", type=int, default=d.density, metavar="D",
                   help="split each face edge into D segments: ~D^2 x the template's face vertices "
                        "(default: %(default)s, about 9x)")
    p.add_argument("--predictions", type=Path, metavar="DIR",
                   help="also write sample predictions <id>.obj (S_L with a smooth ~1.5 mm error, in the "
                        "template topology, each in a random frame) into DIR, for a demo evaluation")
    p.add_argument("--prediction-kind", choices=("perturbed", "mean", "exact"), default="perturbed",
                   help="kind of sample prediction (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run_synth(args: argparse.Namespace) -> int:
    from .core.fileio import write_text_atomic
    from .data import load_template_inputs
    from .synth import SYNTH_JSON, SynthOptions, generate_benchmark, make_sample_predictions
    from .template_masks import plot_template_masks, save_template_masks

    t0 = time.perf_counter()
    inputs = load_template_inputs(args.template, args.template_keypoints, args.realy_data, args.masks)
    options = SynthOptions(density=args.density, noise_mm=args.noise_mm, holes=args.holes,
                           mm_per_unit=inputs.known_mm_per_unit)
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
    from .wrap import WrapOptions

    d = WrapOptions()
    p.add_argument("--scan", type=Path, required=True, help="the aligned scan S_H (OBJ or PLY)")
    _add_template_arguments(p)
    p.add_argument("--scan-landmarks", type=Path, required=True, metavar="FILE",
                   help="3D landmarks on the scan, one 'x y z' row per template keypoint")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--subject", default=None, help="subject id for messages and the report (default: scan stem)")
    p.add_argument("--mm-per-unit", type=float, default=d.mm_per_unit, metavar="X",
                   help="millimetres per scan unit (default: %(default)s)")
    p.add_argument("--flag-threshold-mm", type=float, default=d.flag_threshold_mm, metavar="X",
                   help="flag subjects whose wrap error exceeds this (default: %(default)s, the paper's cut)")
    p.add_argument("--face-margin-mm", type=float, default=FACE_MARGIN_MM, metavar="X",
                   help="the fitted facial region: the four regions plus this margin (default: %(default)s)")


def run_wrap(args: argparse.Namespace) -> int:
    from .core.keypoints import read_points
    from .core.mesh import read_mesh
    from .data import load_template_inputs
    from .template_masks import face_part_mask
    from .wrap import WrapOptions, wrap, write_wrap_outputs

    subject = args.subject or Path(args.scan).stem
    inputs = load_template_inputs(args.template, args.template_keypoints, args.realy_data, args.template_masks)
    scan = read_mesh(args.scan, subject)
    landmarks = read_points(args.scan_landmarks, subject)
    options = WrapOptions(mm_per_unit=args.mm_per_unit, flag_threshold_mm=args.flag_threshold_mm)
    facial = face_part_mask(inputs.mesh, inputs.masks, inputs.mm_per_unit, args.face_margin_mm)
    result = wrap(scan, inputs.mesh, inputs.keypoint_def, inputs.keypoints, landmarks, facial, options, subject=subject,
                  landmarks_path=args.scan_landmarks)
    result.report["template"] = inputs.name
    result.report["facial_region"] = ("template masks from " + str(args.template_masks) if args.template_masks
                                      else "generated automatically from the template's keypoints "
                                           "(realy_build.template_masks)")
    write_wrap_outputs(result, Path(args.out))
    r = result.report
    print(f"wrap {subject}: wrap error {r['wrap_error_mm']:.4f} mm (median {r['median_mm']:.4f}, p95 "
          f"{r['p95_mm']:.4f}) over {r['n_scan_vertices']} scan vertices; "
          f"landmarks {r['landmark_error_mm']['mean']:.2f} mm;"
          f" {r['spike_removal']['spikes']} spike(s), {r['spike_removal']['moved']} vertices moved;"
          f" {r['seconds']:.1f} s"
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
(scale, R, t, mm_per_unit = scan-unit-mm / scale = mm per aligned unit, the 2D and lifted 3D
landmarks, per-iteration residuals and changes), frontal.png (the last frontal render, landmarks
drawn: green used, red rejected). A subject that fails (no face from any orientation, no
convergence, an implausible fit, bad input) gets a one-line error and nothing written; the
others go on. Exit code 1 when any subject failed, 2 for a bad argument.
"""


def add_align_arguments(p: argparse.ArgumentParser) -> None:
    from .align import AlignSettings

    d = AlignSettings()  # the defaults live in the settings dataclass
    p.add_argument("--scan", type=Path, required=True, nargs="+", metavar="SCAN",
                   help="raw scan(s): OBJ with MTL + texture (or PLY with vertex colours; any mesh with --shaded)")
    _add_template_arguments(p)
    p.set_defaults(template="menpo3d")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--init-landmarks", type=Path, metavar="FILE",
                   help="the scan's own 3D landmarks for the start ('x y z' rows or .ljson; 68 iBUG or the "
                        "template's keypoint count); with several scans, FILE may contain {subject}")
    p.add_argument("--detector", choices=("mediapipe", "dlib"), default=d.detector,
                   help="2D landmark detector (default: %(default)s)")
    p.add_argument("--calibration", type=Path, metavar="FILE",
                   help="MediaPipe-to-template mapping (JSON faces/bary or one vertex index per line) instead of "
                        "the automatic calibration")
    p.add_argument("--shaded", action="store_true", help="render without the texture (plain skin shading)")
    p.add_argument("--resolution", type=int, default=d.resolution, metavar="PX",
                   help="side of the frontal image (default: %(default)s)")
    p.add_argument("--max-iterations", type=int, default=d.max_iterations, metavar="N", help="(default: %(default)s)")
    p.add_argument("--tol-rotation-deg", type=float, default=d.tol_rotation_deg, metavar="X",
                   help="(default: %(default)s)")
    p.add_argument("--tol-translation-mm", type=float, default=d.tol_translation_mm, metavar="X",
                   help="(default: %(default)s)")
    p.add_argument("--tol-scale", type=float, default=d.tol_scale, metavar="X",
                   help="relative change of the scale (default: %(default)s)")
    p.add_argument("--scan-unit-mm", dest="scan_mm_per_unit", type=float, default=d.scan_mm_per_unit, metavar="X",
                   help="millimetres per unit of the raw scan (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no per-iteration lines")


def run_align(args: argparse.Namespace) -> int:
    from .align import AlignmentError, AlignSession, AlignSettings, main_log, run
    from .data import load_template
    from .landmarks import DetectorUnavailable, get_detector

    checks = [(args.resolution >= 64, "--resolution must be at least 64"),
              (args.max_iterations >= 1, "--max-iterations must be at least 1"),
              (args.scan_mm_per_unit > 0, "--scan-unit-mm must be positive"),
              (min(args.tol_rotation_deg, args.tol_translation_mm, args.tol_scale) > 0, "tolerances must be positive")]
    for ok, msg in checks:
        if not ok:
            print(f"realy-build align: error: {msg}", file=sys.stderr)
            return EXIT_INPUT_ERROR
    template = load_template(args.template, args.realy_data, args.template_keypoints)
    settings = AlignSettings(detector=args.detector, resolution=args.resolution, max_iterations=args.max_iterations,
                             tol_rotation_deg=args.tol_rotation_deg, tol_translation_mm=args.tol_translation_mm,
                             tol_scale=args.tol_scale, shaded=args.shaded, scan_mm_per_unit=args.scan_mm_per_unit)
    try:
        detector = get_detector(args.detector)
    except DetectorUnavailable as exc:
        print(f"realy-build align: error: {exc}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    scans = list(args.scan)
    failed = []
    session = AlignSession(settings, detector)  # one Blender scene and one detector for the batch
    try:
        for k, scan in enumerate(scans, 1):
            subject = Path(scan).stem
            out = Path(args.out) if len(scans) == 1 else Path(args.out) / subject
            init = None
            if args.init_landmarks is not None:
                init = Path(str(args.init_landmarks).replace("{subject}", subject))
            log = (lambda msg: None) if args.quiet else main_log(subject)
            try:
                doc = run(scan, template, out, settings, init, args.calibration, subject, log, session=session)
            except (InputError, AlignmentError) as exc:
                print(f"realy-build align: [{k}/{len(scans)}] FAILED {exc.line()}", file=sys.stderr, flush=True)
                failed.append(subject)
                continue
            last = doc["iterations"][-1]
            print(f"align [{k}/{len(scans)}] {subject}: scale {doc['scale']:.6g}, metrical scale "
                  f"{doc['mm_per_unit']:.6g} mm/unit, {len(doc['iterations'])} iterations, median landmark residual "
                  f"{last['median_residual_mm']:.2f} mm ({last['inliers']} inliers), {doc['seconds']:.1f} s -> {out}",
                  flush=True)
    finally:
        session.close()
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
    from .core.mesh import read_mesh
    from .data import load_template_inputs
    from .masks import transfer, write_subject

    inputs = load_template_inputs(args.template, args.template_keypoints, args.realy_data, args.template_masks)
    scan = read_mesh(args.scan, args.subject)
    retopo = read_mesh(args.retopo, args.subject)
    if retopo.n_vertices != inputs.mesh.n_vertices or retopo.n_faces != inputs.mesh.n_faces:
        raise InputError(f"S_L has {retopo.n_vertices} vertices / {retopo.n_faces} faces, the template "
                         f"{inputs.mesh.n_vertices} / {inputs.mesh.n_faces}: not the template's topology",
                         args.retopo, args.subject)
    result = transfer(scan, retopo, inputs.masks, inputs.keypoint_def.evaluate(retopo.vertices, retopo.faces),
                      args.subject)
    write_subject(Path(args.out), args.subject, scan, result)
    counts = ", ".join(f"{r} {v.size}" for r, v in result.region_vertices.items())
    print(f"masks {args.subject}: {counts} scan vertices -> {args.out}")
    return EXIT_OK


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
    "demo": (add_demo_arguments, run_demo, "the main job on a built-in default: synth, evaluation, rendering, wrapping",
             DEMO_DESCRIPTION),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="realy-build", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (add_arguments, run, summary, description) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=summary, description=description,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_arguments(p)
        p.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
        p.set_defaults(_run=run)
    return parser


def _renderer():
    """The render stage's shaded renderer when bpy can be imported, else None."""
    import importlib.util

    if importlib.util.find_spec("bpy") is None:
        return None
    from .rendering.scene import render_shaded

    return render_shaded


def realy_eval(argv: list[str] | None = None) -> int:
    """The ``realy-eval`` command: :func:`realy_eval.cli.main` with the render stage's renderer for
    the basis figure (the evaluation package itself never imports a stage)."""
    from realy_eval.cli import main as eval_main

    return eval_main(argv, renderer=_renderer())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(f"realy-build {args.command}", quiet=getattr(args, "quiet", False), verbose=args.verbose)
    try:
        return int(args._run(args))
    except InputError as exc:
        print(f"realy-build {args.command}: error: {exc.line()}", file=sys.stderr)
        return EXIT_INPUT_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
