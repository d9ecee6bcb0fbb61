"""The active object's keypoints drawn over the 3D view: dots (POST_VIEW, the active one larger and
yellow, the ones a built subject's wrap asks to check by hand larger and orange) and their numbers
(POST_PIXEL, ``blf``; a keypoint to check in orange).

Only with a window (not in ``bpy.app.background``: there is no GPU context there). The built-in
shader names changed across the versions the add-on supports: ``POINT_UNIFORM_COLOR`` (4.x+, a
``size`` uniform: the only sized points under Vulkan and Metal), ``UNIFORM_COLOR`` (3.4 already has
it: the GUI test's Blender 3.4.1 draws with it, sized by ``gpu.state.point_size_set``) and the old
``3D_UNIFORM_COLOR`` (dropped in 4.x); the first that exists is used. Drawing reads the keypoints afresh at every
redraw (85 points: microseconds), so undo, loading and picking show at once.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import meshdata

POINT_PX = 7.0
ACTIVE_PX = 12.0
COLOUR = (0.15, 0.85, 1.0, 1.0)
ACTIVE_COLOUR = (1.0, 0.85, 0.1, 1.0)
#: keypoints to check by hand (a built subject's ``check`` list: meshdata.check_slots)
CHECK_PX = 10.0
CHECK_COLOUR = (1.0, 0.35, 0.05, 1.0)
LABEL_COLOUR = (1.0, 1.0, 1.0, 0.9)
LABEL_PX = 11

_handles: list[tuple] = []
_shader: dict = {}


def shader_names() -> list[tuple[str, bool]]:
    """Built-in point shaders to try, best first: (name, takes a ``size`` uniform)."""
    return [("POINT_UNIFORM_COLOR", True), ("UNIFORM_COLOR", False), ("3D_UNIFORM_COLOR", False)]


def _point_shader():
    if "shader" not in _shader:
        import gpu

        for name, sized in shader_names():
            try:
                _shader["shader"] = (gpu.shader.from_builtin(name), sized)
                _shader["name"] = name
                break
            except (ValueError, TypeError, SystemError):
                continue
        else:
            _shader["shader"] = None
    return _shader["shader"]


def placed_world(obj) -> tuple[np.ndarray, np.ndarray]:
    """Slot indices and world positions (k, 3) of the object's placed keypoints."""
    if obj is None or obj.type != "MESH" or "realy_kp_tri" not in obj:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    tri, _w, xyz = meshdata.keypoints_of(obj)
    idx = np.flatnonzero(tri >= 0)
    M = np.array(obj.matrix_world, dtype=np.float64)
    return idx, xyz[idx] @ M[:3, :3].T + M[:3, 3]


def point_groups(obj, idx: np.ndarray) -> list[tuple[np.ndarray, tuple, float]]:
    """``(selection of idx, colour, size in pixels)`` of each kind of dot, drawn in this order (the
    active keypoint last, on top): the others, the ones to check, the active one."""
    active = obj.realy.active_slot
    check = np.isin(idx, meshdata.check_slots(obj))
    return [((idx != active) & ~check, COLOUR, POINT_PX), ((idx != active) & check, CHECK_COLOUR, CHECK_PX),
            (idx == active, ACTIVE_COLOUR, ACTIVE_PX)]


def label_colour(obj, k: int, check: set[int]) -> tuple:
    """The colour of keypoint ``k``'s number (``check``: the slots to check)."""
    if k == obj.realy.active_slot:
        return ACTIVE_COLOUR
    return CHECK_COLOUR if k in check else LABEL_COLOUR


def _draw_points():
    obj = bpy.context.active_object
    idx, pts = placed_world(obj)
    if not len(idx):
        return
    found = _point_shader()
    if found is None:
        return
    import gpu
    from gpu_extras.batch import batch_for_shader

    shader, sized = found
    gpu.state.blend_set("ALPHA")
    gpu.state.depth_test_set("NONE")  # always on top: a keypoint on the far side still shows
    for sel, colour, px in point_groups(obj, idx):
        if not sel.any():
            continue
        batch = batch_for_shader(shader, "POINTS", {"pos": [tuple(p) for p in pts[sel].astype(np.float32)]})
        shader.bind()
        shader.uniform_float("color", colour)
        if sized:
            shader.uniform_float("size", px)
        else:
            gpu.state.point_size_set(px)
        batch.draw(shader)
    if not sized:
        gpu.state.point_size_set(1.0)
    gpu.state.blend_set("NONE")


def _draw_labels():
    obj = bpy.context.active_object
    idx, pts = placed_world(obj)
    if not len(idx):
        return
    import blf
    from bpy_extras import view3d_utils
    from mathutils import Vector

    region, rv3d = bpy.context.region, bpy.context.region_data
    if region is None or rv3d is None:
        return
    font = 0
    scale = bpy.context.preferences.system.ui_scale
    try:
        blf.size(font, LABEL_PX * scale)
    except TypeError:  # Blender 3.x: blf.size(fontid, size, dpi)
        blf.size(font, int(LABEL_PX * scale), 72)
    active = obj.realy.active_slot
    check = set(meshdata.check_slots(obj).tolist())
    for k, p in zip(idx, pts):
        xy = view3d_utils.location_3d_to_region_2d(region, rv3d, Vector(p))
        if xy is None:
            continue
        blf.color(font, *label_colour(obj, int(k), check))
        blf.position(font, xy.x + 6 * scale, xy.y + 4 * scale, 0)
        blf.draw(font, obj.realy.slots[k].name if k == active and k < len(obj.realy.slots) else str(int(k)))


def register():
    if bpy.app.background:
        return
    space = bpy.types.SpaceView3D
    _handles.append(space.draw_handler_add(_draw_points, (), "WINDOW", "POST_VIEW"))
    _handles.append(space.draw_handler_add(_draw_labels, (), "WINDOW", "POST_PIXEL"))


def unregister():
    while _handles:
        bpy.types.SpaceView3D.draw_handler_remove(_handles.pop(), "WINDOW")
    _shader.clear()
