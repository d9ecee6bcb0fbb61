"""Which scan vertices belong to each region: the one definition of the region cut.

A scan region is what the paper's five steps (supplementary, "Transferring Keypoints and Region
Masks") cut out of the scan S_H given S_L (the scan in the template's topology) and the template's
region masks:

1. :func:`candidates_from_retopo` -- every interior region vertex of S_L -> its closest triangle on
   S_H; those triangles and their one-ring neighbours are the candidate region;
2. :func:`add_from_scan` -- the other direction: scan vertices (inside a bounding box around the
   step-1 candidates) whose closest point on S_L lies on a region face are added;
3. :func:`remove_cavities` -- scan vertices whose closest point on S_L lies on a cavity
   pseudo-face (eyeballs, nostrils, mouth cavity) are removed;
4. :func:`crop_to_disk` -- a ball at the nose tip of radius 0.7 x (outer-eye distance + nose
   length), the nose length from the nose bridge (iBUG 27) to the lower nose cartilage (iBUG 33);
5. :func:`largest_component` -- the largest connected piece of the scan faces left.

A region face of S_L is a template face whose three vertices are in the region's vertex set (the
masks' convention). Keypoints go to S_H by closest point.

Both sides of a comparison call :func:`transfer`: the masks stage with the S_L that the wrap
estimated, and the synthetic generator (``realy-build synth``) with its exact S_L. A synthetic
benchmark and one built from its raw scans therefore differ only by what the pipeline estimates
(S_L and its keypoints), never by the definition. On a synthetic scan (S_L subdivided), steps 1-3
give exactly the scan faces whose source triangle is a region triangle (IoU 1.0 on the five
subjects of BENCHMARKS.md, "One region cut"); the disk of step 4 is what REALY adds to that: it cuts
the top of the forehead and the outer cheeks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .geometry import SurfaceQuery, largest_piece
from .layout import REGIONS
from .mesh import Mesh

NOSE_TIP, NOSE_BRIDGE, NOSE_BOTTOM, OUTER_EYES = 30, 27, 33, (36, 45)  # iBUG-68
DISK_FACTOR = 0.7
BOX_MARGIN = 0.1  # step 2's bounding box: step 1's box grown by this fraction of its size


def _face_neighbours(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Face-vertex incidence (m x n)."""
    m = faces.shape[0]
    return sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), faces.ravel())), shape=(m, n_vertices))


def candidates_from_retopo(scan: Mesh, scan_query: SurfaceQuery, retopo: Mesh,
                           region_vertices: np.ndarray) -> np.ndarray:
    """Step 1: scan vertices of the closest scan triangles of the region's S_L vertices and of
    those triangles' one-ring neighbours (triangles sharing a vertex)."""
    hit = np.zeros(scan.n_faces, dtype=bool)
    hit[scan_query.closest(retopo.vertices[region_vertices]).faces] = True
    inc = _face_neighbours(scan.faces, scan.n_vertices)
    ring_vertices = np.asarray(inc[hit].sum(axis=0)).ravel() > 0  # vertices of the hit triangles
    ring_faces = inc @ ring_vertices.astype(np.float64) > 0  # triangles touching them
    keep = np.zeros(scan.n_vertices, dtype=bool)
    keep[scan.faces[ring_faces].ravel()] = True
    return keep


def add_from_scan(scan: Mesh, candidates: np.ndarray, retopo: Mesh, distance_to_retopo: np.ndarray,
                  region_faces: np.ndarray) -> np.ndarray:
    """Step 2: add the scan vertices inside step 1's (grown) bounding box whose closest point on
    S_L lies on a region face: no farther from the region's faces than from S_L as a whole (so a
    point on an edge between a region face and an outside face counts as inside)."""
    if not candidates.any() or not region_faces.any():
        return candidates.copy()
    pts = scan.vertices[candidates]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = (hi - lo) * BOX_MARGIN
    box = np.flatnonzero(((scan.vertices >= lo - pad) & (scan.vertices <= hi + pad)).all(axis=1))
    d_region = SurfaceQuery(retopo.vertices, retopo.faces[region_faces]).closest(scan.vertices[box]).distances
    tol = 1e-9 * float(np.linalg.norm(hi - lo))
    out = candidates.copy()
    out[box[d_region <= distance_to_retopo[box] + tol]] = True
    return out


def remove_cavities(keep: np.ndarray, nearest_on_retopo: np.ndarray, cavity_faces: np.ndarray) -> np.ndarray:
    """Step 3: drop scan vertices whose closest point on S_L lies on a cavity pseudo-face."""
    return keep & ~cavity_faces[nearest_on_retopo]


def disk_radius(keypoints: np.ndarray) -> float:
    """0.7 x (outer-eye distance + nose length), from S_L's iBUG-68 keypoints."""
    eye = np.linalg.norm(keypoints[OUTER_EYES[0]] - keypoints[OUTER_EYES[1]])
    nose = np.linalg.norm(keypoints[NOSE_BRIDGE] - keypoints[NOSE_BOTTOM])
    return float(DISK_FACTOR * (eye + nose))


def crop_to_disk(scan: Mesh, keep: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Step 4: keep what lies within the radius of the nose tip."""
    return keep & (np.linalg.norm(scan.vertices - keypoints[NOSE_TIP], axis=1) <= disk_radius(keypoints))


def largest_component(scan: Mesh, keep: np.ndarray) -> np.ndarray:
    """Step 5: the scan faces with all three vertices kept, largest connected piece (boolean over
    the scan's faces)."""
    faces_in = keep[scan.faces].all(axis=1)
    if not faces_in.any():
        return faces_in
    return largest_piece(scan.faces, scan.n_vertices, faces_in)


def interior_vertices(retopo: Mesh, region_faces: np.ndarray) -> np.ndarray:
    """The region's vertices on S_L whose every face is a region face. Step 1 starts from these:
    a vertex on the region's border also belongs to outside faces, and its closest scan triangle
    plus one ring would reach a ring of scan triangles past the border; step 2 fills the region
    up to its border from the scan's side."""
    inc = _face_neighbours(retopo.faces, retopo.n_vertices).T.tocsr()  # vertex x face
    total = np.asarray(inc.sum(axis=1)).ravel()
    inside = inc @ region_faces.astype(np.float64)
    return np.flatnonzero((total > 0) & (inside == total))


#: a region is covered where the scan lies within this distance of S_L (mm), away from the scan's rim
COVERAGE_DISTANCE_MM = 2.0
#: a point of S_L whose closest scan point is on the scan's rim is covered when it lies no further
#: than this (mm) past the rim along the scan's surface: S_L beside a hole the scan has on purpose
#: (nostrils, mouth cavity cut away) lies on the scan, S_L beyond a cut-off edge lies past it
RIM_OVERHANG_MM = 0.5
#: a scan covering less of a region's template area than this is partial (one side of a face, a
#: cut-off chin): a benchmark takes it only when told to (``realy-build run --allow-partial``)
MIN_REGION_COVERAGE = 0.95


@dataclass
class Transfer:
    region_faces: dict[str, np.ndarray]  # boolean over the scan's faces
    region_vertices: dict[str, np.ndarray]  # sorted scan vertex indices
    keypoints: np.ndarray  # on the scan surface
    steps: dict[str, dict[str, int]]  # per region, vertex counts after each step
    coverage: dict[str, float] | None = None  # per region, the fraction of its template area the scan covers

    def partial_regions(self, minimum: float = MIN_REGION_COVERAGE) -> dict[str, float]:
        """The regions the scan covers less than ``minimum`` of (their covered fractions)."""
        return {r: c for r, c in (self.coverage or {}).items() if c < minimum}


def partial_line(coverage: dict[str, float], minimum: float = MIN_REGION_COVERAGE) -> str:
    """``partial scan: forehead 62 %, cheek 51 % of the template's region covered`` (the regions below
    ``minimum``), or "" when none is."""
    low = [f"{r} {100 * c:.0f} %" for r, c in coverage.items() if c < minimum]
    return f"partial scan: {', '.join(low)} of the template's region covered" if low else ""


def region_coverage(scan: Mesh, scan_query: SurfaceQuery, retopo: Mesh, masks, retopo_keypoints: np.ndarray,
                    mm_per_unit: float | None = None) -> dict[str, float]:
    """Per region, the fraction of its area on S_L (inside the disk of step 4, the part REALY
    compares) under which the scan lies: within :data:`COVERAGE_DISTANCE_MM` of S_L, and, where the
    closest scan point is on a triangle at the scan's rim or a hole, no more than
    :data:`RIM_OVERHANG_MM` past that rim along the scan's surface (the offset's part in the scan
    triangle's plane). A full face scan covers ~1.0 of every region, its nostril and mouth holes
    included; one side of a face about half of each. ``mm_per_unit``: of both meshes (default: the
    outer eye corners of S_L's keypoints taken as 90 mm apart)."""
    from .face import mm_per_unit_from_keypoints
    from .figure import face_normals
    from .geometry import boundary_vertices

    mm = float(mm_per_unit) if mm_per_unit else mm_per_unit_from_keypoints(retopo_keypoints)
    v, f = retopo.vertices, retopo.faces
    tri = v[f]
    centroid = tri.mean(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    in_disk = np.linalg.norm(centroid - retopo_keypoints[NOSE_TIP], axis=1) <= disk_radius(retopo_keypoints)
    rim = boundary_vertices(scan.faces, scan.n_vertices)[scan.faces].any(axis=1)
    face_normal = face_normals(scan.vertices, scan.faces)
    out = {}
    for name in REGIONS:
        sel = np.flatnonzero(masks.region_faces(name) & in_disk)
        if sel.size == 0 or area[sel].sum() <= 0:
            out[name] = 0.0
            continue
        cp = scan_query.closest(centroid[sel])
        offset = centroid[sel] - cp.points
        normal = face_normal[cp.faces]
        overhang = np.linalg.norm(offset - np.sum(offset * normal, axis=1, keepdims=True) * normal, axis=1)
        covered = (cp.distances * mm <= COVERAGE_DISTANCE_MM) & (~rim[cp.faces] | (overhang * mm <= RIM_OVERHANG_MM))
        out[name] = float(area[sel][covered].sum() / area[sel].sum())
    return out


def transfer(scan: Mesh, retopo: Mesh, masks, retopo_keypoints: np.ndarray, subject: str | None = None,
             mm_per_unit: float | None = None) -> Transfer:
    """The five steps for every region, the keypoints by closest point, and how much of each region
    the scan covers (:func:`region_coverage`)."""
    if retopo.n_vertices != int(masks.n_vertices):
        raise InputError(f"S_L has {retopo.n_vertices} vertices but the template masks are for {masks.n_vertices}",
                         retopo.path, subject)
    if retopo_keypoints.shape[0] < 68:
        raise InputError("the region disk needs iBUG-68 keypoints on S_L", retopo.path, subject)
    if scan.n_vertices < 3 or scan.n_faces == 0:
        raise InputError(f"the scan has {scan.n_vertices} vertices and {scan.n_faces} faces: no surface to cut "
                         "regions from", scan.path, subject)
    for mesh, what in ((scan, "the scan"), (retopo, "S_L")):
        if not np.isfinite(mesh.vertices).all():
            raise InputError(f"{what} has non-finite vertex coordinates", mesh.path, subject)
    scan_query = SurfaceQuery(scan.vertices, scan.faces)
    on_retopo = SurfaceQuery(retopo.vertices, retopo.faces).closest(scan.vertices)
    nearest = on_retopo.faces
    cavity = np.zeros(retopo.n_faces, dtype=bool)
    for name in masks.cavities:
        cavity |= masks.region_faces(name)
    faces, verts, steps = {}, {}, {}
    for name in REGIONS:
        rv = interior_vertices(retopo, masks.region_faces(name))
        s1 = candidates_from_retopo(scan, scan_query, retopo, rv)
        s2 = add_from_scan(scan, s1, retopo, on_retopo.distances, masks.region_faces(name))
        s3 = remove_cavities(s2, nearest, cavity)
        s4 = crop_to_disk(scan, s3, retopo_keypoints)
        f5 = largest_component(scan, s4)
        if not f5.any():
            raise InputError(f"region {name!r} is empty on the scan (is S_L aligned with it?)", scan.path, subject)
        faces[name] = f5
        verts[name] = np.unique(scan.faces[f5].ravel())
        steps[name] = {"candidates": int(s1.sum()), "added_from_scan": int(s2.sum()), "without_cavities": int(s3.sum()),
                       "in_disk": int(s4.sum()), "largest_component": int(verts[name].size)}
    keypoints = scan_query.closest(retopo_keypoints).points
    coverage = region_coverage(scan, scan_query, retopo, masks, retopo_keypoints, mm_per_unit)
    return Transfer(faces, verts, keypoints, steps, coverage)
