"""Wrap the template onto an aligned scan: S_L, the scan in the template's topology.

The paper (supplementary, "Retopologizing the Aligned Scans"): the template's facial region is
deformed onto the aligned scan S_H by non-rigid ICP with a smoothness and a landmark term, then
spikes from noisy scan areas are removed by Laplacian editing. Here:

0. **Landmarks and pre-warp.** Scan landmarks within ``landmark_projection_mm`` of the scan are
   moved onto it (3D landmarks belong on the surface; the normal part of their noise would pull
   the template off it, and keypoints carried back to the scan by closest point would then
   disagree with S_L's); one that lands on the edge of a hole or of the scan is dropped (a keypoint
   pulled to a nostril's rim drags the nostril's cavity faces over the skin, and the mask transfer
   then cuts that skin away). The template is then warped by a smoothing thin-plate spline from its
   keypoints to the landmarks, and the spline's own keypoints, projected onto the scan, become the
   landmark targets (denoised landmarks). The distance term cannot see sliding along the surface,
   so this smooth landmark-driven placement is what fixes the template tangentially: on the
   synthetic subjects it halves the sliding with exact landmarks and lifts the mouth's mask
   transfer from IoU 0.93 to >= 0.95 (BENCHMARKS.md, "Wrapping").
1. **NICP** (:func:`realy_build.core.nicp.nicp`, Amberg's per-vertex affine form, the schedule
   :data:`WRAP_STAGES` as data) on a copy normalised to unit size, so the stiffness values do not
   depend on the scan's units. Only template vertices of the facial region get data terms; the
   rest of the head follows through the stiffness. A correspondence (template vertex -> closest
   point on the scan) is dropped when it is farther than ``reject_distance_mm``, when the normals
   disagree by more than ``reject_normal_deg``, or when the closest point lies on a scan triangle
   that touches the scan's boundary (holes and the scan's rim would otherwise pull the template
   over the edge). Template keypoints are pulled to the scan's landmarks, with a decaying weight.
2. **Tangential placement** (:mod:`realy_build.core.shape_prior`): the NICP result starts a fit
   of the whole template under a smooth deformation prior (a low-rank Gaussian process on its
   displacement), point-to-plane, landmarks left out unless ``prior_landmark_sd_mm`` is set. The
   distance term cannot see sliding, the landmarks are the detector's 1-1.5 mm noise; the prior
   decides where along the surface each vertex lies, for the whole face at once. On synthetic
   raw scans the scan keypoints go from 0.49 mm median (1.46 mm at the 95th percentile) to 0.05
   (0.34) mm (BENCHMARKS.md, "Keypoints on the scan"). Its posterior gives every keypoint an
   uncertainty (:attr:`WrapResult.fit`).
3. **Spike removal** (:func:`remove_spikes`): a vertex is a spike when its Laplacian coordinate
   (offset from the mean of its neighbours) differs from the template's by more than
   ``spike_threshold`` mean edge lengths; spikes and ``spike_rings`` rings around them are
   re-solved by Laplacian editing (their Laplacian coordinates set to the template's, every
   other vertex fixed). The report says how many vertices moved.
4. **Wrap error** (supplementary, "Quality of REALY"): distances from the scan's vertices in the
   facial region (those whose closest point on S_L lies on a facial-region face, two rings or
   more inside its border) to S_L, in mm.
   ``wrap_error_mm`` is their mean (the paper's benchmark: 0.047-0.108 mm, mean 0.070 mm; it
   rejects subjects above 0.2 mm); the report also gives the RMS, median and 95th percentile.
   Subjects above ``flag_threshold_mm`` are flagged.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from . import provenance
from .core.errors import InputError
from .core.figure import face_normals
from .core.geometry import SurfaceQuery, boundary_vertices, grow_rings, vertex_adjacency, vertex_normals
from .core.mesh import Mesh
from .core.nicp import NicpStage, nicp
from .core.shape_prior import DeformationPrior, FitOptions, PriorOptions, SurfaceFit, fit_surface
from .core.sparse_solve import solve_spd

# Stiffness from stiff to supple (Amberg et al.: alpha from large to small), for a mesh normalised to
# unit bounding-box diagonal, after the thin-plate pre-warp has placed the template by the landmarks.
# The landmark weight stays at 10 throughout: the distance term only pulls along the normal, so
# between landmarks the template may slide along the scan. Every stage takes its 5 steps (epsilon ~ 0:
# after the pre-warp a step changes X by less than Amberg's usual epsilon while the fit still
# improves; BENCHMARKS.md, "Wrapping", has the measurements).
WRAP_STAGES: tuple[NicpStage, ...] = tuple(
    NicpStage(stiffness=a, landmark_weight=10.0, epsilon=1e-9, max_steps=5) for a in (10.0, 5.0, 2.0, 1.0, 0.5))
#: The NICP that starts the shape-prior fit (the default): the stiff stages of WRAP_STAGES, three
#: steps each. The fit decides the placement along the surface and the detail stages the fine
#: surface, so a start within about a millimetre is all it needs (on 8 synthetic subjects the
#: keypoints come out the same as after all of WRAP_STAGES, in half the time).
START_STAGES: tuple[NicpStage, ...] = tuple(
    NicpStage(stiffness=a, landmark_weight=10.0, epsilon=1e-9, max_steps=3) for a in (10.0, 5.0, 2.0))


#: After the shape-prior fit, the detail it does not follow: NICP without landmarks from the fitted
#: template (BENCHMARKS.md "Keypoints on the scan": the real scan james's wrap error 0.21 -> 0.18 mm).
DETAIL_STAGES: tuple[NicpStage, ...] = tuple(NicpStage(stiffness=a, epsilon=1e-9, max_steps=3) for a in (1.0, 0.5))

log = logging.getLogger(__name__)

#: The smallest scan a wrap takes: a face scan has tens of thousands of vertices, and the fitted
#: facial region needs scan points all over it.
MIN_SCAN_VERTICES = 100
MIN_SCAN_FACES = 100
#: How many scan landmarks must lie near the scan (within the correspondence distance): fewer means
#: the scan and its landmarks are not in one frame, or ``mm_per_unit`` is wrong.
MIN_LANDMARKS = 7


@dataclass(frozen=True)
class WrapOptions:
    stages: tuple[NicpStage, ...] = START_STAGES  # WRAP_STAGES without the shape-prior fit
    mm_per_unit: float = 1.0  # millimetres per scan unit (REALY's metrical scale for normalised scans)
    reject_distance_mm: float = 10.0
    reject_normal_deg: float = 60.0
    reject_boundary: bool = True
    spike_threshold: float = 0.5  # Laplacian deviation from the template, in mean edge lengths
    spike_rings: int = 2
    flag_threshold_mm: float = 0.2
    # landmarks: moved onto the scan when within landmark_projection_mm of it (farther: beyond its
    # edge, kept as given); dropped when that lands on the edge of a hole or of the scan
    project_landmarks: bool = True
    drop_edge_landmarks: bool = True
    # thin-plate pre-warp of the template by the landmarks (smoothing in the normalised frame); the
    # smoothed spline's keypoints, projected onto the scan, become the landmark targets
    prewarp: bool = True
    prewarp_smoothing: float = 3e-3
    denoise_landmarks: bool = True
    landmark_projection_mm: float = 3.0
    # the fit under the smooth deformation prior after NICP (core.shape_prior), with the
    # landmarks at this error (mm, per axis) or without them (None: the geometry alone)
    shape_prior: bool = True
    prior: PriorOptions = PriorOptions()
    prior_fit: FitOptions = FitOptions()
    prior_landmark_sd_mm: float | None = None
    # the template regions whose data the fit samples at prior_fit.fine_spacing_mm (missing masks: none)
    prior_fine_regions: tuple[str, ...] = ("mouth",)
    prior_eye_margin_mm: float = 8.0  # no data term this close to the eyeball cavity (prior_data_vertices)
    # after the shape-prior fit: NICP without landmarks for the detail the prior does not follow
    detail_stages: tuple[NicpStage, ...] = DETAIL_STAGES

    def check(self) -> WrapOptions:
        """The options when every number is usable (type, finite, in range); else a one-line
        :class:`~realy_build.core.errors.UsageError` naming the option."""
        from .core.guard import check_number

        for name in ("mm_per_unit", "reject_distance_mm", "spike_threshold", "flag_threshold_mm"):
            check_number(getattr(self, name), name, minimum=0.0, min_open=True)
        check_number(self.reject_normal_deg, "reject_normal_deg", minimum=0.0, maximum=180.0, min_open=True)
        check_number(self.spike_rings, "spike_rings", minimum=0, maximum=100, integer=True)
        check_number(self.prewarp_smoothing, "prewarp_smoothing", minimum=0.0)
        check_number(self.landmark_projection_mm, "landmark_projection_mm", minimum=0.0)
        if self.prior_landmark_sd_mm is not None:
            check_number(self.prior_landmark_sd_mm, "prior_landmark_sd_mm", minimum=0.0, min_open=True)
        check_number(self.prior_eye_margin_mm, "prior_eye_margin_mm", minimum=0.0)
        self.prior.check()
        self.prior_fit.check()
        if not self.stages:
            from .core.errors import UsageError

            raise UsageError("stages: the NICP schedule is empty")
        return self


@dataclass
class WrapResult:
    retopo: Mesh
    report: dict = field(default_factory=dict)
    fit: SurfaceFit | None = None  # the shape-prior fit (its posterior: keypoint uncertainties), when it ran
    nicp_vertices: np.ndarray | None = None  # S_L after the landmark-guided NICP, before the shape-prior fit


def facial_vertices(template: Mesh, facial_faces: np.ndarray) -> np.ndarray:
    """The template vertices of the facial region (the faces the wrap fits), sorted."""
    return np.unique(template.faces[np.asarray(facial_faces, dtype=bool)].ravel())


def prior_data_vertices(template: Mesh, facial_faces: np.ndarray, masks, template_mm_per_unit: float,
                        eye_margin_mm: float) -> np.ndarray:
    """The template vertices with a data term in the shape-prior fit: the facial region's, without
    those within ``eye_margin_mm`` of the template's eyeball cavity (``masks.cavities["eyeballs"]``,
    when there is one). A real scan has the eyeball where the template has an opening: fitted to it,
    the lids move (on the real scan james the eye keypoints went 2.2 -> 3.2 mm from the annotation;
    with the margin 2.7 mm, BENCHMARKS.md "Keypoints on the scan")."""
    fv = facial_vertices(template, facial_faces)
    eyes = getattr(masks, "cavities", {}).get("eyeballs") if masks is not None else None
    if eye_margin_mm <= 0 or eyes is None or len(eyes) == 0:
        return fv
    from scipy.spatial import cKDTree

    d = cKDTree(template.vertices[np.asarray(eyes, dtype=np.int64)]).query(template.vertices[fv])[0]
    return fv[d * template_mm_per_unit > eye_margin_mm]


def fine_spacing(scan_edge_mm: float, fit: FitOptions) -> float:
    """The shape-prior fit's spacing in ``prior_fine_regions`` on a scan whose triangles' median edge
    is ``scan_edge_mm``: ``fit.fine_spacing_mm``, but no finer than the scan (finer than its triangles
    the samples add no information and outweigh the prior: on james, 4.4 mm triangles, the shaded
    build's mouth went 1.81 -> 2.58 mm at 2 mm) and no coarser than ``fit.sample_spacing_mm``."""
    return float(min(max(scan_edge_mm, fit.fine_spacing_mm), fit.sample_spacing_mm))


def _median_edge(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The median length of the triangles' edges (each edge once per triangle side)."""
    v = vertices[faces]
    return float(np.median(np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2)))


def _region_vertices(masks, regions: tuple[str, ...]) -> np.ndarray | None:
    """The template vertices of ``regions`` (``masks.regions``; None when there are no masks)."""
    have = getattr(masks, "regions", None) or {}
    picked = [np.asarray(have[r], dtype=np.int64) for r in regions if r in have]
    return np.unique(np.concatenate(picked)) if picked else None


#: the priors made in this process, newest last (a batch wraps many scans onto one template)
_PRIORS: list[tuple[str, DeformationPrior]] = []
_PRIORS_KEPT = 2


def make_prior(template: Mesh, facial_faces: np.ndarray, template_mm_per_unit: float,
               options: PriorOptions | None = None) -> DeformationPrior:
    """The template's deformation prior on its facial region (~4 s for HIFI3D); the last two made
    in this process are kept and returned again for the same template, region and options."""
    import hashlib

    options = options or PriorOptions()
    support = facial_vertices(template, facial_faces)
    h = hashlib.sha256()
    for a in (template.vertices.astype(np.float64), support, np.float64(template_mm_per_unit)):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr(options).encode())
    key = h.hexdigest()
    for k, prior in _PRIORS:
        if k == key:
            return prior
    prior = DeformationPrior(template.vertices, support, template_mm_per_unit, options)
    _PRIORS.append((key, prior))
    del _PRIORS[:-_PRIORS_KEPT]
    return prior


#: The keypoint uncertainty (:func:`keypoint_uncertainty`): the posterior standard deviation scaled
#: by this (the prior's amplitudes allow more sliding than the fit leaves: on synthetic subjects the
#: posterior's RMS is 6 times the keypoints' RMS error) ...
POSTERIOR_SCALE = 0.2
#: ... combined with this fraction of the distance between the keypoint of the landmark-guided
#: NICP and of the shape-prior fit (two estimates, one led by the detector, one by the geometry:
#: where they disagree, the model does not explain the scan, as at a real scan's eyes) ...
DISAGREEMENT_SCALE = 0.15
#: ... and the keypoints above this (mm) are listed for a check by hand. The three numbers were
#: chosen on 8 synthetic raw scans (benchmarks/keypoint_accuracy.py, seed 1: Spearman 0.76 against
#: the actual errors, 5.9 keypoints listed per subject holding 95 % of the error above 0.5 mm; RMS
#: uncertainty 1.4 x the RMS error) and checked on others (tests/test_pipeline.py, seed 0)
CHECK_THRESHOLD_MM = 0.35


@dataclass
class KeypointUncertainty:
    """Per keypoint, in mm: ``uncertainty`` = sqrt((POSTERIOR_SCALE * posterior_sd)**2 +
    (DISAGREEMENT_SCALE * disagreement)**2); ``check`` the keypoints above CHECK_THRESHOLD_MM."""

    uncertainty_mm: np.ndarray
    posterior_sd_mm: np.ndarray  # along the surface, under the shape-prior fit's posterior
    disagreement_mm: np.ndarray  # |landmark-guided NICP keypoint - shape-prior keypoint|
    check: np.ndarray  # keypoint indices, largest uncertainty first
    threshold_mm: float = CHECK_THRESHOLD_MM

    def to_json(self) -> dict:
        return {"uncertainty_mm": np.round(self.uncertainty_mm, 4).tolist(),
                "posterior_sd_mm": np.round(self.posterior_sd_mm, 4).tolist(),
                "disagreement_mm": np.round(self.disagreement_mm, 4).tolist(),
                "check": [int(k) for k in self.check], "threshold_mm": self.threshold_mm,
                "definition": f"uncertainty = sqrt(({POSTERIOR_SCALE} * posterior_sd)^2 + ({DISAGREEMENT_SCALE} * "
                              "disagreement)^2): posterior_sd is the keypoint's standard deviation along the "
                              "surface under the wrap's shape-prior fit, disagreement the distance between its "
                              "positions after the landmark-guided NICP and after the shape-prior fit; keypoints "
                              f"above {CHECK_THRESHOLD_MM} mm are listed in 'check' (largest first)",
                "index_base": 0}


def keypoint_uncertainty(result: WrapResult, template: Mesh, keypoint_def, mm_per_unit: float,
                         candidates=None) -> KeypointUncertainty | None:
    """The uncertainty of each of ``keypoint_def``'s keypoints on S_L (:class:`KeypointUncertainty`);
    ``candidates``: the keypoints that may be listed for a check (default all). None when the
    shape-prior fit did not run."""
    if result.fit is None or result.nicp_vertices is None or keypoint_def is None:
        return None
    cov = result.fit.point_covariance(template.faces, keypoint_def.triangles, keypoint_def.weights)
    v = result.retopo.vertices
    n = face_normals(v, template.faces[keypoint_def.triangles])
    along_normal = np.einsum("ki,kij,kj->k", n, cov, n)
    sd = np.sqrt(np.maximum(np.trace(cov, axis1=1, axis2=2) - along_normal, 0.0))
    before = keypoint_def.evaluate(result.nicp_vertices, template.faces)
    after = keypoint_def.evaluate(v, template.faces)
    dis = np.linalg.norm(before - after, axis=1) * mm_per_unit
    u = np.sqrt((POSTERIOR_SCALE * sd) ** 2 + (DISAGREEMENT_SCALE * dis) ** 2)
    allowed = np.zeros(u.size, dtype=bool)
    allowed[np.arange(u.size) if candidates is None else np.asarray(list(candidates), dtype=np.int64)] = True
    over = np.flatnonzero((u > CHECK_THRESHOLD_MM) & allowed)
    return KeypointUncertainty(u, sd, dis, over[np.argsort(-u[over], kind="stable")])


def _landmark_vertices(template: Mesh, keypoint_def, keypoints: np.ndarray) -> np.ndarray:
    """A template vertex per keypoint: the corner with the largest barycentric weight, or the
    nearest vertex for point keypoints."""
    if keypoint_def is not None and hasattr(keypoint_def, "triangles"):
        corners = template.faces[keypoint_def.triangles]
        w = np.c_[keypoint_def.weights[:, 0], keypoint_def.weights[:, 1],
                  1 - keypoint_def.weights[:, 0] - keypoint_def.weights[:, 1]]
        return corners[np.arange(len(corners)), np.argmax(w, axis=1)]
    from scipy.spatial import cKDTree

    return cKDTree(template.vertices).query(keypoints)[1].astype(np.int64)


def check_landmarks(scan_landmarks: np.ndarray, n_template: int, path, subject, warn) -> np.ndarray:
    """Rows kept (boolean); NaN rows are dropped with a warning, a count mismatch is an error."""
    lm = np.asarray(scan_landmarks, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != 3:
        raise InputError(f"scan landmarks must be rows of x y z, got shape {lm.shape}", path, subject)
    if lm.shape[0] != n_template:
        raise InputError(f"{lm.shape[0]} scan landmarks but the template has {n_template} keypoints (same order "
                         "expected)", path, subject)
    ok = np.isfinite(lm).all(axis=1)
    if (~ok).any():
        bad = np.flatnonzero(~ok)
        if ok.sum() < MIN_LANDMARKS:
            raise InputError(f"only {int(ok.sum())} finite scan landmarks (at least {MIN_LANDMARKS} needed)", path,
                             subject)
        warn(f"{bad.size} scan landmark(s) missing or NaN (rows {bad.tolist()[:10]}): wrapping without them")
    return ok


def _laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Uniform graph Laplacian I - D^-1 A (rows: vertex minus the mean of its neighbours)."""
    A = vertex_adjacency(faces, n).astype(np.float64)
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.eye(n) - sp.diags(1.0 / np.maximum(deg, 1)) @ A).tocsr()


def remove_spikes(vertices: np.ndarray, faces: np.ndarray, reference: np.ndarray, threshold: float,
                  rings: int = 2, candidates: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Laplacian spike removal: vertices whose Laplacian coordinate departs from ``reference``'s
    (the template) by more than ``threshold`` mean edge lengths, grown by ``rings``, are re-solved
    with their Laplacian coordinates set to the reference's and all other vertices fixed.
    ``candidates`` (boolean) limits where spikes are looked for."""
    n = vertices.shape[0]
    L = _laplacian(faces, n)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edge_len = float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean())
    delta_ref = L @ reference
    dev = np.linalg.norm(L @ vertices - delta_ref, axis=1) / edge_len
    spikes = dev > threshold
    if candidates is not None:
        spikes &= candidates
    info = {"spikes": int(spikes.sum()), "threshold_edge_lengths": threshold, "max_deviation_edge_lengths":
            float(dev.max(initial=0.0)), "moved": 0, "max_move": 0.0}
    if not spikes.any():
        return vertices.copy(), info
    free = grow_rings(spikes, vertex_adjacency(faces, n), rings)
    fi, fx = np.flatnonzero(free), np.flatnonzero(~free)
    # minimise || L x - delta_ref ||^2 over the free vertices (the fixed ones known)
    Lf, Lx = L[:, fi], L[:, fx]
    rhs = Lf.T @ (delta_ref - Lx @ vertices[fx])
    out = vertices.copy()
    out[fi] = solve_spd((Lf.T @ Lf).tocsr() + 1e-12 * sp.eye(fi.size), rhs)
    move = np.linalg.norm(out - vertices, axis=1)
    info.update(moved=int((move > 1e-9 * edge_len).sum()), max_move=float(move.max()), region_vertices=int(fi.size))
    return out, info


class _ScanTarget:
    """Closest points on the scan, remembering the triangles for the normal and boundary tests."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.query = SurfaceQuery(vertices, faces)
        self.face_normals = face_normals(vertices, faces)
        self.boundary_face = boundary_vertices(faces, vertices.shape[0])[faces].any(axis=1)
        self.last = None

    def match(self, x: np.ndarray):
        self.last = self.query.closest(x)
        return self.last.points, self.last.distances


def _eroded(faces: np.ndarray, face_mask: np.ndarray, n_vertices: int, rings: int) -> np.ndarray:
    """``face_mask`` without the faces within ``rings`` vertex rings of its border."""
    inside = np.zeros(n_vertices, dtype=bool)
    inside[faces[face_mask].ravel()] = True
    outside = ~inside
    on_border = boundary_vertices(faces[face_mask], n_vertices)[faces[face_mask]].any(axis=1)
    outside[faces[face_mask][on_border].ravel()] = True
    outside = grow_rings(outside, vertex_adjacency(faces, n_vertices), rings - 1)
    return face_mask & ~outside[faces].any(axis=1)


def wrap_error(scan: Mesh, retopo: Mesh, facial_faces: np.ndarray, mm_per_unit: float, border_rings: int = 2,
               max_distance_mm: float = 10.0) -> dict:
    """Scan-to-S_L point-to-surface distances over the facial region, in mm.

    Counted are the scan vertices whose closest point on S_L lies on a facial face at least
    ``border_rings`` rings inside the region's border (a scan point beyond the border -- neck,
    hair, ears -- projects onto the border and would measure the scan's extent, not the wrap) and
    within ``max_distance_mm`` of S_L (farther ones are stray pieces the wrap rejected too; their
    number is reported as ``n_beyond_max_distance``)."""
    inner = _eroded(retopo.faces, facial_faces, retopo.n_vertices, border_rings)
    cp = SurfaceQuery(retopo.vertices, retopo.faces).closest(scan.vertices)
    dist = cp.distances * mm_per_unit
    over = inner[cp.faces]
    inside = over & (dist <= max_distance_mm)
    d = dist[inside]
    if d.size == 0:
        return {"wrap_error_mm": float("nan"), "n_scan_vertices": 0}
    return {"wrap_error_mm": float(d.mean()), "rms_mm": float(np.sqrt((d ** 2).mean())),
            "median_mm": float(np.median(d)), "p95_mm": float(np.quantile(d, 0.95)), "max_mm": float(d.max()),
            "n_scan_vertices": int(d.size), "n_beyond_max_distance": int((over & ~inside).sum()),
            "border_rings_excluded": border_rings, "max_distance_mm": max_distance_mm}


def wrap(scan: Mesh, template: Mesh, template_keypoint_def, template_keypoints: np.ndarray,
         scan_landmarks: np.ndarray, facial_faces: np.ndarray, options: WrapOptions = WrapOptions(), *,
         subject: str | None = None, landmarks_path=None, warn=None, prior: DeformationPrior | None = None,
         template_mm_per_unit: float | None = None, masks=None) -> WrapResult:
    """Deform ``template`` onto ``scan`` (both in the aligned frame); ``facial_faces`` (boolean
    over the template's faces) is the region fitted to the scan. ``prior``: the template's
    :func:`make_prior` (made here when the options ask for the shape-prior fit and none is given,
    with ``template_mm_per_unit``, default the scan's); ``masks``: the template's region masks, whose
    eyeball cavity keeps the eye openings out of that fit's data (:func:`prior_data_vertices`)."""
    warn = warn or (lambda msg: log.warning("subject %s: %s", subject, msg))
    t0 = time.perf_counter()
    options.check()
    check_scan(scan, subject)
    facial_faces = np.asarray(facial_faces, dtype=bool)
    if facial_faces.shape != (template.n_faces,) or not facial_faces.any():
        raise InputError(f"the facial region must be a non-empty mask over the template's {template.n_faces} faces, "
                         f"got {int(facial_faces.sum())} of {facial_faces.size}", None, subject)
    ok = check_landmarks(scan_landmarks, len(template_keypoints), landmarks_path, subject, warn)
    n_comp = _components(scan)
    if n_comp > 1:
        warn(f"the scan has {n_comp} connected pieces: all are used as the target")
    facial_v = np.zeros(template.n_vertices, dtype=bool)
    facial_v[template.faces[facial_faces].ravel()] = True

    # normalise: unit bounding-box diagonal, centred on the template
    lo, hi = template.vertices.min(axis=0), template.vertices.max(axis=0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    tv = (template.vertices - centre) / size
    sv = (scan.vertices - centre) / size
    lm = (np.asarray(scan_landmarks, dtype=np.float64)[ok] - centre) / size
    lmk_vertices = _landmark_vertices(template, template_keypoint_def, template_keypoints)[ok]

    target = _ScanTarget(sv, scan.faces)
    mm = size * options.mm_per_unit  # millimetres per normalised unit
    _check_landmarks_near(target, lm, mm, options, landmarks_path, subject)
    landmark_info = {"given": int(ok.sum()), "projected_mean_mm": 0.0, "dropped_at_scan_edge": []}
    if options.project_landmarks:
        lm, edge, offsets = _landmarks_on_scan(target, lm, options.landmark_projection_mm / mm)
        landmark_info["projected_mean_mm"] = float(offsets.mean() * mm) if offsets.size else 0.0
        if options.drop_edge_landmarks and edge.any():
            rows = np.flatnonzero(ok)[edge]
            landmark_info["dropped_at_scan_edge"] = rows.tolist()
            warn(f"{rows.size} scan landmark(s) lie on the edge of a hole or of the scan (rows {rows.tolist()[:10]}): "
                 "wrapping without them")
            ok = ok.copy()
            ok[rows] = False
            lm, lmk_vertices = lm[~edge], lmk_vertices[~edge]
            if ok.sum() < 7:
                raise InputError(f"only {int(ok.sum())} scan landmarks left on the scan (at least 7 needed)",
                                 landmarks_path, subject)
    if options.prewarp:
        src = (np.asarray(template_keypoints, dtype=np.float64)[ok] - centre) / size
        tv, fitted_kp = thin_plate_warp(src, lm, [tv, src], options.prewarp_smoothing)
        if options.denoise_landmarks:
            lm = _landmarks_on_scan(target, fitted_kp, options.landmark_projection_mm / mm)[0]
    flipped = _orientation_check(tv, template.faces, lmk_vertices, target, lm)
    if flipped:
        warn("the scan's triangles face inwards (flipped normals): the normal test uses them reversed")
        target.face_normals = -target.face_normals
    cos_max = np.cos(np.radians(options.reject_normal_deg))
    reject_units = options.reject_distance_mm / options.mm_per_unit / size
    counts, residuals = [], []

    def keep(cur, matched, dist):
        cp = target.last
        vn = vertex_normals(cur, template.faces)
        good = facial_v & (dist < reject_units)
        good &= np.einsum("ij,ij->i", vn, target.face_normals[cp.faces]) > cos_max
        if options.reject_boundary:
            good &= ~target.boundary_face[cp.faces]
        counts.append(int(good.sum()))
        residuals.append(float(dist[good].mean() * size * options.mm_per_unit) if good.any() else float("nan"))
        return good

    res = nicp(tv, template.faces, target, list(options.stages), landmark_indices=lmk_vertices, landmark_targets=lm,
               reject_factor=np.inf, reject_min_distance=np.inf, incremental=False, correspondence_filter=keep,
               solve_increment=True)
    fit = detail = None
    fitted_n = res.vertices
    if options.shape_prior:
        template_mm = template_mm_per_unit or options.mm_per_unit
        if prior is None:
            prior = make_prior(template, facial_faces, template_mm, options.prior)
        landmark_rows = landmark_targets = None
        fit_options = options.prior_fit
        if options.prior_landmark_sd_mm is not None:
            landmark_rows, landmark_targets = prior.rows(lmk_vertices), lm
            fit_options = replace(fit_options, landmark_sd_mm=options.prior_landmark_sd_mm)
        data_vertices = prior_data_vertices(template, facial_faces, masks, template_mm, options.prior_eye_margin_mm)
        scan_edge_mm = _median_edge(sv, scan.faces) * mm
        fit_options = replace(fit_options, fine_spacing_mm=fine_spacing(scan_edge_mm, fit_options))
        fit = fit_surface(prior, template.faces, res.vertices, data_vertices, target.query,
                          vertex_normals(sv, scan.faces), target.boundary_face, mm, fit_options,
                          landmark_rows=landmark_rows, landmark_targets=landmark_targets, flip_normals=flipped,
                          fine_vertices=_region_vertices(masks, options.prior_fine_regions))
        fitted_n = fit.vertices
        if options.detail_stages:
            # the fine detail the smooth prior does not follow (a real face's lids, lips, wrinkles):
            # NICP without landmarks from the fit, stiffness relative to it: a vertex on the surface
            # is pulled along its normal only, so the placement along the surface stays the fit's
            detail = nicp(fitted_n, template.faces, target, list(options.detail_stages), reject_factor=np.inf,
                          reject_min_distance=np.inf, incremental=False, correspondence_filter=keep,
                          solve_increment=True)
            fitted_n = detail.vertices
    fitted = fitted_n * size + centre
    cleaned, spikes = remove_spikes(fitted, template.faces, template.vertices, options.spike_threshold,
                                    options.spike_rings)
    retopo = template.copy(cleaned)
    if not np.isfinite(cleaned).all():
        raise InputError("the wrap diverged (non-finite vertices): check the landmarks and --mm-per-unit",
                         scan.path, subject)
    err = wrap_error(scan, retopo, facial_faces, options.mm_per_unit, max_distance_mm=options.reject_distance_mm)
    if err["n_scan_vertices"] == 0:
        raise InputError(f"no scan vertex lies on the wrapped facial region (within {options.reject_distance_mm:g} mm "
                         "of it): the scan does not cover the face, or is not in the template's frame (align it "
                         "first) or its units are wrong (--mm-per-unit)", scan.path, subject)
    lmk_err = np.linalg.norm(cleaned[lmk_vertices] - np.asarray(scan_landmarks)[ok], axis=1) * options.mm_per_unit
    report = {
        "subject": subject, **err,
        "flagged": bool(not np.isfinite(err["wrap_error_mm"]) or err["wrap_error_mm"] > options.flag_threshold_mm),
        "flag_threshold_mm": options.flag_threshold_mm,
        "landmark_error_mm": {"mean": float(lmk_err.mean()), "max": float(lmk_err.max()), "n": int(ok.sum())},
        "landmarks": landmark_info, "prewarp": {"thin_plate": options.prewarp, "smoothing": options.prewarp_smoothing,
                                                "denoised_landmarks": options.prewarp and options.denoise_landmarks},
        "nicp": {"steps": res.steps, "factorizations": res.n_factorizations, "cg_iterations": res.n_cg_iterations,
                 "mean_residual_per_step_mm": residuals,
                 "correspondences_per_step": counts, "stages": [asdict(s) for s in options.stages]},
        "shape_prior": None if fit is None else {
            "iterations": fit.iterations, "converged": fit.converged, "residual_mm": fit.residual_mm,
            "noise_mm": fit.noise_mm, "correspondences": fit.correspondences, "fitted_points": fit.fitted_points,
            "last_step_mm": fit.last_step_mm, "rank": prior.rank, "variance_kept": prior.variance_fraction,
            "prior": asdict(options.prior), "fit": asdict(fit_options),
            "fine_regions": list(options.prior_fine_regions), "scan_edge_mm": scan_edge_mm,
            "landmark_sd_mm": options.prior_landmark_sd_mm, "eye_margin_mm": options.prior_eye_margin_mm,
            "data_vertices": int(data_vertices.size),
            "detail_nicp": None if detail is None else {"steps": detail.steps,
                                                        "stages": [asdict(st) for st in options.detail_stages]}},
        "spike_removal": spikes, "flipped_scan_normals": bool(flipped), "scan_components": n_comp,
        "facial_template_vertices": int(facial_v.sum()), "mm_per_unit": options.mm_per_unit,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return WrapResult(retopo, report, fit, res.vertices * size + centre if fit is not None else None)


def check_scan(scan: Mesh, subject: str | None = None) -> None:
    """A one-line :class:`InputError` for a scan that cannot be wrapped: too few vertices or
    faces, non-finite coordinates, or no area (every triangle degenerate)."""
    if scan.n_vertices < MIN_SCAN_VERTICES or scan.n_faces < MIN_SCAN_FACES:
        raise InputError(f"the scan has {scan.n_vertices} vertices and {scan.n_faces} faces; a wrap needs a face scan "
                         f"(at least {MIN_SCAN_VERTICES} vertices and {MIN_SCAN_FACES} faces)", scan.path, subject)
    if not np.isfinite(scan.vertices).all():
        raise InputError("non-finite scan vertices", scan.path, subject)
    v, f = scan.vertices, scan.faces
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not (area > 0).any():
        raise InputError("every scan triangle is degenerate (no area)", scan.path, subject)


def _check_landmarks_near(target: _ScanTarget, lm: np.ndarray, mm: float, options: WrapOptions, path,
                          subject) -> None:
    """At least :data:`MIN_LANDMARKS` of the (finite) landmarks ``lm`` within the correspondence
    distance of the scan (``mm``: millimetres per unit of both): else they and the scan are in
    different frames or units."""
    d_mm = target.query.closest(lm).distances * mm
    near = int((d_mm <= options.reject_distance_mm).sum())
    if near < MIN_LANDMARKS:
        raise InputError(f"only {near} of {len(lm)} scan landmarks lie within {options.reject_distance_mm:g} mm "
                         f"of the scan (median distance {float(np.median(d_mm)):.4g} mm; at least {MIN_LANDMARKS} "
                         "needed): are the scan and its landmarks in one frame, and is --mm-per-unit right?",
                         path, subject)


def _landmarks_on_scan(target: _ScanTarget, lm: np.ndarray, max_distance: float):
    """Landmarks within ``max_distance`` of the scan moved onto it (farther ones are beyond its edge,
    a jaw point on a face-only scan, and stay); also which moved ones landed on a triangle at the
    scan's edge (a hole, the rim) and how far each moved."""
    on = target.query.closest(lm)
    near = on.distances <= max_distance
    return (np.where(near[:, None], on.points, lm), near & target.boundary_face[on.faces],
            on.distances[near])


def thin_plate_warp(src: np.ndarray, dst: np.ndarray, points: list[np.ndarray], smoothing: float = 0.0
                    ) -> list[np.ndarray]:
    """The 3D thin-plate spline taking ``src`` to ``dst`` (kernel |r|, the biharmonic kernel in 3D),
    applied to each array of ``points``. ``smoothing`` > 0 gives the approximating spline (Wahba's
    regularised form): |r| is conditionally negative definite, so the smoothing is subtracted from
    the kernel's diagonal (added to that of the positive kernel -|r|).

    This is ``scipy.interpolate.RBFInterpolator(kernel="linear", degree=1, smoothing=smoothing)``:
    scipy's "linear" kernel is -|r| and its smoothing is added to that kernel's diagonal, the same
    sign and scale as above; degree 1 adds the affine part. It replaced a hand-written solve of
    the same system: the pre-warped template agrees to 2e-12 mm (BENCHMARKS.md, "Thin-plate warp
    by RBFInterpolator")."""
    from scipy.interpolate import RBFInterpolator

    spline = RBFInterpolator(np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64),
                             kernel="linear", degree=1, smoothing=smoothing)
    return [spline(np.asarray(pts, dtype=np.float64)) for pts in points]


def _components(mesh: Mesh) -> int:
    from .core.geometry import connected_components

    used = np.zeros(mesh.n_vertices, dtype=bool)
    used[mesh.faces.ravel()] = True
    n, labels = connected_components(mesh.faces, mesh.n_vertices)
    return int(np.unique(labels[used]).size)


def _orientation_check(tv, tf, lmk_vertices, target: _ScanTarget, lm) -> bool:
    """True when the scan's face normals point opposite to the template's near the landmarks."""
    vn = vertex_normals(tv, tf)[lmk_vertices]
    cp = target.query.closest(lm)
    return float(np.einsum("ij,ij->i", vn, target.face_normals[cp.faces]).mean()) < 0


def write_wrap_outputs(result: WrapResult, out_dir: Path) -> None:
    """``retopo.obj`` and ``wrap_report.json`` in ``out_dir``, written in a staging folder and moved
    into place together (other files in ``out_dir`` are left alone)."""
    from .core.fileio import staged_outputs, write_text_atomic
    from .core.obj import write_obj

    with staged_outputs(out_dir, "wrap") as stage:
        write_obj(stage / "retopo.obj", result.retopo, precision=8)
        write_text_atomic(stage / "wrap_report.json",
                          json.dumps({**result.report, "made_by": provenance()}, indent=1) + "\n")


def plot_wrap_heatmap(scan: Mesh, retopo: Mesh, facial_faces: np.ndarray, keypoints: np.ndarray, mm_per_unit: float,
                      png_path: str | Path, title: str = "", vmax_mm: float = 0.5) -> Path:
    """Frontal view of the scan coloured by its distance to S_L (mm), faces outside the measured
    facial region in grey, S_L's keypoints as dots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .core.face import face_frame
    from .core.figure import draw_faces
    from .core.fileio import atomic_path

    frame = face_frame(keypoints)
    inner = _eroded(retopo.faces, facial_faces, retopo.n_vertices, 2)
    cp = SurfaceQuery(retopo.vertices, retopo.faces).closest(scan.vertices)
    d = cp.distances * mm_per_unit
    measured = inner[cp.faces]
    vc = frame.to_canonical(scan.vertices)
    cmap = plt.get_cmap("inferno")
    colours = cmap(np.clip(d[scan.faces].mean(axis=1) / vmax_mm, 0, 1))
    colours[~measured[scan.faces].all(axis=1)] = (0.75, 0.75, 0.75, 1.0)
    fig, ax = plt.subplots(figsize=(6, 6.6), dpi=110)
    draw_faces(ax, vc, scan.faces, colours)
    kc = frame.to_canonical(keypoints)
    ax.plot(kc[:, 0], kc[:, 1], ".", color="#38e", ms=3)
    ax.set_xlim(vc[:, 0].min(), vc[:, 0].max())
    ax.set_ylim(vc[:, 1].min(), vc[:, 1].max())
    ax.set_aspect("equal")
    ax.axis("off")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax_mm))
    fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="scan to S_L distance (mm)")
    dm = d[measured]
    ax.set_title(f"{title}wrap error {dm.mean():.3f} mm (median {np.median(dm):.3f}, p95 {np.quantile(dm, 0.95):.3f})"
                 if dm.size else title, fontsize=9)
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return png_path
