"""Import meshes, REALY subjects and whole benchmark folders through the suite's own readers.

``realy.import_mesh(filepath=)``: an OBJ or PLY (template, scan, S_L ``retopo.obj``), vertex order
and triangle ids kept. ``realy.import_subject(directory=, subject=)``: a REALY subject from a
benchmark folder (``REALY_scan_region/<id>/<region>.obj`` as four objects, the keypoints
``REALY_HIFI3D_keypoints/<id>.obj`` as a vertex-only object, and ``ground_truth/<id>/`` meshes when
present), in a collection named after the subject; with ``subject`` empty, every subject.
"""

from __future__ import annotations

import os
from pathlib import Path

import bpy
from bpy.props import StringProperty

from . import meshdata
from .realy_build.core.errors import InputError
from .realy_build.core.guard import check_id, check_input_dir, check_input_file
from .realy_build.core.keypoints import read_points
from .realy_build.core.layout import GROUND_TRUTH_DIR, KEYPOINT_DIR, REGION_DIR, REGIONS
from .realy_build.core.mesh import read_mesh

MESH_SUFFIXES = (".obj", ".ply")


def import_mesh_file(context, path: str | Path, name: str | None = None, collection=None):
    """Read ``path`` with the suite's reader (every problem a one-line InputError) and add it."""
    path = Path(path)
    check_input_file(path, "mesh", usage=False)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"not a mesh file the suite reads (OBJ or PLY), suffix {path.suffix!r}", path)
    mesh = read_mesh(path)
    return meshdata.new_mesh_object(context, name or path.stem, mesh.vertices, mesh.faces, path.resolve(), collection)


class REALY_OT_import_mesh(meshdata.FileBrowser, bpy.types.Operator):
    """Import an OBJ or PLY keeping its vertex order and triangle ids (the suite's own reader)"""

    bl_idname = "realy.import_mesh"
    bl_label = "Import Mesh (REALY)"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.obj;*.ply", options={"HIDDEN"})

    def execute(self, context):
        try:
            obj = import_mesh_file(context, bpy.path.abspath(self.filepath))
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        self.report({"INFO"}, f"REALY: imported {obj.name}: {obj['realy_vertices']} vertices, "
                              f"{obj['realy_triangles']} triangles")
        return {"FINISHED"}


def subject_ids(root: Path) -> list[str]:
    kp = root / KEYPOINT_DIR
    if not kp.is_dir():
        raise InputError(f"not a REALY benchmark folder: {KEYPOINT_DIR}/ is missing", root)
    ids = sorted(p.stem for p in kp.iterdir() if p.suffix.lower() == ".obj" and not p.name.startswith("."))
    if not ids:
        raise InputError(f"no subjects: {KEYPOINT_DIR}/ holds no <id>.obj", root)
    return ids


def _subject_files(root: Path, subject: str) -> dict:
    check_id(subject, "subject", usage=False)
    kp = root / KEYPOINT_DIR / f"{subject}.obj"
    if not os.path.lexists(kp):
        raise InputError(f"no keypoint file {KEYPOINT_DIR}/{subject}.obj: no subject {subject!r} here", root, subject)
    files = {"keypoints": kp, "regions": {}, "truth": {}}
    for region in REGIONS:
        p = root / REGION_DIR / subject / f"{region}.obj"
        if not os.path.lexists(p):
            raise InputError(f"region mesh missing ({REGION_DIR}/{subject}/{region}.obj)", root, subject)
        files["regions"][region] = p
    truth = root / GROUND_TRUTH_DIR / subject
    if truth.is_dir():
        files["truth"] = {p.stem: p for p in sorted(truth.iterdir()) if p.suffix.lower() in MESH_SUFFIXES}
    return files


def read_subject(root: Path, subject: str) -> dict:
    """Every file of a subject, read (a bad one is a one-line InputError before anything is added)."""
    files = _subject_files(root, subject)
    return {"subject": subject, "files": files, "points": read_points(files["keypoints"], subject),
            "regions": {r: read_mesh(p, subject) for r, p in files["regions"].items()},
            "truth": {name: read_mesh(p, subject) for name, p in files["truth"].items()}}


def add_subject(context, data: dict):
    subject, files = data["subject"], data["files"]
    coll = bpy.data.collections.new(f"REALY {subject}")
    context.scene.collection.children.link(coll)
    for name, mesh in data["truth"].items():
        obj = meshdata.new_mesh_object(context, f"{subject} {name}", mesh.vertices, mesh.faces,
                                       files["truth"][name].resolve(), coll)
        obj["realy_subject"] = subject
    for region, mesh in data["regions"].items():
        obj = meshdata.new_mesh_object(context, f"{subject} {region}", mesh.vertices, mesh.faces,
                                       files["regions"][region].resolve(), coll)
        obj["realy_subject"], obj["realy_region"] = subject, region
    kp = meshdata.new_mesh_object(context, f"{subject} keypoints", data["points"], [],
                                  files["keypoints"].resolve(), coll)
    kp["realy_subject"] = subject
    return coll


class REALY_OT_import_subject(meshdata.FileBrowser, bpy.types.Operator):
    """Import a REALY subject (its four scan regions and keypoints) or, with no subject, a whole benchmark"""

    bl_idname = "realy.import_subject"
    bl_label = "Import REALY Subject"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH", description="the benchmark folder (holding REALY_HIFI3D_keypoints/)")
    subject: StringProperty(description="the subject id; empty for every subject of the benchmark")

    def execute(self, context):
        try:
            root = Path(bpy.path.abspath(self.directory))
            check_input_dir(root, "benchmark folder", usage=False)
            ids = [self.subject] if self.subject else subject_ids(root)
            subjects = [read_subject(root, sid) for sid in ids]  # all read before any is added
            for data in subjects:
                add_subject(context, data)
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        self.report({"INFO"}, f"REALY: imported {len(ids)} subject(s) from {root}")
        return {"FINISHED"}


CLASSES = (REALY_OT_import_mesh, REALY_OT_import_subject)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
