"""REALY views as Blender cameras: ``realy.load_cameras(filepath=views.json)``.

Each view's K, R, t (OpenCV, world to camera) becomes a camera through the suite's camera module
(:meth:`realy_build.core.camera.Camera.blender_intrinsics` and ``blender_pose``, the same
conversion the renderer uses), with the view's RGB image as the camera's background image, in a
collection ``REALY views <subject>``. The scene's resolution is set to the views' size (all views
of a views.json share it) so that looking through a camera shows exactly the rendered frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
from bpy.props import StringProperty

from . import meshdata
from .realy_build.core.camera import Camera
from .realy_build.core.errors import InputError
from .realy_build.core.guard import check_input_file
from .realy_build.core.mesh import read_text_input

REQUIRED = ("name", "K", "R", "t", "width", "height")


def _matrix(value, shape, key: str, view: str, path: Path) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or not np.isfinite(arr).all():
        raise InputError(f"view {view!r}: '{key}' must be a {'x'.join(map(str, shape))} array of finite numbers", path)
    return arr


def read_views(path: Path) -> tuple[str, list[tuple[str, Camera, Path | None]]]:
    """``(subject, [(name, camera, rgb path or None), ...])``; every problem one InputError."""
    check_input_file(path, "views.json", usage=False)
    try:
        doc = json.loads(read_text_input(path, "views.json"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg} at line {exc.lineno})", path) from None
    views = doc.get("views") if isinstance(doc, dict) else None
    if not isinstance(views, list) or not views:
        raise InputError("not a realy-render views.json: no 'views' list", path)
    out = []
    for i, v in enumerate(views):
        if not isinstance(v, dict):
            raise InputError(f"view {i}: not an object", path)
        missing = [k for k in REQUIRED if k not in v]
        if missing:
            raise InputError(f"view {v.get('name', i)!r}: missing key(s) {', '.join(missing)}", path)
        name = str(v["name"])
        K = _matrix(v["K"], (3, 3), "K", name, path)
        R = _matrix(v["R"], (3, 3), "R", name, path)
        t = _matrix(v["t"], (3,), "t", name, path)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError(f"view {name!r}: 'R' is not a rotation", path)
        w, h = v["width"], v["height"]
        if not all(isinstance(x, int) and not isinstance(x, bool) and 0 < x < 1 << 16 for x in (w, h)):
            raise InputError(f"view {name!r}: width and height must be whole numbers of pixels", path)
        cam = Camera(K, R, t, w, h)
        try:
            cam.blender_intrinsics()
        except ValueError as exc:
            raise InputError(f"view {name!r}: {exc}", path) from None
        rgb = v.get("rgb")
        out.append((name, cam, path.parent / rgb if isinstance(rgb, str) and (path.parent / rgb).is_file() else None))
    sizes = {(c.width, c.height) for _, c, _ in out}
    if len(sizes) > 1:
        raise InputError(f"views of different sizes {sorted(sizes)}: one scene resolution cannot show them all", path)
    return str(doc.get("subject", path.parent.name)), out


def add_camera(context, name: str, cam: Camera, rgb: Path | None, collection):
    b = cam.blender_intrinsics()
    data = bpy.data.cameras.new(name)
    data.type = "PERSP"
    data.sensor_fit = b["sensor_fit"]
    data.sensor_width = b["sensor_width"]
    data.lens = b["lens"]
    data.shift_x, data.shift_y = b["shift_x"], b["shift_y"]
    obj = bpy.data.objects.new(name, data)
    location, quaternion = cam.blender_pose()
    obj.rotation_mode = "QUATERNION"
    obj.location = location.tolist()
    obj.rotation_quaternion = quaternion.tolist()
    collection.objects.link(obj)
    if rgb is not None:
        image = bpy.data.images.load(str(rgb), check_existing=True)
        data.show_background_images = True
        bg = data.background_images.new()
        bg.image = image
        bg.alpha = 1.0
    obj["realy_view"] = name
    return obj


class REALY_OT_load_cameras(meshdata.FileBrowser, bpy.types.Operator):
    """Load a realy-render views.json as cameras (exact K, R, t) with each view's RGB as background"""

    bl_idname = "realy.load_cameras"
    bl_label = "Load REALY Cameras"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context):
        try:
            subject, views = read_views(Path(bpy.path.abspath(self.filepath)))
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        coll = bpy.data.collections.new(f"REALY views {subject}")
        context.scene.collection.children.link(coll)
        objs = [add_camera(context, f"{subject} {name}", cam, rgb, coll) for name, cam, rgb in views]
        r = context.scene.render
        r.resolution_x, r.resolution_y = views[0][1].width, views[0][1].height
        r.resolution_percentage = 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        context.scene.camera = objs[0]
        self.report({"INFO"}, f"REALY: {len(objs)} cameras of {subject}")
        return {"FINISHED"}


class REALY_OT_view_camera(bpy.types.Operator):
    """Look through this REALY camera"""

    bl_idname = "realy.view_camera"
    bl_label = "Look Through"
    bl_options = {"REGISTER"}

    camera: StringProperty()

    def execute(self, context):
        obj = bpy.data.objects.get(self.camera)
        if obj is None or obj.type != "CAMERA":
            self.report({"ERROR"}, f"REALY: no camera {self.camera!r}")
            return {"CANCELLED"}
        context.scene.camera = obj
        for area in (context.screen.areas if context.screen else ()):
            if area.type == "VIEW_3D":
                area.spaces.active.region_3d.view_perspective = "CAMERA"
        return {"FINISHED"}


CLASSES = (REALY_OT_load_cameras, REALY_OT_view_camera)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
