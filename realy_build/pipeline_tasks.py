"""The units of work of ``realy-build run`` (:mod:`realy_build.pipeline`): one stage of one subject.

Each task runs in a Dask worker (or in the plain loop, the same functions), reads what earlier
stages wrote under ``BENCH/work/<id>/`` and writes its own folder there::

    work/<id>/align/    aligned.obj (+ material), alignment.json, frontal.png
    work/<id>/wrap/     retopo.obj (S_L), wrap_report.json, wrap_heatmap.png
    work/<id>/masks/    REALY_HIFI3D_keypoints/<id>.obj, REALY_scan_region/<id>/, regions.png
    work/<id>/render/   the five views (RGB, depth EXR, mask, camera, light), views.json, crop512/

**Up to date, like make.** Every stage folder holds ``stamp.json``, written last: the stage's
*key* (a SHA-256 over the content hashes of its inputs, the digests of the stage folders it
reads, and its options) and the digest of what it wrote. A stage whose stamp has the key it would
have now is skipped; otherwise its old stamp is removed first, its outputs are written (each stage
writes atomically), then the new stamp. A stage stopped at any moment, SIGKILL included, has no
stamp and is done again; one whose inputs changed is done again, and so is everything after it
whose inputs change with it (a changed render config re-renders and does not re-wrap).

**Failures.** A task never raises for a subject's problem: bad input, no face, no convergence, an
unexpected exception are returned as the subject's one-line error (the traceback goes to the log
file), so that the other subjects go on and Dask never retries a task that would fail again. A
worker that dies in the middle of a task is a different thing: Dask runs the task again elsewhere.

**Worker state.** The template, its masks and the landmark detector are made once per worker
process and kept for its later tasks (:func:`worker_state`); Blender (the bpy module) is loaded
once per worker and each task builds its scene in it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .core.errors import InputError, SubjectError

log = logging.getLogger(__name__)

STAGES = ("align", "wrap", "masks", "render")
#: what each stage reads besides the subject's scan: the stage folders its key includes
UPSTREAM = {"align": (), "wrap": ("align",), "masks": ("align", "wrap"), "render": ("align",)}
#: bumped when a stage's code changes what it writes: older outputs are then out of date (align 2:
#: a template far from REALY's units is aligned to in REALY's space, realy_build.data.in_realy_space)
STAGE_VERSION = {"align": 2, "wrap": 4, "masks": 2, "render": 1}
STAMP = "stamp.json"
#: work/<id>/wrap/: the keypoints' uncertainty (wrap.KeypointUncertainty as JSON)
UNCERTAINTY_FILE = "keypoint_uncertainty.json"
#: BENCH/refined/<id>.obj: a subject's 85 keypoints refined by hand (the add-on's "Save Refinement"),
#: in the benchmark's (aligned) frame; when it is there, the masks stage publishes it instead of the
#: keypoints carried from S_L (its content is part of the masks stage's key)
REFINED_DIR = "refined"

#: the paper keeps subjects whose wrap error is below this (mm): above it a subject is flagged
WRAP_FLAG_MM = 0.2
#: a subject is flagged when fewer than this fraction of the usable landmarks are alignment inliers
FEW_INLIERS = 0.6
#: a subject is flagged when the wrap could not use more than this fraction of the landmarks
DROPPED_LANDMARKS = 0.3
#: the wrap's landmark weight (every NICP stage) and thin-plate pre-warp smoothing. The alignment's
#: detected landmarks are 1-2 mm noisy: a heavy weight copies that noise into the keypoints, a
#: light one with a stiff pre-warp leaves them where the template's shape puts them (template bias:
#: a mean-face method then scores too well). On three synthetic subjects, evaluated against the
#: truth cut the same way (BENCHMARKS.md, "realy-build run"), weight 0.3 and smoothing 3 kept the
#: regional means closest overall: the mean face -20..+5 %, a method 1.5 mm off +6..+71 %, where
#: weight 1 / smoothing 1 (template_keypoints' setting) gave -1..+25 % and +3..+121 %, and weight
#: 0.1 / smoothing 30 -26..+1 % and +9..+47 %.
WRAP_LANDMARK_WEIGHT = 0.3
WRAP_PREWARP_SMOOTHING = 3.0
#: the landmarks' error (mm) in the wrap's shape-prior fit of a textured scan; a shaded one is fitted
#: by its geometry alone. A detector on a shaded render sees shape only, and its landmarks are 1-1.5 mm
#: off with a bias the geometry does not have (with them, 5 synthetic subjects' keypoints went from
#: 0.05 to 0.18 mm median); on a real textured face the eyes, brows and lips are drawn by the texture
#: that annotators follow and the geometry does not show (james: eye corners 5.8 -> 2.5-3.8 mm)
TEXTURED_LANDMARK_SD_MM = 1.5
#: a scan whose second connected piece has this fraction of the largest one's triangles or more is refused
SECOND_PIECE_FRACTION = 0.1


@dataclass(frozen=True)
class PipelineOptions:
    """What every task of a run needs to know besides its subject (sent to the workers)."""

    bench: str
    template: str = "hifi3d"
    realy_data: str | None = None
    template_keypoints: str | None = None
    template_masks: str | None = None
    template_digest: str = ""  # content hash of the template's files (part of every key)
    detector: str = "mediapipe"
    shaded: bool = False
    resolution: int = 512
    render_config: str = "realy"
    render_overrides: tuple[str, ...] = ()
    render_digest: str = ""  # hash of the resolved render config
    seed: int = 0
    force: bool = False
    allow_partial: bool = False  # build scans that cover only part of a region (flagged)


@dataclass(frozen=True)
class Subject:
    """One scan of the run: its benchmark id and what its alignment starts from."""

    id: str
    scan: str
    scan_digest: str
    scan_mm_per_unit: float = 1.0
    landmarks: str | None = None
    landmarks_digest: str | None = None


@dataclass
class Outcome:
    """What a task returns to the client: ``status`` is ``ran``, ``skipped`` (up to date) or
    ``failed`` (``error`` is the subject's one line; ``upstream``: an earlier stage failed)."""

    stage: str
    id: str
    status: str
    digest: str | None = None
    error: str | None = None
    upstream: bool = False
    seconds: float = 0.0
    info: dict = field(default_factory=dict)
    worker: str | None = None


# ------------------------------------------------------------------------------------- hashes


def file_digest(path: str | Path, h=None) -> str:
    h = h or hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _material_files(path: Path) -> list[Path]:
    """An OBJ's material library and the images it names (those that exist), for its content hash."""
    if path.suffix.lower() != ".obj":
        return []
    out = []
    with open(path, "rb") as f:
        for raw in f:
            if raw.startswith(b"mtllib"):
                name = raw[6:].strip().decode("utf-8", "replace")
                mtl = path.parent / name
                if mtl.is_file():
                    out.append(mtl)
                    for line in mtl.read_bytes().splitlines():
                        parts = line.strip().split(None, 1)
                        if len(parts) == 2 and parts[0].lower().startswith(b"map_"):
                            img = path.parent / parts[1].decode("utf-8", "replace").split()[-1]
                            if img.is_file():
                                out.append(img)
            elif raw.startswith((b"v ", b"f ")):  # the header is over (mtllib comes first in practice)
                if out:
                    break
    return out


def scan_digest(path: str | Path) -> str:
    """SHA-256 over a scan's bytes and those of its material and texture files."""
    path = Path(path)
    h = hashlib.sha256()
    file_digest(path, h)
    for extra in _material_files(path):
        h.update(extra.name.encode())
        file_digest(extra, h)
    return h.hexdigest()


def folder_digest(folder: Path, skip=(STAMP,)) -> str:
    """SHA-256 over the relative names and bytes of every file in ``folder`` (sorted), ``skip`` and
    hidden files left out."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if p.is_dir() or p.name in skip or any(part.startswith(".") for part in rel.parts):
            continue
        h.update(str(rel).encode() + b"\0")
        file_digest(p, h)
    return h.hexdigest()


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def stage_dir(options: PipelineOptions, subject: Subject | str, stage: str) -> Path:
    sid = subject if isinstance(subject, str) else subject.id
    return Path(options.bench) / "work" / sid / stage


def stage_key(stage: str, options: PipelineOptions, subject: Subject, upstream: dict[str, str]) -> str:
    """The key of ``stage`` for ``subject``: what its output depends on (``upstream``: the digests
    of the stage folders it reads)."""
    common = {"stage": stage, "version": STAGE_VERSION[stage], "suite": __version__, "subject": subject.id,
              "scan": subject.scan_digest, "upstream": {k: upstream[k] for k in UPSTREAM[stage]}}
    if stage == "align":
        extra = {"template": options.template_digest, "detector": options.detector, "shaded": options.shaded,
                 "resolution": options.resolution, "scan_mm_per_unit": subject.scan_mm_per_unit,
                 "landmarks": subject.landmarks_digest}
    elif stage == "wrap":
        extra = {"template": options.template_digest, "shaded": options.shaded}
    elif stage == "masks":
        refined = refined_keypoints_path(options, subject.id)
        extra = {"template": options.template_digest, "shaded": options.shaded, "allow_partial": options.allow_partial,
                 "refined_keypoints": file_digest(refined) if refined.is_file() else None}
    else:
        extra = {"render": options.render_digest, "seed": options.seed}
    return _digest({**common, **extra})


def refined_keypoints_path(options: PipelineOptions, sid: str) -> Path:
    """Where a subject's keypoints refined by hand are read from (:data:`REFINED_DIR`)."""
    return Path(options.bench) / REFINED_DIR / f"{sid}.obj"


def read_stamp(folder: Path) -> dict | None:
    try:
        doc = json.loads((folder / STAMP).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and "key" in doc and "digest" in doc else None


def up_to_date(stage: str, options: PipelineOptions, subject: Subject, upstream: dict[str, str]) -> dict | None:
    """The stamp of ``stage`` when it is up to date (same key), else None."""
    if options.force:
        return None
    stamp = read_stamp(stage_dir(options, subject, stage))
    if stamp is not None and stamp["key"] == stage_key(stage, options, subject, upstream):
        return stamp
    return None


def _write_stamp(folder: Path, key: str, info: dict) -> str:
    from .core.fileio import write_text_atomic

    digest = folder_digest(folder)
    write_text_atomic(folder / STAMP, json.dumps({"key": key, "digest": digest, "info": info}, indent=1) + "\n")
    return digest


# -------------------------------------------------------------------------------- worker state


class WorkerState:
    """What a worker keeps between tasks: the template inputs, their facial mask and the landmark
    detector, made on first use. Each alignment builds its own Blender preview scene: swapping the
    scan into the last one (:class:`~realy_build.align.AlignSession`) moves the transform in its
    8th digit, and a rerun must write the same bytes as the first run (the render stage resets
    Blender between alignments anyway)."""

    def __init__(self):
        self.inputs = {}
        self.detectors = {}
        self.tasks = 0

    def template(self, options: PipelineOptions):
        from .data import load_template_inputs
        from .template_masks import face_part_mask

        key = (options.template, options.realy_data, options.template_keypoints, options.template_masks)
        if key not in self.inputs:
            inputs = load_template_inputs(options.template, options.template_keypoints, options.realy_data,
                                          options.template_masks)
            facial = face_part_mask(inputs.mesh, inputs.masks, inputs.mm_per_unit)
            self.inputs[key] = (inputs, facial)
        return self.inputs[key]

    def prior(self, options: PipelineOptions):
        """The template's deformation prior for the wrap's shape-prior fit (made once per worker, ~4 s)."""
        from .wrap import make_prior

        inputs, facial = self.template(options)
        return make_prior(inputs.mesh, facial, inputs.mm_per_unit)

    def detector(self, name: str):
        """The landmark detector ``name``, made once per worker (MediaPipe builds its graphs per detector)."""
        from .landmarks import get_detector

        if name not in self.detectors:
            self.detectors[name] = get_detector(name)
        return self.detectors[name]


_LOCAL_STATE = WorkerState()


def worker_state(bench: str | None = None) -> WorkerState:
    """This Dask worker's :class:`WorkerState` (kept on the worker object), or the process's own
    outside Dask. On a worker's first task its standard output and error (Blender's and the
    detectors' own messages, Dask's logging) go to ``BENCH/work/logs/worker-<host>-<pid>.log``."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return _LOCAL_STATE
    state = getattr(worker, "_realy_state", None)
    if state is None:
        state = WorkerState()
        worker._realy_state = state
        _forget_bpy_paths()
        if bench is not None:
            _output_to_log(Path(bench) / "work" / "logs")
    return state


def _forget_bpy_paths() -> None:
    """Drop the bpy wheel's own script folders from ``sys.path`` before this process imports bpy.
    Importing the wheel puts ``.../bpy/5.0/scripts/modules`` (a ``bpy`` package that needs the
    wheel's ``_bpy``) on ``sys.path``; a worker spawned by a process that had imported bpy inherits
    that path, and its own ``import bpy`` would then find the script package instead of the wheel."""
    import re
    import sys

    if "bpy" in sys.modules:
        return
    sys.path[:] = [p for p in sys.path if not re.search(r"[/\\]bpy[/\\]\d+\.\d+[/\\]scripts", p)]


def _output_to_log(folder: Path) -> None:
    import socket
    import sys

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"worker-{socket.gethostname()}-{os.getpid()}.log"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


# ------------------------------------------------------------------------------------- tasks


def run_stage(stage: str, options: PipelineOptions, subject: Subject, *upstream: Outcome) -> Outcome:
    """Bring ``stage`` of ``subject`` up to date (or report why it cannot): the Dask task."""
    from .core.console import working_on, write_crash_log

    t0 = time.perf_counter()
    worker_state(options.bench)
    for up in upstream:
        if up.status == "failed":
            return Outcome(stage, subject.id, "failed", error=up.error, upstream=True, worker=_worker_name())
    digests = {u.stage: u.digest for u in upstream}
    folder = stage_dir(options, subject, stage)
    stamp = up_to_date(stage, options, subject, digests)
    if stamp is not None:
        return Outcome(stage, subject.id, "skipped", stamp["digest"], info=stamp.get("info", {}),
                       worker=_worker_name())
    key = stage_key(stage, options, subject, digests)
    running = folder.parent / f".{stage}.running-{os.getpid()}"  # what is being worked on (ls -a work/<id>)
    try:
        (folder / STAMP).unlink(missing_ok=True)  # out of date from here until the new stamp is written
        folder.parent.mkdir(parents=True, exist_ok=True)
        for old in folder.parent.glob(f".{stage}.running-*"):  # of a killed run
            old.unlink(missing_ok=True)
        running.touch()
        with working_on(subject.id, subject.scan):
            info = _STAGE_FUNCTIONS[stage](options, subject, folder)
        digest = _write_stamp(folder, key, info)
    except SubjectError as exc:
        line = exc.line() if exc.subject is not None else f"subject {subject.id}: {exc.line()}"
        return Outcome(stage, subject.id, "failed", error=line, seconds=time.perf_counter() - t0,
                       worker=_worker_name())
    except (Exception, SystemExit) as exc:  # a bug, an unforeseen input, a missing module: this subject
        # fails, the others go on (a SystemExit would end the worker, and Dask would retry elsewhere)
        path = write_crash_log(f"realy-build run ({stage})", exc)
        what = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
        return Outcome(stage, subject.id, "failed", error=f"subject {subject.id}: {subject.scan}: {stage}: unexpected "
                       f"failure ({what})" + (f"; the traceback is in {path}" if path else ""),
                       seconds=time.perf_counter() - t0, worker=_worker_name())
    finally:
        running.unlink(missing_ok=True)
    worker_state().tasks += 1
    return Outcome(stage, subject.id, "ran", digest, info=info, seconds=time.perf_counter() - t0,
                   worker=_worker_name())


def check_scan_pieces(mesh, path, subject: str) -> None:
    """A scan must be one head: a second connected piece of comparable size (a tenth of the
    largest's triangles or more) is refused; small debris is left to the stages."""
    from .core.geometry import connected_components

    if mesh.n_faces == 0:
        return
    _, labels = connected_components(mesh.faces, mesh.n_vertices)
    sizes = np.sort(np.bincount(labels[mesh.faces[:, 0]]))[::-1]
    if sizes.size > 1 and sizes[1] >= SECOND_PIECE_FRACTION * sizes[0]:
        big = int((sizes >= SECOND_PIECE_FRACTION * sizes[0]).sum())
        raise InputError(f"the scan has {big} large connected pieces ({', '.join(map(str, sizes[:4]))}"
                         f"{' ...' if big > 4 else ''} triangles): one head per scan is expected; crop it", path,
                         subject)


def _align(options: PipelineOptions, subject: Subject, folder: Path) -> dict:
    from .align import AlignSettings, align_scan, check_init_landmarks, write_outputs
    from .core.guard import check_input_file
    from .core.keypoints import read_ljson, read_points
    from .core.mesh import read_mesh

    state = worker_state()
    inputs, _ = state.template(options)
    settings = AlignSettings(detector=options.detector, shaded=options.shaded, resolution=options.resolution,
                             scan_mm_per_unit=subject.scan_mm_per_unit)
    scan_path = Path(subject.scan)
    check_input_file(scan_path, "scan", subject.id)
    scan = read_mesh(scan_path, subject.id)
    check_scan_pieces(scan, scan_path, subject.id)
    init = None
    if subject.landmarks is not None:
        p = check_input_file(subject.landmarks, "scan landmarks (--scan-landmarks)", subject.id)
        init = read_ljson(p, subject.id) if p.suffix.lower() == ".ljson" else read_points(p, subject.id)
        init = check_init_landmarks(init, inputs.template, p, subject.id)
    result = align_scan(scan, scan_path, inputs.template, settings, init, detector=state.detector(options.detector),
                        subject=subject.id)
    doc = write_outputs(result, scan, scan_path, inputs.template, folder, settings, subject.id)
    last = doc["iterations"][-1]
    return {"median_residual_mm": last["median_residual_mm"], "inliers": last["inliers"],
            "landmarks": int(result.targets.use.sum()), "iterations": len(doc["iterations"]),
            "mm_per_unit": doc["mm_per_unit"], "scale": doc["scale"], "start": doc["start"]["kind"]}


@dataclass
class WrapInputs:
    """What the wrap of one subject starts from: the aligned scan, its alignment, and the landmarks
    with the template points they pull (:func:`wrap_inputs`)."""

    scan: object  # the aligned scan (Mesh)
    alignment: dict  # alignment.json
    sources: np.ndarray  # template points, one per used landmark
    landmarks: np.ndarray  # the scan's landmarks (aligned frame)
    use: np.ndarray  # which of the detector's points are used
    dropped: int  # landmarks the alignment's fit rejected
    n_targets: int  # the detector's points that could be used (its silhouette points are not)
    options: object  # WrapOptions


def wrap_inputs(options: PipelineOptions, subject_id: str) -> WrapInputs:
    """The wrap's inputs for ``subject_id`` from its alignment, with the run's wrap settings."""
    from .align import AlignSettings, template_targets
    from .core.mesh import read_mesh
    from .core.nicp import NicpStage
    from .wrap import START_STAGES, WrapOptions

    state = worker_state()
    inputs, _ = state.template(options)
    adir = stage_dir(options, subject_id, "align")
    doc = json.loads((adir / "alignment.json").read_text(encoding="utf-8"))
    scan = read_mesh(adir / "aligned.obj", subject_id)
    settings = AlignSettings(detector=options.detector, shaded=options.shaded, resolution=options.resolution)
    detector = state.detector(options.detector)
    targets = template_targets(inputs.template, detector, settings, None, None, lambda m: None)
    landmarks = np.asarray(doc["landmarks_3d_aligned"], dtype=np.float64)
    use = np.asarray(doc["landmark_used"], dtype=bool) & targets.use
    dropped = int(targets.use.sum() - use.sum())
    if options.shaded:  # a shaded render has no eyebrows: the detector guesses them (template_keypoints)
        use[list(detector.brows)] = False
    stages = tuple(NicpStage(**{**asdict(s), "landmark_weight": WRAP_LANDMARK_WEIGHT}) for s in START_STAGES)
    wopts = WrapOptions(mm_per_unit=float(doc["mm_per_unit"]), prewarp_smoothing=WRAP_PREWARP_SMOOTHING,
                        stages=stages, prior_landmark_sd_mm=None if options.shaded else TEXTURED_LANDMARK_SD_MM)
    return WrapInputs(scan, doc, targets.points[use], landmarks[use], use, dropped, int(targets.use.sum()), wopts)


def evaluated_keypoints() -> tuple[int, ...]:
    """The keypoints REALY's evaluation uses (gICP's and every region's rICP set): the ones a
    builder is asked to check."""
    from realy_eval.protocol import RICP_KEYPOINTS, SEVEN_KEYPOINTS

    return tuple(sorted(set(SEVEN_KEYPOINTS).union(*RICP_KEYPOINTS.values())))


def _wrap(options: PipelineOptions, subject: Subject, folder: Path) -> dict:
    from realy_eval.protocol import available_keypoints

    from . import provenance
    from .core.fileio import write_text_atomic
    from .wrap import keypoint_uncertainty, plot_wrap_heatmap, wrap, write_wrap_outputs

    state = worker_state()
    inputs, facial = state.template(options)
    w = wrap_inputs(options, subject.id)
    warnings = []
    adir = stage_dir(options, subject, "align")
    result = wrap(w.scan, inputs.mesh, None, w.sources, w.landmarks, facial, w.options, subject=subject.id,
                  landmarks_path=adir / "alignment.json", warn=warnings.append, prior=state.prior(options),
                  template_mm_per_unit=inputs.mm_per_unit, masks=inputs.masks)
    result.report["template"] = inputs.name
    result.report["landmarks"] = {"source": "the alignment's detected landmarks (alignment.json)",
                                  "used": int(w.use.sum()), "dropped_by_alignment": w.dropped}
    write_wrap_outputs(result, folder)
    unc = keypoint_uncertainty(result, inputs.mesh, inputs.keypoint_def, w.options.mm_per_unit,
                               candidates=available_keypoints(evaluated_keypoints(), len(inputs.keypoint_def)))
    if unc is not None:
        write_text_atomic(folder / UNCERTAINTY_FILE, json.dumps({"subject": subject.id, **unc.to_json(),
                                                                 "made_by": provenance()}, indent=1) + "\n")
    keypoints = inputs.keypoint_def.evaluate(result.retopo.vertices, result.retopo.faces)
    plot_wrap_heatmap(w.scan, result.retopo, facial, keypoints, w.options.mm_per_unit, folder / "wrap_heatmap.png",
                      title=f"subject {subject.id}: ")
    r = result.report
    # landmarks the wrap could not use: rejected by the alignment's fit, or dropped by the wrap (on the
    # edge of a hole or of the scan, too far from it)
    n_wrap = int(r["landmark_error_mm"].get("n", w.use.sum()))
    return {"wrap_error_mm": r["wrap_error_mm"], "median_mm": r["median_mm"], "p95_mm": r["p95_mm"],
            "landmark_error_mm": r["landmark_error_mm"]["mean"], "flagged": bool(r["flagged"]),
            "landmarks": w.n_targets, "landmarks_used": n_wrap,
            "landmarks_dropped": w.n_targets - n_wrap, "warnings": warnings[:5],
            "keypoint_uncertainty_mm": None if unc is None else np.round(unc.uncertainty_mm, 4).tolist(),
            "check_keypoints": None if unc is None else [int(k) for k in unc.check]}


def _masks(options: PipelineOptions, subject: Subject, folder: Path) -> dict:
    from .core.errors import InputError
    from .core.guard import check_input_file
    from .core.keypoints import read_points
    from .core.mesh import read_mesh
    from .masks import partial_line, transfer, write_subject
    from .pipeline_report import plot_scan_regions

    inputs, _ = worker_state().template(options)
    adir = stage_dir(options, subject, "align")
    scan = read_mesh(adir / "aligned.obj", subject.id)
    retopo = read_mesh(stage_dir(options, subject, "wrap") / "retopo.obj", subject.id)
    mm = float(json.loads((adir / "alignment.json").read_text(encoding="utf-8"))["mm_per_unit"])
    result = transfer(scan, retopo, inputs.masks, inputs.keypoint_def.evaluate(retopo.vertices, retopo.faces),
                      subject.id, mm)
    partial = partial_line(result.coverage)
    if partial and not options.allow_partial:
        raise InputError(f"{partial}: REALY compares whole regions; build it anyway with --allow-partial (the "
                         "benchmark and realy-eval then name the regions it covers only in part)", subject.scan,
                         subject.id)
    source = "S_L (the wrap), by closest point on the scan"
    refined = refined_keypoints_path(options, subject.id)
    if refined.is_file():
        check_input_file(refined, "refined keypoints", subject.id)
        points = read_points(refined, subject.id)
        if points.shape != result.keypoints.shape or not np.isfinite(points).all():
            raise InputError(f"refined keypoints: {points.shape[0]} finite rows of x y z expected "
                             f"{result.keypoints.shape[0]}", refined, subject.id)
        result.keypoints = points
        source = f"refined by hand: {REFINED_DIR}/{subject.id}.obj in the benchmark (sha256 {file_digest(refined)})"
    write_subject(folder, subject.id, scan, result, keypoint_source=source)
    plot_scan_regions(scan.vertices, scan.faces, result.region_faces, result.keypoints, folder / "regions.png")
    return {"region_vertices": {r: int(v.size) for r, v in result.region_vertices.items()},
            "coverage": {r: round(c, 4) for r, c in result.coverage.items()}, "partial": partial or None,
            "refined": refined.is_file()}


def _render(options: PipelineOptions, subject: Subject, folder: Path) -> dict:
    from .render_config import load_config
    from .rendering.views import render_subject

    cfg = load_config(options.render_config, list(options.render_overrides))
    manifest = render_subject(stage_dir(options, subject, "align") / "aligned.obj", folder, cfg, options.seed,
                              subject=subject.id, quiet=True)
    return {"views": [v["name"] for v in manifest["views"]], "render_seconds": manifest["seconds"]}


_STAGE_FUNCTIONS = {"align": _align, "wrap": _wrap, "masks": _masks, "render": _render}


# ---------------------------------------------------------------------------- the benchmark


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _copy_tree(src: Path, dst: Path, bench: Path | None = None) -> None:
    """``src`` into the new folder ``dst`` (hard links where possible); hidden files and stamps are
    left out. With ``bench``, JSON files are rewritten for the benchmark: without their
    ``seconds`` entries (run times) and with paths inside ``bench`` made relative to it, so that
    two builds of a scan give identical files wherever they are."""
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        if p.name.startswith(".") or p.name == STAMP:
            continue
        if p.is_dir():
            _copy_tree(p, dst / p.name, bench)
        elif bench is not None and p.suffix == ".json":
            doc = _for_benchmark(json.loads(p.read_text(encoding="utf-8")), str(bench) + os.sep)
            (dst / p.name).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        else:
            _link_or_copy(p, dst / p.name)


def _for_benchmark(doc, prefix: str):
    if isinstance(doc, dict):
        return {k: _for_benchmark(v, prefix) for k, v in doc.items() if k != "seconds"}
    if isinstance(doc, list):
        return [_for_benchmark(v, prefix) for v in doc]
    if isinstance(doc, str) and doc.startswith(prefix):
        return doc[len(prefix):]
    return doc


PUBLISH_OWNER = "realy-build run"


def unpublish(bench: Path, sid: str) -> None:
    """Take a subject out of the benchmark: its keypoint file first (a subject is in the benchmark
    when its keypoint file is), then its region and image folders."""
    from .core.layout import IMAGE_DIR, KEYPOINT_DIR, REGION_DIR

    (bench / KEYPOINT_DIR / f"{sid}.obj").unlink(missing_ok=True)
    for folder in (bench / REGION_DIR / sid, bench / IMAGE_DIR / sid):
        if folder.is_dir() and not folder.is_symlink():
            shutil.rmtree(folder)


def publish(options: PipelineOptions, sid: str, stages: tuple[str, ...]) -> None:
    """Put subject ``sid`` into the benchmark from its stage folders: ``REALY_image/<id>/`` (the
    render), ``REALY_scan_region/<id>/`` (masks), and last ``REALY_HIFI3D_keypoints/<id>.obj``.
    Each folder is staged and renamed; the keypoint file, written last and atomically, is what
    makes the subject part of the benchmark (:func:`unpublish` removes it first)."""
    from .core.fileio import atomic_path, staged_dir
    from .core.layout import IMAGE_DIR, KEYPOINT_DIR, REGION_DIR

    bench = Path(options.bench)
    (bench / KEYPOINT_DIR / f"{sid}.obj").unlink(missing_ok=True)
    if "render" in stages:
        with staged_dir(bench / IMAGE_DIR / sid, owner=PUBLISH_OWNER) as tmp:
            _copy_tree(stage_dir(options, sid, "render"), tmp, bench=bench.resolve())
    if "masks" in stages:
        mdir = stage_dir(options, sid, "masks")
        with staged_dir(bench / REGION_DIR / sid, owner=PUBLISH_OWNER) as tmp:
            _copy_tree(mdir / REGION_DIR / sid, tmp)
        with atomic_path(bench / KEYPOINT_DIR / f"{sid}.obj") as tmp:
            shutil.copyfile(mdir / KEYPOINT_DIR / f"{sid}.obj", tmp)
