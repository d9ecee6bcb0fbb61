"""realy-build: build REALY-style benchmarks stage by stage, the Blender add-on, and the demo.

Subcommands: synth, align, wrap, masks and template-masks (the stages), addon (the Blender add-on's
zips, :mod:`realy_build.addon_build`) and the main job (demo, in :mod:`realy_build.demo`).

Each subcommand is a pair of plain functions in :data:`SUBCOMMANDS`: ``add_arguments(parser)`` and
``run(args) -> exit code``. Adding a subcommand is one more entry. Rendering has its own entry point,
``realy-render`` (:mod:`realy_build.render`).

Every subcommand checks its arguments before any work (numbers: type, finite, in range; ids that
become file names; input files; output folders that must be writable and must not hold an input)
and runs behind :func:`realy_build.core.console.run_command`: one-line errors, exit code 2 for an
unusable argument or input, 143 on SIGTERM with nothing half-written kept, and an unexpected
failure as one line naming the subject and file, with the traceback in a log file (exit 1).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .core import guard
from .core.console import Parser, configure_logging, run_command, working_on
from .core.errors import InputError, UsageError
from .demo import DEMO_DESCRIPTION, add_demo_arguments, run_demo
from .pipeline import RUN_DESCRIPTION, add_run_arguments, run_pipeline
from .template_masks import FACE_MARGIN_MM

EXIT_OK = 0
EXIT_INPUT_ERROR = 2


# ------------------------------------------------------------------------------ argument types

def _absolute(path: str | Path) -> Path:
    """``path`` absolute, with symbolic links resolved (an output folder given through a link is
    the folder it points to)."""
    return Path(os.path.realpath(os.path.expanduser(str(path))))


def output_dir(path: str | Path, flag: str, inputs=()) -> Path:
    """``path`` (absolute) when it can be an output folder: not the file system root, not an
    existing file, not holding one of ``inputs``, writable (:func:`guard.check_output_dir`)."""
    res = _absolute(path)
    if res == res.parent:
        raise UsageError(f"{flag} is the root of the file system; choose a folder of its own", path)
    guard.check_output_dir(path, flag, inputs=inputs)
    return res


def _template_files(args: argparse.Namespace, masks: Path | None) -> list[Path]:
    from .data import template_input_paths

    return template_input_paths(args.template, args.template_keypoints, args.realy_data, masks)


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
  synth.json                              options, seed, template, per-subject summary
The same seed gives byte-identical files. The benchmark is written in a staging folder and put
in place when complete; ROOT must be new, empty or an earlier synthetic benchmark (marked by a
hidden .realy-output file), so that a real benchmark is never overwritten.
"""


def add_synth_arguments(p: argparse.ArgumentParser) -> None:
    from .synth import SynthOptions
    from .synth.options import MAX_DENSITY, MAX_HOLES, MAX_NOISE_MM, MAX_SUBJECTS

    d = SynthOptions()
    p.add_argument("--template", default="hifi3d",
                   help="'hifi3d' (REALY's template, needs --realy-data), 'menpo3d' (fetched from PyPI into a "
                        "cache) or a path to an OBJ/PLY template (default: %(default)s)")
    p.add_argument("--template-keypoints", type=guard.path_type, metavar="FILE",
                   help="keypoints of the template: REALY barycentric JSON, vertex indices, or x y z rows "
                        "(default: the template's own)")
    p.add_argument("--realy-data", type=guard.path_type, metavar="DIR",
                   help="REALY's public data/ folder (HIFI3D.obj, HIFI3D.txt), for --template hifi3d")
    p.add_argument("--masks", type=guard.path_type, metavar="DIR",
                   help="template region masks written by the masks stage (default: generate them)")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="ROOT", help="benchmark folder to write")
    p.add_argument("-n", "--subjects", type=guard.number_type(integer=True, minimum=1, maximum=MAX_SUBJECTS),
                   default=10, metavar="N", help="number of subjects (default: %(default)s)")
    p.add_argument("--seed", type=guard.number_type(integer=True, minimum=0), default=0, metavar="S",
                   help="random seed, 0 or more (default: %(default)s)")
    p.add_argument("--noise-mm", type=guard.number_type(minimum=0.0, maximum=MAX_NOISE_MM), default=d.noise_mm,
                   metavar="X",
                   help="Gaussian scan noise along the normal, standard deviation in mm (default: %(default)s)")
    p.add_argument("--holes", type=guard.number_type(integer=True, minimum=0, maximum=MAX_HOLES), default=d.holes,
                   metavar="K", help="random disk-shaped holes per scan (default: %(default)s)")
    p.add_argument("--density", type=guard.number_type(integer=True, minimum=1, maximum=MAX_DENSITY),
                   default=d.density, metavar="D",
                   help="split each face edge into D segments: ~D^2 x the template's face vertices "
                        "(default: %(default)s, about 9x)")
    p.add_argument("--predictions", type=guard.path_type, metavar="DIR",
                   help="also write sample predictions <id>.obj (S_L with a smooth ~1.5 mm error, in the "
                        "template topology, each in a random frame) into DIR, for a demo evaluation")
    p.add_argument("--prediction-kind", choices=("perturbed", "mean", "exact"), default="perturbed",
                   help="kind of sample prediction (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _predictions_place(pred: Path | None, out: Path, inputs: list[Path]) -> Path | None:
    """Where ``--predictions`` goes inside the benchmark (a path relative to it), or None when it
    is a folder of its own (checked here: writable, holding no input, not holding the benchmark,
    new or an earlier output of synth)."""
    from .core.fileio import check_replaceable
    from .synth import SYNTH_OWNER
    from .synth.layout import BENCHMARK_ENTRIES

    if pred is None:
        return None
    if pred == out:
        raise UsageError("--predictions is the benchmark folder (--out); give it a folder of its own, "
                         "e.g. ROOT/predictions", pred)
    if out in pred.parents:
        rel = pred.relative_to(out)
        if rel.parts[0] in (*BENCHMARK_ENTRIES, "template_masks", "template_masks.png") or rel.parts[0][:1] == ".":
            raise UsageError(f"--predictions lies inside the benchmark's own {rel.parts[0]}; choose another "
                             "folder, e.g. ROOT/predictions", pred)
        if len(rel.parts) > 1:  # the benchmark replaces ROOT/<first part> as a whole, with what else it holds
            raise UsageError("--predictions inside the benchmark folder must be a folder directly in it, e.g. "
                             "ROOT/predictions", pred)
        check_replaceable(pred, SYNTH_OWNER, "--predictions")
        return rel
    if pred in out.parents:
        raise UsageError("--predictions holds the benchmark folder (--out): replacing it would remove the "
                         "benchmark; choose another folder", pred)
    guard.check_output_dir(pred, "--predictions", inputs=inputs)
    check_replaceable(pred, SYNTH_OWNER, "--predictions")
    return None


def run_synth(args: argparse.Namespace) -> int:
    from .core.fileio import OUTPUT_MARKER, staged_dir, write_text_atomic
    from .data import load_template_inputs
    from .synth import SYNTH_OWNER, SynthOptions, check_benchmark_root, generate_benchmark, make_sample_predictions
    from .template_masks import plot_template_masks, save_template_masks

    t0 = time.perf_counter()
    inputs_files = _template_files(args, args.masks)
    out = output_dir(args.out, "--out", inputs_files)
    check_benchmark_root(out)
    pred = _absolute(args.predictions) if args.predictions is not None else None
    pred_inside = _predictions_place(pred, out, inputs_files)
    inputs = load_template_inputs(args.template, args.template_keypoints, args.realy_data, args.masks)
    options = SynthOptions(density=args.density, noise_mm=args.noise_mm, holes=args.holes,
                           mm_per_unit=inputs.known_mm_per_unit)

    def extras(stage: Path, truths) -> dict | None:
        save_template_masks(inputs.masks, stage / "template_masks")
        plot_template_masks(inputs.mesh, inputs.masks, stage / "template_masks.png", inputs.keypoints)
        if pred is None:
            return None
        kwargs = {"kind": args.prediction_kind, "seed": args.seed}
        if pred_inside is not None:
            preds = make_sample_predictions(truths, inputs.mesh, stage / pred_inside, **kwargs)
            write_text_atomic(stage / pred_inside / OUTPUT_MARKER, SYNTH_OWNER + "\n")
        else:
            with staged_dir(pred, owner=SYNTH_OWNER) as folder:
                preds = make_sample_predictions(truths, inputs.mesh, folder, **kwargs)
        return {"predictions": {
            "folder": str(args.predictions), "kind": args.prediction_kind,
            "subjects": [{"id": p.subject_id, "file": p.path.name, "error_mm": p.error_mm,
                          "transform": p.transform.to_json()} for p in preds],
        }}

    truths = generate_benchmark(inputs.mesh, inputs.keypoint_def, inputs.masks, out, args.subjects, args.seed,
                                options, template_name=inputs.name, progress=not args.quiet, extra_outputs=extras)
    dt = time.perf_counter() - t0
    print(f"wrote {len(truths)} subject(s) to {args.out} in {dt:.1f} s"
          + (f"; predictions in {args.predictions}" if args.predictions is not None else ""))
    return EXIT_OK


# -------------------------------------------------------------------------------------- wrap

WRAP_DESCRIPTION = """\
Wrap the template onto an aligned scan (S_H) to get S_L: the scan in the template's topology,
with the template's vertex order and UVs (realy_build/wrap.py). Landmark-guided non-rigid ICP
(Amberg; the stiffness schedule as data in wrap.WRAP_STAGES) fits the template's facial region
to the scan, rejecting correspondences that are far, whose normals disagree, or that land on the
scan's boundary; the rest of the head follows smoothly. A fit of the whole template under a smooth
deformation prior (core/shape_prior.py: a low-rank Gaussian process, point-to-plane) then decides
where along the surface each vertex lies (the distance term cannot see sliding; the landmarks
pull in their own noise). Laplacian editing then removes spikes.

Scan landmarks: one 'x y z' row per template keypoint, in the template keypoints' order (.txt,
.npy, or an OBJ of 'v' rows such as REALY_HIFI3D_keypoints/<id>.obj); NaN rows are left out
with a warning. Units: --mm-per-unit converts scan units to mm (REALY's metrical scale for
normalised scans; 1 for scans in mm).

Written in OUT: retopo.obj and wrap_report.json (wrap_error_mm = mean scan-to-S_L distance over
the facial region, also RMS/median/p95; landmark error; per-step residuals; spikes removed;
'flagged' when the wrap error exceeds --flag-threshold-mm), both put in place together when the
wrap succeeded. Exit code 3 when flagged, 2 for an unusable argument or input.
"""


def _add_template_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--template", default="hifi3d",
                   help="'hifi3d' (needs --realy-data), 'menpo3d' or a template OBJ/PLY (default: %(default)s)")
    p.add_argument("--template-keypoints", type=guard.path_type, metavar="FILE",
                   help="the template's keypoints: REALY barycentric JSON or vertex indices (default: its own)")
    p.add_argument("--realy-data", type=guard.path_type, metavar="DIR",
                   help="REALY's public data/ folder, for 'hifi3d'")
    p.add_argument("--template-masks", type=guard.path_type, metavar="DIR",
                   help="the template's region masks (default: generated from its keypoints)")


#: the largest face margin the wrap takes: more is the whole head
MAX_FACE_MARGIN_MM = 200.0


def add_wrap_arguments(p: argparse.ArgumentParser) -> None:
    from .wrap import WrapOptions

    d = WrapOptions()
    p.add_argument("--scan", type=guard.path_type, required=True, help="the aligned scan S_H (OBJ or PLY)")
    _add_template_arguments(p)
    p.add_argument("--scan-landmarks", type=guard.path_type, required=True, metavar="FILE",
                   help="3D landmarks on the scan, one 'x y z' row per template keypoint")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="DIR", help="output folder")
    p.add_argument("--subject", default=None,
                   help="subject id for messages and the report, a plain name (default: the scan's file name)")
    p.add_argument("--mm-per-unit", type=guard.number_type(minimum=0.0, min_open=True), default=d.mm_per_unit,
                   metavar="X", help="millimetres per scan unit, positive (default: %(default)s)")
    p.add_argument("--flag-threshold-mm", type=guard.number_type(minimum=0.0, min_open=True),
                   default=d.flag_threshold_mm, metavar="X",
                   help="flag subjects whose wrap error exceeds this (default: %(default)s, the paper's cut)")
    p.add_argument("--face-margin-mm", type=guard.number_type(minimum=0.0, maximum=MAX_FACE_MARGIN_MM),
                   default=FACE_MARGIN_MM, metavar="X",
                   help="the fitted facial region: the four regions plus this margin (default: %(default)s)")


def subject_from(value: str | None, path: Path, flag: str = "--subject", reserve: int = 0) -> str:
    """The subject id given by ``flag``, else the file name of ``path``; either must be a plain
    name (:func:`guard.check_id`), else a :class:`UsageError` (exit 2)."""
    if value is not None:
        return guard.check_id(value, flag, reserve=reserve)
    stem = Path(path).stem
    problem = guard.id_problem(stem, reserve)
    if problem is not None:
        raise UsageError(f"the subject id taken from the file name {problem}; give a plain name with {flag}", path)
    return stem


def run_wrap(args: argparse.Namespace) -> int:
    from .core.keypoints import read_points
    from .core.mesh import read_mesh
    from .data import load_template_inputs
    from .template_masks import face_part_mask
    from .wrap import WrapOptions, wrap, write_wrap_outputs

    subject = subject_from(args.subject, args.scan)
    guard.check_input_file(args.scan, "scan", subject)
    guard.check_input_file(args.scan_landmarks, "scan landmarks", subject)
    out = output_dir(args.out, "--out", [args.scan, args.scan_landmarks, *_template_files(args, args.template_masks)])
    options = WrapOptions(mm_per_unit=args.mm_per_unit, flag_threshold_mm=args.flag_threshold_mm).check()
    inputs = load_template_inputs(args.template, args.template_keypoints, args.realy_data, args.template_masks)
    with working_on(subject, args.scan):
        scan = read_mesh(args.scan, subject)
    with working_on(subject, args.scan_landmarks):
        landmarks = read_points(args.scan_landmarks, subject)
    with working_on(subject, args.scan):
        facial = face_part_mask(inputs.mesh, inputs.masks, inputs.mm_per_unit, args.face_margin_mm)
        result = wrap(scan, inputs.mesh, inputs.keypoint_def, inputs.keypoints, landmarks, facial, options,
                      subject=subject, landmarks_path=args.scan_landmarks, masks=inputs.masks,
                      template_mm_per_unit=inputs.mm_per_unit)
        result.report["template"] = inputs.name
        result.report["facial_region"] = ("template masks from " + str(args.template_masks) if args.template_masks
                                          else "generated automatically from the template's keypoints "
                                               "(realy_build.template_masks)")
    with working_on(subject, out):
        write_wrap_outputs(result, out)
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

Written in OUT (one scan) or OUT/<subject>/ (several; the subject is the scan's file name, which
must then be a plain name and differ from the others'): aligned.obj with its material and
texture (aligned = scale * R @ x + t for every scan vertex x; inputs untouched), alignment.json
(scale, R, t, mm_per_unit = scan-unit-mm / scale = mm per aligned unit, the 2D and lifted 3D
landmarks, per-iteration residuals and changes), frontal.png (the last frontal render, landmarks
drawn: green used, red rejected). A subject that fails (no face from any orientation, no
convergence, an implausible fit, bad input, an unexpected error) gets a one-line error and
nothing written; the others go on. Exit code 1 when any subject failed, 2 for a bad argument.
"""

#: the largest frontal image side and iteration count align takes
MAX_RESOLUTION = 4096
MAX_ITERATIONS = 1000


def add_align_arguments(p: argparse.ArgumentParser) -> None:
    from .align import MIN_RESOLUTION, AlignSettings

    d = AlignSettings()  # the defaults live in the settings dataclass
    positive = guard.number_type(minimum=0.0, min_open=True)
    p.add_argument("--scan", type=guard.path_type, required=True, nargs="+", metavar="SCAN",
                   help="raw scan(s): OBJ with MTL + texture (or PLY with vertex colours; any mesh with --shaded)")
    _add_template_arguments(p)
    p.set_defaults(template="menpo3d")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="DIR", help="output folder")
    p.add_argument("--init-landmarks", type=guard.path_type, metavar="FILE",
                   help="the scan's own 3D landmarks for the start ('x y z' rows or .ljson; 68 iBUG or the "
                        "template's keypoint count); with several scans, FILE may contain {subject}")
    p.add_argument("--detector", choices=("mediapipe", "dlib"), default=d.detector,
                   help="2D landmark detector (default: %(default)s)")
    p.add_argument("--calibration", type=guard.path_type, metavar="FILE",
                   help="MediaPipe-to-template mapping (JSON faces/bary or one vertex index per line) instead of "
                        "the automatic calibration")
    p.add_argument("--shaded", action="store_true", help="render without the texture (plain skin shading)")
    p.add_argument("--resolution", type=guard.number_type(integer=True, minimum=MIN_RESOLUTION,
                                                          maximum=MAX_RESOLUTION),
                   default=d.resolution, metavar="PX", help="side of the frontal image (default: %(default)s)")
    p.add_argument("--max-iterations", type=guard.number_type(integer=True, minimum=1, maximum=MAX_ITERATIONS),
                   default=d.max_iterations, metavar="N", help="(default: %(default)s)")
    p.add_argument("--tol-rotation-deg", type=positive, default=d.tol_rotation_deg, metavar="X",
                   help="(default: %(default)s)")
    p.add_argument("--tol-translation-mm", type=positive, default=d.tol_translation_mm, metavar="X",
                   help="(default: %(default)s)")
    p.add_argument("--tol-scale", type=positive, default=d.tol_scale, metavar="X",
                   help="relative change of the scale (default: %(default)s)")
    p.add_argument("--scan-unit-mm", dest="scan_mm_per_unit", type=positive, default=d.scan_mm_per_unit,
                   metavar="X", help="millimetres per unit of the raw scan (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no per-iteration lines")


def _align_plan(args: argparse.Namespace) -> list[tuple[Path, str, Path, Path | None, str | None]]:
    """Per scan: (scan, subject, output folder, initial landmarks, problem). A problem (a file
    name that is no usable subject id) fails that subject only; two scans of one name are an
    unusable argument (their outputs would overwrite each other)."""
    scans = [Path(s) for s in args.scan]
    batch = len(scans) > 1
    out = _absolute(args.out)
    if batch:
        seen: dict[str, Path] = {}
        for scan in scans:
            if scan.stem in seen and guard.id_problem(scan.stem) is None:
                raise UsageError(f"--scan: {seen[scan.stem]} and {scan} have the same name {scan.stem!r}, and each "
                                 "subject's outputs go to OUT/<name>/; rename one", scan)
            seen[scan.stem] = scan
    plan = []
    for scan in scans:
        subject = scan.stem
        problem = guard.id_problem(subject)
        if problem is not None:
            problem = (f"the subject id from its file name {problem}: the id names the outputs, so it must be a "
                       "plain name (no '/', not '.' or '..', printable); rename the file")
        init = None
        if args.init_landmarks is not None:
            init = Path(str(args.init_landmarks).replace("{subject}", subject)) if problem is None else None
        plan.append((scan, subject, out / subject if batch else out, init, problem))
    return plan


def _shown(subject: str) -> str:
    """A subject id for a one-line message (quoted when it is not a plain name)."""
    return subject if guard.id_problem(subject) is None else repr(subject)


def run_align(args: argparse.Namespace) -> int:
    from .align import AlignmentError, AlignSession, AlignSettings, main_log, read_calibration, run
    from .core.console import write_crash_log
    from .data import load_template
    from .landmarks import DetectorUnavailable, get_detector

    plan = _align_plan(args)
    inputs = [scan for scan, *_ in plan] + [init for *_, init, _ in plan if init is not None]
    inputs += [args.calibration, *_template_files(args, args.template_masks)]
    output_dir(args.out, "--out", [p for p in inputs if p is not None])
    if args.calibration is not None:
        guard.check_input_file(args.calibration, "calibration mapping (--calibration)")
    template = load_template(args.template, args.realy_data, args.template_keypoints)
    settings = AlignSettings(detector=args.detector, resolution=args.resolution, max_iterations=args.max_iterations,
                             tol_rotation_deg=args.tol_rotation_deg, tol_translation_mm=args.tol_translation_mm,
                             tol_scale=args.tol_scale, shaded=args.shaded, scan_mm_per_unit=args.scan_mm_per_unit)
    try:
        detector = get_detector(args.detector)
    except DetectorUnavailable as exc:
        raise UsageError(" ".join(str(exc).split())) from None
    if args.calibration is not None:  # an unusable mapping is an argument's problem, not every subject's
        try:
            read_calibration(args.calibration, template.mesh, detector.n_points)
        except BaseException:
            detector.close()
            raise
    n = len(plan)
    failed = []

    def fail(k: int, subject: str, line: str) -> None:
        print(f"realy-build align: [{k}/{n}] FAILED {line}", file=sys.stderr, flush=True)
        failed.append(_shown(subject))

    session = AlignSession(settings, detector)  # one Blender scene and one detector for the batch
    try:
        for k, (scan, subject, out, init, problem) in enumerate(plan, 1):
            if problem is not None:
                fail(k, subject, InputError(problem, repr(str(scan)) if not str(scan).isprintable() else scan).line())
                continue
            log = (lambda msg: None) if args.quiet else main_log(subject)
            try:
                if os.path.lexists(out) and (out.is_symlink() or not out.is_dir()):
                    raise InputError("the output folder exists and is not a folder", out, subject)
                with working_on(subject, scan):
                    doc = run(scan, template, out, settings, init, args.calibration, subject, log, session=session)
            except (InputError, AlignmentError) as exc:
                fail(k, subject, exc.line())
                continue
            except Exception as exc:  # a bug or an unforeseen input: this subject fails, the others go on
                path = write_crash_log("realy-build align", exc)
                what = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
                fail(k, subject, f"subject {subject}: {scan}: unexpected failure ({what})"
                                 + (f"; the traceback is in {path}" if path else ""))
                continue
            last = doc["iterations"][-1]
            print(f"align [{k}/{n}] {subject}: scale {doc['scale']:.6g}, metrical scale "
                  f"{doc['mm_per_unit']:.6g} mm/unit, {len(doc['iterations'])} iterations, median landmark residual "
                  f"{last['median_residual_mm']:.2f} mm ({last['inliers']} inliers), {doc['seconds']:.1f} s -> {out}",
                  flush=True)
    finally:
        session.close()
        detector.close()
    if n > 1 or failed:
        print(f"align: {n - len(failed)} of {n} aligned" +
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
  REALY_scan_region/<id>/transfer.json            vertex counts after each step, and per region the
                                                  fraction of its template area the scan covers
A scan that covers less than 95 % of a region is written with a warning naming the regions (a
partial scan; realy-build run refuses it without --allow-partial).
A subject's files are replaced only when an earlier run of this command wrote them (a hidden
.realy-output file in REALY_scan_region/<id>/ says so); those of a real benchmark are left alone.
"""


def add_masks_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scan", type=guard.path_type, required=True, help="the aligned scan S_H")
    p.add_argument("--retopo", type=guard.path_type, required=True, help="S_L from the wrap stage (template topology)")
    _add_template_arguments(p)
    p.add_argument("--subject", required=True, help="subject id, a plain name (names the output files)")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="ROOT", help="benchmark root folder")


def run_masks(args: argparse.Namespace) -> int:
    from .core.mesh import read_mesh
    from .data import load_template_inputs
    from .masks import SUBJECT_NAME_RESERVE, check_subject_outputs, partial_line, transfer, write_subject

    subject = guard.check_id(args.subject, "--subject", reserve=SUBJECT_NAME_RESERVE)
    guard.check_input_file(args.scan, "scan", subject)
    guard.check_input_file(args.retopo, "S_L (--retopo)", subject)
    out = output_dir(args.out, "--out", [args.scan, args.retopo, *_template_files(args, args.template_masks)])
    check_subject_outputs(out, subject)
    inputs = load_template_inputs(args.template, args.template_keypoints, args.realy_data, args.template_masks)
    with working_on(subject, args.scan):
        scan = read_mesh(args.scan, subject)
    with working_on(subject, args.retopo):
        retopo = read_mesh(args.retopo, subject)
        if retopo.n_vertices != inputs.mesh.n_vertices or retopo.n_faces != inputs.mesh.n_faces:
            raise InputError(f"S_L has {retopo.n_vertices} vertices / {retopo.n_faces} faces, the template "
                             f"{inputs.mesh.n_vertices} / {inputs.mesh.n_faces}: not the template's topology",
                             args.retopo, subject)
    with working_on(subject, args.scan):
        result = transfer(scan, retopo, inputs.masks, inputs.keypoint_def.evaluate(retopo.vertices, retopo.faces),
                          subject)
    with working_on(subject, out):
        write_subject(out, subject, scan, result)
    counts = ", ".join(f"{r} {v.size}" for r, v in result.region_vertices.items())
    print(f"masks {subject}: {counts} scan vertices -> {args.out}")
    partial = partial_line(result.coverage)
    if partial:
        logging.getLogger("realy_build").warning("subject %s: %s", subject, partial)
    return EXIT_OK


# ----------------------------------------------------------------------------- template-masks

TEMPLATE_MASKS_DESCRIPTION = """\
Make a template's region masks (nose, mouth, forehead, cheek and the cavity areas) from its
keypoints (realy_build/template_masks.py): the masks synth, wrap and masks generate when no
--masks / --template-masks folder is given, written as a folder the add-on and those commands
read (<name>.txt, one 0-based vertex index per line, and masks.json).

--keypoints: 68 (iBUG) or 85 (REALY) keypoints of the template, as a REALY barycentric file
([[face, b1, b2], ...]), one vertex index per line, 'x y z' rows (.txt, .npy, or an OBJ of 'v'
rows; projected onto the surface) or a menpo .ljson.

Written: OUT (a new or empty folder, or an earlier output of this command, replaced as a whole
when done; marked by a hidden .realy-output file) and, with --plot, a PNG of the regions.
"""

TEMPLATE_MASKS_OWNER = "realy-build template-masks"


def add_template_masks_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh", type=guard.path_type, required=True, metavar="TEMPLATE",
                   help="the template mesh (OBJ or PLY)")
    p.add_argument("--keypoints", type=guard.path_type, required=True, metavar="FILE",
                   help="the template's 68 or 85 keypoints (barycentric, vertex indices, x y z rows or .ljson)")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="DIR", help="the masks folder to write")
    p.add_argument("--plot", type=guard.path_type, metavar="PNG", help="also draw the regions into this PNG")


def run_template_masks(args: argparse.Namespace) -> int:
    import logging

    from .core.fileio import check_replaceable, staged_dir
    from .core.keypoints import N_IBUG, N_REALY
    from .core.maskfiles import mask_warnings
    from .data import load_template, load_template_inputs
    from .template_masks import plot_template_masks, save_template_masks

    mesh_path = guard.check_input_file(_absolute(args.mesh), "template mesh (--mesh)")
    kp_path = guard.check_input_file(args.keypoints, "template keypoints (--keypoints)")
    out = output_dir(args.out, "--out", [mesh_path, kp_path])
    check_replaceable(out, TEMPLATE_MASKS_OWNER)
    plot = None
    if args.plot is not None:
        plot = _absolute(args.plot)
        guard.check_output_file(args.plot, "--plot", inputs=[mesh_path, kp_path])
        if plot.suffix.lower() != ".png":
            raise UsageError("--plot must name a .png file", args.plot)
    # the keypoint count first (reading the template is cheap, the masks are not); an absolute
    # path is never taken for the names 'hifi3d' / 'menpo3d'
    n = int(load_template(mesh_path, keypoints=kp_path).keypoints.shape[0])
    if n not in (N_IBUG, N_REALY):
        raise InputError(f"wrong keypoint count: {n} (expected {N_IBUG} or {N_REALY}, iBUG order first)", kp_path)
    inputs = load_template_inputs(mesh_path, kp_path)
    for line in mask_warnings(inputs.masks.regions, inputs.masks.cavities):
        logging.getLogger("realy_build").warning("%s", line)
    with staged_dir(out, owner=TEMPLATE_MASKS_OWNER) as stage:
        save_template_masks(inputs.masks, stage)
        if plot is not None:  # inside OUT it goes into the staged folder, else beside it
            target = stage / plot.relative_to(out) if out in plot.parents else plot
            plot_template_masks(inputs.mesh, inputs.masks, target, inputs.keypoints)
    counts = ", ".join(f"{r} {len(v)}" for r, v in inputs.masks.regions.items())
    cav = ", ".join(f"{c} {len(v)}" for c, v in inputs.masks.cavities.items())
    print(f"template-masks: {counts} vertices (cavities: {cav}) of {inputs.mesh.n_vertices} -> {args.out}"
          + (f"; figure {args.plot}" if plot is not None else ""))
    return EXIT_OK


# ------------------------------------------------------------------------------------- addon

ADDON_DESCRIPTION = """\
Build the installable REALY Suite add-on for Blender (realy_build/addon_build.py): the add-on's
sources (blender_addon/realy_blender/) plus copies of the suite's numpy-only modules it imports
(read from its imports; the build stops with one line if one of them needs more than numpy and
the standard library, which is all Blender's own Python has). Written in DIR:

  realy_blender-<version>.zip          Blender 4.2 and later, as an extension (manifest at the
                                       top): Edit > Preferences > Get Extensions > the menu at the
                                       top right > Install from Disk..., or drag the zip into
                                       Blender, or `blender --command extension install-file -r
                                       user_default -e ZIP`. Built and validated with Blender's own
                                       extension CLI from the bpy wheel (without the wheel: the
                                       same layout, and a note that it was not validated).
  realy_blender-<version>-legacy.zip   Blender 3.4 to 4.1, as a legacy add-on (one folder
                                       realy_blender/ in the zip): Edit > Preferences > Add-ons >
                                       Install..., pick the zip, then tick "REALY Suite".
Blender 4.2+ takes either zip (the legacy zip's folder holds the manifest, so it is installed as
the same extension); Blender 3.4-4.1 takes only the legacy zip.

The add-on runs the suite's heavy stages (wrap, masks, ...) as subprocesses of a realy-suite
environment: set its folder in the add-on's preferences (or REALY_SUITE_ENV). Both zips are
deterministic for the same sources; DIR appears complete or not at all, and must be new, empty or
an earlier output of this command.
"""


def add_addon_arguments(p: argparse.ArgumentParser) -> None:
    from .addon_build import DEFAULT_SOURCE

    p.add_argument("--out", type=guard.path_type, required=True, metavar="DIR", help="folder to write the zips in")
    p.add_argument("--source", type=guard.path_type, default=DEFAULT_SOURCE, metavar="DIR",
                   help="the add-on's sources, a folder named realy_blender (default: the checkout's "
                        "blender_addon/realy_blender)")


def run_addon(args: argparse.Namespace) -> int:
    from .addon_build import build_addon

    output_dir(args.out, "--out", [args.source])
    res = build_addon(args.out, args.source)
    checked = "validated by Blender's extension CLI" if res["validated"] else "NOT validated"
    print(f"addon {res['version']}: {len(res['modules'])} realy_build modules packed with "
          f"{len(res['addon_files'])} add-on files in {res['seconds']:.1f} s")
    print(f"  Blender 4.2+ extension ({checked}): {res['extension_zip']}")
    print(f"  Blender 3.4-4.1 legacy add-on:  {res['legacy_zip']}")
    if res["note"]:
        print(f"  note: {res['note']}")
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
    "template-masks": (add_template_masks_arguments, run_template_masks,
                       "make a template's region masks from its keypoints", TEMPLATE_MASKS_DESCRIPTION),
    "run": (add_run_arguments, run_pipeline, "a folder of raw scans to a REALY benchmark, resumable, on Dask",
            RUN_DESCRIPTION),
    "addon": (add_addon_arguments, run_addon, "build the Blender add-on zips (4.2+ extension, 3.4-4.1 legacy add-on)",
              ADDON_DESCRIPTION),
    "demo": (add_demo_arguments, run_demo, "the main job on a built-in default: synth, evaluation, rendering, wrapping",
             DEMO_DESCRIPTION),
}


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="realy-build", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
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

    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "keypoints":  # realy-eval keypoints ...: uses the align and wrap stages
        from .template_keypoints import main as keypoints_main

        return keypoints_main(args[1:])
    return eval_main(args, renderer=_renderer())


def main(argv: list[str] | None = None) -> int:
    """``realy-build COMMAND ...``: the exit code (0 ok, 1 a subject failed or an unexpected failure,
    2 an unusable argument or input, 3 a flagged wrap, 130 Ctrl-C, 143 SIGTERM)."""
    args = build_parser().parse_args(argv)
    prog = f"realy-build {args.command}"
    configure_logging(prog, quiet=getattr(args, "quiet", False), verbose=args.verbose)
    return run_command(prog, lambda: args._run(args), input_error_code=EXIT_INPUT_ERROR)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
