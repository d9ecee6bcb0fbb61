"""Meshes between the suite's arrays and Blender, keeping vertex order and triangle ids exactly,
each object's record of where it came from, and the add-on's keypoint storage.

Conventions (the contract of every operator):

* A mesh is built from the arrays the suite's own readers return (``foreach_set``), never through
  Blender's importers (they drop unused vertices) nor ``mesh.validate()`` (it deletes degenerate
  and duplicate faces). Its polygons are the reader's fan triangles, so Blender's polygon ``i`` is
  the triangle ``i`` REALY's barycentric files count.
* A mesh edited into other polygons is read back as fan triangles ``(0,1,2),(0,2,3),...`` of each
  polygon from its first loop (``loop_start``/``loop_total``), the split of the suite's readers.
* Each imported object records ``realy_source`` (path), ``realy_vertices``, ``realy_triangles``
  and ``realy_faces_hash`` (the first 16 hex digits of the SHA-256 of its int64 triangles). Saving
  keypoints or masks onto an object whose topology no longer matches its record is refused.
* Keypoints live on the object as ID properties (doubles, so files round-trip exactly):
  ``realy_kp_tri`` (triangle per slot, -1 for an empty slot), ``realy_kp_w`` (b1, b2 per slot: the
  point is ``b1 v0 + b2 v1 + (1 - b1 - b2) v2``) and ``realy_kp_xyz`` (the point, object space).
  Object space is the file's space: imported objects keep an identity transform.
* A built subject's keypoints (``built_ops``) also have ``realy_kp_uncertainty_mm`` (mm per slot)
  and ``realy_kp_check`` (the slots to check by hand, largest uncertainty first); the slot list
  shows both (``check``, ``uncertainty_mm``; -1: unknown).
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path

import bpy
import numpy as np

from .realy_build.core.errors import InputError, printable
from .realy_build.core.keypoints import KEYPOINT_NAMES, N_IBUG, N_REALY


# ----------------------------------------------------------------------------------------- meshes
def faces_hash(triangles: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(triangles, dtype=np.int64).tobytes()).hexdigest()[:16]


def new_mesh_object(context, name: str, vertices: np.ndarray, triangles: np.ndarray, source: str | Path | None,
                    collection=None):
    """A new object holding exactly these vertices and triangles, linked to ``collection`` (else
    the scene's), made active and selected."""
    V = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1)
    T = np.ascontiguousarray(triangles, dtype=np.int32)
    me = bpy.data.meshes.new(name)
    me.vertices.add(V.size // 3)
    me.vertices.foreach_set("co", V)
    n = T.shape[0]
    if n:
        me.loops.add(3 * n)
        me.loops.foreach_set("vertex_index", T.reshape(-1))
        me.polygons.add(n)
        me.polygons.foreach_set("loop_start", np.arange(0, 3 * n, 3, dtype=np.int32))
        if bpy.app.version < (4, 0, 0):  # read-only (derived from loop_start) from 4.0
            me.polygons.foreach_set("loop_total", np.full(n, 3, dtype=np.int32))
    me.update(calc_edges=True)
    obj = bpy.data.objects.new(name, me)
    (collection or context.scene.collection).objects.link(obj)
    record_source(obj, source, V.size // 3, triangles)
    for other in context.view_layer.objects:
        other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    return obj


def record_source(obj, source, n_vertices: int, triangles: np.ndarray) -> None:
    obj["realy_source"] = "" if source is None else str(source)
    obj["realy_vertices"] = int(n_vertices)
    obj["realy_triangles"] = int(len(triangles))
    obj["realy_faces_hash"] = faces_hash(triangles)


def vertices_of(obj) -> np.ndarray:
    me = obj.data
    co = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def corner_vertices(me) -> np.ndarray:
    """Each loop's vertex: the ``.corner_vert`` attribute in Blender 4+ (700x faster to read than
    ``loops.vertex_index``: 0.03 ms against 19 ms for HIFI3D's 122k loops in the 5.0 wheel)."""
    out = np.empty(len(me.loops), dtype=np.int32)
    attr = me.attributes.get(".corner_vert")
    if attr is not None and attr.domain == "CORNER" and attr.data_type == "INT":
        attr.data.foreach_get("value", out)
    else:
        me.loops.foreach_get("vertex_index", out)
    return out


def triangles_of(obj) -> np.ndarray:
    """The mesh's fan triangles (m, 3) int64, in polygon order."""
    me = obj.data
    n = len(me.polygons)
    if not n:
        return np.zeros((0, 3), dtype=np.int64)
    start = np.empty(n, dtype=np.int32)
    me.polygons.foreach_get("loop_start", start)
    loops = corner_vertices(me)
    if len(loops) == 3 * n:  # every polygon has at least 3 corners: all are triangles
        return loops[(start[:, None] + np.arange(3)).ravel()].reshape(-1, 3).astype(np.int64)
    total = np.empty(n, dtype=np.int32)
    me.polygons.foreach_get("loop_total", total)
    k = total - 2  # triangles per polygon
    poly = np.repeat(np.arange(n), k)
    j = np.arange(int(k.sum())) - np.repeat(np.cumsum(k) - k, k) + 1
    s = start[poly]
    return np.stack([loops[s], loops[s + j], loops[s + j + 1]], axis=1).astype(np.int64)


def is_mesh(obj) -> bool:
    return obj is not None and obj.type == "MESH"


def check_topology(obj, doing: str) -> tuple[np.ndarray, np.ndarray]:
    """The object's vertices and triangles; an :class:`InputError` when its topology is no longer
    the one it was imported with (``doing`` says what was refused)."""
    V, T = vertices_of(obj), triangles_of(obj)
    if "realy_faces_hash" in obj:
        rec_v, rec_t = int(obj.get("realy_vertices", -1)), int(obj.get("realy_triangles", -1))
        if len(V) != rec_v or len(T) != rec_t or faces_hash(T) != obj["realy_faces_hash"]:
            raise InputError(f"cannot {doing}: the mesh's topology changed since it was imported "
                             f"({rec_v} vertices and {rec_t} triangles then, {len(V)} and {len(T)} now, or "
                             "its faces were reordered); re-import it, or undo the edit",
                             obj.get("realy_source") or None)
    return V, T


# -------------------------------------------------------------------------------------- keypoints
def slot_count(obj) -> int:
    return int(obj.get("realy_kp_slots", N_REALY))


def keypoints_of(obj) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(triangles (S,), weights (S, 3), points (S, 3))``; empty slots have triangle -1."""
    S = slot_count(obj)
    if "realy_kp_tri" not in obj:
        return np.full(S, -1, dtype=np.int64), np.zeros((S, 3)), np.zeros((S, 3))
    # copies: np.asarray of a double ID property array is a view of its memory, which the next
    # set_keypoints overwrites (or frees)
    tri = np.array(obj["realy_kp_tri"], dtype=np.int64)
    b = np.array(obj["realy_kp_w"], dtype=np.float64).reshape(-1, 2)
    xyz = np.array(obj["realy_kp_xyz"], dtype=np.float64).reshape(-1, 3)
    return tri, np.stack([b[:, 0], b[:, 1], 1.0 - b[:, 0] - b[:, 1]], axis=1), xyz


def set_keypoints(obj, tri: np.ndarray, w: np.ndarray, xyz: np.ndarray) -> None:
    S = int(len(tri))
    obj["realy_kp_slots"] = S
    obj["realy_kp_tri"] = [int(t) for t in tri]
    obj["realy_kp_w"] = [float(x) for x in np.asarray(w, dtype=np.float64)[:, :2].ravel()]
    obj["realy_kp_xyz"] = [float(x) for x in np.asarray(xyz, dtype=np.float64).ravel()]
    ensure_slots(obj)


def ensure_slots(obj) -> None:
    """The object's keypoint list (names and placed flags) for the UI list."""
    S = slot_count(obj)
    slots = obj.realy.slots
    tri = obj.get("realy_kp_tri")
    if len(slots) != S:
        slots.clear()
        for k in range(S):
            slots.add().name = KEYPOINT_NAMES[k]
    check = set(int(k) for k in obj.get("realy_kp_check", ()))
    unc = obj.get("realy_kp_uncertainty_mm")
    for k in range(S):
        placed = tri is not None and int(tri[k]) >= 0
        if slots[k].placed != placed:
            slots[k].placed = placed
        if slots[k].check != (k in check):
            slots[k].check = k in check
        u = float(unc[k]) if unc is not None and k < len(unc) else -1.0
        if abs(slots[k].uncertainty_mm - u) > 1e-6:
            slots[k].uncertainty_mm = u
    if not 0 <= obj.realy.active_slot < S:
        obj.realy.active_slot = 0


def check_slots(obj) -> np.ndarray:
    """The slots to check by hand (``realy_kp_check``, largest uncertainty first) that the object has."""
    S = slot_count(obj)
    return np.array([int(k) for k in obj.get("realy_kp_check", ()) if 0 <= int(k) < S], dtype=np.int64)


def empty_keypoints(obj, slots: int) -> None:
    if slots not in (N_IBUG, N_REALY):
        raise ValueError(slots)
    set_keypoints(obj, np.full(slots, -1), np.zeros((slots, 3)), np.zeros((slots, 3)))


def barycentric(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Weights (k, 3) of ``points`` (k, 3) in triangles ``corners`` (k, 3, 3), of the point projected
    onto each triangle's plane, clamped onto the triangle."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.stack([1.0 - v - w, v, w], axis=1)
    out = np.clip(out, 0.0, 1.0)
    return out / out.sum(axis=1, keepdims=True)


# ------------------------------------------------------------------------------ per-vertex data
def point_attribute(attributes, name: str, data_type: str):
    """The per-vertex attribute ``name`` of type ``data_type`` in ``attributes`` (``mesh.attributes``
    or ``mesh.color_attributes``), made anew when it is missing or of another domain or type."""
    attr = attributes.get(name)
    if attr is None or attr.domain != "POINT" or attr.data_type != data_type:
        if attr is not None:
            attributes.remove(attr)
        attr = attributes.new(name, data_type, "POINT")
    return attr


def set_point_colors(obj, name: str, rgb: np.ndarray) -> None:
    """A per-vertex FLOAT_COLOR attribute ``name`` (RGBA, alpha 1), made the active colour, and the
    3D views switched to show it."""
    me = obj.data
    attr = point_attribute(me.color_attributes, name, "FLOAT_COLOR")
    rgba = np.ones((len(me.vertices), 4), dtype=np.float32)
    rgba[:, :3] = rgb
    attr.data.foreach_set("color", rgba.ravel())
    me.color_attributes.active_color = attr
    me.update()
    show_vertex_colors()


def show_vertex_colors() -> None:
    """The current screen's 3D views show the active colour attribute."""
    screen = getattr(bpy.context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == "VIEW_3D":
            shading = area.spaces.active.shading
            if shading.type not in ("SOLID", "MATERIAL", "RENDERED"):
                shading.type = "SOLID"
            if shading.type == "SOLID":
                shading.color_type = "VERTEX"


# -------------------------------------------------------------------------------- operators
class FileBrowser:
    """Operators with a ``filepath`` or ``directory``: run from the UI, they open the file browser first."""

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


def report_error(op, exc: BaseException) -> set[str]:
    """One line in Blender's report area (and a RuntimeError for ``bpy.ops`` callers)."""
    line = exc.line() if isinstance(exc, InputError) else printable(" ".join(str(exc).split()))
    op.report({"ERROR"}, f"REALY: {line}")
    return {"CANCELLED"}


def require_mesh(obj, doing: str):
    """``obj`` when it is a mesh object, else an InputError saying what ``doing`` needs."""
    if not is_mesh(obj):
        raise InputError(f"cannot {doing}: select a mesh object (the active object is "
                         f"{'none' if obj is None else repr(obj.name) + ', a ' + obj.type.lower()})")
    return obj


def active_mesh(context, doing: str):
    """The active object when it is a mesh (its edit-mode changes flushed to the mesh), else an InputError."""
    obj = require_mesh(context.active_object, doing)
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    return obj


@contextlib.contextmanager
def object_mode(obj):
    """Vertex groups and attributes can be written only outside edit mode: leave it for the block
    (Blender's own mode switch, so edits are kept) and come back."""
    mode = obj.mode
    if mode != "EDIT":
        yield
        return
    bpy.ops.object.mode_set(mode="OBJECT")
    try:
        yield
    finally:
        bpy.ops.object.mode_set(mode=mode)
