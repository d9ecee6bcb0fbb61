"""The region-aware, bidirectional evaluation of one prediction (paper Sec. 6).

1. gICP: a similarity from 7 keypoints brings the prediction S_P to the scan's frame; global
   point-to-surface errors are measured in both directions.
2. rICP (Algorithm 1), per region: rigid ICP of S_P onto the scan region R_H, with the region's
   keypoints as extra, heavily weighted correspondences.
3. bICP (Algorithm 2), per region: non-rigid ICP deforms R_H onto the aligned S_P*; the deformed
   R_H* induces the correspondences; the error is the mean distance between each scan vertex and
   its corresponding point on S_P*, in mm via the subject's metrical scale.
"""

from __future__ import annotations

import json
import numbers
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from realy_build.core import guard
from realy_build.core.console import working_on
from realy_build.core.errors import InputError
from realy_build.core.geometry import (
    SurfaceQuery,
    TrimeshSurfaceQuery,
    barycentric_weights,
    boundary_vertices,
    nearest_vertex,
)
from realy_build.core.keypoints import N_IBUG, N_REALY, BarycentricKeypoints, read_keypoint_definition
from realy_build.core.mesh import Mesh
from realy_build.core.nicp import PointTarget, SurfaceTarget, nicp
from realy_build.core.obj import read_obj, read_vertex_rows
from realy_build.core.scales import MetricalScales
from realy_build.core.sparse_solve import ReusingSolver, SpsolveSolver
from realy_build.core.transforms import Similarity, realy_similarity, umeyama

from .protocol import REGIONS, RICP_KEYPOINT_DIVISOR, RICP_KEYPOINTS, SEVEN_KEYPOINTS, Protocol, available_keypoints

# ------------------------------------------------------------------------------------- inputs


@dataclass
class Topology:
    """A prediction topology: its template mesh (faces) and its keypoint definition."""

    name: str
    mesh: Mesh
    keypoints: BarycentricKeypoints
    mask_faces: np.ndarray | None = None  # faces kept for bICP (REALY's --template_mask)

    @property
    def n_keypoints(self) -> int:
        return len(self.keypoints)


def resolve_topology_paths(name_or_path: str, template_dir: str | Path = "./data") -> tuple[Path, Path]:
    """``HIFI3D`` -> ``<template_dir>/HIFI3D.obj`` + ``.txt``; a path to an OBJ -> it and the TXT beside it.

    Both must be regular files (a folder, a FIFO or a broken link is named as such); nothing is read."""
    p = Path(name_or_path)
    if p.suffix.lower() == ".obj":
        obj = p
    else:
        obj = Path(template_dir) / f"{name_or_path}.obj"
    txt = obj.with_suffix(".txt")
    if not os.path.lexists(obj):
        raise InputError(f"unknown topology {name_or_path!r}: no {obj.name} in {obj.parent} "
                         "(give --template_dir, or a path to the topology's OBJ with its .txt beside it)", obj)
    guard.check_input_file(obj, f"the mesh of topology {name_or_path!r}")
    if not os.path.lexists(txt):
        raise InputError(f"topology {name_or_path!r} has no keypoint file {txt.name} beside its OBJ", txt)
    guard.check_input_file(txt, f"the keypoint file of topology {name_or_path!r}")
    return obj, txt


def read_template_mask(path: str | Path, n_vertices: int) -> np.ndarray:
    """REALY's ``--template_mask``: one 0 or 1 per template vertex (comma or white-space separated)."""
    data = guard.read_input_bytes(path, "template mask")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"template mask is not text (byte {exc.start} is not UTF-8)", path) from None
    try:
        values = np.array(text.replace(",", " ").split(), dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"cannot parse the template mask as 0/1 values ({exc})", path) from None
    if values.size != n_vertices:
        raise InputError(f"template mask has {values.size} values but the topology has {n_vertices} vertices", path)
    bad = ~np.isin(values, (0.0, 1.0))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"template mask value {k + 1} is {values[k]:g}; every value must be 0 or 1", path)
    return values.astype(np.int64)


def load_topology(name_or_path: str, template_dir: str | Path = "./data",
                  template_mask: str | Path | None = None) -> Topology:
    obj, txt = resolve_topology_paths(name_or_path, template_dir)
    mesh = read_obj(obj)
    kp = read_keypoint_definition(txt, mesh.faces)
    kp.check_topology(mesh.n_faces, txt)
    if len(kp) not in (68, N_REALY):
        raise InputError(f"wrong keypoint count: {len(kp)} (expected 68 or 85)", txt)
    mask_faces = None
    if template_mask is not None:
        vmask = read_template_mask(template_mask, mesh.n_vertices)
        mask_faces = (vmask[mesh.faces] == 1).all(axis=1)
        if not mask_faces.any():
            raise InputError("template mask keeps no triangle (no face has all three vertices 1)", template_mask)
    return Topology(name=Path(name_or_path).stem if obj == Path(name_or_path) else str(name_or_path),
                    mesh=mesh, keypoints=kp, mask_faces=mask_faces)


@dataclass
class GroundTruth:
    subject_id: int
    keypoints: np.ndarray  # (85, 3) scan units; (68, 3) for a benchmark built on a 68-keypoint template
    regions: dict[str, Mesh]  # or a RegionFiles: each region read when it is first used
    mm_per_unit: float  # mm per scan unit


class RegionFiles(dict):
    """A subject's scan regions, each read (and prepared for the protocol) when first used, so that
    the processes evaluating them read them in parallel. Every file was checked to exist first."""

    def __init__(self, paths: dict[str, Path], protocol: Protocol, subject: str):
        super().__init__()
        self.paths, self.protocol, self.subject = paths, protocol, subject

    def __missing__(self, name: str) -> Mesh:
        mesh = read_region(self.paths[name], self.protocol, self.subject)
        self[name] = mesh
        return mesh

    def __reduce__(self):  # sent without the regions read so far
        return (RegionFiles, (self.paths, self.protocol, self.subject))


def read_region(path: Path, protocol: Protocol, subject: str) -> Mesh:
    with working_on(subject, path):
        return _prepare_region(read_obj(path, subject, allow_degenerate=False), protocol, path, subject)


def _as_float32(v: np.ndarray) -> np.ndarray:
    return v.astype(np.float32).astype(np.float64)


def _prepare_region(mesh: Mesh, protocol: Protocol, path, subject) -> Mesh:
    v = _as_float32(mesh.vertices) if protocol.emulate_float32 else mesh.vertices
    f = mesh.faces
    if protocol.merge_duplicate_scan_vertices:
        import trimesh  # the REALY code loads scan regions with trimesh(process=True)

        tm = trimesh.Trimesh(vertices=v, faces=f, process=True)
        v, f = np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64)
    used = np.unique(f)
    if used.size != v.shape[0]:  # unreferenced vertices have no stiffness: drop them
        remap = np.full(v.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        v, f = v[used], remap[f]
    if f.shape[0] == 0:
        raise InputError("empty region (no faces)", path, subject)
    return Mesh(v, f, path=str(path))


def subject_scale(mm_per_unit, subject_id: int, subject: str | None = None,
                  scale_path: str | Path | None = None) -> float:
    """A subject's mm per scan unit from ``mm_per_unit``: the benchmark's
    :class:`~realy_build.core.scales.MetricalScales` (line ``subject_id``), the subject's own number,
    or a sequence of per-subject numbers (index ``subject_id - 1``); a one-line error otherwise."""
    if isinstance(mm_per_unit, MetricalScales):
        return mm_per_unit.of(subject_id, subject)
    if isinstance(mm_per_unit, numbers.Real) and not isinstance(mm_per_unit, bool):
        scale = float(mm_per_unit)
    else:
        values = np.asarray(mm_per_unit, dtype=np.float64).reshape(-1)
        if not 1 <= subject_id <= values.size:
            raise InputError(f"no metrical scale for subject {subject_id} (the file has {values.size} values)",
                             scale_path, subject)
        scale = float(values[subject_id - 1])
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"metrical scale of subject {subject_id} is {scale} (must be a positive number of mm "
                         "per scan unit)", scale_path, subject)
    return scale


def load_ground_truth(subject_id: int, keypoints_root: str | Path, region_root: str | Path,
                      mm_per_unit, protocol: Protocol, subject: str | None = None,
                      scale_path: str | Path | None = None, lazy: bool = False) -> GroundTruth:
    """Subject ``subject_id``'s keypoints, scan regions and metrical scale (``mm_per_unit``: see
    :func:`subject_scale`). Every problem is an :class:`InputError` naming the subject and the file.
    ``lazy``: the region files are checked now and read when used (:class:`RegionFiles`)."""
    subject = subject or str(subject_id)
    scale = subject_scale(mm_per_unit, subject_id, subject, scale_path)
    kp_path = Path(keypoints_root) / f"{subject_id}.obj"
    guard.check_input_file(kp_path, "ground-truth keypoints", subject)
    with working_on(subject, kp_path):
        gt = read_obj_points(kp_path, subject)
    if gt.shape[0] not in (N_REALY, N_IBUG):
        raise InputError(f"wrong keypoint count: {gt.shape[0]} (expected {N_REALY}, or {N_IBUG} for a "
                         "68-keypoint benchmark)", kp_path, subject)
    if protocol.emulate_float32:
        gt = _as_float32(gt)
    paths = {}
    for name in REGIONS:
        paths[name] = Path(region_root) / str(subject_id) / f"{name}.obj"
        guard.check_input_file(paths[name], f"scan region {name}", subject)
    regions = RegionFiles(paths, protocol, subject)
    if not lazy:
        for name in REGIONS:
            regions[name]  # noqa: B018 - read now
    return GroundTruth(subject_id, gt, regions, scale)


def coverage_note(region_root: str | Path, subject_id: int) -> str:
    """The note on a subject built from a partial scan: ``partial scan: forehead 62 %, ... of the
    template's region covered`` from ``REALY_scan_region/<id>/transfer.json`` (written by
    ``realy-build masks`` and ``realy-build run``), or "" (a full scan, or a benchmark without that file)."""
    from realy_build.core.region_cut import partial_line

    path = Path(region_root) / str(subject_id) / "transfer.json"
    try:
        if not path.is_file() or path.stat().st_size > 1 << 20:
            return ""
        coverage = json.loads(path.read_text(encoding="utf-8")).get("coverage")
        if not isinstance(coverage, dict):
            return ""
        return partial_line({str(k): float(v) for k, v in coverage.items()})
    except (OSError, ValueError, TypeError, AttributeError):
        return ""


def read_obj_points(path: Path, subject: str | None) -> np.ndarray:
    """A REALY keypoint file's points (``v`` rows), all finite."""
    pts = read_vertex_rows(path, subject)
    if not np.isfinite(pts).all():
        raise InputError("keypoints contain NaN or infinite values", path, subject)
    return pts


# -------------------------------------------------------------------------------- the stages


@dataclass(frozen=True)
class Backend:
    """How the geometry is computed (not what): closest-point queries and the NICP linear solver."""

    name: str
    surface_query: type = SurfaceQuery
    solver: type = ReusingSolver


#: libigl AABB closest points; one factorisation reused as CG preconditioner across NICP steps.
FAST = Backend("fast", SurfaceQuery, ReusingSolver)
#: What the REALY code does: trimesh closest points and a fresh sparse solve every step
#: (``spsolve`` here; the REALY code uses CHOLMOD). For benchmarks only.
BASELINE = Backend("baseline", TrimeshSurfaceQuery, SpsolveSolver)


def solve_similarity(protocol: Protocol, src, dst, weights=None, with_scale=True) -> Similarity:
    if protocol.similarity == "realy":
        return realy_similarity(src, dst, weights, with_scale=with_scale)
    return umeyama(src, dst, weights, with_scale=with_scale)


def gicp(pred_keypoints: np.ndarray, gt_keypoints: np.ndarray, protocol: Protocol) -> Similarity:
    """Global similarity from the 7 keypoints (eye corners, nose bottom, mouth corners)."""
    idx = list(SEVEN_KEYPOINTS)
    return solve_similarity(protocol, pred_keypoints[idx], gt_keypoints[idx], with_scale=True)


@dataclass
class RigidFit:
    transform: Similarity  # maps the gICP-aligned prediction onto the region
    iterations: int
    residual: float  # final weighted mean squared residual
    initial_distances: np.ndarray  # region vertex -> prediction distances before the first step


def ricp(pred_query: SurfaceQuery, region_points: np.ndarray, pred_keypoints: np.ndarray, gt_keypoints: np.ndarray,
         keypoint_weight: float, protocol: Protocol) -> RigidFit:
    """rICP (Algorithm 1): rigid ICP of the prediction onto one scan region.

    Correspondences: every region vertex and its closest point on the prediction, plus the
    region's keypoint pairs weighted ``keypoint_weight`` each. The prediction's AABB tree is built
    once; each query maps the region points back by the current transform instead.
    """
    T = Similarity.identity()
    err_prev = 0.0
    it = 0
    n = region_points.shape[0]
    weights = np.concatenate([np.ones(n), np.full(len(pred_keypoints), float(keypoint_weight))])
    dst = np.vstack([region_points, gt_keypoints])
    initial = None
    while True:
        back = T.inverse().apply(region_points)
        closest = pred_query.closest(back)
        if initial is None:
            initial = closest.distances
        cp = T.apply(closest.points)
        src = np.vstack([cp, T.apply(pred_keypoints)])
        S = solve_similarity(protocol, src, dst, weights, with_scale=False)
        moved = S.apply(src)
        if protocol.emulate_float32:
            moved = moved.astype(np.float32)
        err = float((weights * ((moved - dst) ** 2).sum(axis=1)).sum() / weights.sum())
        if abs(err - err_prev) < protocol.ricp_tolerance or it >= protocol.ricp_max_iterations:
            if protocol.ricp_apply_last_step:
                T = S.compose(T)
            break
        it += 1
        err_prev = err
        T = S.compose(T)
    return RigidFit(T, it, err, initial)


@dataclass
class RegionResult:
    error_mm: float
    vertex_error_mm: np.ndarray
    ricp_iterations: int
    nicp_steps: int
    gicp_h2p_mm: float  # e(T_h->p): scan region -> prediction, after gICP
    gicp_p2h_mm: float  # e(T_p->h): prediction -> scan region, after gICP
    ricp_h2p_mm: float
    ricp_p2h_mm: float
    ricp_transform: Similarity
    deformed_region: np.ndarray
    correspondences: np.ndarray  # points on the aligned prediction matched to each region vertex
    scan_region: Mesh | None = None  # the scan region as evaluated (read where the region ran)


@dataclass
class SubjectResult:
    subject: str
    subject_id: int
    gicp_transform: Similarity
    regions: dict[str, RegionResult] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def errors_mm(self) -> dict[str, float]:
        return {r: self.regions[r].error_mm for r in REGIONS}


#: prediction vertices farther than this from a region's bounding box are not matched to it (p2h)
P2H_MARGIN_MM = 25.0


def _p2h(pred_vertices: np.ndarray, region: Mesh, region_query: SurfaceQuery, region_boundary: np.ndarray,
         margin: float) -> float:
    """Mean point-to-surface distance prediction -> scan region, over the region's footprint.

    Only prediction vertices whose closest point on the region lies inside it (not on its border)
    count, so the rest of the head does not count against a region; vertices farther than
    ``margin`` from the region's bounding box are skipped before the query (they are off the
    footprint in any realistic case, and skipping them saves most of the work).
    """
    lo, hi = region.vertices.min(axis=0) - margin, region.vertices.max(axis=0) + margin
    near = np.all((pred_vertices >= lo) & (pred_vertices <= hi), axis=1)
    if not near.any():
        return float("nan")
    cp = region_query.closest(pred_vertices[near])
    bary = barycentric_weights(cp.points, region.vertices[region.faces[cp.faces]])
    on_edge = (bary < 1e-9).any(axis=1) & region_boundary[region.faces[cp.faces]].any(axis=1)
    inside = ~on_edge
    return float(cp.distances[inside].mean()) if inside.any() else float("nan")


@dataclass
class _RegionTask:
    """What one region's rICP and bICP need (sent to a region process as it is)."""

    name: str
    regions: dict  # the subject's regions (a RegionFiles reads this one where the task runs)
    Vg: np.ndarray  # the gICP-aligned prediction
    faces: np.ndarray
    bicp_faces: np.ndarray
    kp_g: np.ndarray
    kp_gt: np.ndarray
    mm_per_unit: float
    protocol: Protocol
    backend: Backend


def _evaluate_region(task: _RegionTask, query_all: SurfaceQuery | None = None) -> RegionResult:
    """rICP and bICP of one region (Algorithms 1 and 2); ``query_all`` is the aligned prediction's
    tree when the caller has one."""
    protocol, backend, Vg = task.protocol, task.backend, task.Vg
    region = task.regions[task.name]
    name, kp_g, kp_gt, mm = task.name, task.kp_g, task.kp_gt, task.mm_per_unit
    n_kp = kp_gt.shape[0]
    if query_all is None:
        query_all = backend.surface_query(Vg, task.faces)
    rq = SurfaceQuery(region.vertices, region.faces)  # our addition (p2h errors): always libigl
    rb = boundary_vertices(region.faces, region.vertices.shape[0])
    margin = P2H_MARGIN_MM / mm
    g_p2h = _p2h(Vg, region, rq, rb, margin)

    # 2. rICP (its first query is the gICP scan -> prediction distance)
    ridx = available_keypoints(RICP_KEYPOINTS[name], n_kp)
    rate = region.vertices.shape[0] / max(len(ridx), 1) / RICP_KEYPOINT_DIVISOR[name]
    fit = ricp(query_all, region.vertices, kp_g[ridx], kp_gt[ridx], float(int(rate)), protocol)
    g_h2p = float(fit.initial_distances.mean())
    Vr = fit.transform.apply(Vg)
    if protocol.emulate_float32:
        Vr = _as_float32(Vr)
    kp_r = fit.transform.apply(kp_g)
    pred_query = backend.surface_query(Vr, task.bicp_faces)
    first = pred_query.closest(region.vertices)  # bICP's initial correspondences and the rICP h2p error
    r_h2p, r_p2h = float(first.distances.mean()), _p2h(Vr, region, rq, rb, margin)

    # 3. bICP
    stages, with_landmarks = protocol.stages_for(name)
    initial = first.points
    target = PointTarget(initial) if protocol.bicp_target == "points" else SurfaceTarget(Vr, task.bicp_faces)
    lmk_idx = lmk_tgt = None
    if with_landmarks:
        bidx = available_keypoints(protocol.bicp_keypoints[name], n_kp)
        lmk_idx, lmk_dist = (nearest_vertex(region.vertices, kp_gt[bidx]) if bidx
                             else (np.zeros(0, int), np.zeros(0)))
        lmk_tgt = kp_r[bidx]
        if protocol.bicp_landmark_max_mm is not None:  # a keypoint off the region would drag its border
            near = lmk_dist * mm <= protocol.bicp_landmark_max_mm
            lmk_idx, lmk_tgt = lmk_idx[near], lmk_tgt[near]
        if lmk_idx.size == 0:  # no usable landmark: the schedule without landmarks
            stages, with_landmarks, lmk_idx, lmk_tgt = list(protocol.stages_without_landmarks), False, None, None
    deformed = nicp(region.vertices, region.faces, target, stages, landmark_indices=lmk_idx,
                    landmark_targets=lmk_tgt, reject_factor=protocol.reject_factor,
                    reject_min_distance=protocol.reject_min_distance, solver=backend.solver(block=4))
    corr = pred_query.closest(deformed.vertices)
    vertex_err = np.linalg.norm(corr.points - region.vertices, axis=1) * mm
    return RegionResult(
        error_mm=float(vertex_err.mean()), vertex_error_mm=vertex_err, ricp_iterations=fit.iterations,
        nicp_steps=deformed.steps, gicp_h2p_mm=g_h2p * mm, gicp_p2h_mm=g_p2h * mm,
        ricp_h2p_mm=r_h2p * mm, ricp_p2h_mm=r_p2h * mm, ricp_transform=fit.transform,
        deformed_region=deformed.vertices, correspondences=corr.points, scan_region=region)


#: bytes of a scan region's OBJ per vertex (its "v" row and about two "f" rows), to rank unread regions
_OBJ_BYTES_PER_VERTEX = 80


def _region_vertices(task: _RegionTask) -> int:
    """The task's region's vertex count; estimated from its file's size when it is not read yet."""
    if task.name in task.regions.keys():
        return task.regions[task.name].vertices.shape[0]
    try:
        return os.stat(task.regions.paths[task.name]).st_size // _OBJ_BYTES_PER_VERTEX
    except OSError:  # gone since it was checked: the read reports it, in one line
        return 0


def _single_threaded(queries_too: bool = True):
    """One BLAS thread (the numbers then do not depend on the threads: BLAS kernels round by their
    partition) and, while several processes share the cores, single-threaded nearest-point queries
    (their answers are the same on any number of threads). Returns what ``_restore`` takes."""
    from threadpoolctl import threadpool_limits

    from realy_build.core import geometry

    limit = threadpool_limits(limits=1)
    return limit, geometry.set_query_threads(1 if queries_too else -1)


def _restore(saved) -> None:
    from realy_build.core import geometry

    limit, query_threads = saved
    limit.restore_original_limits()
    geometry.set_query_threads(query_threads)


def _init_region_process(parent_pid: int) -> None:
    from realy_build.core.console import die_with_parent

    global _REGION_LIMIT
    die_with_parent(parent_pid)  # a region process ends with the process it works for, even after SIGKILL
    _REGION_LIMIT = _single_threaded()


_REGION_LIMIT = None


class RegionPool:
    """Evaluates the regions of a subject in parallel (they are independent once gICP is done):
    the calling process takes the largest region, ``processes - 1`` forked processes the others.
    Close it (or use ``with``) to end them."""

    def __init__(self, processes: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.processes = max(2, int(processes))
        self._pool = ProcessPoolExecutor(max_workers=self.processes - 1,
                                         mp_context=multiprocessing.get_context("fork"),
                                         initializer=_init_region_process, initargs=(os.getpid(),))

    def evaluate(self, tasks: list[_RegionTask], query_all: SurfaceQuery | None = None) -> dict[str, RegionResult]:
        order = sorted(tasks, key=lambda t: -_region_vertices(t))  # largest first
        futures = {t.name: self._pool.submit(_evaluate_region, t) for t in order[1:]}
        results = {}
        try:
            results[order[0].name] = _evaluate_region(order[0], query_all)
            for t in reversed(order[1:]):  # a region no process has started yet: do it here
                if futures[t.name].cancel():
                    results[t.name] = _evaluate_region(t, query_all)
            for name, fut in futures.items():
                if name not in results:
                    results[name] = fut.result()
        except BaseException:
            for f in futures.values():
                f.cancel()
            raise
        return {t.name: results[t.name] for t in tasks}

    def close(self, kill: bool = False) -> None:
        if kill:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.kill()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> RegionPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close(kill=exc[0] is not None)


def evaluate_subject(pred_vertices: np.ndarray, topology: Topology, gt: GroundTruth, protocol: Protocol,
                     pred_keypoints: np.ndarray | None = None, subject: str | None = None,
                     regions: tuple[str, ...] = REGIONS, backend: Backend = FAST,
                     pool: RegionPool | None = None) -> SubjectResult:
    """Run gICP, rICP and bICP for one prediction against one subject's ground truth; with a
    :class:`RegionPool`, the regions run in its processes. The numbers are the same bit for bit
    either way: every region runs with one BLAS thread (which is also faster here)."""
    saved = _single_threaded(queries_too=pool is not None)
    try:
        return _evaluate_subject(pred_vertices, topology, gt, protocol, pred_keypoints, subject, regions, backend, pool)
    finally:
        _restore(saved)


def _evaluate_subject(pred_vertices, topology, gt, protocol, pred_keypoints, subject, regions, backend,
                      pool) -> SubjectResult:
    t0 = time.perf_counter()
    faces = topology.mesh.faces
    V = _as_float32(pred_vertices) if protocol.emulate_float32 else np.asarray(pred_vertices, dtype=np.float64)
    if pred_keypoints is None:
        kp_pred = topology.keypoints.evaluate(V, faces)
    else:
        kp_pred = np.asarray(pred_keypoints, dtype=np.float64)
        if protocol.emulate_float32:
            kp_pred = _as_float32(kp_pred)
    n_kp = min(kp_pred.shape[0], gt.keypoints.shape[0])  # 68-point sets use REALY's first 68 (iBUG)
    kp_pred = kp_pred[:n_kp]
    kp_gt = gt.keypoints[:n_kp]

    # 1. gICP
    G = gicp(kp_pred, kp_gt, protocol)
    Vg = G.apply(V)
    if protocol.emulate_float32:
        Vg = _as_float32(Vg)
    kp_g = G.apply(kp_pred)
    bicp_faces = faces if topology.mask_faces is None else faces[topology.mask_faces]
    result = SubjectResult(subject=subject or str(gt.subject_id), subject_id=gt.subject_id, gicp_transform=G)
    def regions_of(name: str) -> dict:  # what a task carries: its region if it is read, else the files
        if isinstance(gt.regions, RegionFiles) and name not in gt.regions.keys():
            return gt.regions  # read where the task runs
        return {name: gt.regions[name]}

    tasks = [_RegionTask(name, regions_of(name), Vg, faces, bicp_faces, kp_g, kp_gt, gt.mm_per_unit, protocol,
                         backend) for name in regions]
    query_all = backend.surface_query(Vg, faces)
    if pool is not None and len(tasks) > 1:
        result.regions.update(pool.evaluate(tasks, query_all))
        for name, rr in result.regions.items():  # the regions read by the other processes
            if rr.scan_region is not None and name not in gt.regions:
                gt.regions[name] = rr.scan_region
    else:
        for task in tasks:
            result.regions[task.name] = _evaluate_region(task, query_all)
    result.seconds = time.perf_counter() - t0
    return result
