"""Error maps: ``realy-eval``'s ``error_maps/<subject>/<region>.ply`` (per-vertex ``error_mm``) as
a heat-map on the active region mesh, and a ``results.json`` subject's per-region summary.

The heat-map is the colour attribute ``REALY error`` (jet from 0 mm to the object's ``max_mm``, the
same colour map as the PLY's own colours: :mod:`realy_build.core.colormap`); the errors themselves
are kept in the float attribute ``error_mm`` so the max-mm slider recolours without reloading.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
from bpy.props import StringProperty

from . import meshdata
from .realy_build.core.colormap import error_rgb
from .realy_build.core.errors import InputError
from .realy_build.core.guard import check_input_file
from .realy_build.core.layout import REGIONS
from .realy_build.core.mesh import read_text_input
from .realy_build.core.ply import read_ply_vertices

HEAT_MAP = "REALY error"
ERROR_ATTRIBUTE = "error_mm"
#: Vertices of the error map and of the mesh must agree within this fraction of the mesh's size.
SAME_MESH_TOLERANCE = 1e-5


def paint_heat_map(obj, max_mm: float) -> np.ndarray:
    me = obj.data
    err = np.empty(len(me.vertices), dtype=np.float32)
    me.attributes[ERROR_ATTRIBUTE].data.foreach_get("value", err)
    rgb = error_rgb(err, max_mm)
    meshdata.set_point_colors(obj, HEAT_MAP, rgb)
    return rgb


def read_error_map(path: Path, V: np.ndarray) -> np.ndarray:
    check_input_file(path, "error map", usage=False)
    verts, props = read_ply_vertices(path)
    if ERROR_ATTRIBUTE not in props:
        raise InputError(f"not an error map: the PLY has no per-vertex '{ERROR_ATTRIBUTE}' property", path)
    if len(verts) != len(V):
        raise InputError(f"error map of a mesh with {len(verts)} vertices, the active object has {len(V)} (import the "
                         "region it was computed on: REALY_scan_region/<subject>/<region>.obj)", path)
    size = float(np.ptp(V, axis=0).max()) if len(V) else 0.0
    gap = float(np.abs(verts - V).max()) if len(V) else 0.0
    if gap > SAME_MESH_TOLERANCE * max(size, 1e-12):
        raise InputError(f"error map of another mesh: its vertices differ from the active object's by up to {gap:.4g} "
                         "units", path)
    err = np.asarray(props[ERROR_ATTRIBUTE], dtype=np.float64)
    if not np.isfinite(err).all() or (err < 0).any():
        raise InputError("error_mm holds negative or non-finite values", path)
    return err


def apply_error_map(obj, err: np.ndarray, source: str) -> None:
    with meshdata.object_mode(obj):
        _apply_error_map(obj, err, source)


def _apply_error_map(obj, err: np.ndarray, source: str) -> None:
    attr = meshdata.point_attribute(obj.data.attributes, ERROR_ATTRIBUTE, "FLOAT")
    attr.data.foreach_set("value", np.asarray(err, dtype=np.float32))
    obj["realy_error_map"] = source
    paint_heat_map(obj, obj.realy.max_mm)


def read_results(path: Path, subject: str) -> dict:
    """One subject's record of a ``results.json``."""
    try:
        doc = json.loads(read_text_input(path, "results.json"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg} at line {exc.lineno})", path) from None
    subjects = doc.get("subjects") if isinstance(doc, dict) else None
    if not isinstance(subjects, list):
        raise InputError("not a realy-eval results.json (no 'subjects' list)", path)
    names = [s.get("subject") for s in subjects if isinstance(s, dict)]
    if not subject:
        if len(names) != 1:
            raise InputError(f"results.json holds {len(names)} subjects: say which (subject=...)", path)
        subject = names[0]
    rec = next((s for s in subjects if isinstance(s, dict) and s.get("subject") == subject), None)
    if rec is None:
        raise InputError(f"no subject {subject!r} in results.json ({', '.join(map(str, names[:5]))}"
                         f"{', ...' if len(names) > 5 else ''})", path)
    if rec.get("status") != "ok":
        raise InputError(f"subject {subject!r} failed in that evaluation: {rec.get('message', '')}", path)
    errors = rec.get("errors_mm")
    if not isinstance(errors, dict) or not all(isinstance(errors.get(r), (int, float)) for r in REGIONS):
        raise InputError(f"subject {subject!r} has no errors_mm for the four regions", path)
    return rec


def set_summary(obj, subject: str, errors_mm: dict) -> None:
    obj.realy.error_subject = subject
    obj.realy.region_errors.clear()
    for region in REGIONS:
        item = obj.realy.region_errors.add()
        item.name, item.error_mm = region, float(errors_mm[region])


class REALY_OT_load_error_map(meshdata.FileBrowser, bpy.types.Operator):
    """Show an error map (error_maps/<subject>/<region>.ply) as a heat-map on the active region mesh, or a
    results.json subject's per-region errors (and its error map when the active object is one of its regions)"""

    bl_idname = "realy.load_error_map"
    bl_label = "Load Error Map"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    subject: StringProperty(description="the subject, for a results.json (empty: its only one)")
    filter_glob: StringProperty(default="*.ply;*.json", options={"HIDDEN"})

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "show an error map")
            path = Path(bpy.path.abspath(self.filepath))
            if path.suffix.lower() == ".json":
                check_input_file(path, "results.json", usage=False)
                rec = read_results(path, self.subject or "")
                err = None
                region = obj.get("realy_region")
                ply = path.parent / "error_maps" / str(rec["subject"]) / f"{region}.ply"
                if region in REGIONS and ply.is_file():
                    err = read_error_map(ply, meshdata.vertices_of(obj))
                set_summary(obj, str(rec["subject"]), rec["errors_mm"])
                if err is not None:
                    apply_error_map(obj, err, str(ply))
                mean = float(np.mean([rec["errors_mm"][r] for r in REGIONS]))
                self.report({"INFO"}, f"REALY: {rec['subject']}: mean {mean:.3f} mm over the four regions")
            else:
                err = read_error_map(path, meshdata.vertices_of(obj))
                apply_error_map(obj, err, str(path))
                self.report({"INFO"}, f"REALY: error map on {obj.name}: mean {err.mean():.3f} mm, "
                                      f"max {err.max():.3f} mm")
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        return {"FINISHED"}


CLASSES = (REALY_OT_load_error_map,)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
