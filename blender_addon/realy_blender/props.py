"""The add-on's properties: per object (keypoint list, heat-map range, summaries) and per scene."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, CollectionProperty, FloatProperty, IntProperty, PointerProperty, StringProperty


class REALY_PG_slot(bpy.types.PropertyGroup):
    """One keypoint slot in the list (its numbers live in the object's ID properties)."""

    placed: BoolProperty(name="Placed", default=False)
    check: BoolProperty(name="Check", default=False,
                        description="The benchmark's wrap is unsure of this keypoint: check it by hand")
    uncertainty_mm: FloatProperty(name="Uncertainty (mm)", default=-1.0,
                                  description="The keypoint's uncertainty from the wrap (mm; -1: unknown)")


class REALY_PG_region_error(bpy.types.PropertyGroup):
    error_mm: FloatProperty(name="Error (mm)", default=0.0)


def _recolour(self, context):
    from . import errormap_ops

    obj = self.id_data
    if obj is not None and "error_mm" in getattr(obj.data, "attributes", {}):
        errormap_ops.paint_heat_map(obj, self.max_mm)


class REALY_PG_object(bpy.types.PropertyGroup):
    slots: CollectionProperty(type=REALY_PG_slot)
    active_slot: IntProperty(name="Active keypoint", default=0, min=0)
    max_mm: FloatProperty(name="Max (mm)", description="Error shown in dark red and above (the heat-map's top)",
                          default=4.0, min=0.01, soft_max=20.0, update=_recolour)
    error_subject: StringProperty(name="Subject")
    region_errors: CollectionProperty(type=REALY_PG_region_error)


class REALY_PG_scene(bpy.types.PropertyGroup):
    stage_running: BoolProperty(default=False)
    stage_name: StringProperty(default="")
    stage_status: StringProperty(default="")
    stage_progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    last_error: StringProperty(default="")
    stage_out: StringProperty(name="Output folder", subtype="DIR_PATH", default="",
                              description="Where the stages write (realy.run_stage's out when it is not given)")
    realy_data: StringProperty(name="REALY data", subtype="DIR_PATH", default="",
                               description="REALY's public data/ folder (HIFI3D.obj, HIFI3D.txt), for the hifi3d "
                                           "template; empty: the REALY_DATA environment variable")


CLASSES = (REALY_PG_slot, REALY_PG_region_error, REALY_PG_object, REALY_PG_scene)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.realy = PointerProperty(type=REALY_PG_object)
    bpy.types.Scene.realy = PointerProperty(type=REALY_PG_scene)


def unregister():
    del bpy.types.Scene.realy
    del bpy.types.Object.realy
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
