"""The masks stage: the keypoints and the four region masks carried from S_L (template topology)
to the scan S_H, written in REALY's layout.

Which scan vertices belong to a region is decided in one place, :mod:`realy_build.core.region_cut`
(the paper's five steps: closest triangles and their ring, the scan's side, cavities, the disk at
the nose tip, the largest piece); the synthetic generator cuts its truth with the same function.
:func:`write_subject` writes the official REALY layout for one subject; it replaces a subject's
files only when an earlier run of this stage wrote them (:data:`MASKS_OWNER`, a hidden marker file
in the subject's region folder, which REALY's evaluation never reads: it opens the region files by
name).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from . import provenance
from .core.errors import UsageError
from .core.fileio import OUTPUT_MARKER, replaceable_problem, staged_dir, write_text_atomic
from .core.guard import check_id
from .core.layout import KEYPOINT_DIR, REGION_DIR, REGIONS
from .core.mesh import Mesh
from .core.obj import write_obj, write_points_obj
from .core.region_cut import MIN_REGION_COVERAGE, NOSE_TIP, Transfer, disk_radius, partial_line, transfer

__all__ = ["MASKS_OWNER", "MIN_REGION_COVERAGE", "NOSE_TIP", "Transfer", "check_subject_outputs", "disk_radius",
           "partial_line", "transfer", "write_subject"]

#: The command whose earlier output a subject's layout files may replace (the region folder's marker).
MASKS_OWNER = "realy-build masks"
#: Bytes a subject id must leave free in a file name: ``.<id>.obj.part-<pid>.<random>`` (the
#: keypoint file's temporary name) is the longest name made from it.
SUBJECT_NAME_RESERVE = 30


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


def write_subject(root: Path, subject: str, scan: Mesh, result: Transfer, precision: int = 8,
                  keypoint_source: str = "S_L, by closest point on the scan") -> dict:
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
        partial = result.partial_regions()
        write_text_atomic(stage / "transfer.json", json.dumps({
            "subject": subject, "steps": result.steps, "index_base": 0, "keypoints": keypoint_source,
            "coverage": result.coverage, "partial": bool(partial), "partial_regions": partial,
            "coverage_note": f"per region, the fraction of its template area (inside the nose-tip disk) that the "
                             f"scan covers; below {MIN_REGION_COVERAGE:g} the scan is partial there",
            "made_by": provenance()}, indent=1) + "\n")
    write_points_obj(keypoints, result.keypoints)  # after the marked region folder: a rerun may replace it
    return result.steps
