"""Drive the add-on in a real Blender window (run by ``tests/test_addon_gui.py`` under Xvfb).

    xvfb-run -a -s "-screen 0 1600x1000x24" blender --factory-startup --enable-event-simulate \\
        --python tests/addon_gui_script.py -- OUTDIR

``OUTDIR/config.json`` (written by the test) names the add-on's folder, REALY's data, a masks
folder, an error-map PLY and the realy-suite environment. The steps are chained with
``bpy.app.timers`` (each registers the next: timers queued before the window is up all fire at
once) and mouse/keyboard input is ``window.event_simulate`` (queued: it is handled when the step
returns to the event loop, so each step checks what the previous one's events did). The steps:

1. enable the add-on, import HIFI3D with its keypoints and masks, give the 3D view the whole
   window, look at the face from the front, open the sidebar;
2. bring the REALY tab to the front with Ctrl+wheel over the sidebar (Blender 3.4 has no API for
   the tab) until the Keypoints panel draws; screenshots before and after;
3. start ``realy.pick_keypoints`` and click on the forehead; the keypoint must land on the clicked
   pixel (``view3d_utils.location_3d_to_region_2d``) and the next empty slot become active; drag it;
   clear it with X; end with Esc; Ctrl+Z brings it back;
4. load REALY cameras (a views.json) and look through one; draw the closed panels (Masks,
   Cameras) as popups (``wm.call_panel``), and every panel with no active object;
5. load an error map (heat-map screenshot);
6. run the SYNTH stage and, while it runs, keep simulating events and counting them (a counting
   modal operator) and the timer ticks: the UI stays live;
7. write ``OUTDIR/result.json`` and quit.

Any exception ends the run with its traceback in result.json.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from pathlib import Path

import bpy

OUT = Path(sys.argv[sys.argv.index("--") + 1]).resolve()
CFG = json.loads((OUT / "config.json").read_text(encoding="utf-8"))
RESULT: dict = {"blender": bpy.app.version_string, "steps": [], "error": None, "t0": time.monotonic()}
STATE: dict = {"tab_tries": 0, "events_counted": 0, "panel_draws": 0}
MOVES_PER_TICK = 3


# ------------------------------------------------------------------------------------ plumbing
def save_result():
    RESULT["seconds"] = time.monotonic() - RESULT.pop("t0", time.monotonic())
    (OUT / "result.json").write_text(json.dumps(RESULT, indent=1, default=float), encoding="utf-8")


def quit_blender():
    save_result()
    win = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=win):
        bpy.ops.wm.quit_blender()


def step(fn):
    """A timer step: record it, run it, and on any exception record the traceback and quit."""
    def run(*args):
        RESULT["steps"].append([fn.__name__, round(time.monotonic() - RESULT["t0"], 2)])
        print(f"GUI step: {fn.__name__}", flush=True)
        try:
            fn(*args)
        except Exception:  # noqa: BLE001 - the test reads the traceback from result.json
            RESULT["error"] = f"{fn.__name__}: {traceback.format_exc()}"
            quit_blender()
        return None
    run.__name__ = fn.__name__
    return run


def then(fn, delay=0.3):
    bpy.app.timers.register(fn, first_interval=delay)


def window():
    return bpy.context.window_manager.windows[0]


def view3d():
    """The (largest) 3D view area, its WINDOW and UI regions, and its region_3d."""
    areas = [a for a in window().screen.areas if a.type == "VIEW_3D"]
    area = max(areas, key=lambda a: a.width * a.height)
    regions = {r.type: r for r in area.regions}
    return area, regions["WINDOW"], regions["UI"], area.spaces.active.region_3d


def override(area=None, region=None):
    kw = {"window": window()}
    if area is not None:
        kw["area"] = area
    if region is not None:
        kw["region"] = region
    return bpy.context.temp_override(**kw)


def redraw():
    with override():
        bpy.ops.wm.redraw_timer(type="DRAW_WIN_SWAP", iterations=1)


def screenshot(name: str) -> str:
    area, region, _ui, _rv3d = view3d()
    redraw()
    path = OUT / f"{name}.png"
    with override(area, region):
        bpy.ops.screen.screenshot(filepath=str(path))
    RESULT.setdefault("screenshots", {})[name] = str(path)
    return str(path)


def simulate(kind, value, xy, **mods):
    window().event_simulate(kind, value, x=int(xy[0]), y=int(xy[1]), **mods)


def operator_exists(idname: str) -> bool:
    from realy_blender.ui import operator_exists as registered

    return registered(idname)


def rect(region) -> list[int]:
    return [region.x, region.y, region.width, region.height]


class REALY_TEST_OT_count_events(bpy.types.Operator):
    """Counts the mouse moves the window handles (passes every event on)."""

    bl_idname = "realy_test.count_events"
    bl_label = "Count events"

    def invoke(self, context, event):
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "MOUSEMOVE":
            STATE["events_counted"] += 1
        return {"PASS_THROUGH"}


# --------------------------------------------------------------------------------------- steps
@step
def setup():
    import addon_utils

    sys.path.append(CFG["addon_parent"])
    mod = addon_utils.enable("realy_blender", default_set=True, handle_error=None)
    assert mod is not None, "the add-on did not enable"
    bpy.context.preferences.addons["realy_blender"].preferences.environment = CFG["env"]
    from realy_blender import ui

    panel = ui.REALY_PT_keypoints
    original = panel.draw

    def counted(self, context):
        STATE["panel_draws"] += 1
        original(self, context)
    panel.draw = counted

    for obj in list(bpy.data.objects):  # the factory scene's cube, light and camera
        bpy.data.objects.remove(obj)
    assert bpy.ops.realy.import_mesh(filepath=CFG["mesh"]) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    RESULT["object"] = obj.name
    RESULT["loaded"] = {}
    if operator_exists("realy.load_keypoints"):
        RESULT["loaded"]["keypoints"] = sorted(bpy.ops.realy.load_keypoints(filepath=CFG["keypoints"]))
    if CFG.get("masks") and operator_exists("realy.load_masks"):
        RESULT["loaded"]["masks"] = sorted(bpy.ops.realy.load_masks(directory=CFG["masks"]))
    bpy.ops.ed.undo_push(message="REALY GUI test: loaded")
    _area, region, _ui, _rv3d = view3d()
    centre = (region.x + region.width // 2, region.y + region.height // 2)
    simulate("ESC", "PRESS", centre)  # the splash screen (a first start: --factory-startup)
    simulate("ESC", "RELEASE", centre)
    # Ctrl+Space: the 3D view gets the whole window (a bigger, clearer shot); the operator called from
    # a timer (screen.screen_full_area with a context override) crashes Blender 3.4's next redraw
    simulate("MOUSEMOVE", "NOTHING", centre)
    simulate("SPACE", "PRESS", centre, ctrl=True)
    simulate("SPACE", "RELEASE", centre, ctrl=True)
    then(start_counting)


@step
def start_counting():
    with override():
        bpy.ops.realy_test.count_events("INVOKE_DEFAULT")
    then(frame_face)


@step
def frame_face():
    from mathutils import Quaternion, Vector
    from realy_blender import meshdata

    area, region, ui_region, rv3d = view3d()
    space = area.spaces.active
    space.show_region_ui = True
    space.overlay.show_floor = False
    space.overlay.show_axis_x = space.overlay.show_axis_y = False
    obj = bpy.data.objects[RESULT["object"]]
    V = meshdata.vertices_of(obj)
    centre = (V.min(0) + V.max(0)) / 2
    rv3d.view_perspective = "PERSP"
    rv3d.view_rotation = Quaternion((1.0, 0.0, 0.0, 0.0))  # looking down -z: HIFI3D faces +z, y up
    rv3d.view_location = Vector(centre.tolist())
    rv3d.view_distance = float(np.ptp(V[:, 1])) * 1.25
    RESULT["regions"] = {"window": rect(region), "sidebar": rect(ui_region), "area": rect(area)}
    then(shot_without_panel, 0.5)


@step
def shot_without_panel():
    STATE["draws_before"] = STATE["panel_draws"]
    RESULT["sidebar_before"] = screenshot("sidebar_before")
    RESULT["panel_drawn_before_tab"] = STATE["panel_draws"] > 0
    then(next_tab, 0.1)


@step
def next_tab():
    _area, _region, ui_region, _rv3d = view3d()
    STATE["draws_before"] = STATE["panel_draws"]
    tabs = (ui_region.x + ui_region.width - 10, ui_region.y + ui_region.height - 200)  # over the tab column
    simulate("MOUSEMOVE", "NOTHING", tabs)
    simulate("WHEELDOWNMOUSE", "PRESS", tabs)  # the mouse wheel over the tabs: the sidebar's next tab
    STATE["tab_tries"] += 1
    then(check_tab, 0.4)


@step
def check_tab():
    redraw()
    if STATE["panel_draws"] == STATE["draws_before"]:
        if STATE["tab_tries"] >= 8:
            raise AssertionError(f"the REALY tab did not come up after {STATE['tab_tries']} Ctrl+wheel steps")
        then(next_tab, 0.1)
        return
    RESULT["tab_tries"] = STATE["tab_tries"]
    screenshot("panel")
    then(start_pick)


# ---- picking
def _region_px(region, rv3d, obj, slot):
    from bpy_extras import view3d_utils
    from mathutils import Vector
    from realy_blender import meshdata

    tri, _w, xyz = meshdata.keypoints_of(obj)
    if tri[slot] < 0:
        return None
    p = view3d_utils.location_3d_to_region_2d(region, rv3d, obj.matrix_world @ Vector(xyz[slot].tolist()))
    return None if p is None else (float(p.x), float(p.y))


@step
def start_pick():
    from realy_blender import meshdata, pick

    area, region, _ui, rv3d = view3d()
    obj = bpy.data.objects[RESULT["object"]]
    pick.ensure_keypoints(obj)
    tri = meshdata.keypoints_of(obj)[0]
    RESULT["placed_before_pick"] = int((tri >= 0).sum())
    # a forehead pixel: above the top of the nose bridge (keypoint 27), away from every keypoint
    placed = [_region_px(region, rv3d, obj, k) for k in range(len(tri)) if tri[k] >= 0]
    top = _region_px(region, rv3d, obj, 27) if tri[27] >= 0 else (region.width / 2, region.height * 0.62)
    target = None
    for up in (90, 120, 150, 60, 180):
        cand = (round(top[0]) + 7, round(top[1]) + up)
        if all(p is None or np.hypot(p[0] - cand[0], p[1] - cand[1]) > 3 * pick.GRAB_PX for p in placed):
            target = cand
            break
    assert target is not None, "no free forehead pixel"
    for k in (0, 1):
        pick.clear(obj, k)
    obj.realy.active_slot = 0
    bpy.ops.ed.undo_push(message="REALY GUI test: slots 0 and 1 emptied")
    RESULT["click_region_px"] = list(target)
    with override(area, region):
        RESULT["pick_started"] = sorted(bpy.ops.realy.pick_keypoints("INVOKE_DEFAULT"))
    xy = (region.x + target[0], region.y + target[1])
    simulate("MOUSEMOVE", "NOTHING", xy)
    simulate("LEFTMOUSE", "PRESS", xy)
    simulate("LEFTMOUSE", "RELEASE", xy)
    then(check_click)


@step
def check_click():
    from realy_blender import meshdata

    _area, region, _ui, rv3d = view3d()
    obj = bpy.data.objects[RESULT["object"]]
    p = _region_px(region, rv3d, obj, 0)
    RESULT["click_placed"] = p is not None
    assert p is not None, "the click placed no keypoint in slot 0"
    click = RESULT["click_region_px"]
    RESULT["click_reprojection_px"] = float(np.hypot(p[0] - click[0], p[1] - click[1]))
    RESULT["active_after_click"] = obj.realy.active_slot
    RESULT["click_triangle"] = int(meshdata.keypoints_of(obj)[0][0])
    screenshot("pick")
    # drag keypoint 0 to the right along the surface, in steps
    start = (region.x + click[0], region.y + click[1])
    simulate("MOUSEMOVE", "NOTHING", start)
    simulate("LEFTMOUSE", "PRESS", start)
    for dx in (10, 20, 30, 40):
        simulate("MOUSEMOVE", "NOTHING", (start[0] + dx, start[1] + dx // 4))
    simulate("LEFTMOUSE", "RELEASE", (start[0] + 40, start[1] + 10))
    RESULT["drag_region_px"] = [click[0] + 40, click[1] + 10]
    then(check_drag)


@step
def check_drag():
    from realy_blender import meshdata

    _area, region, _ui, rv3d = view3d()
    obj = bpy.data.objects[RESULT["object"]]
    p = _region_px(region, rv3d, obj, 0)
    assert p is not None, "the drag lost keypoint 0"
    d = RESULT["drag_region_px"]
    RESULT["drag_reprojection_px"] = float(np.hypot(p[0] - d[0], p[1] - d[1]))
    RESULT["drag_triangle"] = int(meshdata.keypoints_of(obj)[0][0])
    RESULT["active_after_drag"] = obj.realy.active_slot
    xy = (region.x + d[0], region.y + d[1])
    simulate("X", "PRESS", xy)
    simulate("X", "RELEASE", xy)
    then(check_clear)


@step
def check_clear():
    from realy_blender import meshdata

    _area, region, _ui, _rv3d = view3d()
    obj = bpy.data.objects[RESULT["object"]]
    RESULT["cleared_by_x"] = bool(meshdata.keypoints_of(obj)[0][0] < 0)
    xy = (region.x + region.width // 2, region.y + region.height // 2)
    simulate("ESC", "PRESS", xy)
    simulate("ESC", "RELEASE", xy)
    then(undo_clear)


@step
def undo_clear():
    _area, region, _ui, _rv3d = view3d()
    xy = (region.x + region.width // 2, region.y + region.height // 2)
    simulate("Z", "PRESS", xy, ctrl=True)  # Ctrl+Z: the X is undone
    simulate("Z", "RELEASE", xy, ctrl=True)
    then(check_undo)


@step
def check_undo():
    from realy_blender import meshdata

    _area, region, _ui, rv3d = view3d()
    obj = bpy.data.objects[RESULT["object"]]  # an undo step replaces the object: look it up again
    tri = meshdata.keypoints_of(obj)[0]
    RESULT["undo_restored"] = bool(tri[0] >= 0)
    RESULT["undo_triangle"] = int(tri[0])
    p = _region_px(region, rv3d, obj, 0)
    d = RESULT["drag_region_px"]
    RESULT["undo_reprojection_px"] = None if p is None else float(np.hypot(p[0] - d[0], p[1] - d[1]))
    RESULT["slot1_after_esc"] = int(tri[1])
    then(popups)


# ---- the closed panels (Masks, Cameras) drawn as popups, and every panel with no active object
@step
def popups():
    area, region, _ui, rv3d = view3d()
    if CFG.get("views") and operator_exists("realy.load_cameras"):
        RESULT["cameras_loaded"] = sorted(bpy.ops.realy.load_cameras(filepath=CFG["views"]))
        cams = sorted(o.name for o in bpy.context.scene.objects if o.type == "CAMERA")
        RESULT["cameras"] = cams
        with override(area, region):
            RESULT["view_camera"] = sorted(bpy.ops.realy.view_camera(camera=cams[-1]))
        RESULT["looking_through"] = [rv3d.view_perspective, bpy.context.scene.camera.name]
        rv3d.view_perspective = "PERSP"  # back to the face view
    bpy.context.view_layer.objects.active = bpy.data.objects[RESULT["object"]]
    STATE["popups"] = ["REALY_PT_masks", "REALY_PT_cameras"]
    simulate("MOUSEMOVE", "NOTHING", (region.x + 300, region.y + region.height - 150))
    then(next_popup, 0.2)


@step
def next_popup():
    area, region, _ui, _rv3d = view3d()
    if not STATE["popups"]:
        then(no_active_object, 0.1)
        return
    name = STATE["popups"].pop(0)
    with override(area, region):
        RESULT.setdefault("popups", {})[name] = sorted(bpy.ops.wm.call_panel(name=name, keep_open=True))
    then(lambda: shot_popup(name), 0.3)


@step
def shot_popup(name):
    screenshot(name.lower())
    _area, region, _ui, _rv3d = view3d()
    xy = (region.x + 300, region.y + region.height - 150)
    simulate("ESC", "PRESS", xy)
    simulate("ESC", "RELEASE", xy)
    then(next_popup, 0.2)


@step
def no_active_object():
    bpy.context.view_layer.objects.active = None
    redraw()
    RESULT["drawn_without_active_object"] = True
    then(heat_map, 0.1)


# ---- heat map
@step
def heat_map():
    obj = bpy.data.objects[RESULT["object"]]
    bpy.context.view_layer.objects.active = obj
    if not (CFG.get("error_map") and operator_exists("realy.load_error_map")):
        RESULT["heat_map"] = "skipped: no realy.load_error_map"
        then(start_stage)
        return
    obj.realy.max_mm = 4.0
    RESULT["heat_map"] = sorted(bpy.ops.realy.load_error_map(filepath=CFG["error_map"]))
    then(shot_heat_map, 0.3)


@step
def shot_heat_map():
    screenshot("heatmap")
    then(start_stage)


# ---- a stage while the UI keeps going
@step
def start_stage():
    area, region, _ui, _rv3d = view3d()
    if not operator_exists("realy.run_stage"):
        RESULT["stage"] = "skipped: no realy.run_stage"
        then(finish)
        return
    scene = bpy.context.scene
    scene.realy.realy_data = CFG["realy_data"]
    kw = {"stage": "SYNTH", "out": str(OUT / "synth"), "subjects": 1, "seed": 0}
    if CFG.get("masks"):
        kw["template_masks"] = CFG["masks"]
    STATE.update(ticks=[], moves=0, counted_at_start=STATE["events_counted"], stage_t0=time.monotonic(),
                 statuses=[], progress=[])
    with override(area, region):
        RESULT["stage_started"] = sorted(bpy.ops.realy.run_stage("INVOKE_DEFAULT", **kw))
    RESULT["stage_running_after_invoke"] = bool(scene.realy.stage_running)
    bpy.app.timers.register(tick, first_interval=0.05)


def tick():
    """Every 0.1 s while the stage runs: note the tick's time, simulate mouse moves over the viewport."""
    try:
        scene = bpy.context.scene
        if not scene.realy.stage_running or time.monotonic() - STATE["stage_t0"] > 120:
            then(stage_done, 0.2)
            return None
        STATE["ticks"].append(time.monotonic())
        _area, region, _ui, _rv3d = view3d()
        for _ in range(MOVES_PER_TICK):
            k = STATE["moves"]
            simulate("MOUSEMOVE", "NOTHING", (region.x + 200 + 40 * (k % 10), region.y + 300 + 7 * (k % 5)))
            STATE["moves"] += 1
        STATE["statuses"].append(scene.realy.stage_status)
        STATE["progress"].append(round(float(scene.realy.stage_progress), 3))
        if len(STATE["ticks"]) == 3:
            screenshot("stage")
        return 0.1
    except Exception:  # noqa: BLE001
        RESULT["error"] = f"tick: {traceback.format_exc()}"
        quit_blender()
        return None


@step
def stage_done():
    scene = bpy.context.scene
    times = [STATE["stage_t0"], *STATE["ticks"]]
    RESULT["stage"] = {
        "seconds": time.monotonic() - STATE["stage_t0"],
        "ticks": len(STATE["ticks"]),
        "max_tick_gap_s": max(b - a for a, b in zip(times, times[1:])) if len(times) > 1 else None,
        "moves_simulated": STATE["moves"],
        "moves_handled": STATE["events_counted"] - STATE["counted_at_start"],
        "status": scene.realy.stage_status,
        "last_error": scene.realy.last_error,
        "statuses": sorted(set(STATE["statuses"])),
        "progress_seen": sorted(set(STATE["progress"])),
        "objects": sorted(o.name for o in scene.objects),
        "wrote": sorted(p.name for p in (OUT / "synth").iterdir()) if (OUT / "synth").is_dir() else [],
    }
    then(finish)


@step
def finish():
    from realy_blender import draw

    RESULT["panel_draws"] = STATE["panel_draws"]
    RESULT["point_shader"] = draw._shader.get("name")
    quit_blender()


import numpy as np  # noqa: E402 - Blender's own numpy (after bpy: the script's imports are bpy's first)

bpy.utils.register_class(REALY_TEST_OT_count_events)
then(setup, 0.5)
