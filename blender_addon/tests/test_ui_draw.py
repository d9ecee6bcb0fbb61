"""The sidebar panels' draw code, without a window: each panel's ``draw`` runs on a recording layout
that checks every property, list and operator it is given against Blender's RNA (a typo, a
property another module renamed or an operator missing would raise), in both Blender versions the
tests run in. States: no active object, a camera active, a bare mesh, a mesh with keypoints,
masks, an error map summary and REALY cameras, and a running stage. The real drawing, in a
window, is ``tests/test_addon_gui.py``.
"""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from addon_helpers import active, import_template, write_built_subject
from realy_blender import mask_ops, ui


class _Op:
    """What ``layout.operator`` returns: only the operator's own properties can be set."""

    def __init__(self, idname):
        mod, _, name = idname.partition(".")
        object.__setattr__(self, "_props", getattr(getattr(bpy.ops, mod), name).get_rna_type().properties)

    def __setattr__(self, key, value):
        assert key in self._props, f"operator has no property {key!r}"
        prop = self._props[key]
        if prop.type == "ENUM":
            assert value in {e.identifier for e in prop.enum_items}, (key, value)


class Layout:
    """Records what a panel draws; checks names against the RNA as Blender's layout would."""

    def __init__(self, log):
        self.log = log
        self.enabled = True

    def __setattr__(self, key, value):
        assert key in ("log", "enabled", "alert"), f"UILayout has no attribute {key!r} set here"
        if key == "alert" and value:  # a row drawn in red: the next entries are inside it
            self.log.append(("alert", True))
        object.__setattr__(self, key, value)

    def _child(self, *args, **kwargs):
        return Layout(self.log)

    row = column = box = split = grid_flow = _child

    def label(self, text="", icon="NONE", **kwargs):
        self._icon(icon)
        self.log.append(("label", text))

    def _icon(self, icon):
        icons = bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items.keys()
        assert icon in icons, f"no icon {icon!r}"

    def operator(self, idname, text="", icon="NONE", **kwargs):
        assert ui.operator_exists(idname), f"unregistered operator {idname} drawn"
        self._icon(icon)
        self.log.append(("operator", idname, text))
        return _Op(idname)

    def operator_menu_enum(self, idname, prop, text="", icon="NONE"):
        assert ui.operator_enum(idname, prop), (idname, prop)
        self._icon(icon)
        self.log.append(("menu", idname, prop))

    def prop(self, data, name, text=None, slider=False, **kwargs):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.log.append(("prop", name))

    def template_list(self, listtype, list_id, data, prop, active_data, active_prop, rows=5, **kwargs):
        assert listtype in dir(bpy.types) or getattr(bpy.types, listtype, None) is not None
        assert prop in data.bl_rna.properties and active_prop in active_data.bl_rna.properties
        self.log.append(("list", prop, len(getattr(data, prop))))
        cls = getattr(bpy.types, listtype)
        for i, item in enumerate(getattr(data, prop)):  # the rows, as the list would draw them
            cls.draw_item(cls, bpy.context, Layout(self.log), data, item, 0, active_data, active_prop, i)


PANELS = (ui.REALY_PT_import, ui.REALY_PT_keypoints, ui.REALY_PT_masks, ui.REALY_PT_error_map,
          ui.REALY_PT_cameras, ui.REALY_PT_stages)


def draw_all() -> list:
    log = []
    for panel in PANELS:
        fake = type("P", (), {"layout": Layout(log)})()
        panel.draw(fake, bpy.context)
    return log


def texts(log) -> str:
    return "\n".join(str(e[-1]) if e[0] == "label" else " ".join(map(str, e)) for e in log)


def test_panels_draw_with_no_active_object_and_with_a_camera():
    out = texts(draw_all())
    assert out.count("No active mesh") == 3  # keypoints, masks, error map (their buttons still drawn)
    assert "operator realy.import_mesh" in out and "operator realy.load_keypoints" in out
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    out = texts(draw_all())
    assert "cam: not a mesh" in out


def test_panels_draw_a_mesh_with_everything_loaded():
    obj, kp_file = import_template("HIFI3D")
    out = texts(draw_all())
    assert "No keypoints yet" in out and "No region groups yet" in out and "No REALY cameras" in out
    assert bpy.ops.realy.load_keypoints(filepath=str(kp_file)) == {"FINISHED"}
    obj = active()
    mask_ops.set_groups(obj, {name: np.arange(10 * k, 10 * k + 5 + k) for k, name in enumerate(ui.MASK_GROUPS)})
    item = obj.realy.region_errors.add()
    item.name, item.error_mm = "nose", 1.25
    obj.realy.error_subject = "042"
    cam = bpy.data.objects.new("view 0", bpy.data.cameras.new("view 0"))
    cam["realy_view"] = "0"
    bpy.context.scene.collection.objects.link(cam)
    log = draw_all()
    out = texts(log)
    assert ("list", "slots", 85) in log and "85/85 placed" in out
    assert "00 jaw 0" in out and "84" in " ".join(str(e) for e in log if e[0] == "label")
    counts = ui.group_counts(obj)
    assert counts == {name: 5 + k for k, name in enumerate(ui.MASK_GROUPS)}
    assert f"{counts['nose']} vertices" in out
    assert "1.250 mm" in out and "Subject 042" in out
    assert "operator realy.view_camera" in out
    assert [e for e in log if e[0] == "menu"] == [("menu", "realy.new_keypoints", "slots"),
                                                  ("menu", "realy.save_keypoints", "format")]
    legend = [ui.legend_colour(i) for i in range(ui.LEGEND_STEPS)]
    assert legend[0][2] > 0.4 and legend[0][0] == 0 and legend[-1][0] > 0.4 and legend[-1][2] == 0  # blue .. red
    assert tuple(bpy.context.window_manager.realy_legend.c5) == pytest.approx(legend[-1])


def test_panels_draw_a_built_subject_with_the_keypoints_to_check(tmp_path):
    write_built_subject(tmp_path, "1", check=(35, 31))
    out = texts(draw_all())
    assert "operator realy.import_built_subject Built Subject to Check" in out
    assert "realy.save_refinement" not in out and "To check" not in out
    assert bpy.ops.realy.import_built_subject(directory=str(tmp_path), subject="1") == {"FINISHED"}
    log = draw_all()
    out = texts(log)
    assert "operator realy.save_refinement Save Refinement" in out
    assert f"Built subject 1 ({tmp_path.name})" in out
    assert "To check (> 0.3 mm)" in out
    # one button per keypoint to check, largest uncertainty first (as the wrap listed them): it makes
    # that keypoint the list's active slot
    assert [e[2] for e in log if e[:2] == ("operator", "wm.context_set_int")] == ["35", "31"]
    obj = active()
    assert bpy.ops.wm.context_set_int(data_path="active_object.realy.active_slot", value=31) == {"FINISHED"}
    assert obj.realy.active_slot == 31
    labels = [e for e in log if e[0] in ("label", "alert")]
    rows = {e[1]: i for i, e in enumerate(labels) if e[0] == "label" and e[1][:2].isdigit() and " " in e[1]}
    alerted = sorted(int(name[:2]) for name, i in rows.items() if i and labels[i - 1] == ("alert", True))
    assert alerted == [31, 35]
    assert labels[rows["35 nose base 4"] + 1] == ("label", "0.90 mm")
    assert labels[rows["31 nose base 0"] + 1] == ("label", "0.80 mm")
    assert labels[rows["00 jaw 0"] + 1] == ("label", "0.05 mm")
    assert "85/85 placed" in out


def test_a_running_stage_shows_progress_and_cancel():
    state = bpy.context.scene.realy
    state.stage_running, state.stage_name, state.stage_status, state.stage_progress = True, "SYNTH", "2/4", 0.5
    log = draw_all()
    out = texts(log)
    assert "SYNTH: 2/4" in out and ("prop", "stage_progress") in log and "operator realy.cancel_stage" in out
    stages = [e[2] for e in log if e[0] == "operator" and e[1] == "realy.run_stage"]
    assert stages == [name for _i, name, _d in ui.operator_enum("realy.run_stage", "stage")] and len(stages) >= 6
    state.stage_running = False


def test_a_missing_operator_is_a_greyed_label():
    log = []
    assert ui.button(Layout(log), "realy.no_such_operator", "Nothing") is None
    assert log == [("label", "Nothing (unavailable)")]
    assert not ui.operator_exists("realy.no_such_operator") and ui.operator_exists("realy.pick_keypoints")


def test_mask_counts_follow_group_changes():
    obj, _ = import_template("HIFI3D")
    vg = obj.vertex_groups.new(name="nose")
    vg.add([0, 1, 2], 1.0, "REPLACE")
    vg.add([3], 0.2, "REPLACE")  # below 0.5: outside
    assert ui.group_counts(obj) == {"nose": 3}
    obj.vertex_groups.new(name="mouth").add([5, 6], 1.0, "REPLACE")  # a new group: the cache key changes
    assert ui.group_counts(obj) == {"nose": 3, "mouth": 2}
