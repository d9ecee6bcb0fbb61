"""The add-on in a real Blender window: Debian's Blender 3.4 under Xvfb runs ``addon_gui_script.py``.

What a headless test cannot see: the REALY tab of the sidebar really shows the add-on's panels, a
click in the viewport places a keypoint exactly under the mouse and a drag moves it, X and Ctrl+Z,
the closed panels draw (as popups) and every panel draws with no active object, the heat-map
shows, and a stage runs while the window keeps handling events. The script writes the measured
figures into ``result.json`` and screenshots (1600x1000) that the tests check for content: the
sidebar region must change when the REALY tab comes up, the heat-map must be in the viewport.

Skips without ``xvfb-run`` or ``blender`` on PATH (``scripts/setup.sh`` installs Debian's ``xvfb``,
``xauth`` and ``blender`` when run as root). One run (~30 s) serves every test of the file.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).with_name("addon_gui_script.py")
ANCHORS = ROOT.parent / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
TIMEOUT_S = 240
W, H = 1600, 1000
DOT_RGB = (38, 217, 255)  # realy_blender.draw.COLOUR (0.15, 0.85, 1.0) in 8 bits
SHOTS = ("sidebar_before", "panel", "pick", "realy_pt_masks", "realy_pt_cameras", "heatmap", "stage")
pytestmark = pytest.mark.slow


def _views_json(path: Path, vertices: np.ndarray) -> None:
    """Two REALY-style views of the mesh (front, 30 degrees to the left), as realy-render writes them."""
    from realy_build.core.camera import centred_intrinsics, fit_camera, orbit, rotation_about

    K = centred_intrinsics(700.0, 512)
    front, target = fit_camera(vertices, K, 512, 512, np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]), 0.8)
    left = orbit(front, target, rotation_about(np.array([0.0, 1.0, 0.0]), np.radians(30.0)))
    views = [front.to_json(name="front"), left.to_json(name="left30")]
    path.write_text(json.dumps({"subject": "HIFI3D", "views": views}), encoding="utf-8")


def _error_map(path: Path, mesh) -> None:
    """An error-map PLY of the mesh (as realy-eval writes them): 0 mm at the nose tip to 5 mm."""
    from realy_build.core.colormap import error_colors_u8
    from realy_build.core.ply import write_ply

    V = mesh.vertices
    err = np.linalg.norm(V - V[np.argmax(V[:, 2])], axis=1)
    err = 5.0 * err / err.max()
    write_ply(path, mesh, vertex_colors_u8=error_colors_u8(err, 4.0), vertex_scalars={"error_mm": err})


@pytest.fixture(scope="module")
def gui(tmp_path_factory):
    blender, xvfb = shutil.which("blender"), shutil.which("xvfb-run")
    if blender is None or xvfb is None:
        pytest.skip("no `blender` or `xvfb-run` on PATH (scripts/setup.sh installs Debian's blender and xvfb)")
    mesh_path, kp_path = REALY_DATA / "HIFI3D.obj", REALY_DATA / "HIFI3D.txt"
    if not (mesh_path.is_file() and kp_path.is_file()):
        pytest.skip(f"reference data missing: {mesh_path}")
    from realy_build.core.mesh import read_mesh

    out = tmp_path_factory.mktemp("addon-gui")
    mesh = read_mesh(mesh_path)
    _error_map(out / "error.ply", mesh)
    _views_json(out / "views.json", mesh.vertices)
    bin_dir = Path(sys.executable).parent
    masks = None
    if (bin_dir / "realy-build").is_file():
        run = subprocess.run([str(bin_dir / "realy-build"), "template-masks", "--mesh", str(mesh_path), "--keypoints",
                              str(kp_path), "--out", str(out / "masks")], capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        masks = str(out / "masks")
    config = {"addon_parent": str(ROOT / "blender_addon"), "mesh": str(mesh_path), "keypoints": str(kp_path),
              "masks": masks, "error_map": str(out / "error.ply"), "views": str(out / "views.json"),
              "env": sys.prefix, "realy_data": str(REALY_DATA)}
    (out / "config.json").write_text(json.dumps(config), encoding="utf-8")
    cmd = [xvfb, "-a", "-s", f"-screen 0 {W}x{H}x24", blender, "--factory-startup", "--enable-event-simulate",
           "--python", str(SCRIPT), "--", str(out)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=out, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # its own process group: Xvfb and Blender go together
    try:
        log, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        log, _ = proc.communicate()
        pytest.fail(f"the GUI run took over {TIMEOUT_S} s:\n{log[-3000:]}")
    seconds = time.monotonic() - t0
    result_path = out / "result.json"
    assert result_path.is_file(), f"rc {proc.returncode}, no result.json:\n{log[-3000:]}"
    result = json.loads(result_path.read_text(encoding="utf-8"))
    print(f"GUI run: {seconds:.1f} s wall, script {result.get('seconds', 0):.1f} s")
    return {"rc": proc.returncode, "log": log, "result": result, "out": out, "seconds": seconds}


@functools.cache
def _png(path) -> np.ndarray:
    """A screenshot as float RGB (read once: the pure-numpy reader takes ~0.3 s a shot)."""
    from realy_build.core.png import read_png

    img = read_png(path)[..., :3].astype(np.float64)
    img.setflags(write=False)
    return img


def _crop(img: np.ndarray, region: list[int]) -> np.ndarray:
    """A region's pixels; Blender's region rectangles count y from the window's bottom."""
    x, y, w, h = region
    return img[img.shape[0] - (y + h):img.shape[0] - y, x:x + w]


def test_the_run_completes_without_errors(gui):
    r = gui["result"]
    assert r["error"] is None, r["error"]
    assert gui["rc"] == 0, gui["log"][-3000:]
    assert r["steps"][-1][0] == "finish"
    assert "Traceback" not in gui["log"], gui["log"][-3000:]  # panel draws, draw handlers, operators
    assert "missing srna" not in gui["log"]  # no button of an unregistered operator
    assert r["blender"].startswith("3.") or r["blender"].startswith("4.") or r["blender"].startswith("5.")
    assert r["loaded"]["keypoints"] == ["FINISHED"]
    assert r["point_shader"] in ("POINT_UNIFORM_COLOR", "UNIFORM_COLOR", "3D_UNIFORM_COLOR")
    print(f"GUI steps (s): {r['steps']}")
    assert gui["seconds"] < 120


def test_screenshots_are_full_windows_with_content(gui):
    shots = gui["result"]["screenshots"]
    for name in SHOTS:
        img = _png(shots[name])
        assert img.shape == (H, W, 3), (name, img.shape)
        assert img.std() > 10, f"{name}: a blank screenshot (std {img.std():.1f})"
        assert Path(shots[name]).stat().st_size > 50_000


def test_the_realy_tab_shows_the_panels(gui):
    r = gui["result"]
    assert not r["panel_drawn_before_tab"] and r["panel_draws"] > 0 and r["tab_tries"] <= 8
    before, after = _png(r["screenshots"]["sidebar_before"]), _png(r["screenshots"]["panel"])
    sidebar, window = r["regions"]["sidebar"], r["regions"]["window"]
    changed = np.abs(_crop(after, sidebar) - _crop(before, sidebar)).mean()
    viewport = [window[0], window[1], sidebar[0] - window[0], window[3]]  # the viewport left of the sidebar
    same = np.abs(_crop(after, viewport) - _crop(before, viewport)).mean()
    print(f"sidebar change {changed:.1f}, viewport change {same:.2f} (mean abs, 0-255)")
    assert changed > 5 and same < 1.0


def test_a_click_places_the_keypoint_under_the_mouse_and_a_drag_moves_it(gui):
    r = gui["result"]
    assert r["pick_started"] == ["RUNNING_MODAL"] and r["click_placed"]
    print(f"GUI pick: click reprojects {r['click_reprojection_px']:.4f} px, drag {r['drag_reprojection_px']:.4f} px")
    assert r["click_reprojection_px"] < 1.0
    assert r["active_after_click"] == 1  # the next empty slot
    assert r["drag_reprojection_px"] < 1.0 and r["drag_triangle"] != r["click_triangle"]
    assert r["active_after_drag"] == 0  # the dragged keypoint is the active one
    assert r["cleared_by_x"]
    assert r["undo_restored"] and r["undo_triangle"] == r["drag_triangle"] and r["undo_reprojection_px"] < 1.0
    assert r["slot1_after_esc"] == -1
    # the overlay draws the new keypoint's dot on the clicked pixel (draw.COLOUR, cyan), where the face was
    x, y = r["click_region_px"]
    row, col = H - 1 - (r["regions"]["window"][1] + y), r["regions"]["window"][0] + x
    dot = np.median(_png(r["screenshots"]["pick"])[row - 2:row + 3, col - 2:col + 3].reshape(-1, 3), axis=0)
    face = np.median(_png(r["screenshots"]["panel"])[row - 2:row + 3, col - 2:col + 3].reshape(-1, 3), axis=0)
    print(f"pixel at the click: {dot} (before: {face})")
    assert np.abs(dot - np.array(DOT_RGB)).max() < 25 and np.abs(face - np.array(DOT_RGB)).max() > 60


def test_closed_panels_and_no_active_object_draw(gui):
    r = gui["result"]
    assert r["popups"] == {"REALY_PT_masks": ["INTERFACE"], "REALY_PT_cameras": ["INTERFACE"]}
    assert r["drawn_without_active_object"]
    if "cameras_loaded" in r:
        assert r["cameras_loaded"] == ["FINISHED"] and len(r["cameras"]) == 2
        assert r["view_camera"] == ["FINISHED"] and r["looking_through"] == ["CAMERA", r["cameras"][-1]]
    # the popups are drawn over the viewport's top-left, where the plain view shows the face's background
    pick = _png(r["screenshots"]["pick"])
    for name in ("realy_pt_masks", "realy_pt_cameras"):
        popup = _png(r["screenshots"][name])
        assert np.abs(popup[160:260, 200:400] - pick[160:260, 200:400]).mean() > 5, name


def test_the_heat_map_shows(gui):
    r = gui["result"]
    if r["heat_map"] != ["FINISHED"]:
        pytest.skip(str(r["heat_map"]))
    window, sidebar = r["regions"]["window"], r["regions"]["sidebar"]
    viewport = [window[0], window[1], sidebar[0] - window[0], window[3]]

    def red(name):
        img = _crop(_png(r["screenshots"][name]), viewport)
        return float(((img[..., 0] > 150) & (img[..., 1] < 70) & (img[..., 2] < 70)).mean())

    print(f"strong red in the viewport: heat-map {red('heatmap'):.3f}, before {red('pick'):.4f}")
    assert red("heatmap") > 0.01 and red("pick") < 0.25 * red("heatmap")


def test_a_stage_runs_while_the_window_handles_events(gui):
    r = gui["result"]
    stage = r["stage"]
    if isinstance(stage, str):
        pytest.skip(stage)
    if not (Path(sys.prefix) / "bin" / "realy-build").is_file():
        pytest.skip("this environment has no realy-build")
    print(f"GUI stage: {stage['seconds']:.1f} s, {stage['ticks']} timer ticks (largest gap "
          f"{stage['max_tick_gap_s']:.2f} s), {stage['moves_handled']}/{stage['moves_simulated']} simulated mouse "
          "moves handled while it ran")
    assert r["stage_started"] == ["RUNNING_MODAL"] and r["stage_running_after_invoke"]
    assert "done" in stage["status"] and not stage["last_error"], stage
    assert stage["ticks"] >= 2 and stage["max_tick_gap_s"] < 0.6 * stage["seconds"]
    assert stage["moves_handled"] >= stage["moves_simulated"] > 0
    assert "REALY_HIFI3D_keypoints" in stage["wrote"] and any(o.endswith("keypoints") for o in stage["objects"])
