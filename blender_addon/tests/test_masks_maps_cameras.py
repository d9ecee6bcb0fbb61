"""Masks folders <-> vertex groups, error maps as heat-maps, views.json as cameras: exact values,
and every bad input one report with nothing in the scene changed."""

from __future__ import annotations

import json

import bpy
import numpy as np
import pytest
from addon_helpers import import_template, scene_state
from realy_blender import meshdata
from realy_blender.realy_build.core import camera as cam_mod
from realy_blender.realy_build.core.colormap import error_colors_u8, error_rgb
from realy_blender.realy_build.core.maskfiles import TemplateMasks, load_template_masks, save_template_masks
from realy_blender.realy_build.core.mesh import Mesh
from realy_blender.realy_build.core.obj import read_obj
from realy_blender.realy_build.core.ply import write_ply
from realy_blender.realy_build.core.png import write_png


def _masks_folder(V: np.ndarray, folder, overlap: bool = False):
    """Four regions (and a cavity) cut from the template by position: known index sets."""
    x, y = V[:, 0], V[:, 1]
    c = np.median(V, axis=0)
    s = np.ptp(V[:, 0])
    regions = {"nose": np.flatnonzero((abs(x - c[0]) < 0.1 * s) & (abs(y - c[1]) < 0.1 * s)),
               "mouth": np.flatnonzero((abs(x - c[0]) < 0.15 * s) & (y < c[1] - 0.15 * s) & (y > c[1] - 0.3 * s)),
               "forehead": np.flatnonzero(y > c[1] + 0.2 * s),
               "cheek": np.flatnonzero((abs(x - c[0]) > 0.2 * s) & (abs(y - c[1]) < 0.2 * s))}
    if overlap:
        regions["mouth"] = np.union1d(regions["mouth"], regions["nose"][:10])
    cavities = {"eyeballs": np.arange(5), "nostrils": np.arange(10, 20)}
    save_template_masks(TemplateMasks(regions, cavities, n_vertices=len(V)), folder)
    return regions, cavities


def test_masks_folder_round_trips_through_vertex_groups(tmp_path):
    obj, _ = import_template("HIFI3D")
    V = meshdata.vertices_of(obj)
    regions, cavities = _masks_folder(V, tmp_path / "in")
    assert bpy.ops.realy.load_masks(directory=str(tmp_path / "in")) == {"FINISHED"}
    assert {g.name for g in obj.vertex_groups} == {*regions, *cavities}
    assert "REALY regions" in obj.data.color_attributes
    assert bpy.ops.realy.save_masks(directory=str(tmp_path / "out")) == {"FINISHED"}
    back = load_template_masks(tmp_path / "out", n_vertices=len(V))
    for name, idx in regions.items():
        assert np.array_equal(back.regions[name], idx), name
    for name, idx in cavities.items():
        assert np.array_equal(back.cavities[name], idx), name


def test_overlaps_the_format_does_not_expect_are_warned(tmp_path):
    from realy_blender.mask_ops import load_masks

    obj, _ = import_template("HIFI3D")
    _masks_folder(meshdata.vertices_of(obj), tmp_path / "m", overlap=True)
    warnings = load_masks(obj, tmp_path / "m")
    assert any("'nose' and 'mouth' overlap on 10 vertices" in w for w in warnings)
    assert not any("'nose' and 'forehead'" in w for w in warnings)  # a band the format expects


def test_saving_masks_refuses_an_empty_region(tmp_path):
    obj, _ = import_template("HIFI3D")
    _masks_folder(meshdata.vertices_of(obj), tmp_path / "in")
    bpy.ops.realy.load_masks(directory=str(tmp_path / "in"))
    obj.vertex_groups.remove(obj.vertex_groups["cheek"])
    with pytest.raises(RuntimeError, match="cheek have no vertex"):
        bpy.ops.realy.save_masks(directory=str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_masks_for_another_vertex_count_change_nothing(tmp_path):
    obj, _ = import_template("HIFI3D")
    V = meshdata.vertices_of(obj)
    _masks_folder(V[:-100], tmp_path / "short")  # made for a mesh of 100 fewer vertices
    before = scene_state()
    with pytest.raises(RuntimeError, match="vertices"):
        bpy.ops.realy.load_masks(directory=str(tmp_path / "short"))
    with pytest.raises(RuntimeError, match="masks.json not found"):
        bpy.ops.realy.load_masks(directory=str(tmp_path))
    assert scene_state() == before


def test_heat_map_equals_the_numpy_colour_map(tmp_path):
    obj, _ = import_template("FLAME")
    mesh = read_obj(str(obj["realy_source"]))
    err = np.random.default_rng(1).gamma(2.0, 0.8, mesh.n_vertices)
    ply = tmp_path / "nose.ply"
    write_ply(ply, mesh, vertex_colors_u8=error_colors_u8(err, 4.0), vertex_scalars={"error_mm": err})
    assert bpy.ops.realy.load_error_map(filepath=str(ply)) == {"FINISHED"}
    attr = obj.data.color_attributes["REALY error"]
    rgba = np.empty(len(obj.data.vertices) * 4, dtype=np.float32)
    attr.data.foreach_get("color", rgba)
    want = error_rgb(err.astype(np.float32), obj.realy.max_mm)
    assert np.abs(rgba.reshape(-1, 4)[:, :3] - want).max() <= 1e-6
    obj.realy.max_mm = 2.0  # the slider recolours
    attr.data.foreach_get("color", rgba)
    assert np.abs(rgba.reshape(-1, 4)[:, :3] - error_rgb(err.astype(np.float32), 2.0)).max() <= 1e-6


def test_results_json_gives_the_region_summary(tmp_path):
    obj, _ = import_template("FLAME")
    obj["realy_region"] = "nose"
    doc = {"subjects": [{"subject": "007", "status": "ok",
                         "errors_mm": {"nose": 1.5, "mouth": 2.0, "forehead": 1.25, "cheek": 1.75}}]}
    (tmp_path / "results.json").write_text(json.dumps(doc))
    mesh = read_obj(str(obj["realy_source"]))
    err = np.linspace(0, 5, mesh.n_vertices)
    (tmp_path / "error_maps" / "007").mkdir(parents=True)
    write_ply(tmp_path / "error_maps" / "007" / "nose.ply", mesh, vertex_scalars={"error_mm": err})
    assert bpy.ops.realy.load_error_map(filepath=str(tmp_path / "results.json")) == {"FINISHED"}
    assert obj.realy.error_subject == "007"
    assert {r.name: r.error_mm for r in obj.realy.region_errors} == {"nose": 1.5, "mouth": 2.0, "forehead": 1.25,
                                                                     "cheek": 1.75}
    assert "REALY error" in obj.data.color_attributes
    with pytest.raises(RuntimeError, match="no subject '9'"):
        bpy.ops.realy.load_error_map(filepath=str(tmp_path / "results.json"), subject="9")


def test_error_map_of_another_mesh_changes_nothing(tmp_path):
    obj, _ = import_template("FLAME")
    mesh = read_obj(str(obj["realy_source"]))
    before = scene_state()
    other = tmp_path / "other.ply"
    write_ply(other, Mesh(mesh.vertices[:-1], mesh.faces[:10]),
              vertex_scalars={"error_mm": np.ones(mesh.n_vertices - 1)})
    with pytest.raises(RuntimeError, match="vertices"):
        bpy.ops.realy.load_error_map(filepath=str(other))
    moved = tmp_path / "moved.ply"
    write_ply(moved, Mesh(mesh.vertices + 0.5, mesh.faces), vertex_scalars={"error_mm": np.ones(mesh.n_vertices)})
    with pytest.raises(RuntimeError, match="another mesh"):
        bpy.ops.realy.load_error_map(filepath=str(moved))
    plain = tmp_path / "plain.ply"
    write_ply(plain, mesh)
    with pytest.raises(RuntimeError, match="no per-vertex 'error_mm'"):
        bpy.ops.realy.load_error_map(filepath=str(plain))
    assert scene_state() == before


def _views_json(tmp_path, V):
    K = cam_mod.centred_intrinsics(1400.0, 512)
    target = V.mean(axis=0)
    size = float(np.ptp(V, axis=0).max())
    views = []
    for i, angle in enumerate((0.0, 25.0, -30.0)):
        R0 = cam_mod.rotation_about(np.array([0.0, 1.0, 0.0]), np.radians(angle))
        eye = target + R0 @ np.array([0.0, 0.0, 2.5 * size])
        cam = cam_mod.look_at(K, 512, 512, eye, target, np.array([0.0, 1.0, 0.0]))
        rgb = f"view_{i:02d}_rgb.png"
        write_png(tmp_path / rgb, np.full((8, 8, 3), 40 * i, dtype=np.uint8))
        views.append({"name": f"view_{i:02d}", "rgb": rgb, **{k: v for k, v in cam.to_json().items()
                                                               if k != "conventions"}})
    (tmp_path / "views.json").write_text(json.dumps({"subject": "s1", "views": views}))
    return views


def test_cameras_reproject_like_the_json(tmp_path):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    obj, _ = import_template("HIFI3D")
    V = meshdata.vertices_of(obj)
    views = _views_json(tmp_path, V)
    assert bpy.ops.realy.load_cameras(filepath=str(tmp_path / "views.json")) == {"FINISHED"}
    scene = bpy.context.scene
    pts = V[:: max(1, len(V) // 500)]
    worst = 0.0
    for v in views:
        cam_obj = bpy.data.objects[f"s1 {v['name']}"]
        K, R, t = np.array(v["K"]), np.array(v["R"]), np.array(v["t"])
        x = (R @ pts.T).T + t
        want = (K @ x.T).T
        want = want[:, :2] / want[:, 2:]
        got = np.array([world_to_camera_view(scene, cam_obj, Vector(p))[:2] for p in pts])
        got = np.stack([got[:, 0] * v["width"] - 0.5, (1.0 - got[:, 1]) * v["height"] - 0.5], axis=1)
        worst = max(worst, float(np.abs(got - want).max()))
        assert cam_obj.data.background_images[0].image.size[0] == 8
    print(f"camera reprojection: worst {worst:.2e} px")
    assert worst <= 1e-3, worst


@pytest.mark.parametrize("broken, problem", [
    (lambda d: d["views"][1].pop("K"), "missing key(s) K"),
    (lambda d: d["views"][0].pop("t"), "missing key(s) t"),
    (lambda d: d["views"][2].update(R=[[1, 0], [0, 1]]), "'R' must be a 3x3"),
    (lambda d: d["views"][0].update(width="wide"), "whole numbers"),
    (lambda d: d.pop("views"), "no 'views' list"),
])
def test_views_json_with_missing_keys_changes_nothing(tmp_path, broken, problem):
    import_template("HIFI3D")
    _views_json(tmp_path, meshdata.vertices_of(bpy.context.view_layer.objects.active))
    doc = json.loads((tmp_path / "views.json").read_text())
    broken(doc)
    (tmp_path / "views.json").write_text(json.dumps(doc))
    before = scene_state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.realy.load_cameras(filepath=str(tmp_path / "views.json"))
    assert problem in str(err.value) and "views.json" in str(err.value)
    assert scene_state() == before


def test_masks_load_and_save_in_edit_mode(tmp_path):
    obj, _ = import_template("HIFI3D")
    regions, _ = _masks_folder(meshdata.vertices_of(obj), tmp_path / "in")
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.realy.load_masks(directory=str(tmp_path / "in")) == {"FINISHED"}
    assert obj.mode == "EDIT"
    assert bpy.ops.realy.save_masks(directory=str(tmp_path / "out")) == {"FINISHED"}
    back = load_template_masks(tmp_path / "out")
    assert all(np.array_equal(back.regions[r], regions[r]) for r in regions)


@pytest.mark.slow
def test_auto_masks_are_the_projects_automatic_masks(tmp_path, monkeypatch):
    """realy.auto_masks runs realy-build template-masks in the suite's environment: the vertex
    groups equal that command's own folder for the same keypoints."""
    import subprocess

    from addon_helpers import ROOT

    env = ROOT / ".venv"
    if not (env / "bin" / "realy-build").is_file():
        pytest.fail(f"the suite's environment {env} has no bin/realy-build (run scripts/setup.sh)")
    monkeypatch.setenv("REALY_SUITE_ENV", str(env))
    obj, kp_file = import_template("HIFI3D")
    with pytest.raises(RuntimeError, match="keypoint slots are empty"):
        bpy.ops.realy.auto_masks()
    bpy.ops.realy.load_keypoints(filepath=str(kp_file))
    assert bpy.ops.realy.auto_masks() == {"FINISHED"}
    got = {g.name for g in obj.vertex_groups}
    subprocess.run([str(env / "bin" / "realy-build"), "template-masks", "--mesh", str(obj["realy_source"]),
                    "--keypoints", str(kp_file), "--out", str(tmp_path / "cli")], check=True, capture_output=True)
    want = load_template_masks(tmp_path / "cli")
    from realy_blender.mask_ops import group_sets

    sets = group_sets(obj)
    assert got >= set(want.regions)
    for name, idx in {**want.regions, **want.cavities}.items():
        assert np.array_equal(sets.get(name, np.zeros(0, int)), idx), name
