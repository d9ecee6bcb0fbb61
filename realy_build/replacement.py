"""The paper's region-replacement experiment (REALY Sec. 6, Tables 3 and 4) on synthetic subjects.

A prediction is built from subject A's retopologized mesh S_L with one region replaced by the same
region of subject B, so the true correspondences between prediction and scan are known exactly
(the prediction shares S_L's topology; every synthetic scan vertex carries its S_L triangle and
barycentric weights). Evaluating it against A's scan measures, for gICP, rICP and bICP:

* alignment error: mean distance of the aligned prediction's vertices to A's S_L vertices with
  the same index, over each region's template vertices;
* correspondence error: mean distance between the point each scan vertex is matched to on the
  aligned prediction and its true corresponding point (same triangle, same weights);
* the region errors themselves (gICP / rICP: scan -> prediction point-to-surface distance; bICP:
  the REALY error).

All in mm. A good evaluation reports the replaced region's error as the largest.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from realy_build.core.geometry import SurfaceQuery
from realy_build.core.layout import GROUND_TRUTH_DIR, KEYPOINT_DIR, METRICAL_SCALE_FILE, REGION_DIR
from realy_build.core.scales import MetricalScales, read_scales
from realy_eval.pipeline import Topology, evaluate_subject, load_ground_truth
from realy_eval.protocol import REGIONS, Protocol

METHODS = ("gICP", "rICP", "bICP")


@dataclass
class ReplacementRow:
    """One prediction (subject A with ``replaced`` from subject B) and what each method measured."""

    subject: str
    replaced: str
    errors_mm: dict[str, dict[str, float]]  # method -> region -> error
    alignment_mm: dict[str, dict[str, float]]  # method -> region -> alignment error
    correspondence_mm: dict[str, dict[str, float]]  # method -> region -> correspondence error

    def mean(self, table: str, method: str) -> float:
        return float(np.mean([getattr(self, table)[method][r] for r in REGIONS]))


def _true_points(vertices: np.ndarray, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    return np.einsum("qc,qcd->qd", bary, vertices[faces[tri]])


def evaluate_replacement(prediction_vertices: np.ndarray, retopo_vertices: np.ndarray, topology: Topology,
                         region_vertices: dict[str, np.ndarray], region_truth: dict[str, dict[str, np.ndarray]],
                         bench_root: Path, subject_id: int, protocol: Protocol, replaced: str,
                         scales: MetricalScales) -> ReplacementRow:
    """Evaluate one region-swapped prediction and measure alignment and correspondence errors.

    ``region_vertices[r]``: template vertex indices of region r; ``region_truth[r]``: the scan
    region's vertices as written (``points``) with their S_L triangle (``tri``) and weights (``bary``).
    """
    gt = load_ground_truth(subject_id, bench_root / KEYPOINT_DIR, bench_root / REGION_DIR,
                           scales, protocol, scale_path=scales.path)
    res = evaluate_subject(prediction_vertices, topology, gt, protocol)
    faces = topology.mesh.faces
    errors = {m: {} for m in METHODS}
    align = {m: {} for m in METHODS}
    corr = {m: {} for m in METHODS}
    Vg = res.gicp_transform.apply(prediction_vertices)
    qg = SurfaceQuery(Vg, faces)
    for r in REGIONS:
        rr = res.regions[r]
        region = gt.regions[r]
        # the evaluation may merge or reorder region vertices: find each one's written twin
        truth = region_truth[r]
        d, idx = cKDTree(truth["points"]).query(region.vertices)
        assert d.max() < 1e-5, "scan region vertices do not match the ground truth"
        tri, bary = truth["tri"][idx], truth["bary"][idx]
        Vr = rr.ricp_transform.apply(Vg)
        s = gt.mm_per_unit
        tv = region_vertices[r]
        align["gICP"][r] = float(np.linalg.norm(Vg[tv] - retopo_vertices[tv], axis=1).mean() * s)
        align["rICP"][r] = align["bICP"][r] = float(np.linalg.norm(Vr[tv] - retopo_vertices[tv], axis=1).mean() * s)
        cg = qg.closest(region.vertices)
        cr = SurfaceQuery(Vr, faces).closest(region.vertices)
        corr["gICP"][r] = float(np.linalg.norm(cg.points - _true_points(Vg, faces, tri, bary), axis=1).mean() * s)
        true_r = _true_points(Vr, faces, tri, bary)
        corr["rICP"][r] = float(np.linalg.norm(cr.points - true_r, axis=1).mean() * s)
        corr["bICP"][r] = float(np.linalg.norm(rr.correspondences - true_r, axis=1).mean() * s)
        errors["gICP"][r] = float(cg.distances.mean() * s)
        errors["rICP"][r] = float(cr.distances.mean() * s)
        errors["bICP"][r] = rr.error_mm
    return ReplacementRow(str(subject_id), replaced, errors, align, corr)


def format_table(rows: list[ReplacementRow]) -> str:
    """Markdown: per replaced region, the bICP error of every region, then the mean alignment and
    correspondence errors of each method (averaged over subjects and the four regions)."""
    out = ["| replaced | " + " | ".join(f"bICP {r}" for r in REGIONS)
           + " | align gICP | align rICP | corr gICP | corr rICP | corr bICP |",
           "|---" * (len(REGIONS) + 6) + "|"]
    for replaced in REGIONS:
        sel = [row for row in rows if row.replaced == replaced]
        if not sel:
            continue
        cells = [f"{np.mean([row.errors_mm['bICP'][r] for row in sel]):.3f}" for r in REGIONS]
        cells += [f"{np.mean([row.mean('alignment_mm', m) for row in sel]):.3f}" for m in ("gICP", "rICP")]
        cells += [f"{np.mean([row.mean('correspondence_mm', m) for row in sel]):.3f}" for m in METHODS]
        out.append(f"| {replaced} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def run_experiment(bench_root: str | Path, topology: Topology, masks, protocol: Protocol,
                   subjects: list[str] | None = None, regions: tuple[str, ...] = REGIONS,
                   seed: int = 0, align_swapped: bool = False) -> list[ReplacementRow]:
    """For every subject A (and B = the next subject) and every region, swap and evaluate.

    ``bench_root`` is a synthetic benchmark written by ``realy-build synth`` in ``topology``;
    each swapped prediction is moved by a random similarity first, as real predictions are.
    ``align_swapped`` fits B's region rigidly onto A's before the swap (shape change only); by
    default B's region keeps its place, as when one subject's S_L vertices replace another's in
    the common template frame.
    """
    from realy_build.core.obj import read_obj
    from realy_build.core.transforms import Similarity, random_rotation
    from realy_build.synth import make_region_swap_prediction, read_subject_truth

    bench_root = Path(bench_root)
    scales = read_scales(bench_root / METRICAL_SCALE_FILE)  # line-indexed: line k is subject k
    if subjects is None:
        subjects = sorted((p.name for p in (bench_root / GROUND_TRUTH_DIR).iterdir() if p.is_dir()), key=int)
    truths = {s: read_subject_truth(bench_root, s) for s in subjects}
    rng = np.random.default_rng(seed)
    rows = []
    for k, a in enumerate(subjects):
        b = subjects[(k + 1) % len(subjects)]
        ta = truths[a]
        region_truth = {}
        for r in REGIONS:
            pts = read_obj(bench_root / REGION_DIR / a / f"{r}.obj").vertices
            region_truth[r] = {"points": pts, "tri": ta["arrays"][f"{r}_tri"], "bary": ta["arrays"][f"{r}_bary"]}
        for replaced in regions:
            pred = make_region_swap_prediction(ta["retopo"], truths[b]["retopo"], masks, replaced,
                                               align=align_swapped)
            move = Similarity(float(rng.uniform(0.8, 1.25)), random_rotation(rng), rng.normal(0, 20, 3))
            rows.append(evaluate_replacement(move.apply(pred.vertices), ta["retopo"].vertices, topology,
                                             {r: np.asarray(masks.regions[r]) for r in REGIONS}, region_truth,
                                             bench_root, int(a), protocol, replaced, scales))
    return rows
