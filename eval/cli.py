"""``realy-eval``: evaluate predicted meshes region by region against REALY ground truth.

Accepts the flags of the public REALY ``main.py`` verbatim, so it can replace
``python main.py ...``, and runs from any folder.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from realy_build.core import guard
from realy_build.core.console import (
    Parser,
    check_stop,
    die_with_parent,
    logging_as,
    run_command,
    signals_held,
    stop_pool,
    working_on,
    write_crash_log,
)
from realy_build.core.errors import InputError, UsageError, printable
from realy_build.core.fileio import staged_outputs
from realy_build.core.keypoints import read_points
from realy_build.core.mesh import Mesh
from realy_build.core.obj import read_obj, write_obj
from realy_build.core.scales import read_scales

from .pipeline import (
    Topology,
    coverage_note,
    evaluate_subject,
    load_ground_truth,
    load_topology,
    resolve_topology_paths,
)
from .protocol import PROTOCOLS, REGIONS
from .report import SubjectRecord, format_summary, write_error_map, write_reports

PROG = "realy-eval"
#: --workers above this is a mistake, not a machine (each worker holds a topology and a subject).
MAX_WORKERS = 256
#: what realy-eval writes into --save: files, and folders it replaces as a whole
OUTPUT_FILES = ("REALY_error.txt", "results.json", "results.csv", "summary.txt", "summary.json",
                "per_region_errors.png", "error_histogram.png")
ERROR_MAPS, ALIGNED = "error_maps", "region_align_save"

log = logging.getLogger(__name__)

EPILOG = """\
inputs
  ground truth   REALY layout: <REALY_HIFI3D_keypoints>/<id>.obj (85 keypoints as 'v' rows),
                 <REALY_scan_region>/<id>/{nose,mouth,forehead,cheek}.obj, and the metrical
                 scale file (one mm-per-unit value per subject, line <id>).
  predictions    one OBJ per image, <id>[_<suffix>].obj, all in one topology, for instance
                 1.obj or 1_side.obj; quads are split (0,1,2),(0,2,3).
  topology       --template_topology NAME looks up NAME.obj and NAME.txt (85 or 68 barycentric
                 keypoints) in --template_dir; or give the path of the OBJ, its .txt beside it.

outputs in --save
  REALY_error.txt       the official per-subject file (subject, nose, mouth, forehead, cheek; mm)
  results.json/.csv     per subject and region: bICP error, gICP and rICP point-to-surface errors
                        in both directions (h2p: scan->prediction, p2h: prediction->scan), iterations
  summary.txt/.json     mean, median, std (ddof=1) per region and "all" (mean of regional means)
  error_maps/<subject>/<region>.ply   scan region with per-vertex error_mm and colour (0-4 mm)
  per_region_errors.png, error_histogram.png

protocols
  realy   reproduces the public REALY code, quirks included (default)
  paper   follows the paper where the code differs (see README, "Protocols")

realy-eval basis --meshes DIR --out NAME.npz exports a PCA 3DMM basis (realy-eval basis --help).
realy-eval keypoints --template MY.obj --template_dir REALY/data --out MY.txt makes the 85
keypoints for a topology of your own (realy-eval keypoints --help).

Every argument is checked before any work: a missing folder, an unusable metrical scale file
or topology, or a --save that is a file, cannot be written or holds an input ends the run at
once (exit code 2) and nothing is written. A subject's own problem (a broken prediction, a
blank or non-numeric line of the scale file, a file name that is not <id>[_<suffix>].obj or
holds a control character) fails that subject, in one line naming it and the file; the others
are still evaluated. Everything is written into a hidden staging folder in --save and moved into
place at the end: a run that is stopped (Ctrl-C, SIGTERM, SIGKILL) leaves no half-written report,
and the next run removes what a killed one left. Worker processes end with the command.

The exit code is 0 when every subject was evaluated, 1 when some failed (they are listed in
summary.txt and results.json; the others are still evaluated) or on an unexpected error (one
line naming the subject and file, the traceback in a log file), 2 for unusable arguments,
130 for Ctrl-C and 143 for SIGTERM.
"""


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Region-aware bidirectional evaluation of 3D face reconstructions (REALY, ECCV 2022): "
                    "gICP, then per region rICP and bICP; errors in mm.")
    p.add_argument("--REALY_HIFI3D_keypoints", default="./data/REALY_HIFI3D_keypoints",
                   help="folder of ground-truth keypoint OBJs <id>.obj (default: %(default)s)")
    p.add_argument("--REALY_scan_region", default="./data/REALY_scan_region",
                   help="folder of ground-truth scan regions <id>/<region>.obj (default: %(default)s)")
    p.add_argument("--prediction", required=True, help="folder of predicted meshes <id>[_<suffix>].obj")
    p.add_argument("--template_topology", default="HIFI3D",
                   help="topology of the predictions: a name looked up in --template_dir, or a path to its OBJ "
                        "(default: %(default)s)")
    p.add_argument("--template_dir", default="./data", help="where topology names are looked up (default: %(default)s)")
    p.add_argument("--template_mask", default=None,
                   help="optional 0/1 per template vertex (comma or newline separated): only faces with all "
                        "vertices 1 are used for the bICP correspondences, as in the REALY code")
    p.add_argument("--scale_path", default="./data/metrical_scale.txt",
                   help="metrical scale file, mm per scan unit, line k for subject k (default: %(default)s)")
    p.add_argument("--save", required=True, help="output folder")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default="realy", help="default: %(default)s")
    p.add_argument("--prediction_keypoints", default=None,
                   help="optional folder of per-prediction keypoints <stem>.txt/.npy (68 or 85 'x y z' rows) used "
                        "instead of the topology's barycentric keypoints")
    p.add_argument("--workers", type=guard.number_type(integer=True, minimum=1, maximum=MAX_WORKERS), default=1,
                   help=f"subjects evaluated in parallel, 1 to {MAX_WORKERS} (default: %(default)s)")
    p.add_argument("--region_workers", type=guard.number_type(integer=True, minimum=1, maximum=4), default=None,
                   help="processes for the four regions of one subject, 1 to 4 (default: one more than the "
                        "cores per --workers, at most 4, or 1 below 2 cores per worker: on 2 cores, 3 with "
                        "--workers 1 and 1 with --workers 2); the numbers do not depend on it")
    p.add_argument("--save_meshes", action="store_true",
                   help="also write the aligned predictions and deformed scan regions (region_align_save/)")
    p.add_argument("--no_plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no_error_maps", action="store_true", help="skip the per-region PLY error maps")
    p.add_argument("--quiet", action="store_true", help="no progress bar (warnings and errors only)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
    return p


def subject_id_of(stem: str) -> int | None:
    """The subject id a prediction's file name starts with (``12`` of ``12.obj`` or ``12_side.obj``):
    ASCII digits only (``str.isdigit`` also takes ``²`` and other scripts' digits)."""
    head = stem.split("_")[0]
    if re.fullmatch(r"[0-9]+", head) is None:
        return None
    return int(head)


def name_problem(stem: str) -> str | None:
    """Why a prediction's file name cannot name a subject in the line-based reports, or None."""
    if stem.isprintable():
        return None
    bad = next(c for c in stem if not c.isprintable())
    if 0xDC80 <= ord(bad) <= 0xDCFF:
        what = f"a byte that is not UTF-8 (0x{ord(bad) - 0xDC00:02x})"
    else:
        what = f"the unprintable character U+{ord(bad):04X}"
    return (f"the file name holds {what}; the subject's name is written on one line of REALY_error.txt and "
            "results.csv: rename the file")


def discover_predictions(folder: Path) -> list[tuple[str, Path]]:
    """The predictions ``<folder>/*.obj`` in subject-id order; hidden files (``.NAME.obj``: editors'
    and macOS' companions) are skipped, with a warning."""
    folder = guard.check_input_dir(folder, "prediction folder")
    try:
        names = os.listdir(folder)
    except OSError as exc:
        raise UsageError(f"prediction folder cannot be read ({exc.strerror or exc})", folder) from None
    objs = [n for n in names if n.endswith(".obj")]
    hidden = sorted(n for n in objs if n.startswith("."))
    files = [folder / n for n in objs if not n.startswith(".")]
    if hidden and files:
        log.warning("%s: %d hidden .obj file(s) skipped (%s%s)", folder, len(hidden), printable(hidden[0]),
                    ", ..." if len(hidden) > 1 else "")
    if not files:
        raise UsageError("no .obj predictions in the folder" +
                         (f" ({len(hidden)} hidden ones are skipped)" if hidden else ""), folder)
    files.sort(key=lambda p: (subject_id_of(p.stem) or 0, p.stem))
    return [(p.stem, p) for p in files]


# ---------------------------------------------------------------------------- arguments, up front

def _input_folder(path, flag: str) -> Path:
    return guard.check_input_dir(path, f"{flag} folder")


def _check_save(save: Path, inputs: list, args) -> None:
    """Refuse, before any work, a --save that cannot take the results: a file, unwritable, equal to
    or holding an input (also through a symbolic link), or holding a file or folder of realy-eval's
    output names that realy-eval cannot replace."""
    guard.check_output_dir(save, "--save", inputs)  # symbolic links followed too
    if not save.is_dir():
        return
    for name in OUTPUT_FILES:
        p = save / name
        if os.path.lexists(p) and (p.is_dir() or not (p.is_file() or p.is_symlink())):
            raise UsageError(f"--save holds {name}, which is not a file, where realy-eval writes that file: "
                             "move it away or choose another folder", save)
    folders = ([] if args.no_error_maps else [ERROR_MAPS]) + ([ALIGNED] if args.save_meshes else [])
    for name in folders:
        p = save / name
        if not os.path.lexists(p):
            continue
        if p.is_symlink() or not p.is_dir():
            raise UsageError(f"--save holds {name}, which is not a folder, where realy-eval writes a folder: "
                             "move it away or choose another folder", save)
        if any(os.scandir(p)) and not _previous_output(save):
            raise UsageError(f"--save holds a folder {name}/ that realy-eval did not write (no results.json of "
                             "realy-eval beside it); realy-eval replaces that folder as a whole, so it is left "
                             "alone: choose another folder", save)


def _previous_output(save: Path) -> bool:
    """Whether ``save`` holds the results of an earlier realy-eval run (its results.json)."""
    try:
        data = json.loads((save / "results.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and "made_by" in data and "subjects" in data


def prepare(args: argparse.Namespace) -> dict:
    """Check every argument before any work (exit code 2 for each problem, nothing written): the
    folders, the scale file, the topology, --save; then read the scale file and the topology."""
    pred_dir = _input_folder(args.prediction, "prediction")
    kp_dir = None if args.prediction_keypoints is None else _input_folder(args.prediction_keypoints,
                                                                          "--prediction_keypoints")
    gt_kp = _input_folder(args.REALY_HIFI3D_keypoints, "--REALY_HIFI3D_keypoints")
    gt_regions = _input_folder(args.REALY_scan_region, "--REALY_scan_region")
    scale_path = guard.check_input_file(args.scale_path, "metrical scale file (--scale_path)", usage=True)
    topo_obj, topo_txt = resolve_topology_paths(args.template_topology, args.template_dir)
    if args.template_mask is not None:
        guard.check_input_file(args.template_mask, "template mask (--template_mask)", usage=True)
    save = Path(args.save)
    _check_save(save, [pred_dir, kp_dir, gt_kp, gt_regions, scale_path, topo_obj, topo_txt, args.template_mask],
                args)
    preds = discover_predictions(pred_dir)
    try:
        scales = read_scales(scale_path)
    except InputError as exc:
        raise UsageError(exc.problem, exc.path) from None
    topology = load_topology(args.template_topology, args.template_dir, args.template_mask)
    return {"predictions": preds, "scales": scales, "topology": topology, "save": save}


# ------------------------------------------------------------------------------- one subject

# Worker state: the arguments, the topology and the metrical scales, set once per process.
_STATE: dict = {}


def _init_worker(state: dict, pooled: bool = False, parent_pid: int | None = None) -> None:
    if pooled:
        die_with_parent(parent_pid)  # a pool worker ends when realy-eval does, even after SIGKILL
        # One BLAS thread per worker process: with the default two, OpenBLAS's idle threads spin
        # and take the other worker's core (BENCHMARKS.md: --workers 2 ran 18 % faster so).
        from threadpoolctl import threadpool_limits

        state = {**state, "blas_limit": threadpool_limits(limits=1)}
    _STATE.clear()
    _STATE.update(state)


def default_region_workers(workers: int, cores: int | None = None) -> int:
    """Region processes per subject when --region_workers is not given: 1 when each subject worker
    has less than 2 cores, else one more than its cores (at most 4). The regions differ in cost
    (the forehead takes 2-3 times the nose), so with one process per core one of them waits for the
    last region; a third process on 2 cores lets the system share them out (BENCHMARKS.md: 8.1 ->
    7.4 s for one 134k-vertex subject). Every process runs one BLAS thread."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    per_worker = cores // max(1, workers)
    return 1 if per_worker < 2 else min(4, per_worker + 1)


def _region_pool():
    """This process's pool for the regions of a subject (made at the first subject), or None."""
    n = int(_STATE.get("region_workers") or 1)
    if n <= 1:
        return None
    if _STATE.get("region_pool") is None:
        from .pipeline import RegionPool

        with signals_held():
            _STATE["region_pool"] = RegionPool(n)
    return _STATE["region_pool"]


def _close_region_pool(kill: bool = False) -> None:
    pool = _STATE.pop("region_pool", None)
    if pool is not None:
        pool.close(kill=kill)


def _read_prediction(path: Path, stem: str, topology: Topology) -> Mesh:
    guard.check_input_file(path, "prediction", stem)
    mesh = read_obj(path, stem, allow_degenerate=False)
    if mesh.n_vertices != topology.mesh.n_vertices or mesh.n_faces != topology.mesh.n_faces:
        raise InputError(f"prediction has {mesh.n_vertices} vertices and {mesh.n_faces} triangles but topology "
                         f"{topology.name} has {topology.mesh.n_vertices} and {topology.mesh.n_faces} "
                         "(prediction topology does not match the keypoint file)", path, stem)
    return mesh


def _prediction_keypoints(folder: Path, stem: str) -> np.ndarray:
    found = next((c for c in (folder / f"{stem}.npy", folder / f"{stem}.txt") if os.path.lexists(c)), None)
    if found is None:
        raise InputError(f"no keypoint file {stem}.txt or {stem}.npy", folder, stem)
    guard.check_input_file(found, "prediction keypoint file", stem)
    with working_on(stem, found):
        return read_points(found, stem, expected=(68, 85))


def evaluate_one(stem: str, path: str) -> SubjectRecord:
    """Evaluate one prediction file; never raises for bad input or an unexpected failure (returns a
    failed record whose message names the subject and the file, and, for an unexpected failure, the
    log file that holds the traceback). Stopping (SIGTERM, Ctrl-C) is not caught."""
    sid = subject_id_of(stem)
    t0 = time.perf_counter()
    try:
        with working_on(stem, path):
            return _evaluate(stem, Path(path), sid, t0)
    except InputError as exc:
        return SubjectRecord(stem, sid, "failed", message=exc.with_subject(stem).line(),
                             seconds=time.perf_counter() - t0)
    except Exception as exc:  # a numerical or other unexpected failure must not stop the batch
        where = getattr(exc, "realy_context", None) or f"subject {stem}: {path}: "
        crash_log = write_crash_log(PROG, exc)
        what = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
        return SubjectRecord(stem, sid, "failed", seconds=time.perf_counter() - t0,
                             message=f"{where}unexpected failure ({what})"
                                     + (f"; the traceback is in {crash_log}" if crash_log else ""))


def _evaluate(stem: str, path: Path, sid: int | None, t0: float) -> SubjectRecord:
    args = _STATE["args"]
    topology: Topology = _STATE["topology"]
    protocol = PROTOCOLS[args["protocol"]]
    problem = name_problem(stem)
    if problem is not None:
        raise InputError(problem, path, stem)
    if sid is None:
        raise InputError("file name must start with the numeric subject id (ASCII digits), as in 12.obj or 12_side.obj",
                         path, stem)
    pred = _read_prediction(path, stem, topology)
    kp = None
    if args["prediction_keypoints"]:
        kp = _prediction_keypoints(Path(args["prediction_keypoints"]), stem)
    gt = load_ground_truth(sid, args["REALY_HIFI3D_keypoints"], args["REALY_scan_region"], _STATE["scales"],
                           protocol, subject=stem, scale_path=args["scale_path"], lazy=True)
    try:
        res = evaluate_subject(pred.vertices, topology, gt, protocol, pred_keypoints=kp, subject=stem,
                               pool=_region_pool())
    except BrokenProcessPool:
        _close_region_pool(kill=True)  # the next subject gets new processes
        raise InputError("a region process stopped (killed, out of memory or crashed); run with "
                         "--region_workers 1 to see why", path, stem) from None
    out = Path(_STATE["out"])
    if not args["no_error_maps"]:
        for region in REGIONS:
            write_error_map(out / ERROR_MAPS / stem / f"{region}.ply", gt.regions[region],
                            res.regions[region].vertex_error_mm)
    if args["save_meshes"]:
        folder = out / ALIGNED / stem
        write_obj(folder / "at_global.obj", Mesh(res.gicp_transform.apply(pred.vertices), topology.mesh.faces))
        for region in REGIONS:
            rr = res.regions[region]
            Vr = rr.ricp_transform.apply(res.gicp_transform.apply(pred.vertices))
            write_obj(folder / f"at_{region}.obj", Mesh(Vr, topology.mesh.faces))
            write_obj(folder / f"deform_{region}.obj", Mesh(rr.deformed_region, gt.regions[region].faces))
    details = {r: {"gicp_h2p_mm": x.gicp_h2p_mm, "gicp_p2h_mm": x.gicp_p2h_mm, "ricp_h2p_mm": x.ricp_h2p_mm,
                   "ricp_p2h_mm": x.ricp_p2h_mm, "ricp_iterations": x.ricp_iterations,
                   "nicp_steps": x.nicp_steps, "n_scan_vertices": int(x.vertex_error_mm.size)}
               for r, x in res.regions.items()}
    return SubjectRecord(stem, sid, "ok", message=coverage_note(args["REALY_scan_region"], sid),
                         errors_mm=res.errors_mm, details=details,
                         seconds=time.perf_counter() - t0, mm_per_unit=gt.mm_per_unit,
                         vertex_errors_mm={r: x.vertex_error_mm.astype(np.float32) for r, x in res.regions.items()})


# ------------------------------------------------------------------------------------ the batch

def _worker_died(stem: str, path: Path) -> SubjectRecord:
    return SubjectRecord(stem, subject_id_of(stem), "failed",
                         message=f"subject {stem}: {path}: the worker process evaluating it stopped (killed, out "
                                 "of memory or crashed); run with --workers 1 to see which subject causes it")


def evaluate_all(preds: list[tuple[str, Path]], state: dict, workers: int, progress) -> list[SubjectRecord]:
    """Every prediction's record, in file order; ``workers`` processes in parallel (they end with
    this process; when it is stopped, they are stopped before the exception goes on)."""
    workers = min(workers, len(preds))
    if workers <= 1:
        _init_worker(state)
        records = []
        try:
            for stem, path in preds:
                records.append(evaluate_one(stem, str(path)))
                check_stop()
                progress(records[-1])
        except BaseException:
            _close_region_pool(kill=True)
            raise
        _close_region_pool()
        return records
    pool, futures, records = None, [], []
    try:
        with signals_held():  # the workers are forked here (at the first submit); a stop signal
            pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,  # comes after
                                       initargs=(state, True, os.getpid()))
            futures = [pool.submit(evaluate_one, stem, str(path)) for stem, path in preds]
        for (stem, path), fut in zip(preds, futures):
            try:
                records.append(fut.result())
            except BrokenProcessPool:
                records.append(_worker_died(stem, path))
            check_stop()
            progress(records[-1])
    except BaseException:  # SIGTERM (Terminated), Ctrl-C, or an error: no worker outlives this
        for fut in futures:
            fut.cancel()
        if pool is not None:
            stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return records


def run(args: argparse.Namespace) -> int:
    plan = prepare(args)
    preds, save = plan["predictions"], plan["save"]
    args_dict = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    from tqdm import tqdm

    created = not os.path.lexists(save)
    bar = tqdm(total=len(preds), desc="evaluating", unit="subject", disable=args.quiet, file=sys.stderr)

    def progress(rec: SubjectRecord) -> None:
        bar.update(1)
        if rec.status != "ok" and not args.quiet:  # all failures are listed at the end, also with --quiet
            bar.write(f"{PROG}: failed: {rec.message}", file=sys.stderr)

    meta = {"topology": args.template_topology, "prediction": printable(args.prediction),
            "ground_truth": {"keypoints": printable(args.REALY_HIFI3D_keypoints),
                             "regions": printable(args.REALY_scan_region), "scale": printable(args.scale_path)}}
    try:
        with staged_outputs(save, "realy-eval") as stage:  # moved into --save only when all is written
            state = {"args": args_dict, "topology": plan["topology"], "scales": plan["scales"], "out": str(stage),
                     "region_workers": args.region_workers or default_region_workers(args.workers)}
            records = evaluate_all(preds, state, args.workers, progress)
            bar.close()
            try:
                with working_on(path=save):
                    summary = write_reports(stage, records, args.protocol, meta, plots=not args.no_plots)
            except OSError as exc:
                raise UsageError(f"--save: cannot write the results ({exc.strerror or exc})", save) from None
            check_stop()  # a stop that came while writing: nothing is moved into --save
    except BaseException:
        bar.close()
        if created:  # nothing was kept: do not leave an empty --save behind either
            with contextlib.suppress(OSError):
                save.rmdir()
        raise
    sys.stdout.write(format_summary(summary, args.protocol))
    for r in records:
        if r.status == "ok" and r.message:
            print(f"{PROG}: subject {r.subject}: {r.message}", file=sys.stderr)
    failed = [r for r in records if r.status != "ok"]
    for r in failed:
        print(f"realy-eval: failed: {r.message}", file=sys.stderr)
    print(f"results written to {printable(save)}", file=sys.stderr)
    return 1 if failed else 0


def main(argv: list[str] | None = None, renderer=None) -> int:
    """``realy-eval``. ``renderer``: how ``realy-eval basis`` renders its figure (see
    :func:`realy_eval.basis.plot_variations`); the ``realy-eval`` command passes the render stage's.

    Runs behind :func:`realy_build.core.console.run_command`: no traceback reaches the user."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "basis":  # realy-eval basis ...: the PCA basis export
        from .basis_cli import main as basis_main

        return basis_main(argv[1:], renderer)

    def body() -> int:
        args = build_parser().parse_args(argv)
        with logging_as(PROG, quiet=args.quiet, verbose=args.verbose):
            return run(args)

    return run_command(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
