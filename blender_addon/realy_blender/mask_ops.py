"""Region masks as vertex groups: load and save the suite's masks folder, generate them from the
keypoints, and show them as a colour overlay.

A vertex belongs to a region when its weight in the region's vertex group is at least 0.5
(painting in weight paint mode or assigning in edit mode both work). Group names are the
region and cavity names of the format (:mod:`realy_build.core.maskfiles`): nose, mouth, forehead,
cheek, eyeballs, nostrils, mouth_cavity.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import bpy
import numpy as np
from bpy.props import StringProperty

from . import meshdata
from .realy_build.core.errors import InputError
from .realy_build.core.guard import check_output_dir
from .realy_build.core.keypoints import format_points
from .realy_build.core.layout import CAVITIES, REGIONS
from .realy_build.core.maskfiles import (
    REGION_COLORS,
    TemplateMasks,
    load_template_masks,
    mask_warnings,
    save_template_masks,
)
from .realy_build.core.mesh import Mesh
from .realy_build.core.obj import write_obj

GROUPS = (*REGIONS, *CAVITIES)
#: Weight from which a vertex counts as inside its group.
INSIDE_WEIGHT = 0.5
OVERLAY = "REALY regions"
_CAVITY_COLOR = (0.15, 0.15, 0.15)
_OUTSIDE_COLOR = (0.6, 0.6, 0.6)


def set_groups(obj, sets: dict[str, np.ndarray]) -> None:
    """Replace the named vertex groups by these index sets (weight 1)."""
    for name, idx in sets.items():
        vg = obj.vertex_groups.get(name)
        if vg is not None:
            obj.vertex_groups.remove(vg)
        vg = obj.vertex_groups.new(name=name)
        if len(idx):
            vg.add(np.asarray(idx, dtype=np.int64).tolist(), 1.0, "REPLACE")


def group_sets(obj) -> dict[str, np.ndarray]:
    """Vertex indices (sorted) of every mask group the object has, weight >= :data:`INSIDE_WEIGHT`."""
    wanted = {vg.index: vg.name for vg in obj.vertex_groups if vg.name in GROUPS}
    members: dict[int, list[int]] = {g: [] for g in wanted}
    if wanted:
        for v in obj.data.vertices:
            for g in v.groups:
                if g.group in members and g.weight >= INSIDE_WEIGHT:
                    members[g.group].append(v.index)
    return {wanted[g]: np.asarray(idx, dtype=np.int64) for g, idx in members.items()}


def paint_overlay(obj, sets: dict[str, np.ndarray]) -> None:
    """A colour attribute with each region's colour (the mean where regions overlap), cavities dark."""
    n = len(obj.data.vertices)
    rgb = np.zeros((n, 3))
    count = np.zeros(n)
    for region in REGIONS:
        idx = sets.get(region, ())
        rgb[idx] += REGION_COLORS[region]
        count[idx] += 1
    rgb[count > 0] /= count[count > 0, None]
    rgb[count == 0] = _OUTSIDE_COLOR
    for cavity in CAVITIES:
        rgb[sets.get(cavity, np.zeros(0, dtype=np.int64))] = _CAVITY_COLOR
    meshdata.set_point_colors(obj, OVERLAY, rgb)


def load_masks(obj, directory: Path) -> list[str]:
    masks = load_template_masks(directory, n_vertices=len(obj.data.vertices))
    sets = {**masks.regions, **masks.cavities}
    with meshdata.object_mode(obj):
        set_groups(obj, sets)
        paint_overlay(obj, sets)
    return mask_warnings(masks.regions, masks.cavities)


class REALY_OT_load_masks(meshdata.FileBrowser, bpy.types.Operator):
    """Load a masks folder (masks.json and one index file per region) as vertex groups"""

    bl_idname = "realy.load_masks"
    bl_label = "Load Masks"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH")

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "load masks")
            warnings = load_masks(obj, Path(bpy.path.abspath(self.directory)))
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        for line in warnings:
            self.report({"WARNING"}, f"REALY: {line}")
        self.report({"INFO"}, f"REALY: masks loaded onto {obj.name}")
        return {"FINISHED"}


def save_masks(obj, directory: Path) -> list[str]:
    meshdata.check_topology(obj, "save masks")
    sets = group_sets(obj)
    regions = {r: sets[r] for r in REGIONS if r in sets}
    cavities = {c: sets[c] for c in CAVITIES if c in sets}
    missing = [r for r in REGIONS if not len(regions.get(r, ()))]
    if missing:
        raise InputError(f"cannot save masks: region(s) {', '.join(missing)} have no vertex (a vertex group named "
                         "after each region, weight >= 0.5, is needed)")
    check_output_dir(directory, "masks folder")
    save_template_masks(TemplateMasks(regions, cavities, n_vertices=len(obj.data.vertices)), directory)
    return mask_warnings(regions, cavities)


class REALY_OT_save_masks(meshdata.FileBrowser, bpy.types.Operator):
    """Save the region vertex groups as a masks folder (masks.json and one index file per region)"""

    bl_idname = "realy.save_masks"
    bl_label = "Save Masks"
    bl_options = {"REGISTER"}

    directory: StringProperty(subtype="DIR_PATH")

    def execute(self, context):
        try:
            obj = meshdata.active_mesh(context, "save masks")
            warnings = save_masks(obj, Path(bpy.path.abspath(self.directory)))
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        for line in warnings:
            self.report({"WARNING"}, f"REALY: {line}")
        self.report({"INFO"}, f"REALY: masks saved to {self.directory}")
        return {"FINISHED"}


class REALY_OT_auto_masks(bpy.types.Operator):
    """Generate the four regions and the cavities from the keypoints (realy-build template-masks, run in the
    realy-suite environment)"""

    bl_idname = "realy.auto_masks"
    bl_label = "Automatic Masks"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from . import prefs, stage_ops

        try:
            obj = meshdata.active_mesh(context, "make masks")
            tri, _w, xyz = meshdata.keypoints_of(obj)
            if (tri < 0).any() or len(tri) < 68:
                raise InputError(f"cannot make masks: {int((tri < 0).sum())} keypoint slots are empty; place or load "
                                 "all keypoints first")
            V, T = meshdata.check_topology(obj, "make masks")
            command = str(prefs.command_path("realy-build"))
            with tempfile.TemporaryDirectory(prefix="realy-masks-") as tmp:
                tmp = Path(tmp)
                write_obj(tmp / "mesh.obj", Mesh(V, T), precision=9)
                (tmp / "keypoints.txt").write_text(format_points(xyz), encoding="utf-8")
                stage_ops.run_command([command, "template-masks", "--mesh", str(tmp / "mesh.obj"),
                                       "--keypoints", str(tmp / "keypoints.txt"), "--out", str(tmp / "masks")],
                                      timeout=600)
                warnings = load_masks(obj, tmp / "masks")
        except (InputError, OSError) as exc:
            return meshdata.report_error(self, exc)
        for line in warnings:
            self.report({"WARNING"}, f"REALY: {line}")
        self.report({"INFO"}, f"REALY: automatic masks on {obj.name}")
        return {"FINISHED"}


CLASSES = (REALY_OT_load_masks, REALY_OT_save_masks, REALY_OT_auto_masks)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
