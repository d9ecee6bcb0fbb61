"""Place keypoints on a mesh by clicking in the 3D view (``realy.pick_keypoints``).

The tool is modal on the active mesh: a left click puts the active keypoint slot where the mouse
ray meets the surface and moves on to the next empty slot; pressing on a placed keypoint (within
``GRAB_PX`` pixels) makes it active instead, and a left drag moves the point along the surface; X
clears the active slot; Esc or a right click ends the tool. Every change is its own undo step.

Ray casting uses the add-on's own BVH of the mesh's fan triangles (:mod:`.surface`, cached per
object), built in object space, so the hit's triangle index is the suite's triangle id
(``Object.ray_cast`` answers with the evaluated mesh's faces, wrong under modifiers). The BVH
(float32 inside) only finds the triangle; the point and its weights are computed in float64 from
that triangle's corners, so they lie on the surface to round-off. Weights follow the add-on's convention (``meshdata``):
``point = w0 v0 + w1 v1 + w2 v2`` with ``v`` the triangle's corners in order, stored as ``b1 = w0``,
``b2 = w1``.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Vector

from . import meshdata, surface
from .realy_build.core.errors import InputError
from .realy_build.core.keypoints import N_REALY

#: A press within this many pixels of a placed keypoint grabs that keypoint instead of placing the active one.
GRAB_PX = 10.0
#: Events the tool lets through to Blender while it runs: view navigation, and N (the sidebar).
NAVIGATION = {"MIDDLEMOUSE", "WHEELUPMOUSE", "WHEELDOWNMOUSE", "WHEELINMOUSE", "WHEELOUTMOUSE", "TRACKPADPAN",
              "TRACKPADZOOM", "MOUSEROTATE", "MOUSESMARTZOOM", "NDOF_MOTION", "N",
              *(f"NUMPAD_{k}" for k in ("0", "1", "2", "3", "4", "5", "6", "7", "8", "9", "PERIOD", "PLUSMINUS",
                                        "MINUS", "PLUS", "SLASH", "ASTERIX"))}

# ------------------------------------------------------------------------------------ ray casting
def cast(obj, origin_world, direction_world):
    """Where the ray (world space) first meets the object's surface: ``(triangle, weights (3,),
    point (3,) in object space)`` or None. ``point = weights @ corners`` of the fan triangle.

    The ray is taken into object space by the inverse world matrix and cast through the add-on's
    cached BVH (:mod:`.surface`, rebuilt when the mesh's shape or topology changes)."""
    inv = np.linalg.inv(np.array(obj.matrix_world, dtype=np.float64))
    o = inv[:3, :3] @ np.asarray(origin_world, dtype=np.float64) + inv[:3, 3]
    d = inv[:3, :3] @ np.asarray(direction_world, dtype=np.float64)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0 or not len(obj.data.polygons):
        return None
    return surface.ray(obj, o, d / norm)


def ray_through(region, rv3d, xy) -> tuple[np.ndarray, np.ndarray]:
    """World-space origin and unit direction of the view ray through region pixel ``xy``."""
    from bpy_extras import view3d_utils

    coord = Vector((float(xy[0]), float(xy[1])))
    origin = np.array(view3d_utils.region_2d_to_origin_3d(region, rv3d, coord), dtype=np.float64)
    direction = np.array(view3d_utils.region_2d_to_vector_3d(region, rv3d, coord), dtype=np.float64)
    return origin, direction / np.linalg.norm(direction)


# -------------------------------------------------------------------------------- keypoint edits
def ensure_keypoints(obj) -> None:
    """Give an object without keypoint slots the 85 empty REALY slots."""
    if "realy_kp_tri" not in obj:
        meshdata.empty_keypoints(obj, N_REALY)
    elif len(obj.realy.slots) != meshdata.slot_count(obj):
        meshdata.ensure_slots(obj)


def _check_slot(obj, slot: int) -> int:
    S = meshdata.slot_count(obj)
    if not 0 <= int(slot) < S:
        raise InputError(f"no keypoint slot {slot}: the object {obj.name!r} has slots 0..{S - 1}")
    return int(slot)


def place(obj, slot: int, triangle: int, weights, point) -> None:
    """Put keypoint ``slot`` on ``triangle`` with ``weights`` (3,) at ``point`` (object space)."""
    ensure_keypoints(obj)
    slot = _check_slot(obj, slot)
    me = obj.data
    n_tri = len(me.loops) - 2 * len(me.polygons)  # fan triangles: loop_total - 2 per polygon
    if not 0 <= int(triangle) < n_tri:
        raise InputError(f"no triangle {triangle} on {obj.name!r} ({n_tri} triangles)")
    tri, w, xyz = meshdata.keypoints_of(obj)
    tri[slot] = int(triangle)
    w[slot] = np.asarray(weights, dtype=np.float64).reshape(3)
    xyz[slot] = np.asarray(point, dtype=np.float64).reshape(3)
    meshdata.set_keypoints(obj, tri, w, xyz)


def clear(obj, slot: int) -> bool:
    """Empty keypoint ``slot``; False when it was empty already."""
    ensure_keypoints(obj)
    slot = _check_slot(obj, slot)
    tri, w, xyz = meshdata.keypoints_of(obj)
    if tri[slot] < 0:
        return False
    tri[slot], w[slot], xyz[slot] = -1, 0.0, 0.0
    meshdata.set_keypoints(obj, tri, w, xyz)
    return True


def next_empty(obj, after: int) -> int:
    """The first empty slot after ``after`` (wrapping round), else ``after`` itself."""
    tri = meshdata.keypoints_of(obj)[0]
    S = len(tri)
    for k in range(1, S + 1):
        j = (after + k) % S
        if tri[j] < 0:
            return j
    return after


def push_undo(message: str) -> None:
    """One undo step for a keypoint edit (the tool's changes are undone one by one)."""
    bpy.ops.ed.undo_push(message=message)


def grab(obj, region, rv3d, xy, radius: float = GRAB_PX) -> int | None:
    """The placed keypoint drawn nearest to region pixel ``xy`` within ``radius`` pixels, if any."""
    from bpy_extras import view3d_utils

    tri, _w, xyz = meshdata.keypoints_of(obj)
    M = obj.matrix_world
    best, best_d = None, radius
    for k in np.flatnonzero(tri >= 0):
        p = view3d_utils.location_3d_to_region_2d(region, rv3d, M @ Vector(xyz[k]))
        if p is None:
            continue
        dist = float(np.hypot(p.x - xy[0], p.y - xy[1]))
        if dist <= best_d:
            best, best_d = int(k), dist
    return best


# ----------------------------------------------------------------------------------- the tool
def _window_region(area):
    for region in area.regions:
        if region.type == "WINDOW":
            return region
    return None


def _pickable(obj, doing: str = "pick keypoints"):
    """The object if keypoints can be picked on it, else a one-line :class:`InputError`."""
    meshdata.require_mesh(obj, doing)
    if obj.mode != "OBJECT":
        raise InputError(f"cannot {doing}: {obj.name!r} is in {obj.mode.lower()} mode; switch to object mode (Tab)")
    if not len(obj.data.polygons):
        raise InputError(f"cannot {doing}: {obj.name!r} has no faces")
    return obj


class REALY_OT_pick_keypoints(bpy.types.Operator):
    """Click on the mesh to place the active keypoint (then the next empty one); drag a keypoint to move it
    along the surface; X clears the active keypoint; Esc or right click ends"""

    bl_idname = "realy.pick_keypoints"
    bl_label = "Pick Keypoints"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"

    def invoke(self, context, event):
        try:
            obj = _pickable(context.active_object)
            ensure_keypoints(obj)
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        self._drag = None  # (slot, placed anew, moved) while the left button is down
        context.window_manager.modal_handler_add(self)
        self._status(context, obj)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        return self.invoke(context, None)

    # ------------------------------------------------------------------------------- helpers
    # The area, its region and the object are looked up at every event, never kept: an undo step
    # replaces the object, and the screen may change while the tool runs. The tool follows the
    # active object (the one the overlay draws).
    @staticmethod
    def _view(context):
        area = context.area
        if area is None or area.type != "VIEW_3D":
            return None, None, None
        region = _window_region(area)
        return area, region, area.spaces.active.region_3d

    @staticmethod
    def _xy(region, event):
        return event.mouse_x - region.x, event.mouse_y - region.y

    def _inside(self, region, event) -> bool:
        x, y = self._xy(region, event)
        return 0 <= x < region.width and 0 <= y < region.height

    def _hit(self, obj, region, rv3d, event):
        origin, direction = ray_through(region, rv3d, self._xy(region, event))
        return cast(obj, origin, direction)

    def _status(self, context, obj):
        area = context.area
        if area is None:
            return
        k = obj.realy.active_slot
        name = obj.realy.slots[k].name if k < len(obj.realy.slots) else str(k)
        placed = int((meshdata.keypoints_of(obj)[0] >= 0).sum())
        area.header_text_set(f"REALY keypoints on {obj.name}: click to place {name}  ({placed}/"
                             f"{meshdata.slot_count(obj)} placed)  drag: move  X: clear  Esc/right click: done")
        area.tag_redraw()

    def _finish(self, context):
        if context.area is not None:
            context.area.header_text_set(None)
            context.area.tag_redraw()
        # Every change already has its own undo step (push_undo): CANCELLED keeps the UNDO flag from
        # adding one more, identical, step (the changes stay: nothing is reverted on cancel).
        return {"CANCELLED"}

    # --------------------------------------------------------------------------------- modal
    def modal(self, context, event):
        area, region, rv3d = self._view(context)
        if region is None or rv3d is None:
            return self._finish(context)
        if event.type in {"ESC", "RIGHTMOUSE"} and event.value == "PRESS":
            return self._finish(context)
        if self._drag is None and (event.type in NAVIGATION or not self._inside(region, event)):
            return {"PASS_THROUGH"}  # view navigation, and the sidebar/header (the keypoint list) stay live
        try:
            obj = _pickable(context.active_object)
            if event.type == "LEFTMOUSE" and event.value in {"PRESS", "DOUBLE_CLICK"}:  # quick clicks: both
                self._press(obj, region, rv3d, event)
            elif event.type == "MOUSEMOVE" and self._drag is not None:
                hit = self._hit(obj, region, rv3d, event)
                if hit is not None:
                    place(obj, self._drag[0], *hit)
                    self._drag = (self._drag[0], self._drag[1], True)
            elif event.type == "LEFTMOUSE" and event.value == "RELEASE" and self._drag is not None:
                slot, new, moved = self._drag
                self._drag = None
                if new or moved:
                    push_undo("Place keypoint" if new else "Move keypoint")
                if new:
                    obj.realy.active_slot = next_empty(obj, slot)
            elif event.type == "X" and event.value == "PRESS":
                if clear(obj, obj.realy.active_slot):
                    push_undo("Clear keypoint")
            elif event.type == "MOUSEMOVE":
                return {"PASS_THROUGH"}
            else:
                return {"RUNNING_MODAL"}
        except (InputError, OSError) as exc:
            meshdata.report_error(self, exc)
            return self._finish(context)
        self._status(context, obj)
        return {"RUNNING_MODAL"}

    def _press(self, obj, region, rv3d, event):
        xy = self._xy(region, event)
        k = grab(obj, region, rv3d, xy)
        if k is not None:  # a press on a placed keypoint: it becomes active and follows a drag
            obj.realy.active_slot = k
            self._drag = (k, False, False)
            return
        hit = self._hit(obj, region, rv3d, event)
        if hit is None:
            return
        k = obj.realy.active_slot
        place(obj, k, *hit)
        self._drag = (k, True, False)


CLASSES = (REALY_OT_pick_keypoints,)

register, unregister = bpy.utils.register_classes_factory(CLASSES)

