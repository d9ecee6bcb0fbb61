"""The add-on's sidebar: View3D > Sidebar (N) > REALY, one panel per task.

Import (meshes, REALY subjects and subjects of a built benchmark), Keypoints (the slot list with
the keypoints to check highlighted, load/save, a built subject's refinement, the pick tool, mirror,
snap), Masks (load/save/auto and the region groups' vertex counts), Error map (load, the heat-map's
range, its colour legend and the per-region summary), Cameras (load a views.json, look through
each camera) and Stages (run the suite's commands, their progress, cancel).

The panels only draw: every change is an operator of the other modules. A button whose operator is
not registered (a module that failed to load, an older add-on) is drawn as a greyed label instead
of Blender's "unknown operator" button, and every panel draws with no active object or one that is
not a mesh. (``layout.operator`` with an unregistered id draws nothing, prints "operator missing
srna" and returns None, so setting its properties would raise in the middle of the panel.)
"""

from __future__ import annotations

import time
from pathlib import Path

import bpy
import numpy as np
from bpy.props import FloatVectorProperty, PointerProperty

from . import meshdata
from .mask_ops import GROUPS as MASK_GROUPS
from .mask_ops import group_sets
from .realy_build.core.colormap import error_rgb
from .realy_build.core.errors import InputError

CATEGORY = "REALY"
#: Colour swatches of the heat-map legend (0 mm ... max mm).
LEGEND_STEPS = 6
#: Vertex counts of the mask groups are recounted at most this often while nothing tells of a change.
COUNT_REFRESH_SECONDS = 2.0
#: Buttons per row for the keypoints to check
CHECK_COLUMNS = 6


# ------------------------------------------------------------------------------------ helpers
def operator_exists(idname: str) -> bool:
    """Whether ``module.name`` is a registered operator (``hasattr(bpy.ops.x, 'y')`` is always True)."""
    mod, _, name = idname.partition(".")
    try:
        getattr(getattr(bpy.ops, mod), name).get_rna_type()
    except (AttributeError, KeyError):
        return False
    return True


def operator_enum(idname: str, prop: str) -> list[tuple[str, str, str]]:
    """``(identifier, name, description)`` of an operator's enum property; [] when there is none."""
    if not operator_exists(idname):
        return []
    mod, _, name = idname.partition(".")
    p = getattr(getattr(bpy.ops, mod), name).get_rna_type().properties.get(prop)
    if p is None or p.type != "ENUM":
        return []
    return [(e.identifier, e.name, e.description) for e in p.enum_items]


def button(layout, idname: str, text: str, icon: str = "NONE", **props):
    """``layout.operator`` with ``props`` set, or a greyed label when the operator is missing."""
    if not operator_exists(idname):
        row = layout.row()
        row.enabled = False
        row.label(text=f"{text} (unavailable)", icon="ERROR")
        return None
    op = layout.operator(idname, text=text, icon=icon)
    for key, value in props.items():
        setattr(op, key, value)
    return op


def active_mesh(context):
    obj = context.active_object
    return obj if meshdata.is_mesh(obj) else None


def no_mesh(layout, context) -> None:
    obj = context.active_object
    layout.label(text="No active mesh" if obj is None else f"{obj.name}: not a mesh", icon="INFO")


# -------------------------------------------------------------------------- mask group counts
_counts: dict[str, tuple] = {}  # object name -> (signature, time, {group: count})


def group_counts(obj) -> dict[str, int]:
    """Vertices of each mask group the object has, as the masks operators read them
    (:func:`.mask_ops.group_sets`). That is a Python loop over the vertices (0.07-0.1 s for 100k:
    vertex groups have no array access), so it is cached until the object's geometry changes
    (depsgraph), its groups change, or ``COUNT_REFRESH_SECONDS``."""
    wanted = {vg.index: vg.name for vg in obj.vertex_groups if vg.name in MASK_GROUPS}
    sig = (len(obj.data.vertices), tuple(sorted(wanted.items())))
    hit = _counts.get(obj.name_full)
    now = time.monotonic()
    if hit is not None and hit[0] == sig and now - hit[1] < COUNT_REFRESH_SECONDS:
        return hit[2]
    counts = {name: len(idx) for name, idx in group_sets(obj).items()}
    _counts[obj.name_full] = (sig, now, counts)
    return counts


@bpy.app.handlers.persistent
def _forget_counts(scene, depsgraph=None):
    if depsgraph is None:
        _counts.clear()
        return
    for update in depsgraph.updates:
        if update.is_updated_geometry and isinstance(update.id, bpy.types.Object):
            _counts.pop(update.id.original.name_full, None)


@bpy.app.handlers.persistent
def _forget_all(*_args):
    _counts.clear()


# ------------------------------------------------------------------------------- the legend
def legend_colour(i: int) -> tuple[float, float, float]:
    """The heat-map's colour at step ``i`` of ``LEGEND_STEPS`` (0 mm ... max mm): the values the
    heat-map writes into its colour attribute, so the swatches match the viewport."""
    return tuple(float(c) for c in error_rgb(np.array([i / (LEGEND_STEPS - 1)]), 1.0)[0])


def _swatch(i: int):
    return FloatVectorProperty(name=f"Legend {i}", subtype="COLOR", size=3, min=0.0, max=1.0,
                               get=lambda self: legend_colour(i))


class REALY_PG_legend(bpy.types.PropertyGroup):
    """Read-only colours for the legend's swatches (a panel can only show colours as properties)."""

    __annotations__ = {f"c{i}": _swatch(i) for i in range(LEGEND_STEPS)}


# --------------------------------------------------------------------------------- the list
class REALY_UL_keypoints(bpy.types.UIList):
    """The active mesh's keypoint slots: index and name, the uncertainty (a built subject's, in mm)
    and whether the slot is placed; a keypoint to check by hand is drawn in red with a warning icon."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0, flt_flag=0):
        name = item.name if item.name.startswith(f"{index:02d}") else f"{index:02d} {item.name}"
        row = layout.row(align=True)
        row.alert = item.check
        row.label(text=name, icon="ERROR" if item.check else "NONE")
        if item.uncertainty_mm >= 0:
            row.label(text=f"{item.uncertainty_mm:.2f} mm")
        row.label(text="", icon="CHECKMARK" if item.placed else "DOT")


def check_buttons(layout, obj) -> None:
    """A built subject's keypoints to check by hand: a red heading and one button per keypoint
    (largest uncertainty first) that makes it the list's active slot (Blender's own
    ``wm.context_set_int``), ready for the pick tool's drag."""
    check = [int(k) for k in meshdata.check_slots(obj)]
    if not check:
        return
    box = layout.box()
    row = box.row()
    row.alert = True
    threshold = obj.get("realy_kp_check_threshold_mm")
    row.label(text="To check" + (f" (> {threshold:g} mm)" if threshold is not None else ""), icon="ERROR")
    grid = box.grid_flow(columns=CHECK_COLUMNS, even_columns=True, align=True)
    for k in check:
        button(grid, "wm.context_set_int", str(k), data_path="active_object.realy.active_slot", value=k)


# ------------------------------------------------------------------------------------ panels
class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = CATEGORY


class REALY_PT_import(_Panel, bpy.types.Panel):
    bl_label = "Import"
    bl_idname = "REALY_PT_import"

    def draw(self, context):
        col = self.layout.column(align=True)
        button(col, "realy.import_mesh", "Mesh (OBJ/PLY)", "IMPORT")
        button(col, "realy.import_subject", "REALY Subject", "OUTLINER_COLLECTION")
        button(col, "realy.import_built_subject", "Built Subject to Check", "VIEWZOOM")
        obj = active_mesh(context)
        if obj is not None and "realy_vertices" in obj:
            col = self.layout.column(align=True)
            col.label(text=obj.name, icon="MESH_DATA")
            col.label(text=f"{obj['realy_vertices']} vertices, {obj['realy_triangles']} triangles")
            if "realy_bench" in obj:
                col.label(text=f"Built subject {obj.get('realy_subject', '?')} ({Path(obj['realy_bench']).name})")


class REALY_PT_keypoints(_Panel, bpy.types.Panel):
    bl_label = "Keypoints"
    bl_idname = "REALY_PT_keypoints"

    def draw(self, context):
        layout = self.layout
        obj = active_mesh(context)
        row = layout.row(align=True)  # no icons: three buttons fit the sidebar's default width
        if operator_enum("realy.new_keypoints", "slots"):
            row.operator_menu_enum("realy.new_keypoints", "slots", text="New")
        button(row, "realy.load_keypoints", "Load")
        if operator_enum("realy.save_keypoints", "format"):
            row.operator_menu_enum("realy.save_keypoints", "format", text="Save")
        else:
            button(row, "realy.save_keypoints", "Save")
        if obj is None:
            no_mesh(layout, context)
            return
        if "realy_bench" in obj:  # a built subject (built_ops): its refinement goes back to the benchmark
            button(layout, "realy.save_refinement", "Save Refinement", "FILE_TICK")
        slots = obj.realy.slots
        if len(slots):
            placed = sum(1 for s in slots if s.placed)
            layout.label(text=f"{placed}/{len(slots)} placed")
            check_buttons(layout, obj)
            layout.template_list("REALY_UL_keypoints", "", obj.realy, "slots", obj.realy, "active_slot", rows=6)
        else:
            layout.label(text="No keypoints yet: load a file, or pick", icon="INFO")
        col = layout.column(align=True)
        button(col, "realy.auto_keypoints", "Auto-place (realy-eval keypoints)", "AUTO")
        button(col, "realy.pick_keypoints", "Pick on Surface", "RESTRICT_SELECT_OFF")
        row = col.row(align=True)
        button(row, "realy.mirror_keypoint", "Mirror", "MOD_MIRROR")
        button(row, "realy.snap_keypoints", "Snap", "SNAP_ON")


class REALY_PT_masks(_Panel, bpy.types.Panel):
    bl_label = "Masks"
    bl_idname = "REALY_PT_masks"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        button(row, "realy.load_masks", "Load", "FILEBROWSER")
        button(row, "realy.save_masks", "Save", "FILE_TICK")
        button(row, "realy.auto_masks", "Auto", "AUTO")
        obj = active_mesh(context)
        if obj is None:
            no_mesh(layout, context)
            return
        counts = group_counts(obj)
        if not counts:
            layout.label(text="No region groups yet", icon="INFO")
            return
        col = layout.column(align=True)
        for name in MASK_GROUPS:
            if name in counts:
                split = col.split(factor=0.6)
                split.label(text=name, icon="GROUP_VERTEX")
                split.label(text=f"{counts[name]} vertices")


class REALY_PT_error_map(_Panel, bpy.types.Panel):
    bl_label = "Error Map"
    bl_idname = "REALY_PT_error_map"

    def draw(self, context):
        layout = self.layout
        button(layout, "realy.load_error_map", "Load Error Map / Results", "FILEBROWSER")
        obj = active_mesh(context)
        if obj is None:
            no_mesh(layout, context)
            return
        layout.prop(obj.realy, "max_mm", slider=True)
        legend = context.window_manager.realy_legend
        layout.label(text="Error (mm); red: max and above")
        row = layout.row(align=True)
        for i in range(LEGEND_STEPS):
            col = row.column(align=True)
            col.prop(legend, f"c{i}", text="")
            col.label(text=f"{obj.realy.max_mm * i / (LEGEND_STEPS - 1):.3g}")
        if len(obj.realy.region_errors):
            box = layout.box()
            box.label(text=f"Subject {obj.realy.error_subject}" if obj.realy.error_subject else "Per region")
            col = box.column(align=True)
            for item in obj.realy.region_errors:
                split = col.split(factor=0.6)
                split.label(text=item.name)
                split.label(text=f"{item.error_mm:.3f} mm")


class REALY_PT_cameras(_Panel, bpy.types.Panel):
    bl_label = "Cameras"
    bl_idname = "REALY_PT_cameras"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        button(layout, "realy.load_cameras", "Load views.json", "FILEBROWSER")
        cams = sorted((o for o in context.scene.objects if o.type == "CAMERA" and "realy_view" in o),
                      key=lambda o: o.name)
        if not cams:
            layout.label(text="No REALY cameras", icon="INFO")
            return
        col = layout.column(align=True)
        for cam in cams:
            row = col.row(align=True)
            row.label(text=cam.name, icon="OUTLINER_OB_CAMERA" if cam == context.scene.camera else "CAMERA_DATA")
            button(row, "realy.view_camera", "", "HIDE_OFF", camera=cam.name)


class REALY_PT_stages(_Panel, bpy.types.Panel):
    bl_label = "Stages"
    bl_idname = "REALY_PT_stages"

    def draw(self, context):
        layout = self.layout
        state = context.scene.realy
        try:
            from . import prefs

            prefs.command_path("realy-build")
        except InputError as exc:
            layout.label(text=exc.problem, icon="ERROR")
        for name, text in (("stage_out", "Output"), ("realy_data", "REALY data")):
            if name in state.bl_rna.properties:
                split = layout.split(factor=0.38, align=True)
                split.label(text=text)
                split.prop(state, name, text="")
        stages = operator_enum("realy.run_stage", "stage")
        col = layout.column(align=True)
        col.enabled = not state.stage_running
        if not stages:
            button(col, "realy.run_stage", "Run Stage")
        grid = col.grid_flow(columns=2, even_columns=True, align=True)
        for ident, name, _desc in stages:
            grid.operator("realy.run_stage", text=name).stage = ident
        if state.stage_running:
            layout.label(text=f"{state.stage_name}: {state.stage_status}", icon="SORTTIME")
            layout.prop(state, "stage_progress", text="Progress", slider=True)
            button(layout, "realy.cancel_stage", "Cancel", "CANCEL")
        elif state.stage_status:
            layout.label(text=state.stage_status, icon="INFO")
        if state.last_error:
            layout.label(text=state.last_error, icon="ERROR")


CLASSES = (REALY_PG_legend, REALY_UL_keypoints, REALY_PT_import, REALY_PT_keypoints, REALY_PT_masks,
           REALY_PT_error_map, REALY_PT_cameras, REALY_PT_stages)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.WindowManager.realy_legend = PointerProperty(type=REALY_PG_legend)
    bpy.app.handlers.depsgraph_update_post.append(_forget_counts)
    bpy.app.handlers.undo_post.append(_forget_all)
    bpy.app.handlers.load_post.append(_forget_all)


def unregister():
    for handlers, fn in ((bpy.app.handlers.load_post, _forget_all), (bpy.app.handlers.undo_post, _forget_all),
                         (bpy.app.handlers.depsgraph_update_post, _forget_counts)):
        if fn in handlers:
            handlers.remove(fn)
    del bpy.types.WindowManager.realy_legend
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    _counts.clear()
