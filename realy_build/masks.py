"""Carry the keypoints and the four region masks from S_L (template topology) to the scan S_H.

The five steps of the paper's supplementary ("Transferring Keypoints and Region Masks"), each a
function below:

1. :func:`candidates_from_retopo` -- every region vertex of S_L -> its closest triangle on S_H;
   those triangles and their one-ring neighbours are the candidate region;
2. :func:`add_from_scan` -- the other direction: scan vertices (inside a bounding box around the
   step-1 candidates) whose closest point on S_L lies on a region face are added;
3. :func:`remove_cavities` -- scan vertices whose closest point on S_L lies on a cavity
   pseudo-face (eyeballs, nostrils, mouth cavity) are removed;
4. :func:`crop_to_disk` -- a ball at the nose tip of radius 0.7 x (outer-eye distance + nose
   length), the nose length from the nose bridge (iBUG 27) to the lower nose cartilage (iBUG 33);
5. :func:`largest_component` -- the largest connected piece of the scan faces left.

A region face of S_L is a template face whose three vertices are in the region's vertex set (the
masks' convention). Keypoints go to S_H by closest point. :func:`write_subject` writes the
official REALY layout for one subject; it replaces a subject's files only when an earlier run of
this stage wrote them (:data:`MASKS_OWNER`, a hidden marker file in the subject's region folder,
which REALY's evaluation never reads: it opens the region files by name).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from . import provenance
from .core.errors import InputError, UsageError
from .core.fileio import OUTPUT_MARKER, replaceable_problem, staged_dir, write_text_atomic
from .core.geometry import SurfaceQuery, largest_piece
from .core.guard import check_id
from .core.layout import KEYPOINT_DIR, REGION_DIR, REGIONS
from .core.mesh import Mesh
from .core.obj import write_obj, write_points_obj

NOSE_TIP, NOSE_BRIDGE, NOSE_BOTTOM, OUTER_EYES = 30, 27, 33, (36, 45)  # iBUG-68
DISK_FACTOR = 0.7
BOX_MARGIN = 0.1  # step 2's bounding box: step 1's box grown by this fraction of its size

#: The command whose earlier output a subject's layout files may replace (the region folder's marker).
MASKS_OWNER = "realy-build masks"
#: Bytes a subject id must leave free in a file name: ``.<id>.obj.part-<pid>.<random>`` (the
#: keypoint file's temporary name) is the longest name made from it.
SUBJECT_NAME_RESERVE = 30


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


@dataclass
class Transfer:
    region_faces: dict[str, np.ndarray]  # boolean over the scan's faces
    region_vertices: dict[str, np.ndarray]  # sorted scan vertex indices
    keypoints: np.ndarray  # on the scan surface
    steps: dict[str, dict[str, int]]  # per region, vertex counts after each step


def transfer(scan: Mesh, retopo: Mesh, masks, retopo_keypoints: np.ndarray, subject: str | None = None) -> Transfer:
    """The five steps for every region, and the keypoints by closest point."""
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
    return Transfer(faces, verts, keypoints, steps)


def _paths(root: Path, subject: str) -> tuple[Path, Path]:
    return Path(root) / REGION_DIR / subject, Path(root) / KEYPOINT_DIR / f"{subject}.obj"


def check_subject_outputs(root: str | Path, subject: str) -> None:
    """Before any work: a :class:`UsageError` when writing ``subject``'s layout under ``root`` would
    replace something this stage did not write (a region folder without its marker, a keypoint
    file beside no marked region folder: a real benchmark's subject), when the layout's folders
    are files, or when ``subject`` is not a plain name."""
    check_id(subject, "the subject id", reserve=SUBJECT_NAME_RESERVE)
    region, keypoints = _paths(root, subject)
    for folder in (region.parent, keypoints.parent):
        if os.path.lexists(folder) and not folder.is_dir():
            raise UsageError("exists and is not a folder, where the REALY layout has one", folder)
    problem = replaceable_problem(region, MASKS_OWNER)
    if problem is not None:
        raise UsageError(f"subject {subject}'s region folder {problem}", region)
    ours = os.path.lexists(region / OUTPUT_MARKER)
    if os.path.lexists(keypoints) and (keypoints.is_symlink() or not keypoints.is_file()):
        raise UsageError("exists and is not a regular file, where the subject's keypoints go", keypoints)
    if os.path.lexists(keypoints) and not ours:
        raise UsageError(f"subject {subject}'s keypoint file exists and is not an output of {MASKS_OWNER} (no "
                         f"marked {REGION_DIR}/{subject}/ beside it): it is left alone; choose a new root or "
                         "another subject id", keypoints)


def write_subject(root: Path, subject: str, scan: Mesh, result: Transfer, precision: int = 8) -> dict:
    """The REALY layout for one subject: ``REALY_HIFI3D_keypoints/<id>.obj``,
    ``REALY_scan_region/<id>/<region>.obj`` and, beside them, ``<region>_vertices.txt`` and
    ``<region>_faces.txt`` (0-based indices into the scan). The region folder is written in a
    staging folder and renamed, then the keypoint file is written atomically; both replace only an
    earlier output of this stage (:func:`check_subject_outputs`)."""
    check_subject_outputs(root, subject)
    region, keypoints = _paths(root, subject)
    with staged_dir(region, owner=MASKS_OWNER) as stage:
        for name in REGIONS:
            mesh, _ = scan.submesh(result.region_faces[name])
            write_obj(stage / f"{name}.obj", mesh, precision=precision)
            write_text_atomic(stage / f"{name}_vertices.txt", "\n".join(map(str, result.region_vertices[name])) + "\n")
            write_text_atomic(stage / f"{name}_faces.txt",
                              "\n".join(map(str, np.flatnonzero(result.region_faces[name]))) + "\n")
        write_text_atomic(stage / "transfer.json", json.dumps({"subject": subject, "steps": result.steps,
                                                               "index_base": 0, "made_by": provenance()},
                                                              indent=1) + "\n")
    write_points_obj(keypoints, result.keypoints)  # after the marked region folder: a rerun may replace it
    return result.steps
