"""A subject of a benchmark built by ``realy-build run``: import it to check its keypoints by hand,
and save the refinement for the next run to publish.

``realy.import_built_subject(directory=BENCH, subject=ID)`` reads, and checks, before anything is
added to the scene:

* ``BENCH/work/<id>/align/aligned.obj``: the scan in the benchmark's frame, imported keeping its
  vertex order (an identity transform: object space is the benchmark's frame);
* the 85 keypoints: ``BENCH/refined/<id>.obj`` (a refinement saved earlier) when it is there, else
  the published ``BENCH/REALY_HIFI3D_keypoints/<id>.obj``; they fill the object's keypoint slots (as
  Load Keypoints does: kept exactly, each attached to its closest surface point);
* ``BENCH/work/<id>/wrap/keypoint_uncertainty.json`` when present: each slot's uncertainty (mm) and
  the ``check`` keypoints, which the Keypoints panel's list and the viewport overlay highlight.

The object records the benchmark folder (``realy_bench``), the subject (``realy_subject``) and the
SHA-256 of the ``aligned.obj`` it was imported from (``realy_aligned_sha256``).

``realy.save_refinement`` writes the active built subject's 85 slot positions to
``BENCH/refined/<id>.obj`` (``v x y z`` rows, shortest exact floats, atomically). The next
``realy-build run`` with the same arguments re-runs only that subject's masks stage and publishes
them as ``REALY_HIFI3D_keypoints/<id>.obj``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import bpy
import numpy as np
from bpy.props import StringProperty

from . import meshdata, surface
from .realy_build.core.errors import InputError
from .realy_build.core.fileio import write_text_atomic
from .realy_build.core.guard import check_id, check_input_dir, check_input_file, check_output_file, read_input_bytes
from .realy_build.core.keypoints import N_REALY, format_points, read_points
from .realy_build.core.layout import KEYPOINT_DIR
from .realy_build.core.mesh import decode_text, read_mesh

#: The benchmark's working folders (realy_build.pipeline_tasks: BENCH/work/<id>/<stage>/).
WORK_DIR = "work"
ALIGNED = ("align", "aligned.obj")
#: pipeline_tasks.UNCERTAINTY_FILE, in the wrap stage's folder
UNCERTAINTY = ("wrap", "keypoint_uncertainty.json")
#: pipeline_tasks.REFINED_DIR: BENCH/refined/<id>.obj, the keypoints refined by hand
REFINED_DIR = "refined"


def built_files(root: Path, subject: str) -> dict[str, Path | None]:
    """The files of a built subject: ``aligned``, ``keypoints`` (the refinement when there is one,
    else the published file) and ``uncertainty`` (None when the wrap wrote none)."""
    work = root / WORK_DIR / subject
    refined = root / REFINED_DIR / f"{subject}.obj"
    published = root / KEYPOINT_DIR / f"{subject}.obj"
    uncertainty = work.joinpath(*UNCERTAINTY)
    return {"aligned": work.joinpath(*ALIGNED), "keypoints": refined if os.path.lexists(refined) else published,
            "refined": refined, "uncertainty": uncertainty if os.path.lexists(uncertainty) else None}


def file_sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_uncertainty(path: Path, subject: str, n: int = N_REALY) -> dict:
    """``{"uncertainty_mm": [n floats], "check": [indices], "threshold_mm": float or None}`` of a
    ``keypoint_uncertainty.json``; every problem is one InputError naming the file and subject."""
    text = decode_text(read_input_bytes(path, "keypoint uncertainty file", subject), path, subject,
                       "keypoint uncertainty file")
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise InputError(f"not valid JSON ({getattr(exc, 'msg', exc)}, line {getattr(exc, 'lineno', '?')})", path,
                         subject) from None
    if not isinstance(doc, dict):
        raise InputError(f"expected a JSON object, found {type(doc).__name__}", path, subject)
    if "subject" in doc and str(doc["subject"]) != subject:
        raise InputError(f"it is subject {doc['subject']!r}'s, not {subject!r}'s", path, subject)
    if doc.get("index_base", 0) != 0:
        raise InputError(f"index_base {doc['index_base']!r}: keypoint indices are 0-based here", path, subject)
    unc = doc.get("uncertainty_mm")
    if not isinstance(unc, list) or len(unc) != n:
        count = f"{len(unc)} values" if isinstance(unc, list) else f"a {type(unc).__name__}"
        raise InputError(f"uncertainty_mm: one value per keypoint expected ({n}), found {count}", path, subject)
    bad = [i for i, u in enumerate(unc) if not _number(u) or u < 0]
    if bad:
        raise InputError(f"uncertainty_mm: keypoint {bad[0]} has {unc[bad[0]]!r}, not a finite number >= 0", path,
                         subject)
    check = doc.get("check", [])
    if not isinstance(check, list) or not all(isinstance(k, int) and not isinstance(k, bool) for k in check):
        raise InputError("check: a list of keypoint indices expected", path, subject)
    out = [k for k in check if not 0 <= k < n]
    if out:
        raise InputError(f"check: keypoint {out[0]} does not exist (0..{n - 1})", path, subject)
    threshold = doc.get("threshold_mm")
    return {"uncertainty_mm": [float(u) for u in unc], "check": list(dict.fromkeys(int(k) for k in check)),
            "threshold_mm": float(threshold) if _number(threshold) else None}


def read_built_subject(root: Path, subject: str) -> dict:
    """Everything a built subject's import needs, read and checked (one-line InputErrors)."""
    check_input_dir(root, "benchmark folder", usage=False)
    check_id(subject, "subject", root, usage=False)
    files = built_files(root, subject)
    aligned = files["aligned"]
    check_input_file(aligned, "aligned scan", subject,
                     missing="no aligned scan: is this a folder realy-build run built, and subject "
                             f"{subject} one of its subjects?")
    data = read_input_bytes(aligned, "aligned scan", subject)
    mesh = read_mesh(aligned, subject)
    if not len(mesh.faces):
        raise InputError("the aligned scan has no faces to put keypoints on", aligned, subject)
    kp = files["keypoints"]
    check_input_file(kp, "keypoint file", subject)
    points = read_points(kp, subject)
    if len(points) != N_REALY:
        raise InputError(f"wrong keypoint count: {len(points)} (expected {N_REALY})", kp, subject)
    unc = None if files["uncertainty"] is None else read_uncertainty(files["uncertainty"], subject)
    return {"root": root, "subject": subject, "files": files, "mesh": mesh, "points": points, "uncertainty": unc,
            "aligned_sha256": file_sha256(data)}


def add_built_subject(context, data: dict):
    """The aligned scan as a new active object, its keypoint slots filled and marked."""
    subject, files = data["subject"], data["files"]
    obj = meshdata.new_mesh_object(context, f"{subject} aligned", data["mesh"].vertices, data["mesh"].faces,
                                   files["aligned"].resolve())
    obj["realy_subject"] = subject
    obj["realy_bench"] = str(data["root"].resolve())
    obj["realy_aligned_sha256"] = data["aligned_sha256"]
    unc = data["uncertainty"]
    if unc is not None:  # before the slots are made: meshdata.ensure_slots copies them into the list
        obj["realy_kp_uncertainty_mm"] = unc["uncertainty_mm"]
        obj["realy_kp_check"] = unc["check"]
        if unc["threshold_mm"] is not None:
            obj["realy_kp_check_threshold_mm"] = unc["threshold_mm"]
    tri, w, xyz = surface.nearest(obj, data["points"])
    meshdata.set_keypoints(obj, tri, w, data["points"])
    obj["realy_kp_source"] = str(files["keypoints"].resolve())
    check = meshdata.check_slots(obj)
    obj.realy.active_slot = int(check[0]) if len(check) else 0
    return obj


def is_built_subject(obj) -> bool:
    return meshdata.is_mesh(obj) and "realy_bench" in obj and "realy_subject" in obj


def refinement_text(points: np.ndarray) -> str:
    """``v x y z`` rows, each coordinate the shortest text that reads back to the same float64."""
    return "".join(f"v {row}\n" for row in format_points(points).splitlines())


def refinement(obj) -> tuple[Path, str, np.ndarray]:
    """``(output path, subject, points (85, 3))`` of the active built subject, checked."""
    if not is_built_subject(obj):
        raise InputError(f"cannot save a refinement: {obj.name!r} is not a built subject (import one with Import > "
                         "Built Subject)")
    subject = str(obj["realy_subject"])
    root = Path(obj["realy_bench"])
    check_id(subject, "subject", root, usage=False)
    meshdata.check_topology(obj, "save the refinement")
    tri, _w, xyz = meshdata.keypoints_of(obj)
    if len(tri) != N_REALY:
        raise InputError(f"cannot save a refinement: {len(tri)} keypoint slots, {N_REALY} expected (load the "
                         "subject's keypoints again, or re-import it)")
    empty = np.flatnonzero(tri < 0)
    if empty.size:
        names = ", ".join(obj.realy.slots[int(k)].name for k in empty[:3]) if len(obj.realy.slots) == len(tri) \
            else ", ".join(str(int(k)) for k in empty[:3])
        raise InputError(f"cannot save a refinement: {empty.size} of {len(tri)} slots are empty ({names}"
                         f"{', ...' if empty.size > 3 else ''}); place them first")
    if not np.isfinite(xyz).all():
        raise InputError("cannot save a refinement: a keypoint has a NaN or infinite coordinate")
    check_input_dir(root, "benchmark folder", subject, usage=False)
    aligned = root / WORK_DIR / subject / Path(*ALIGNED)
    now = file_sha256(read_input_bytes(aligned, "aligned scan", subject))
    if obj.get("realy_aligned_sha256") not in (None, now):
        raise InputError("cannot save a refinement: the aligned scan changed since the subject was imported (the "
                         "benchmark was rebuilt?); import the subject again", aligned, subject)
    out = root / REFINED_DIR / f"{subject}.obj"
    check_output_file(out, "refined keypoint file", inputs=[aligned])
    return out, subject, xyz


class REALY_OT_import_built_subject(meshdata.FileBrowser, bpy.types.Operator):
    """Import a subject of a benchmark built by realy-build run (its aligned scan and 85 keypoints, the refined ones
    when saved) to check its keypoints by hand: the uncertain ones are marked"""

    bl_idname = "realy.import_built_subject"
    bl_label = "Import Built Subject"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH", description="the benchmark folder realy-build run wrote (its --out)")
    subject: StringProperty(name="Subject", description="the subject id (work/<id>/ in the benchmark folder)")

    def execute(self, context):
        try:
            if not self.subject:
                raise InputError("import a built subject: give the subject id (a folder of work/ in the benchmark)")
            data = read_built_subject(Path(bpy.path.abspath(self.directory)), self.subject)
            obj = add_built_subject(context, data)
        except (InputError, OSError, ValueError) as exc:
            return meshdata.report_error(self, exc)
        check = meshdata.check_slots(obj)
        source = "refined" if data["files"]["keypoints"] == data["files"]["refined"] else "published"
        if data["uncertainty"] is None:
            note = "no keypoint uncertainty (the wrap wrote none)"
        elif len(check):
            note = f"check keypoints {', '.join(str(int(k)) for k in check)}"
        else:
            note = "no keypoint to check"
        self.report({"INFO"}, f"REALY: imported built subject {self.subject}: {obj['realy_vertices']} vertices, "
                              f"{N_REALY} {source} keypoints; {note}")
        return {"FINISHED"}


class REALY_OT_save_refinement(bpy.types.Operator):
    """Save the built subject's 85 keypoints as its refinement (BENCH/refined/<id>.obj): the next realy-build run
    publishes them"""

    bl_idname = "realy.save_refinement"
    bl_label = "Save Refinement"
    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "save a refinement")
            out, subject, xyz = refinement(obj)
            write_text_atomic(out, refinement_text(xyz))
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        self.report({"INFO"}, f"REALY: saved {len(xyz)} keypoints to {out}; run realy-build run again to republish "
                              f"subject {subject}")
        return {"FINISHED"}


CLASSES = (REALY_OT_import_built_subject, REALY_OT_save_refinement)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
