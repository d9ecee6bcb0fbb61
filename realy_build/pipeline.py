"""``realy-build run``: a folder of raw scans to a REALY benchmark in one resumable command, on Dask.

Per scan: align (:mod:`realy_build.align`) -> wrap (:mod:`realy_build.wrap`, guided by the
alignment's landmarks) -> masks and keypoints onto the scan (:mod:`realy_build.masks`), and,
beside the wrap, the five REALY views of the aligned scan (:mod:`realy_build.rendering`). The
tasks (:mod:`realy_build.pipeline_tasks`) run on a Dask ``LocalCluster`` of ``--workers``
single-threaded processes, or on the cluster ``--scheduler`` names; this process plans, shows
progress, puts finished subjects into the benchmark and writes the report.

Layout of BENCH::

    subjects.json                    id <-> scan file and its content hash (ids are never renumbered)
    REALY_HIFI3D_keypoints/<id>.obj  the 85 keypoints on the scan (what makes a subject part of B)
    REALY_scan_region/<id>/          nose, mouth, forehead, cheek .obj (+ vertex and face indices)
    REALY_image/<id>/                the five views: <view>_rgb.png (1024 x 1024), _depth.exr, _mask.png,
                                     _camera.json, _light.json, views.json; crop512/ the 512 x 512 crops
    metrical_scale.txt               line k: mm per unit of subject k (nan for a subject not built)
    work/<id>/{align,wrap,masks,render}/   each stage's outputs and stamp.json (wrap/keypoint_uncertainty.json:
                                     each keypoint's uncertainty and those to check by hand)
    refined/<id>.obj                 keypoints refined by hand (the add-on's Save Refinement): when there,
                                     the masks stage publishes them (their content is part of its key)
    report/index.html, report/summary.json the quality report
"""

from __future__ import annotations

import argparse
import glob
import json
import logging
import os
import sys
import time
from pathlib import Path

from .core import guard
from .core.errors import InputError, UsageError
from .core.layout import KEYPOINT_DIR
from .pipeline_tasks import (
    DROPPED_LANDMARKS,
    FEW_INLIERS,
    STAGES,
    UPSTREAM,
    WRAP_FLAG_MM,
    Outcome,
    PipelineOptions,
    Subject,
    file_digest,
    folder_digest,
    publish,
    read_stamp,
    run_stage,
    scan_digest,
    stage_dir,
    unpublish,
    up_to_date,
)

log = logging.getLogger(__name__)

OWNER = "realy-build run"
SUBJECTS_FILE = "subjects.json"
PUBLISHED = "published.json"  # work/<id>/published.json: the stage digests now in the benchmark
SCAN_SUFFIXES = (".obj", ".ply")
LANDMARK_SUFFIXES = (".txt", ".npy", ".ljson", ".obj", ".xyz")
MAX_WORKERS = 256
#: the paper's wrap errors (REALY, ECCV 2022, section 3): the report shows them beside ours
PAPER_WRAP_MM = (0.047, 0.108)

RUN_DESCRIPTION = """\
From a folder of raw scans to a REALY benchmark, in one resumable command on Dask.

Per scan: align to the template (its own landmarks from --scan-landmarks DIR/<scan name>.txt
when there is one, else automatic from any pose) -> wrap the template onto it (the alignment's
landmarks guide the wrap) -> carry the template's keypoints and four region masks onto the scan
-> render the five REALY views of the aligned scan (--config) -> put the subject into BENCH in
REALY's layout: REALY_HIFI3D_keypoints/<id>.obj, REALY_scan_region/<id>/, REALY_image/<id>/
(five 1024 x 1024 views with depth and camera, and their 512 x 512 crops in crop512/) and
metrical_scale.txt (line k: mm per unit of subject k; nan for one that is not built). Every
stage's own outputs are kept in BENCH/work/<id>/<stage>/.

Ids: 1..N in the scans' sorted order, recorded in BENCH/subjects.json with each scan's content
hash; scans added later get the next ids, nothing is renumbered.

Like make: each stage records the hashes of its inputs and options (stamp.json); a rerun skips
what is up to date and redoes only what changed (a changed render config re-renders and does not
re-wrap; --force redoes everything). A run stopped at any moment, SIGKILL included, leaves no
half-written subject in BENCH; the next run finishes the work.

Dask: a LocalCluster of --workers processes with one thread each, or the running cluster that
--scheduler names (BENCH, the scans and the template on a file system all workers share). Each
worker keeps its template, detector and Blender (loaded once) between tasks. A subject that fails gets
its one-line error and the others go on (exit code 1 and a summary); a worker that dies in the
middle of a task has its task run again on another.

Keypoints to check: each subject's keypoints get an uncertainty (mm) in
BENCH/work/<id>/wrap/keypoint_uncertainty.json and the summary; the report lists the evaluated ones
above 0.35 mm ("check keypoints 7, 9 in Blender"). Keypoints refined by hand go into
BENCH/refined/<id>.obj (85 'v x y z' rows in the benchmark's frame; the add-on's Save Refinement
writes it): the next run re-runs that subject's masks stage only and publishes them.

Partial scans: a scan that covers less than 95 % of a region's template area (one side of a face,
a cut-off chin) fails with the covered fractions, unless --allow-partial: then it is built, flagged,
and realy-eval names its partial regions.

Report: BENCH/report/index.html (a static page: thumbnails, alignment residual, wrap error,
flags, failures) and BENCH/report/summary.json.
"""


# --------------------------------------------------------------------------------- arguments


def _stages_type(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in str(text).split(",") if s.strip())
    bad = [s for s in names if s not in STAGES]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"unknown stage {bad[0]!r}: choose from {','.join(STAGES)}" if bad else
                                         f"no stage given: choose from {','.join(STAGES)}")
    # a stage needs the stages it reads
    want = set(names)
    for s in names:
        want.update(UPSTREAM[s])
        if s == "masks":
            want.update(UPSTREAM["wrap"])
    return tuple(s for s in STAGES if s in want)


def _unit_type(text: str):
    """A number (mm per scan unit, every scan) or a file of ``NAME VALUE`` lines (per scan)."""
    try:
        float(text)
    except ValueError:
        return guard.path_type(text)
    return guard.number_type(minimum=0.0, min_open=True)(text)


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scans", required=True, metavar="DIR|GLOB",
                   help="a folder of raw scans (its .obj and .ply files) or a glob pattern (quote it), "
                        "e.g. 'scans/*/scan.obj'")
    p.add_argument("--template", default="hifi3d", help="hifi3d (with --realy-data), menpo3d, or a mesh path "
                                                        "(default: %(default)s)")
    p.add_argument("--template-keypoints", type=guard.path_type, metavar="FILE",
                   help="the template's keypoints, when not beside the mesh")
    p.add_argument("--realy-data", type=guard.path_type, metavar="DIR",
                   default=os.environ.get("REALY_DATA") or None,
                   help="REALY's public data/ folder (HIFI3D.obj, HIFI3D.txt; default: $REALY_DATA)")
    p.add_argument("--template-masks", type=guard.path_type, metavar="DIR",
                   help="the template's region masks folder (default: made from its keypoints)")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="BENCH", help="the benchmark folder")
    p.add_argument("--scan-landmarks", type=guard.path_type, metavar="DIR",
                   help="per scan its own landmarks, DIR/<scan name>.txt (.npy, .ljson, .obj): 68 or the "
                        "template's count x 3, in the raw scan's frame; scans without one are aligned automatically")
    p.add_argument("--scan-unit-mm", type=_unit_type, default=1.0, metavar="X|FILE",
                   help="millimetres per raw scan unit (default: 1, scans in mm), or a file of 'NAME X' lines "
                        "(NAME: the scan's file name or stem) for scans in different units")
    p.add_argument("--shaded", action="store_true",
                   help="detect landmarks on a shaded render (scans without texture or vertex colours)")
    p.add_argument("--detector", choices=("mediapipe", "dlib"), default="mediapipe",
                   help="landmark detector (default: %(default)s)")
    p.add_argument("--stages", type=_stages_type, default=STAGES, metavar="LIST",
                   help="the stages to run, comma-separated (default: align,wrap,masks,render); a stage brings "
                        "the ones it reads")
    p.add_argument("--workers", type=guard.number_type(integer=True, minimum=1, maximum=MAX_WORKERS), default=2,
                   metavar="N", help="local Dask worker processes, one thread each (default: %(default)s)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="a running Dask scheduler to use instead of a local cluster")
    p.add_argument("--config", default="realy", metavar="PRESET|TOML",
                   help="render config: a preset in render_configs/ or a TOML file (default: %(default)s)")
    p.add_argument("--render-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a render config key, e.g. --render-set cycles.samples=8 (repeatable)")
    p.add_argument("--seed", type=guard.number_type(integer=True, minimum=0), default=0,
                   help="render seed (views and lights), 0 or more (default: %(default)s)")
    p.add_argument("--allow-partial", action="store_true",
                   help="build scans that cover less than 95 %% of a region's template area (one side of a face, a "
                        "cut-off chin); without it they fail with the covered fractions. Their regions are "
                        "flagged in the report, and realy-eval names them")
    p.add_argument("--force", action="store_true", help="redo every stage, up to date or not")
    p.add_argument("--no-dask", action="store_true",
                   help="run the tasks in this process one after another, without Dask (for debugging; the "
                        "baseline of benchmarks/pipeline_speed.py)")
    p.add_argument("--no-report", action="store_true", help="do not write BENCH/report/")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------------- planning


def find_scans(pattern: str) -> list[Path]:
    """The scans ``--scans`` names: a folder's .obj/.ply files, or a glob's, sorted; absolute."""
    path = Path(os.path.expanduser(pattern))
    if path.is_dir():
        found = [p for p in path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and not p.name.startswith(".")]
    elif path.exists():
        found = [path]
    else:
        found = [Path(p) for p in glob.glob(os.path.expanduser(pattern), recursive=True)]
        if not found and not glob.has_magic(pattern):
            raise UsageError("--scans: no such folder or file", pattern)
        found = [p for p in found if p.suffix.lower() in SCAN_SUFFIXES]
    found = sorted({Path(os.path.abspath(p)) for p in found if p.is_file() or not p.exists()})
    if not found:
        raise UsageError("--scans: no .obj or .ply scan there", pattern)
    return found


def read_units(path: Path) -> dict[str, float]:
    """A scan-units file: ``NAME VALUE`` per line (``#`` comments), NAME a scan's file name or stem."""
    out = {}
    text = guard.read_input_bytes(path, "scan units file (--scan-unit-mm)").decode("utf-8", "replace")
    for k, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        try:
            value = float(parts[-1])
        except ValueError:
            value = float("nan")
        if len(parts) != 2 or not value > 0 or value == float("inf"):
            raise UsageError(f"line {k} is not 'NAME MM_PER_UNIT' with a positive number: {line[:60]!r}", path)
        out[parts[0]] = value
    return out


def load_subjects(bench: Path) -> list[dict]:
    path = bench / SUBJECTS_FILE
    if not path.is_file():
        return []
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        rows = doc["subjects"]
        assert all({"id", "scan"} <= set(r) for r in rows)
    except (ValueError, KeyError, TypeError, AssertionError):
        raise UsageError("is not a subjects file of realy-build run (id <-> scan); move it away", path) from None
    return rows


def assign_ids(rows: list[dict], scans: list[Path], digests: dict[Path, str]) -> list[dict]:
    """The subjects file's rows with ``scans`` added: a scan already listed (same path) keeps its id
    (its hash is updated when its content changed), a new one gets the next id."""
    by_scan = {r["scan"]: r for r in rows}
    next_id = max((int(r["id"]) for r in rows), default=0) + 1
    for scan in scans:
        row = by_scan.get(str(scan))
        if row is None:
            row = {"id": str(next_id), "scan": str(scan)}
            next_id += 1
            rows.append(row)
            by_scan[str(scan)] = row
        row["sha256"] = digests[scan]
    return rows


def _landmark_file(folder: Path | None, scan: Path) -> Path | None:
    if folder is None:
        return None
    for name in (scan.stem, scan.name):
        for suffix in LANDMARK_SUFFIXES:
            p = folder / f"{name}{suffix}"
            if p.is_file():
                return p
    return None


def _template_digest(args) -> str:
    from .data import template_input_paths

    h = []
    for p in template_input_paths(args.template, args.template_keypoints, args.realy_data, args.template_masks):
        p = Path(p)
        h.append([str(p.name), folder_digest(p) if p.is_dir() else file_digest(p) if p.is_file() else None])
    return json.dumps([str(args.template).lower() if str(args.template).lower() in ("hifi3d", "menpo3d") else "", h])


def plan_stages(options: PipelineOptions, subject: Subject, stages: tuple[str, ...]) -> dict[str, Outcome]:
    """The stages of ``subject`` that are up to date, as outcomes (the others are missing)."""
    done: dict[str, Outcome] = {}
    for stage in stages:
        if any(u not in done for u in UPSTREAM[stage]):
            continue
        stamp = up_to_date(stage, options, subject, {u: done[u].digest for u in UPSTREAM[stage]})
        if stamp is not None:
            done[stage] = Outcome(stage, subject.id, "skipped", stamp["digest"], info=stamp.get("info", {}))
    return done


def _published_record(outcomes: dict[str, Outcome], stages) -> dict:
    return {s: outcomes[s].digest for s in stages if s in ("masks", "render")}


def is_published(options: PipelineOptions, sid: str, record: dict) -> bool:
    try:
        have = json.loads((Path(options.bench) / "work" / sid / PUBLISHED).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return have == record and (Path(options.bench) / KEYPOINT_DIR / f"{sid}.obj").is_file()


def mark_published(options: PipelineOptions, sid: str, record: dict) -> None:
    from .core.fileio import write_text_atomic

    write_text_atomic(Path(options.bench) / "work" / sid / PUBLISHED, json.dumps(record, indent=1) + "\n")


# ------------------------------------------------------------------------------------ running


class Progress:
    """One bar over all tasks, with per-stage counts (tqdm on stderr; nothing with --quiet)."""

    def __init__(self, totals: dict[str, int], quiet: bool):
        self.totals = totals
        self.done = dict.fromkeys(totals, 0)
        self.failed = 0
        self.bar = None
        if not quiet:
            from tqdm import tqdm

            self.bar = tqdm(total=sum(totals.values()), unit="task", desc="realy-build run", file=sys.stderr,
                            dynamic_ncols=True)
            self._post()

    def _post(self) -> None:
        parts = [f"{s} {self.done[s]}/{n}" for s, n in self.totals.items() if n]
        self.bar.set_postfix_str(", ".join(parts) + (f", failed {self.failed}" if self.failed else ""))

    def add(self, outcome: Outcome) -> None:
        self.done[outcome.stage] = self.done.get(outcome.stage, 0) + 1
        if outcome.status == "failed" and not outcome.upstream:
            self.failed += 1
        if self.bar is not None:
            self.bar.update(1)
            self._post()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _client(args):
    """A Dask client: on the scheduler --scheduler names, else on a new LocalCluster."""
    import importlib.util

    from distributed import Client, LocalCluster

    if args.scheduler:
        try:
            return Client(args.scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as exc:
            raise UsageError(f"--scheduler: cannot reach {args.scheduler} ({' '.join(str(exc).split())[:200]})") \
                from None
    import dask

    # Dask starts each worker process with one BLAS / OpenMP thread (with fewer workers than cores the
    # stages' numerics take the cores left over) and with MALLOC_TRIM_THRESHOLD_ set, which turns off
    # glibc's adaptive mmap threshold: every large numpy array is then mapped and unmapped anew, and
    # the stages ran 20-50 % slower in a worker than in a plain loop. Its statistical profiler
    # (a stack sample every 10 ms, under the GIL) is off too.
    threads = max(1, (os.cpu_count() or 1) // args.workers)
    dask.config.set({"distributed.nanny.pre-spawn-environ": {k: threads for k in (
                        "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
                     "distributed.worker.profile.enabled": False})
    dashboard = ":0" if importlib.util.find_spec("bokeh") is not None else None
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                           dashboard_address=dashboard, silence_logs=logging.ERROR, worker_dashboard_address=None)
    return Client(cluster), cluster


def execute(work: list[tuple[Subject, dict[str, Outcome]]], options: PipelineOptions, stages, args,
            on_subject, progress: Progress) -> dict[str, dict[str, Outcome]]:
    """Run the missing stages of every subject on Dask; ``on_subject(id, outcomes)`` is called in
    this process as soon as a subject's last stage is back (it publishes). Returns every outcome."""
    from .core.console import check_stop

    results: dict[str, dict[str, Outcome]] = {s.id: dict(done) for s, done in work}
    if args.no_dask:
        for subject, done in work:
            for stage in stages:
                if stage not in done:
                    outcome = run_stage(stage, options, subject, *[results[subject.id][u] for u in UPSTREAM[stage]])
                    results[subject.id][stage] = outcome
                    progress.add(outcome)
                    check_stop()
            on_subject(subject.id, results[subject.id])
        return results
    from distributed import as_completed

    client, cluster = _client(args)
    try:
        if client.dashboard_link and not args.quiet:
            print(f"realy-build run: Dask dashboard at {client.dashboard_link}", file=sys.stderr, flush=True)
        futures = {}
        for subject, done in work:
            made: dict[str, object] = {}
            for stage in stages:
                if stage in done:
                    continue
                ups = [made.get(u, done.get(u)) for u in UPSTREAM[stage]]
                fut = client.submit(run_stage, stage, options, subject, *ups, pure=False,
                                    key=f"{stage}-{subject.id}-{time.time_ns()}")
                made[stage] = fut
                futures[fut] = (subject.id, stage)
        for fut in as_completed(list(futures)):
            sid, stage = futures[fut]
            try:
                outcome = fut.result()
            except Exception as exc:  # the task could not be run at all (a worker kept dying, ...)
                what = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
                outcome = Outcome(stage, sid, "failed", error=f"subject {sid}: {stage}: the task failed on the "
                                                              f"cluster ({what})")
            results[sid][stage] = outcome
            progress.add(outcome)
            if all(s in results[sid] for s in stages):
                on_subject(sid, results[sid])
            check_stop()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return results


def run_pipeline(args: argparse.Namespace) -> int:
    from .cli import output_dir
    from .core.fileio import OUTPUT_MARKER, replaceable_problem, write_text_atomic
    from .core.layout import METRICAL_SCALE_FILE
    from .data import template_input_paths
    from .render_config import load_config

    t_start = time.perf_counter()
    scans = find_scans(args.scans)
    units = args.scan_unit_mm
    unit_file = None
    if isinstance(units, Path):
        unit_file = guard.check_input_file(units, "scan units file (--scan-unit-mm)", usage=True)
        units = read_units(unit_file)
    lm_dir = None
    if args.scan_landmarks is not None:
        lm_dir = guard.check_input_dir(args.scan_landmarks, "scan landmarks folder (--scan-landmarks)", usage=True)
    inputs = [*scans, *template_input_paths(args.template, args.template_keypoints, args.realy_data,
                                             args.template_masks)] + ([lm_dir] if lm_dir else [])
    bench = output_dir(args.out, "--out", inputs + ([unit_file] if unit_file else []))
    problem = replaceable_problem(bench, OWNER)
    if problem is not None:
        raise UsageError(f"--out {problem}", args.out)
    try:
        cfg = load_config(args.config, list(args.render_set)) if "render" in args.stages else None
    except InputError as exc:
        raise UsageError(exc.line()) from None
    if args.template.lower() == "hifi3d" and args.realy_data is None:
        raise UsageError("--template hifi3d needs REALY's data folder: --realy-data DIR (or set REALY_DATA)")
    bench.mkdir(parents=True, exist_ok=True)
    if not (bench / OUTPUT_MARKER).exists():
        write_text_atomic(bench / OUTPUT_MARKER, OWNER + "\n")

    # ids (recorded before any work: a run stopped now keeps them)
    digests, unreadable = {}, {}
    for scan in scans:
        try:
            digests[scan] = scan_digest(scan)
        except OSError as exc:
            digests[scan] = ""
            unreadable[scan] = f"{scan}: cannot be read ({exc.strerror or exc})"
    rows = assign_ids(load_subjects(bench), scans, digests)
    write_text_atomic(bench / SUBJECTS_FILE, json.dumps({"subjects": rows, "note": "ids are never renumbered: "
                                                         "scans added later get the next ids"}, indent=1) + "\n")
    this_run = {str(s) for s in scans}
    options = PipelineOptions(
        bench=str(bench), template=str(args.template), realy_data=str(args.realy_data) if args.realy_data else None,
        template_keypoints=str(args.template_keypoints) if args.template_keypoints else None,
        template_masks=str(args.template_masks) if args.template_masks else None,
        template_digest=_template_digest(args), detector=args.detector, shaded=args.shaded,
        render_config=str(args.config), render_overrides=tuple(args.render_set),
        render_digest=json.dumps(cfg, sort_keys=True, default=str) if cfg is not None else "", seed=args.seed,
        force=args.force, allow_partial=bool(getattr(args, "allow_partial", False)))
    stages = tuple(args.stages)

    subjects: list[Subject] = []
    early_fail: dict[str, str] = {}
    for row in rows:
        if row["scan"] not in this_run:
            continue
        scan = Path(row["scan"])
        if scan in unreadable:
            early_fail[row["id"]] = f"subject {row['id']}: {unreadable[scan]}"
            continue
        mm = units.get(scan.name, units.get(scan.stem)) if isinstance(units, dict) else float(units)
        if mm is None:
            early_fail[row["id"]] = (f"subject {row['id']}: {scan}: no line for this scan in the scan units file "
                                     f"{unit_file}")
            continue
        lm = _landmark_file(lm_dir, scan)
        subjects.append(Subject(row["id"], str(scan), row["sha256"], float(mm), str(lm) if lm else None,
                                file_digest(lm) if lm else None))

    # what is up to date
    work = []
    results: dict[str, dict[str, Outcome]] = {}
    for subject in subjects:
        done = plan_stages(options, subject, stages)
        results[subject.id] = done
        if len(done) < len(stages):
            work.append((subject, done))
    totals = {s: sum(1 for subj, done in work if s not in done) for s in stages}
    published: dict[str, bool] = {}

    def on_subject(sid: str, outcomes: dict[str, Outcome]) -> None:
        if any(o.status == "failed" for o in outcomes.values()):
            unpublish(bench, sid)
            (bench / "work" / sid / PUBLISHED).unlink(missing_ok=True)
            published[sid] = False
            return
        record = _published_record(outcomes, stages)
        if not is_published(options, sid, record):
            (bench / "work" / sid / PUBLISHED).unlink(missing_ok=True)
            publish(options, sid, stages)
            mark_published(options, sid, record)
        published[sid] = True

    n_tasks = sum(totals.values())
    if n_tasks:
        if not args.quiet:
            print(f"realy-build run: {len(subjects)} scan(s), {n_tasks} task(s) to run "
                  f"({', '.join(f'{s} {n}' for s, n in totals.items())}), the rest is up to date", file=sys.stderr,
                  flush=True)
        progress = Progress(totals, args.quiet)
        try:
            results.update(execute(work, options, stages, args, on_subject, progress))
        finally:
            progress.close()
    for subject in subjects:  # up to date already: still put into the benchmark if it is not there
        if subject.id not in published:
            on_subject(subject.id, results[subject.id])

    # the metrical scales (line k: subject k), the report, the summary line
    by_id = {int(r["id"]): r for r in rows}
    lines = []
    for k in range(1, max(by_id, default=0) + 1):
        stamp = read_stamp(stage_dir(options, str(k), "align"))
        ok = stamp is not None and (bench / KEYPOINT_DIR / f"{k}.obj").is_file()
        lines.append(repr(float(stamp["info"]["mm_per_unit"])) if ok else "nan")
    lines += [lines[-1] if lines else "nan"] * max(0, 2 - len(lines))  # the official reader wants 2 lines or more
    write_text_atomic(bench / METRICAL_SCALE_FILE, "\n".join(lines) + "\n")

    summary = build_summary(options, rows, subjects, results, early_fail, stages, totals,
                            time.perf_counter() - t_start, args)
    write_text_atomic(bench / "work" / "summary.json", json.dumps(summary, indent=1) + "\n")
    if not args.no_report and (n_tasks or not _report_current(bench, summary)):
        from .pipeline_report import write_report

        write_report(bench, summary)
    c = summary["counts"]
    failed = [s for s in summary["subjects"] if s["status"] == "failed"]
    print(f"realy-build run: {c['built']} of {c['subjects']} built" +
          (f"; failed: {', '.join(s['id'] for s in failed)}" if failed else "") +
          f"; {n_tasks} task(s) run in {summary['seconds']:.1f} s -> {bench}", flush=True)
    for s in failed:
        print(f"realy-build run: FAILED {s['error']}", file=sys.stderr, flush=True)
    return 1 if failed else 0


def _report_current(bench: Path, summary: dict) -> bool:
    """Whether BENCH/report already shows these subjects as they are (a run that did nothing keeps it)."""
    def strip(doc):
        return [{k: v for k, v in s.items() if k not in ("seconds", "ran")} for s in doc["subjects"]], doc["counts"]

    try:
        old = json.loads((bench / "report" / "summary.json").read_text(encoding="utf-8"))
        return (bench / "report" / "index.html").is_file() and strip(old) == strip(summary)
    except (OSError, ValueError, KeyError, TypeError):
        return False


def build_summary(options, rows, subjects, results, early_fail, stages, totals, seconds, args) -> dict:
    """The run's summary (report/summary.json): per subject its status, measurements and flags."""
    from datetime import UTC, datetime

    from .core.region_cut import MIN_REGION_COVERAGE
    from .wrap import CHECK_THRESHOLD_MM

    bench = Path(options.bench)
    out = []
    in_run = {s.id for s in subjects}
    counts = {"subjects": 0, "built": 0, "failed": 0, "missing": 0}
    stage_counts = {s: {"ran": 0, "skipped": 0, "failed": 0} for s in stages}
    for row in sorted(rows, key=lambda r: int(r["id"])):
        sid = row["id"]
        entry = {"id": sid, "scan": row["scan"], "status": "missing", "error": None, "failed_stage": None,
                 "alignment": None, "wrap": None, "keypoints": None, "coverage": None, "flags": [], "images": {},
                 "seconds": {}, "ran": []}
        if sid in early_fail:
            entry.update(status="failed", error=early_fail[sid], failed_stage="input")
        elif sid in in_run:
            outs = results.get(sid, {})
            for stage in stages:
                o = outs.get(stage)
                if o is not None:
                    stage_counts[stage]["failed" if o.status == "failed" else o.status] += 1
                    if o.status == "ran":
                        entry["seconds"][stage] = round(o.seconds, 2)
                        entry["ran"].append(stage)
            fail = next((outs[s] for s in stages if s in outs and outs[s].status == "failed" and not outs[s].upstream),
                        None)
            if fail is not None:
                entry.update(status="failed", error=fail.error, failed_stage=fail.stage)
            elif all(s in outs for s in stages):
                entry["status"] = "built"
            a = outs.get("align")
            if a is not None and a.status != "failed":
                entry["alignment"] = {k: a.info.get(k) for k in ("median_residual_mm", "inliers", "landmarks",
                                                                 "iterations", "mm_per_unit")}
                if a.info.get("landmarks") and a.info["inliers"] < FEW_INLIERS * a.info["landmarks"]:
                    entry["flags"].append(f"few inliers: {a.info['inliers']} of {a.info['landmarks']} landmarks")
            w = outs.get("wrap")
            if w is not None and w.status != "failed":
                entry["wrap"] = {k: w.info.get(k) for k in ("wrap_error_mm", "median_mm", "p95_mm",
                                                            "landmark_error_mm")}
                if (w.info.get("wrap_error_mm") or 0) > WRAP_FLAG_MM:
                    entry["flags"].append(f"wrap error {w.info['wrap_error_mm']:.3f} mm > {WRAP_FLAG_MM} mm "
                                          "(the paper filters these)")
                n_lm, dropped = w.info.get("landmarks") or 0, w.info.get("landmarks_dropped") or 0
                if n_lm and dropped > DROPPED_LANDMARKS * n_lm:
                    entry["flags"].append(f"dropped landmarks: {dropped} of {n_lm} not used by the wrap (rejected "
                                          "by the alignment's fit, or on a hole's edge)")
            m = outs.get("masks")
            refined = m is not None and m.status != "failed" and bool(m.info.get("refined"))
            if w is not None and w.status != "failed" and w.info.get("keypoint_uncertainty_mm") is not None:
                check = [] if refined else list(w.info.get("check_keypoints") or [])
                entry["keypoints"] = {"uncertainty_mm": w.info["keypoint_uncertainty_mm"], "check": check,
                                      "check_threshold_mm": CHECK_THRESHOLD_MM, "refined": refined}
                if check:
                    entry["flags"].append(f"check keypoints {', '.join(map(str, check))} in Blender (uncertainty "
                                          f"above {CHECK_THRESHOLD_MM:g} mm)")
            elif refined:
                entry["keypoints"] = {"uncertainty_mm": None, "check": [], "refined": True}
            if refined:
                entry["flags"].append("keypoints refined by hand (refined/" + sid + ".obj)")
            if m is not None and m.status != "failed":
                entry["coverage"] = m.info.get("coverage")
                if m.info.get("partial"):
                    entry["flags"].append(m.info["partial"])
            work = bench / "work" / sid
            entry["images"] = {"frontal": str(work / "align" / "frontal.png"),
                               "heatmap": str(work / "wrap" / "wrap_heatmap.png"),
                               "regions": str(work / "masks" / "regions.png")}
        else:
            entry["error"] = "the scan is not in this run's --scans (its id is kept)"
        counts["subjects"] += 1
        counts[entry["status"]] += 1
        out.append(entry)
    return {"bench": str(bench), "template": options.template,
            "created": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "counts": counts, "stages": stage_counts, "tasks_run": totals, "seconds": round(seconds, 2),
            "workers": None if args.scheduler else args.workers, "scheduler": args.scheduler,
            "thresholds": {"wrap_error_mm": WRAP_FLAG_MM, "paper_wrap_error_mm": list(PAPER_WRAP_MM),
                           "keypoint_check_mm": CHECK_THRESHOLD_MM, "region_coverage": MIN_REGION_COVERAGE,
                           "min_inlier_fraction": FEW_INLIERS,
                           "dropped_landmark_fraction": DROPPED_LANDMARKS},
            "subjects": out}
