"""Keypoint files on the active mesh: load, save, mirror a left/right pair, snap onto the surface.

Formats (read by the suite's own readers, :mod:`realy_build.core.keypoints`):

* REALY barycentric ``[[triangle, b1, b2], ...]`` (``HIFI3D.txt``): kept exactly (doubles);
* vertex indices, one 0-based index per line: a keypoint at weight 1 on a corner of a triangle
  that uses the vertex;
* ``x y z`` rows (``.txt``), ``v`` rows (``.obj``), ``.npy`` and menpo ``.ljson`` (68 points): the
  points are kept exactly and each is attached to its closest surface point (for picking, mirroring
  and the barycentric and index formats).

85 slots (iBUG-68 then REALY's 17) or 68 for a 68-point file. Saving needs every slot placed, and
a mesh whose topology is the one it was imported with.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy.props import EnumProperty, StringProperty

from . import meshdata, surface
from .realy_build.core.errors import InputError
from .realy_build.core.fileio import write_text_atomic
from .realy_build.core.guard import check_input_file, check_output_file
from .realy_build.core.keypoints import (
    MIRROR,
    N_IBUG,
    N_REALY,
    BarycentricKeypoints,
    format_barycentric,
    format_points,
    format_vertex_indices,
    parse_barycentric,
    read_keypoint_definition,
    read_ljson,
    read_points,
)
from .realy_build.core.mesh import read_text_input

FORMATS = (("BARYCENTRIC", "REALY barycentric", "[triangle, b1, b2] rows, as REALY's HIFI3D.txt"),
           ("INDICES", "Vertex indices", "one 0-based vertex index per line"),
           ("XYZ", "x y z rows", "one point per line, object space"))
#: A keypoint saved as a vertex index must sit on that vertex within this weight.
ON_VERTEX = 1e-9


def _first_row(text: str) -> list[str]:
    for line in text.splitlines():
        row = line.partition("#")[0].split()
        if row:
            return row
    return []


def read_keypoint_file(path: Path, V: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(triangles, weights, points)`` of a keypoint file on this mesh, every problem one InputError."""
    check_input_file(path, "keypoint file", usage=False)
    suffix = path.suffix.lower()
    points = tri = w = None
    if suffix == ".ljson":
        points = read_ljson(path)
    elif suffix in (".obj", ".npy"):
        points = read_points(path)
    else:
        text = read_text_input(path, "keypoint file")
        if text.lstrip().startswith("["):
            kp = parse_barycentric(text, path, n_faces=len(T))
            tri, w = kp.triangles, kp.weights
        elif len(_first_row(text)) == 1:
            kp = read_keypoint_definition(path, T, n_vertices=len(V))
            tri, w = kp.triangles, kp.weights
        else:
            points = read_points(path)
    n = len(points) if points is not None else len(tri)
    if n not in (N_REALY, N_IBUG):
        raise InputError(f"wrong keypoint count: {n} (expected {N_REALY}, or {N_IBUG} for iBUG-68)", path)
    if points is not None:
        return None, None, points
    return tri, w, np.einsum("kc,kcd->kd", w, V[T[tri]])


def load_onto(obj, path: Path) -> int:
    V, T = meshdata.vertices_of(obj), meshdata.triangles_of(obj)
    if not len(T):
        raise InputError("the active object has no faces to put keypoints on", path)
    tri, w, xyz = read_keypoint_file(path, V, T)
    if tri is None:  # points: attached to their closest surface points, kept as they are
        tri, w, _ = surface.nearest(obj, xyz)
    meshdata.set_keypoints(obj, tri, w, xyz)
    obj["realy_kp_source"] = str(path)
    return len(tri)


def keypoints_text(obj, fmt: str) -> tuple[str, int]:
    """The file text, and how many keypoints were moved to a vertex (INDICES only)."""
    V, T = meshdata.check_topology(obj, "save keypoints")
    tri, w, xyz = meshdata.keypoints_of(obj)
    empty = np.flatnonzero(tri < 0)
    if empty.size:
        names = ", ".join(obj.realy.slots[int(k)].name for k in empty[:3]) if len(obj.realy.slots) else ""
        raise InputError(f"cannot save keypoints: {empty.size} of {len(tri)} slots are empty ({names}"
                         f"{', ...' if empty.size > 3 else ''}); place them, or load a keypoint file")
    if (tri >= len(T)).any():
        raise InputError(f"cannot save keypoints: they refer to triangle {int(tri.max())} but the mesh has {len(T)}")
    if fmt == "BARYCENTRIC":
        return format_barycentric(BarycentricKeypoints(tri, w)), 0
    if fmt == "INDICES":
        corner = w.argmax(axis=1)
        moved = int((w[np.arange(len(w)), corner] < 1.0 - ON_VERTEX).sum())
        return format_vertex_indices(T[tri, corner]), moved
    if fmt == "XYZ":
        return format_points(xyz), 0
    raise InputError(f"unknown keypoint format {fmt!r} (BARYCENTRIC, INDICES or XYZ)")


class REALY_OT_load_keypoints(meshdata.FileBrowser, bpy.types.Operator):
    """Load a keypoint file onto the active mesh (REALY barycentric, vertex indices, x y z rows, .obj, .ljson)"""

    bl_idname = "realy.load_keypoints"
    bl_label = "Load Keypoints"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.txt;*.json;*.obj;*.npy;*.ljson", options={"HIDDEN"})

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "load keypoints")
            n = load_onto(obj, Path(bpy.path.abspath(self.filepath)))
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        self.report({"INFO"}, f"REALY: {n} keypoints on {obj.name}")
        return {"FINISHED"}


class REALY_OT_save_keypoints(meshdata.FileBrowser, bpy.types.Operator):
    """Save the active mesh's keypoints (every slot placed) as a REALY barycentric, vertex-index or x y z file"""

    bl_idname = "realy.save_keypoints"
    bl_label = "Save Keypoints"
    bl_options = {"REGISTER"}

    filepath: StringProperty(subtype="FILE_PATH")
    format: EnumProperty(name="Format", items=FORMATS, default="BARYCENTRIC")

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "save keypoints")
            text, moved = keypoints_text(obj, self.format)
            path = Path(bpy.path.abspath(self.filepath))
            check_output_file(path, "keypoint file")
            write_text_atomic(path, text)
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        if moved:
            self.report({"WARNING"}, f"REALY: {moved} keypoints were not on a vertex: saved their nearest corner")
        self.report({"INFO"}, f"REALY: saved {path}")
        return {"FINISHED"}


def mirror_plane(obj, xyz: np.ndarray, placed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(point, unit normal)`` of the face's symmetry plane: from the placed left/right pairs (two or
    more), else the object's x = 0 plane (the REALY templates are symmetric about it)."""
    pairs = [(a, MIRROR[a]) for a in range(len(xyz)) if MIRROR[a] > a and MIRROR[a] < len(xyz)
             and placed[a] and placed[MIRROR[a]]]
    if len(pairs) >= 2:
        d = np.array([xyz[a] - xyz[b] for a, b in pairs])
        ref = d[np.argmax(np.linalg.norm(d, axis=1))]
        d *= np.sign(d @ ref)[:, None]
        n = d.sum(axis=0)
        if np.linalg.norm(n) > 0:
            mid = np.mean([(xyz[a] + xyz[b]) / 2 for a, b in pairs], axis=0)
            return mid, n / np.linalg.norm(n)
    return np.zeros(3), np.array([1.0, 0.0, 0.0])


class REALY_OT_mirror_keypoint(bpy.types.Operator):
    """Place the active keypoint's left/right partner at its mirror image on the surface"""

    bl_idname = "realy.mirror_keypoint"
    bl_label = "Mirror Keypoint"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "mirror a keypoint")
            tri, w, xyz = meshdata.keypoints_of(obj)
            k = obj.realy.active_slot
            if not 0 <= k < len(tri) or tri[k] < 0:
                raise InputError("cannot mirror: the active keypoint slot is empty")
            partner = MIRROR[k]
            if partner == k:
                raise InputError(f"keypoint {k} lies on the face's midline: it has no left/right partner")
            point, n = mirror_plane(obj, xyz, tri >= 0)
            target = xyz[k] - 2.0 * float((xyz[k] - point) @ n) * n
            t, ww, p = surface.nearest(obj, target[None])
            tri[partner], w[partner], xyz[partner] = t[0], ww[0], p[0]
            meshdata.set_keypoints(obj, tri, w, xyz)
        except (InputError, OSError, ValueError) as exc:
            return meshdata.report_error(self, exc)
        self.report({"INFO"}, f"REALY: keypoint {partner} mirrors keypoint {k}")
        return {"FINISHED"}


class REALY_OT_snap_keypoints(bpy.types.Operator):
    """Move every placed keypoint onto its closest point on the surface (after the mesh was edited)"""

    bl_idname = "realy.snap_keypoints"
    bl_label = "Snap Keypoints"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "snap keypoints")
            tri, w, xyz = meshdata.keypoints_of(obj)
            placed = np.flatnonzero(tri >= 0)
            if not placed.size:
                raise InputError("cannot snap: no keypoint is placed")
            t, ww, p = surface.nearest(obj, xyz[placed])
            moved = float(np.linalg.norm(p - xyz[placed], axis=1).max())
            tri[placed], w[placed], xyz[placed] = t, ww, p
            meshdata.set_keypoints(obj, tri, w, xyz)
        except (InputError, OSError, ValueError) as exc:
            return meshdata.report_error(self, exc)
        self.report({"INFO"}, f"REALY: snapped {placed.size} keypoints (largest move {moved:.4g} units)")
        return {"FINISHED"}


class REALY_OT_new_keypoints(bpy.types.Operator):
    """Start the active mesh's keypoints afresh: empty slots, 85 (iBUG-68 and REALY's 17) or 68"""

    bl_idname = "realy.new_keypoints"
    bl_label = "New Keypoints"
    bl_options = {"REGISTER", "UNDO"}

    slots: EnumProperty(name="Slots", items=(("85", "85 (REALY)", "iBUG-68 and REALY's 17 extra points"),
                                             ("68", "68 (iBUG)", "iBUG-68 only, for 68-point templates")),
                        default="85")

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "start keypoints")
        except InputError as exc:
            return meshdata.report_error(self, exc)
        meshdata.empty_keypoints(obj, int(self.slots))
        obj.realy.active_slot = 0
        return {"FINISHED"}


class REALY_OT_auto_keypoints(bpy.types.Operator):
    """Place REALY's 85 keypoints automatically: realy-eval keypoints (align, wrap HIFI3D, carry its keypoints), run
    in the realy-suite environment on the active mesh; refine the result by picking"""

    bl_idname = "realy.auto_keypoints"
    bl_label = "Auto-place Keypoints"
    bl_options = {"REGISTER", "UNDO"}

    realy_data: StringProperty(name="REALY data", subtype="DIR_PATH", default="",
                               description="REALY's data/ folder (empty: the scene's, else $REALY_DATA)")

    def execute(self, context):
        import json
        import os
        import tempfile

        from . import prefs, stage_ops
        from .realy_build.core.mesh import Mesh
        from .realy_build.core.obj import write_obj

        try:
            obj = meshdata.active_mesh(context, "auto-place keypoints")
            data = self.realy_data or context.scene.realy.realy_data or os.environ.get("REALY_DATA", "")
            if not data:
                raise InputError("auto-place needs REALY's data folder (HIFI3D.obj, HIFI3D.txt): set REALY data in the "
                                 "REALY panel, or $REALY_DATA")
            V, T = meshdata.check_topology(obj, "auto-place keypoints")
            command = str(prefs.command_path("realy-eval"))
            with tempfile.TemporaryDirectory(prefix="realy-keypoints-") as tmp:
                tmp = Path(tmp)
                write_obj(tmp / "template.obj", Mesh(V, T), precision=9)
                stage_ops.run_command([command, "keypoints", "--template", str(tmp / "template.obj"), "--template_dir",
                                       bpy.path.abspath(data), "--out", str(tmp / "keypoints.txt"),
                                       "--report", str(tmp / "report.json"), "--quiet"], timeout=900)
                n = load_onto(obj, tmp / "keypoints.txt")
                report = json.loads((tmp / "report.json").read_text(encoding="utf-8"))
        except (InputError, OSError, ValueError) as exc:
            return meshdata.report_error(self, exc)
        obj["realy_kp_source"] = "realy-eval keypoints"
        bad = report.get("summary", {}).get("unreliable", [])
        if bad:
            self.report({"WARNING"}, f"REALY: check keypoints {', '.join(map(str, bad))} (unreliable)")
        self.report({"INFO"}, f"REALY: {n} keypoints placed automatically on {obj.name} "
                              f"(wrap error {report.get('wrap', {}).get('wrap_error_mm', float('nan')):.3f} mm)")
        return {"FINISHED"}


CLASSES = (REALY_OT_new_keypoints, REALY_OT_auto_keypoints, REALY_OT_load_keypoints,
           REALY_OT_save_keypoints, REALY_OT_mirror_keypoint,
           REALY_OT_snap_keypoints)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
