"""Synthetic REALY-style benchmarks whose ground truth is known exactly.

For each subject this module makes what the REALY paper starts from, but with nothing unknown:

* ``S_L`` (``retopo``): the template deformed by a seeded, smooth (C-infinity: sums of Gaussians and
  a linear map), plausible shape variation, in the template's topology with its UVs;
* ``S_H`` (``scan``): the facial part of ``S_L`` subdivided (every triangle split into
  ``density**2`` triangles, new vertices jittered *within* ``S_L``'s surface), so every scan vertex
  has a known exact correspondence (``S_L`` triangle, barycentric weights); optionally noise along
  the normal and disk-shaped holes;
* the REALY layout (keypoints, region crops, ``metrical_scale.txt``) in the aligned frame, plus a
  ``ground_truth/`` folder with everything needed to test the later stages (alignment, wrapping,
  masks, evaluation) against exact answers.

Units. The template's units are the benchmark's "scan units" (REALY normalises its scans to the
HIFI3D template space). Millimetres per unit are estimated from the outer eye corners (iBUG
keypoints 36 and 45) with an adult exocanthion distance of :data:`OUTER_EYE_DISTANCE_MM` (90 mm,
Farkas' anthropometric mean; HIFI3D: 9.266 units -> 9.71 mm/unit; REALY's own 100 metrical scales
average 8.95 mm/unit). Each subject gets its own ``metrical_scale`` = base mm/unit x a size factor
in ``size_factor_range``: a bigger person normalised to template size. Every amplitude below is in
millimetres and converted with the subject's own metrical scale.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .core.errors import InputError
from .core.geometry import connected_components, unique_edges, vertex_adjacency, vertex_normals
from .core.keypoints import BarycentricKeypoints, read_keypoint_definition, read_points
from .core.mesh_io import Mesh, atomic_path, write_obj, write_points_obj, write_text_atomic
from .core.transforms import Similarity, random_rotation

REGIONS: tuple[str, ...] = ("nose", "mouth", "forehead", "cheek")
CAVITIES: tuple[str, ...] = ("eyeballs", "nostrils", "mouth_cavity")

OUTER_EYE_KEYPOINTS = (36, 45)  # iBUG-68 outer eye corners
OUTER_EYE_DISTANCE_MM = 90.0  # adult exocanthion-exocanthion distance (Farkas), used for mm per unit

SYNTH_FORMAT = "realy-synth/1"
KEYPOINT_DIR = "REALY_HIFI3D_keypoints"
REGION_DIR = "REALY_scan_region"
GROUND_TRUTH_DIR = "ground_truth"
METRICAL_SCALE_FILE = "metrical_scale.txt"
SYNTH_JSON = "synth.json"
MIN_METRICAL_SCALE_LINES = 2  # the official REALY code indexes metrical_scale.txt as an array
MAX_JITTER = 0.2  # lattice jitter bound that keeps every sub-triangle's orientation
NPZ_DATE = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamp: regions.npz is byte-identical across runs


# ------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class Bump:
    """One region-level shape parameter: a Gaussian displacement field (amplitude ~ N(0, sd), in mm).

    ``centres`` holds one or two keypoint groups (two = a left/right pair sharing one amplitude, with
    ``asymmetry`` relative jitter each); a centre is the mean of its keypoints plus ``offset_mm`` in
    the face frame (x lateral, y up, z forward), snapped forward onto the skin. ``direction`` is
    ``"normal"`` (smoothed surface normal at the centre) or ``"lateral"`` (away from the midline).
    """

    name: str
    centres: tuple[tuple[int, ...], ...]
    sigma_mm: float
    amplitude_sd_mm: float
    direction: str = "normal"
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    asymmetry: float = 0.2


# Region-level shape parameters: nose length/width, lips, brow ridge, cheek fullness, ... Only iBUG-68
# keypoints are used, so 68-keypoint templates (menpo3d) work too. The mouth's spreads follow adult
# norms: lip protrusion about 2 mm standard deviation (Ricketts' E-line norms, upper and lower lip
# each "x +- 2 mm" behind the line) and mouth width ch-ch about 3.4 mm (Farkas' anthropometric
# norms), i.e. 1.7 mm per corner; they were 1.2 and 1.0 mm, which made the mouth the least varied
# region (the region-replacement experiment, BENCHMARKS.md).
DEFAULT_BUMPS: tuple[Bump, ...] = (
    Bump("nose_projection", ((30,),), sigma_mm=10.0, amplitude_sd_mm=2.0),
    Bump("nose_bridge", ((27, 28),), sigma_mm=9.0, amplitude_sd_mm=1.2),
    Bump("nose_width", ((31,), (35,)), sigma_mm=7.0, amplitude_sd_mm=1.0, direction="lateral"),
    Bump("upper_lip", ((51,),), sigma_mm=8.0, amplitude_sd_mm=2.0),
    Bump("lower_lip", ((57,),), sigma_mm=8.0, amplitude_sd_mm=2.0),
    Bump("mouth_width", ((48,), (54,)), sigma_mm=7.0, amplitude_sd_mm=1.7, direction="lateral"),
    Bump("brow_ridge", ((19,), (24,)), sigma_mm=12.0, amplitude_sd_mm=1.2),
    Bump("glabella", ((21, 22),), sigma_mm=10.0, amplitude_sd_mm=1.0),
    Bump("forehead", ((19, 24),), sigma_mm=25.0, amplitude_sd_mm=1.5, offset_mm=(0.0, 30.0, 0.0)),
    Bump("cheek_fullness", ((2, 41, 48), (14, 46, 54)), sigma_mm=16.0, amplitude_sd_mm=1.8),
    Bump("chin", ((8,),), sigma_mm=14.0, amplitude_sd_mm=1.5),
    Bump("jaw_width", ((4,), (12,)), sigma_mm=18.0, amplitude_sd_mm=1.5, direction="lateral"),
)


@dataclass(frozen=True)
class SynthOptions:
    """Everything that shapes a synthetic benchmark; all lengths in millimetres unless named otherwise."""

    density: int = 3  # each face edge split into `density` segments: ~density**2 x template face vertices
    noise_mm: float = 0.0  # Gaussian noise of scan vertices along the scan normal (standard deviation)
    holes: int = 0  # random disk-shaped holes per scan (centres inside the four regions)
    hole_radius_mm: tuple[float, float] = (4.0, 8.0)
    jitter: float = 0.2  # in-surface jitter of new scan vertices, fraction of a sub-edge (<= 0.2: no flips)
    face_margin_mm: float = 12.0  # the scan covers the four regions plus this margin (cavities excluded)
    mm_per_unit: float | None = None  # template mm per unit; None: from the outer eye corners
    size_factor_range: tuple[float, float] = (0.9, 1.1)  # subject size -> metrical_scale = base x factor
    scale_sd: float = 0.025  # global anisotropic scale per face axis: 1 + N(0, sd), clipped to the limit
    scale_limit: float = 0.05
    global_rbf_count: int = 6  # smooth low-frequency deformation: Gaussian RBFs with random 3D offsets
    global_rbf_sigma_mm: float = 50.0
    global_rbf_amplitude_sd_mm: float = 1.5
    bumps: tuple[Bump, ...] = DEFAULT_BUMPS
    amplitude_limit_sd: float = 2.5  # every random amplitude is clipped to this many standard deviations
    raw_scale_range: tuple[float, float] = (0.5, 2.0)  # raw scan = s R x + t
    raw_translation_mm: float = 500.0
    precision: int = 10  # decimals in retopo / scan / region OBJs (scan vertices lie on S_L to ~1e-10)
    raw_precision: int = 8

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------- result types


@dataclass
class RegionTruth:
    """One region crop of a scan: which scan vertices it holds and where they lie on ``S_L``."""

    scan_vertices: np.ndarray  # (r,) indices into scan.obj, in region-OBJ vertex order
    tri: np.ndarray  # (r,) S_L (template) triangle of each region vertex
    bary: np.ndarray  # (r, 3) barycentric weights in that triangle (noise-free foot point)
    template_vertices: np.ndarray  # template vertex indices of the region
    n_faces: int


@dataclass
class SubjectTruth:
    """What one synthetic subject is, in memory (the scan itself is only on disk: ``ground_truth_dir``)."""

    subject_id: str
    metrical_scale: float  # mm per scan unit
    size_factor: float
    retopo: Mesh  # S_L, aligned frame, template topology
    keypoints: np.ndarray  # (k, 3) keypoints of S_L
    raw_transform: Similarity  # scan_raw = scale R scan + t (realy_build.core.transforms)
    regions: dict[str, RegionTruth]
    n_scan_vertices: int
    n_scan_faces: int
    ground_truth_dir: Path
    shape_parameters_mm: dict[str, list[float]] = field(default_factory=dict)


# ------------------------------------------------------------------------------ template prep


def mm_per_unit_from_keypoints(keypoints: np.ndarray) -> float:
    """Template millimetres per unit from the outer eye corners (iBUG 36, 45) and a 90 mm distance."""
    a, b = OUTER_EYE_KEYPOINTS
    if keypoints.shape[0] <= max(a, b):
        raise InputError(f"need iBUG keypoints {a} and {b} to estimate the template's units "
                         f"(have {keypoints.shape[0]}); pass SynthOptions(mm_per_unit=...)")
    d = float(np.linalg.norm(keypoints[a] - keypoints[b]))
    if not d > 0:
        raise InputError("outer eye corners (keypoints 36, 45) coincide; check the template keypoints")
    return OUTER_EYE_DISTANCE_MM / d


def face_frame(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face centre and axes (rows: x lateral 36->45, y up chin->brows, z forward towards the nose tip)."""
    x = keypoints[45] - keypoints[36]
    x /= np.linalg.norm(x)
    up = 0.5 * (keypoints[19] + keypoints[24]) - keypoints[8]
    y = up - x * (up @ x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    centre = keypoints[:68].mean(axis=0)
    if (keypoints[30] - centre) @ z < 0:  # left-handed keypoint layout: keep z towards the nose
        z = -z
    return centre, np.stack([x, y, z])


def _in_set(faces: np.ndarray, vertices: np.ndarray, n_vertices: int) -> np.ndarray:
    """Faces whose three vertices are all in ``vertices``."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[np.asarray(vertices, dtype=np.int64)] = True
    return mask[faces].all(axis=1)


def _largest_component_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Boolean mask over ``faces``: the faces of the component with most faces."""
    if faces.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    _, labels = connected_components(faces, n_vertices)
    face_label = labels[faces[:, 0]]
    counts = np.bincount(face_label)
    return face_label == int(np.argmax(counts))


def region_vertex_sets(masks) -> dict[str, np.ndarray]:
    missing = [r for r in REGIONS if r not in masks.regions]
    if missing:
        raise InputError(f"template masks lack region(s) {', '.join(missing)}")
    return {r: np.unique(np.asarray(masks.regions[r], dtype=np.int64)) for r in REGIONS}


def face_part(template: Mesh, masks, margin_units: float) -> np.ndarray:
    """Template triangles the scan covers: the four regions plus a margin, minus cavities, one piece."""
    regions = region_vertex_sets(masks)
    union = np.unique(np.concatenate(list(regions.values())))
    d, _ = cKDTree(template.vertices[union]).query(template.vertices, k=1)
    near = d <= margin_units
    cavity = np.zeros(template.n_vertices, dtype=bool)
    for name, idx in getattr(masks, "cavities", {}).items():
        cavity[np.asarray(idx, dtype=np.int64)] = True
    keep = near[template.faces].all(axis=1) & ~cavity[template.faces].any(axis=1)
    tri = np.flatnonzero(keep)
    largest = _largest_component_faces(template.faces[tri], template.n_vertices)
    return tri[largest]


# --------------------------------------------------------------------------------- subdivision


@dataclass(frozen=True)
class Subdivision:
    """Topology of the scan: template triangles ``faces`` each split into ``n**2`` (edges in ``n``).

    Scan vertices are ordered: template corners, then ``n-1`` points per template edge (from its
    smaller to its larger vertex), then interior points per triangle. The topology is the same for
    every subject; only the jitter (and so the barycentric weights) differs.
    """

    n: int
    faces: np.ndarray  # (m,) template triangle indices
    corner_vertices: np.ndarray  # (c,) template vertex of scan vertices 0..c-1
    n_edges: int
    sub_faces: np.ndarray  # (m * n**2, 3) scan faces
    sub_source: np.ndarray  # (m * n**2,) template triangle each scan face lies in
    src_face: np.ndarray  # (V,) template triangle holding each scan vertex
    kind: np.ndarray  # (V,) 0 corner, 1 edge point, 2 interior point
    corner: np.ndarray  # (V,) corner 0..2 in src_face for corners
    edge_pq: np.ndarray  # (V, 2) local corners (p, q) in src_face of an edge point's edge
    edge_forward: np.ndarray  # (V,) True if template vertex p < q (the global edge runs p -> q)
    edge_slot: np.ndarray  # (V,) global edge id * (n-1) + k-1
    lattice: np.ndarray  # (V, 2) integer lattice coordinates (i, j) of interior points
    interior_slot: np.ndarray  # (V,) row * n_interior + local id, for interior points

    @property
    def n_vertices(self) -> int:
        return int(self.src_face.shape[0])

    def barycentric(self, rng: np.random.Generator | None, jitter: float) -> np.ndarray:
        """Weights (V, 3) of every scan vertex in its ``src_face``, new vertices jittered in-surface."""
        n = self.n
        nv = self.n_vertices
        w = np.zeros((nv, 3))
        c = self.kind == 0
        w[np.flatnonzero(c), self.corner[c]] = 1.0

        e = self.kind == 1
        n_int = (n - 1) * (n - 2) // 2
        if rng is not None and jitter > 0:
            edge_jit = rng.uniform(-jitter, jitter, size=self.n_edges * (n - 1))
            int_jit = rng.uniform(-jitter, jitter, size=(self.faces.shape[0] * n_int, 2))
        else:
            edge_jit = np.zeros(self.n_edges * (n - 1))
            int_jit = np.zeros((self.faces.shape[0] * n_int, 2))
        k = (self.edge_slot[e] % max(n - 1, 1)) + 1
        t = (k + edge_jit[self.edge_slot[e]]) / n  # from the edge's smaller vertex
        t_from_p = np.where(self.edge_forward[e], t, 1.0 - t)
        rows = np.flatnonzero(e)
        w[rows, self.edge_pq[e, 0]] = 1.0 - t_from_p
        w[rows, self.edge_pq[e, 1]] = t_from_p

        i = self.kind == 2
        ij = self.lattice[i] + int_jit[self.interior_slot[i]]
        w[i, 1] = ij[:, 0] / n
        w[i, 2] = ij[:, 1] / n
        w[i, 0] = 1.0 - w[i, 1] - w[i, 2]
        return w


def build_subdivision(template_faces: np.ndarray, faces: np.ndarray, n: int) -> Subdivision:
    """Split each template triangle in ``faces`` into ``n**2`` triangles (welded along shared edges)."""
    if n < 1:
        raise InputError(f"density must be >= 1, got {n}")
    tri = template_faces[faces]  # (m, 3) template vertex ids
    m = tri.shape[0]
    corner_vertices = np.unique(tri)
    remap = np.full(int(template_faces.max()) + 1, -1, dtype=np.int64)
    remap[corner_vertices] = np.arange(corner_vertices.size)
    edges = unique_edges(tri)
    n_edges = edges.shape[0]
    big = int(template_faces.max()) + 1
    edge_keys = edges[:, 0] * big + edges[:, 1]
    n_int = (n - 1) * (n - 2) // 2
    c0 = corner_vertices.size
    e0 = c0 + n_edges * (n - 1)

    lat = [(i, j) for j in range(n + 1) for i in range(n + 1 - j)]
    lat_id = {p: k for k, p in enumerate(lat)}
    L = len(lat)
    index = np.zeros((m, L), dtype=np.int64)
    kinds = np.zeros(L, dtype=np.int64)
    corner_of = np.zeros(L, dtype=np.int64)
    pq_of = np.zeros((L, 2), dtype=np.int64)
    int_local = np.full(L, -1, dtype=np.int64)
    next_int = 0
    for k, (i, j) in enumerate(lat):
        if (i, j) == (0, 0) or i == n or j == n:
            c = 0 if (i, j) == (0, 0) else (1 if i == n else 2)
            kinds[k], corner_of[k] = 0, c
            index[:, k] = remap[tri[:, c]]
            continue
        if j == 0:
            p, q, kl = 0, 1, i
        elif i + j == n:
            p, q, kl = 1, 2, j
        elif i == 0:
            p, q, kl = 0, 2, j
        else:
            kinds[k], int_local[k] = 2, next_int
            index[:, k] = e0 + np.arange(m) * n_int + next_int
            next_int += 1
            continue
        kinds[k], pq_of[k] = 1, (p, q)
        a, b = tri[:, p], tri[:, q]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        eid = np.searchsorted(edge_keys, lo * big + hi)
        kg = np.where(a < b, kl, n - kl)
        index[:, k] = c0 + eid * (n - 1) + kg - 1

    sub = []
    for j in range(n):
        for i in range(n - j):
            sub.append((lat_id[(i, j)], lat_id[(i + 1, j)], lat_id[(i, j + 1)]))
            if i + j <= n - 2:
                sub.append((lat_id[(i + 1, j)], lat_id[(i + 1, j + 1)], lat_id[(i, j + 1)]))
    sub = np.array(sub, dtype=np.int64)  # (n**2, 3) lattice ids
    sub_faces = index[:, sub].reshape(-1, 3)
    sub_source = np.repeat(faces, sub.shape[0])

    uniq, first = np.unique(index.ravel(), return_index=True)
    if uniq.size != e0 + m * n_int or uniq[-1] != uniq.size - 1:  # pragma: no cover - internal check
        raise AssertionError("subdivision indices are not contiguous")
    row, lk = np.divmod(first, L)
    kind = kinds[lk]
    pq = pq_of[lk]
    forward = tri[row, pq[:, 0]] < tri[row, pq[:, 1]]
    edge_slot = np.where(kind == 1, uniq - c0, 0)
    lattice = np.array(lat, dtype=np.float64)[lk]
    interior_slot = np.where(kind == 2, row * n_int + np.maximum(int_local[lk], 0), 0)
    return Subdivision(n=n, faces=faces, corner_vertices=corner_vertices, n_edges=n_edges,
                       sub_faces=sub_faces, sub_source=sub_source, src_face=faces[row], kind=kind,
                       corner=corner_of[lk], edge_pq=pq, edge_forward=forward, edge_slot=edge_slot,
                       lattice=lattice, interior_slot=interior_slot)


# ----------------------------------------------------------------------------- shape variation


def _snap_forward(template: Mesh, candidates: np.ndarray, point: np.ndarray, axes: np.ndarray,
                  radius: float) -> int:
    """The front-most candidate vertex near the forward ray through ``point`` (the skin, not the inside)."""
    rel = (template.vertices[candidates] - point) @ axes.T
    lateral = np.hypot(rel[:, 0], rel[:, 1])
    near = lateral <= radius
    if not near.any():
        return int(candidates[np.argmin(lateral)])
    pick = np.flatnonzero(near)
    return int(candidates[pick[np.argmax(rel[pick, 2])]])


@dataclass(frozen=True)
class _BumpSite:
    name: str
    centre: np.ndarray  # (3,) on the template surface
    direction: np.ndarray  # (3,) unit
    sigma_mm: float
    amplitude_sd_mm: float
    pair_index: int  # index of the amplitude this site shares
    asymmetry: float


@dataclass(frozen=True)
class ShapeModel:
    """The template-dependent part of the shape variation, computed once per template."""

    centre: np.ndarray
    axes: np.ndarray
    sites: tuple[_BumpSite, ...]
    n_parameters: int
    face_vertices: np.ndarray  # template vertices of the scanned face part (global RBF centres)


def build_shape_model(template: Mesh, keypoints: np.ndarray, face_tri: np.ndarray, mm_per_unit: float,
                      bumps: Sequence[Bump]) -> ShapeModel:
    centre, axes = face_frame(keypoints)
    face_vertices = np.unique(template.faces[face_tri])
    normals = vertex_normals(template.vertices, template.faces)
    tree = cKDTree(template.vertices[face_vertices])
    sites = []
    for p_idx, bump in enumerate(bumps):
        for g in bump.centres:
            if max(g) >= keypoints.shape[0]:
                raise InputError(f"shape parameter {bump.name!r} uses keypoint {max(g)} but the template has "
                                 f"{keypoints.shape[0]} keypoints")
            c = keypoints[list(g)].mean(axis=0) + (np.asarray(bump.offset_mm) / mm_per_unit) @ axes
            vid = _snap_forward(template, face_vertices, c, axes, radius=3.0 / mm_per_unit)
            pos = template.vertices[vid]
            if bump.direction == "normal":
                near = face_vertices[tree.query_ball_point(pos, 0.5 * bump.sigma_mm / mm_per_unit)]
                d = normals[near].sum(axis=0)
            elif bump.direction == "lateral":
                side = np.sign((pos - centre) @ axes[0]) or 1.0
                d = side * axes[0]
            else:
                raise InputError(f"shape parameter {bump.name!r}: unknown direction {bump.direction!r}")
            sites.append(_BumpSite(bump.name, pos, d / np.linalg.norm(d), bump.sigma_mm, bump.amplitude_sd_mm,
                                   p_idx, bump.asymmetry))
    return ShapeModel(centre, axes, tuple(sites), len(bumps), face_vertices)


def _gaussian_field(points: np.ndarray, centres: np.ndarray, sigma: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Sum of Gaussian RBFs: ``sum_i vectors_i exp(-|x - c_i|^2 / (2 sigma_i^2))`` at every point."""
    if centres.shape[0] == 0:
        return np.zeros_like(points)
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
    return np.exp(-d2 / (2.0 * sigma[None, :] ** 2)) @ vectors


def sample_retopo(template: Mesh, model: ShapeModel, metrical_scale: float, options: SynthOptions,
                  rng: np.random.Generator) -> tuple[np.ndarray, dict[str, list[float]]]:
    """``S_L`` vertices: template + global smooth deformation + region bumps (all C-infinity)."""
    lim = options.amplitude_limit_sd
    x = template.vertices
    mm = 1.0 / metrical_scale  # units per millimetre for this subject
    params: dict[str, list[float]] = {}

    # region-level bumps (shared amplitude per parameter, relative asymmetry per side)
    base = np.clip(rng.standard_normal(model.n_parameters), -lim, lim)
    centres, sigmas, vectors = [], [], []
    for site in model.sites:
        asym = np.clip(rng.standard_normal(), -lim, lim) * site.asymmetry
        amp_mm = base[site.pair_index] * site.amplitude_sd_mm * (1.0 + asym)
        params.setdefault(site.name, []).append(float(amp_mm))
        centres.append(site.centre)
        sigmas.append(site.sigma_mm * mm)
        vectors.append(site.direction * amp_mm * mm)

    # global low-frequency deformation: a few wide RBFs with random 3D offsets on the face
    k = options.global_rbf_count
    pick = rng.choice(model.face_vertices.size, size=k, replace=False) if k else np.zeros(0, dtype=np.int64)
    offs = np.clip(rng.standard_normal((k, 3)), -lim, lim) * options.global_rbf_amplitude_sd_mm
    params["global_rbf_offsets"] = offs.ravel().tolist()
    centres.extend(x[model.face_vertices[pick]])
    sigmas.extend([options.global_rbf_sigma_mm * mm] * k)
    vectors.extend(offs * mm)

    disp = _gaussian_field(x, np.asarray(centres).reshape(-1, 3), np.asarray(sigmas),
                           np.asarray(vectors).reshape(-1, 3))

    # global anisotropic scale along the face axes, about the face centre
    scale = 1.0 + np.clip(rng.standard_normal(3) * options.scale_sd, -options.scale_limit, options.scale_limit)
    params["scale"] = scale.tolist()
    A = model.axes.T @ np.diag(scale) @ model.axes
    return model.centre + (x + disp - model.centre) @ A.T, params


def random_similarity(rng: np.random.Generator, scale_range: tuple[float, float],
                      translation_units: float) -> Similarity:
    """Scale uniform in ``scale_range``, uniform rotation, translation of random direction and length."""
    s = float(rng.uniform(*scale_range))
    R = random_rotation(rng)
    d = rng.standard_normal(3)
    t = d / np.linalg.norm(d) * rng.uniform(0.0, translation_units)
    return Similarity(s, R, t)


# -------------------------------------------------------------------------------- file writing


def save_npz_deterministic(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez`` without timestamps (atomic): identical arrays give identical bytes."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for key in arrays:
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=NPZ_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def _replace_dir(staging: Path, final: Path) -> None:
    """Move a fully written staging folder into place (removing an older one first)."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(staging, final)


def _staging(final: Path) -> Path:
    tmp = final.parent / f".{final.name}.part"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


# ---------------------------------------------------------------------------------- benchmark


@dataclass(frozen=True)
class _Prepared:
    face_tri: np.ndarray
    subdivision: Subdivision
    model: ShapeModel
    mm_per_unit: float
    region_vertices: dict[str, np.ndarray]
    region_faces: dict[str, np.ndarray]  # bool over template faces
    keypoints: np.ndarray


def _prepare(template: Mesh, keypoint_def: BarycentricKeypoints, masks, options: SynthOptions) -> _Prepared:
    keypoint_def.check_topology(template.n_faces)
    keypoints = keypoint_def.evaluate(template.vertices, template.faces)
    mpu = options.mm_per_unit or mm_per_unit_from_keypoints(keypoints)
    regions = region_vertex_sets(masks)
    for name, idx in regions.items():
        if idx.size and (idx.min() < 0 or idx.max() >= template.n_vertices):
            raise InputError(f"template mask {name!r} refers to vertex {int(idx.max())} but the template has "
                             f"{template.n_vertices} vertices (masks made for another template?)")
    face_tri = face_part(template, masks, options.face_margin_mm / mpu)
    if face_tri.size == 0:
        raise InputError("the template's face part is empty: check the template masks")
    region_faces = {r: _in_set(template.faces, v, template.n_vertices) for r, v in regions.items()}
    sub = build_subdivision(template.faces, face_tri, int(options.density))
    model = build_shape_model(template, keypoints, face_tri, mpu, options.bumps)
    return _Prepared(face_tri, sub, model, mpu, regions, region_faces, keypoints)


def _subject_rng(seed: int, index: int) -> np.random.Generator:
    """One independent stream per subject: subject i is the same whatever the number of subjects."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _express_in_faces(template_faces: np.ndarray, tri: np.ndarray, bary: np.ndarray, crop_faces: np.ndarray,
                      crop_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-express crop vertices in the source triangle of a crop face that uses them.

    A scan vertex on a template edge or corner is stored in one adjacent template triangle, which may
    lie outside the region; here every crop vertex gets a triangle of the crop (so of the region),
    with the same point (its weights move to the corners the two triangles share).
    """
    n = tri.shape[0]
    pick = np.zeros(n, dtype=np.int64)
    pick[crop_faces.ravel()] = np.repeat(crop_source, 3)
    old_corners = template_faces[tri]  # (n, 3)
    new_corners = template_faces[pick]
    same = old_corners[:, :, None] == new_corners[:, None, :]  # (n, old, new)
    w = np.einsum("nc,nck->nk", bary, same.astype(np.float64))
    lost = np.abs(bary.sum(axis=1) - w.sum(axis=1))
    if lost.size and lost.max() > 1e-12:  # pragma: no cover - a crop face always contains its vertices
        raise AssertionError("a crop vertex does not lie on its crop face's source triangle")
    return pick, w


def _make_subject(index: int, template: Mesh, keypoint_def: BarycentricKeypoints, prep: _Prepared,
                  options: SynthOptions, seed: int, out_root: Path) -> SubjectTruth:
    sid = str(index)
    rng = _subject_rng(seed, index)
    size_factor = float(rng.uniform(*options.size_factor_range))
    ms = prep.mm_per_unit * size_factor  # mm per scan unit for this subject

    # S_L, rounded to what its OBJ stores so the scan lies on the written surface too
    retopo_v, params = sample_retopo(template, prep.model, ms, options, rng)
    retopo_v = np.round(retopo_v, options.precision)
    retopo = template.copy(retopo_v)
    keypoints = keypoint_def.evaluate(retopo_v, template.faces)

    # S_H: subdivided face part, new vertices jittered inside S_L's triangles
    sub = prep.subdivision
    bary = sub.barycentric(rng, options.jitter)
    src = sub.src_face
    scan_v = np.einsum("vc,vcd->vd", bary, retopo_v[template.faces[src]])
    scan_f = sub.sub_faces
    face_src = sub.sub_source

    # holes: disks around random scan points inside the regions
    if options.holes > 0:
        in_regions = np.zeros(template.n_faces, dtype=bool)
        for mask in prep.region_faces.values():
            in_regions |= mask
        cand = np.flatnonzero(in_regions[src])
        if cand.size:
            centres = scan_v[rng.choice(cand, size=int(options.holes), replace=True)]
            radii = rng.uniform(*options.hole_radius_mm, size=int(options.holes)) / ms
            gone = np.zeros(scan_v.shape[0], dtype=bool)
            tree = cKDTree(scan_v)
            for c, r in zip(centres, radii):
                gone[tree.query_ball_point(c, r)] = True
            keep = ~gone[scan_f].any(axis=1)
            scan_f, face_src = scan_f[keep], face_src[keep]
            used = np.unique(scan_f)
            remap = np.full(scan_v.shape[0], -1, dtype=np.int64)
            remap[used] = np.arange(used.size)
            scan_v, bary, src, scan_f = scan_v[used], bary[used], src[used], remap[scan_f]

    # noise along the scan normal (the stored (tri, bary) stay the noise-free foot point)
    if options.noise_mm > 0:
        normals = vertex_normals(scan_v, scan_f)
        scan_v = scan_v + normals * (rng.standard_normal(scan_v.shape[0]) * options.noise_mm / ms)[:, None]
    scan_v = np.round(scan_v, options.precision)
    scan = Mesh(scan_v, scan_f)

    raw = random_similarity(rng, options.raw_scale_range, options.raw_translation_mm / ms)

    # regions: scan faces whose source triangle lies in the template region, largest piece
    regions: dict[str, RegionTruth] = {}
    region_meshes: dict[str, Mesh] = {}
    for name in REGIONS:
        sel = np.flatnonzero(prep.region_faces[name][face_src])
        largest = _largest_component_faces(scan_f[sel], scan_v.shape[0])
        face_mask = np.zeros(scan_f.shape[0], dtype=bool)
        face_mask[sel[largest]] = True
        if not face_mask.any():
            raise InputError(f"region {name!r} has no scan faces (holes too large, or the region mask lies "
                             "outside the scanned face part)", subject=sid)
        sub_mesh, used = scan.submesh(face_mask)
        region_meshes[name] = sub_mesh
        tri, w = _express_in_faces(template.faces, src[used], bary[used], sub_mesh.faces, face_src[face_mask])
        regions[name] = RegionTruth(used, tri, w, prep.region_vertices[name], sub_mesh.n_faces)

    # ---- write: staged subject folders, then atomic renames
    gt_final = out_root / GROUND_TRUTH_DIR / sid
    gt = _staging(gt_final)
    write_obj(gt / "retopo.obj", retopo, precision=options.precision)
    write_obj(gt / "scan.obj", scan, precision=options.precision)
    write_obj(gt / "scan_raw.obj", Mesh(raw.apply(scan_v), scan_f), precision=options.raw_precision)
    _write_json(gt / "transform.json", {
        "convention": "raw = s * R @ aligned + t (column vectors); aligned = R.T @ (raw - t) / s",
        "aligned": "scan.obj", "raw": "scan_raw.obj", "units": "scan units (mm = units * metrical_scale)",
        "metrical_scale": ms, "s": float(raw.scale), **raw.to_json(),
    })
    arrays: dict[str, np.ndarray] = {"scan_tri": src.astype(np.int64), "scan_bary": bary}
    for name, reg in regions.items():
        arrays[f"{name}_scan_vertices"] = reg.scan_vertices.astype(np.int64)
        arrays[f"{name}_tri"] = reg.tri.astype(np.int64)
        arrays[f"{name}_bary"] = reg.bary
        arrays[f"{name}_template_vertices"] = reg.template_vertices.astype(np.int64)
    save_npz_deterministic(gt / "regions.npz", arrays)

    reg_final = out_root / REGION_DIR / sid
    reg_dir = _staging(reg_final)
    for name, mesh in region_meshes.items():
        write_obj(reg_dir / f"{name}.obj", mesh, precision=options.precision)
    write_points_obj(out_root / KEYPOINT_DIR / f"{sid}.obj", keypoints)
    _replace_dir(reg_dir, reg_final)
    _replace_dir(gt, gt_final)

    return SubjectTruth(sid, ms, size_factor, retopo, keypoints, raw, regions, scan_v.shape[0], scan_f.shape[0],
                        gt_final, params)


def _previous_subject_ids(out_root: Path) -> set[str]:
    """Subject ids of an earlier synthetic benchmark in ``out_root`` (from its synth.json)."""
    try:
        meta = json.loads((out_root / SYNTH_JSON).read_text())
        if meta.get("format") == SYNTH_FORMAT:
            return {str(s["id"]) for s in meta.get("subjects", [])}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return set()


def _remove_subject(out_root: Path, sid: str) -> None:
    for folder in (out_root / REGION_DIR / sid, out_root / GROUND_TRUTH_DIR / sid):
        if folder.is_dir():
            shutil.rmtree(folder)
    (out_root / KEYPOINT_DIR / f"{sid}.obj").unlink(missing_ok=True)


def generate_benchmark(template_mesh: Mesh, template_keypoint_def: BarycentricKeypoints, masks, out_root: str | Path,
                       n_subjects: int, seed: int, options: SynthOptions | None = None, *,
                       template_name: str = "template", progress: bool = False) -> list[SubjectTruth]:
    """Write a synthetic REALY benchmark of ``n_subjects`` (ids "1".."N") under ``out_root``.

    Layout (aligned frame): ``REALY_HIFI3D_keypoints/<id>.obj``, ``REALY_scan_region/<id>/<region>.obj``,
    ``metrical_scale.txt``; ground truth in ``ground_truth/<id>/`` (``retopo.obj``, ``scan.obj``,
    ``scan_raw.obj``, ``transform.json``, ``regions.npz``); ``synth.json`` is written last and marks a
    complete benchmark. Every file is written atomically, subject folders are staged then renamed.
    The same seed gives byte-identical files.
    """
    from tqdm import tqdm

    options = options or SynthOptions()
    if not 0.0 <= options.jitter <= MAX_JITTER:
        raise InputError(f"jitter must be in [0, {MAX_JITTER}] (larger values can flip scan triangles), "
                         f"got {options.jitter}")
    if n_subjects < 1:
        raise InputError(f"need at least one subject, got {n_subjects}")
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    (out_root / KEYPOINT_DIR).mkdir(exist_ok=True)
    (out_root / REGION_DIR).mkdir(exist_ok=True)
    (out_root / GROUND_TRUTH_DIR).mkdir(exist_ok=True)
    previous_ids = _previous_subject_ids(out_root)
    if (out_root / SYNTH_JSON).exists():
        (out_root / SYNTH_JSON).unlink()  # the benchmark is incomplete until this run finishes

    prep = _prepare(template_mesh, template_keypoint_def, masks, options)
    truths = []
    for i in tqdm(range(1, n_subjects + 1), desc="synth subjects", unit="subject", disable=not progress):
        truths.append(_make_subject(i, template_mesh, template_keypoint_def, prep, options, seed, out_root))

    for sid in sorted(previous_ids - {t.subject_id for t in truths}):  # subjects of an earlier, larger run
        _remove_subject(out_root, sid)

    scales = [t.metrical_scale for t in truths]
    padded = scales + [scales[-1]] * max(0, MIN_METRICAL_SCALE_LINES - len(scales))
    write_text_atomic(out_root / METRICAL_SCALE_FILE, "".join(f"{s:.18e}\n" for s in padded))

    n_face_vertices = int(prep.subdivision.corner_vertices.size)
    _write_json(out_root / SYNTH_JSON, {
        "format": SYNTH_FORMAT,
        "template": template_name,
        "seed": int(seed),
        "n_subjects": int(n_subjects),
        "template_vertices": template_mesh.n_vertices,
        "template_face_vertices": n_face_vertices,
        "template_face_triangles": int(prep.face_tri.size),
        "mm_per_unit": prep.mm_per_unit,
        "mm_per_unit_source": ("SynthOptions.mm_per_unit (the template's known units)" if options.mm_per_unit else
                               f"outer eye corners {OUTER_EYE_KEYPOINTS} = {OUTER_EYE_DISTANCE_MM} mm"),
        "metrical_scale_padding_lines": len(padded) - len(scales),
        "keypoints": len(template_keypoint_def),
        "options": options.to_json(),
        "subjects": [{
            "id": t.subject_id, "metrical_scale": t.metrical_scale, "size_factor": t.size_factor,
            "scan_vertices": t.n_scan_vertices, "scan_faces": t.n_scan_faces,
            "scan_density": t.n_scan_vertices / n_face_vertices,
            "regions": {r: {"vertices": int(reg.scan_vertices.size), "faces": reg.n_faces}
                        for r, reg in t.regions.items()},
            "raw_transform": t.raw_transform.to_json(),
            "shape_parameters_mm": t.shape_parameters_mm,
        } for t in truths],
    })
    return truths


# ------------------------------------------------------------------------- loading the inputs


@dataclass
class SynthInputs:
    """A template, its keypoint definition and its region masks, ready for :func:`generate_benchmark`."""

    template: Any  # realy_build.data.Template
    mesh: Mesh
    keypoint_def: BarycentricKeypoints
    keypoints: np.ndarray
    masks: Any  # realy_build.template_masks.TemplateMasks
    name: str
    units_mm: float | None  # the template's known mm per unit (None: estimate from the eye corners)


def load_synth_inputs(template: str | Path, template_keypoints: str | Path | None = None,
                      realy_data: str | Path | None = None, masks_dir: str | Path | None = None) -> SynthInputs:
    """Load a template (``hifi3d``, ``menpo3d`` or an OBJ path), its keypoints and masks for the CLI.

    ``template_keypoints`` overrides the template's own keypoints: a REALY barycentric file, a list of
    vertex indices, or 3D points (``.npy``/``.txt``/``.obj``, projected onto the surface). Masks are
    read from ``masks_dir`` when given, otherwise generated from the template and its keypoints.
    """
    from .data import keypoints_on_surface, load_template
    from .template_masks import generate_template_masks, load_template_masks

    is_name = str(template).lower() in ("hifi3d", "menpo3d")
    tpl = load_template(template, realy_data=realy_data,
                        keypoints=None if is_name else template_keypoints)
    mesh = tpl.mesh
    kdef = tpl.keypoint_def
    if template_keypoints is not None and is_name:
        path = Path(template_keypoints)
        try:
            kdef = read_keypoint_definition(path, mesh.faces)
        except InputError:
            kdef = keypoints_on_surface(mesh, read_points(path))
    elif kdef is None:
        kdef = keypoints_on_surface(mesh, np.asarray(tpl.keypoints, dtype=np.float64))
    kdef.check_topology(mesh.n_faces, path=template_keypoints)
    keypoints = kdef.evaluate(mesh.vertices, mesh.faces)
    if masks_dir is not None:
        masks = load_template_masks(masks_dir, mesh.n_vertices, faces=mesh.faces)
    else:
        masks = generate_template_masks(mesh, keypoints)
    return SynthInputs(tpl, mesh, kdef, keypoints, masks, str(tpl.name), tpl.units_mm)


# ------------------------------------------------------------------------------- predictions


def ring_distance(faces: np.ndarray, n_vertices: int, seeds: np.ndarray, max_rings: int) -> np.ndarray:
    """Edge-ring distance of every vertex from the ``seeds`` set (0 inside; ``max_rings+1`` = farther)."""
    adj = vertex_adjacency(faces, n_vertices)
    dist = np.full(n_vertices, max_rings + 1, dtype=np.int64)
    front = np.zeros(n_vertices, dtype=bool)
    front[np.asarray(seeds, dtype=np.int64)] = True
    dist[front] = 0
    reached = front.copy()
    for r in range(1, max_rings + 1):
        front = (adj @ front.astype(np.float64) > 0) & ~reached
        dist[front] = r
        reached |= front
    return dist


def make_region_swap_prediction(retopo_a: Mesh, retopo_b: Mesh, masks, region: str, blend_rings: int = 2,
                                align: bool = False) -> Mesh:
    """``S_L`` of subject A with ``region`` taken from subject B (same topology), blended at the border.

    With ``align``, B's region is first moved by the rigid transform that best fits
    it onto A's region (Umeyama over the region's vertices), so the swap changes the region's
    shape, not its place on the face. Region vertices are then B's; the ``blend_rings`` rings of
    vertices around the region move from B to A with a smoothstep weight (no step, and no crack
    since the topology is shared); all other vertices are A's. This is the region-replacement
    experiment of the REALY paper (Tables 3-4).
    """
    if retopo_a.n_vertices != retopo_b.n_vertices or not np.array_equal(retopo_a.faces, retopo_b.faces):
        raise InputError("region swap needs two meshes in the same topology")
    if region not in masks.regions:
        raise InputError(f"unknown region {region!r} (have {', '.join(masks.regions)})")
    inside = np.asarray(masks.regions[region])
    vb = retopo_b.vertices
    if align:
        from .core.transforms import umeyama

        vb = umeyama(vb[inside], retopo_a.vertices[inside], with_scale=False).apply(vb)
    dist = ring_distance(retopo_a.faces, retopo_a.n_vertices, inside, blend_rings)
    u = dist / (blend_rings + 1.0)  # 0 in the region, 1 beyond the blend rings
    w_b = 1.0 - u * u * (3.0 - 2.0 * u)  # smoothstep from 1 (B) to 0 (A)
    w_b[dist > blend_rings] = 0.0
    w_b[dist == 0] = 1.0
    v = retopo_a.vertices + w_b[:, None] * (vb - retopo_a.vertices)
    v[dist == 0] = vb[dist == 0]
    v[dist > blend_rings] = retopo_a.vertices[dist > blend_rings]
    return retopo_a.copy(v)


@dataclass(frozen=True)
class SamplePrediction:
    subject_id: str
    path: Path
    kind: str
    error_mm: float
    transform: Similarity  # prediction = s R (aligned-frame shape) + t


PREDICTION_KINDS = ("perturbed", "mean", "exact")


def make_sample_predictions(truths: Sequence[SubjectTruth], template_mesh: Mesh, out_dir: str | Path, *,
                            kind: str = "perturbed", error_mm: float = 1.5, error_sigma_mm: float = 20.0,
                            n_error_rbfs: int = 8, seed: int = 0, transform: bool = True,
                            scale_range: tuple[float, float] = (0.5, 2.0), translation_mm: float = 500.0
                            ) -> list[SamplePrediction]:
    """Write ``<id>.obj`` predictions (template topology) for each subject, each in a random frame.

    ``kind``: ``"perturbed"`` = ``S_L`` plus a smooth random error (``n_error_rbfs`` Gaussian RBFs
    of width ``error_sigma_mm`` centred on random keypoints, 3D offsets of standard deviation
    ``error_mm``), ``"mean"`` = the template
    itself, ``"exact"`` = ``S_L``. With ``transform`` each is moved by a random similarity (as real
    reconstructions come in arbitrary frames); the evaluation must undo it.
    """
    if kind not in PREDICTION_KINDS:
        raise InputError(f"unknown prediction kind {kind!r} (choose {', '.join(PREDICTION_KINDS)})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for t in truths:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1_000_003, int(t.subject_id)]))
        if kind == "mean":
            v = template_mesh.vertices.copy()
        else:
            v = t.retopo.vertices.copy()
        if kind == "perturbed" and n_error_rbfs > 0:
            mm = 1.0 / t.metrical_scale
            pick = rng.choice(t.keypoints.shape[0], size=n_error_rbfs, replace=False)  # error on the face
            offs = rng.standard_normal((n_error_rbfs, 3)) * error_mm * mm
            v = v + _gaussian_field(v, t.keypoints[pick], np.full(n_error_rbfs, error_sigma_mm * mm), offs)
        sim = (random_similarity(rng, scale_range, translation_mm / t.metrical_scale) if transform
               else Similarity.identity())
        path = out_dir / f"{t.subject_id}.obj"
        write_obj(path, template_mesh.copy(sim.apply(v)))
        written.append(SamplePrediction(t.subject_id, path, kind, float(error_mm if kind == "perturbed" else 0.0), sim))
    return written


#: SynthOptions fields that shape the subjects (rather than how their scans are sampled)
SHAPE_FIELDS: tuple[str, ...] = ("size_factor_range", "scale_sd", "scale_limit", "global_rbf_count",
                                 "global_rbf_sigma_mm", "global_rbf_amplitude_sd_mm", "bumps", "amplitude_limit_sd")


def has_default_shape_model(out_root: str | Path) -> bool:
    """Whether the benchmark under ``out_root`` was generated with this code's default shape
    variation (its ``synth.json`` options); False when it is missing or unreadable. Benchmarks
    that reuse a generated folder call this so an older generator's subjects are not reused."""
    try:
        stored = json.loads((Path(out_root) / SYNTH_JSON).read_text())["options"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    current = json.loads(json.dumps(SynthOptions().to_json()))
    return all(stored.get(k) == current[k] for k in SHAPE_FIELDS)


def read_subject_truth(out_root: str | Path, subject_id: str) -> dict[str, Any]:
    """The ground truth of one subject as written by :func:`generate_benchmark` (for tests and later stages)."""
    from .core.mesh_io import read_obj

    gt = Path(out_root) / GROUND_TRUTH_DIR / str(subject_id)
    if not gt.is_dir():
        raise InputError("no ground truth for this subject (run `realy-build synth` first)", gt, str(subject_id))
    with np.load(gt / "regions.npz") as z:
        arrays = {k: z[k] for k in z.files}
    transform = json.loads((gt / "transform.json").read_text())
    return {"retopo": read_obj(gt / "retopo.obj", str(subject_id)), "scan": read_obj(gt / "scan.obj", str(subject_id)),
            "arrays": arrays,
            "raw_transform": Similarity.from_json(transform),
            "metrical_scale": float(transform["metrical_scale"])}
