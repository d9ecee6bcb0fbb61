"""Import and keypoint files through the add-on: exact vertex order, round trips, mirror and snap,
and bad files refused with one report and nothing changed."""

from __future__ import annotations

import json

import bpy
import numpy as np
import pytest
from addon_helpers import REALY_DATA, active, anchor, import_template, scene_state
from realy_blender import meshdata
from realy_blender.realy_build.core.keypoints import MIRROR, read_keypoint_definition
from realy_blender.realy_build.core.obj import read_obj


@pytest.mark.parametrize("name", ["HIFI3D", "BFM09", "FLAME"])
def test_import_keeps_vertices_and_triangles(name):
    obj, _ = import_template(name)
    mesh = read_obj(anchor("realy_data", f"{name}.obj"))
    assert np.array_equal(meshdata.triangles_of(obj), mesh.faces)
    assert np.abs(meshdata.vertices_of(obj) - mesh.vertices).max() <= 1e-6 * np.abs(mesh.vertices).max()
    assert obj["realy_vertices"] == mesh.n_vertices and obj["realy_triangles"] == mesh.n_faces


@pytest.mark.parametrize("name", ["HIFI3D", "BFM09", "FLAME"])
def test_barycentric_round_trip(name, tmp_path):
    obj, kp_file = import_template(name)
    assert bpy.ops.realy.load_keypoints(filepath=str(kp_file)) == {"FINISHED"}
    out = tmp_path / "out.txt"
    assert bpy.ops.realy.save_keypoints(filepath=str(out), format="BARYCENTRIC") == {"FINISHED"}
    a, b = np.array(json.loads(kp_file.read_text()), float), np.array(json.loads(out.read_text()), float)
    assert a.shape == b.shape == (85, 3)
    assert np.array_equal(a[:, 0], b[:, 0])
    assert np.abs(a[:, 1:] - b[:, 1:]).max() <= 1e-6
    assert all(s.placed for s in obj.realy.slots) and len(obj.realy.slots) == 85


def test_vertex_index_and_xyz_round_trips_are_exact(tmp_path):
    obj, kp_file = import_template("HIFI3D")
    mesh = read_obj(anchor("realy_data", "HIFI3D.obj"))
    kp = read_keypoint_definition(kp_file, mesh.faces)
    idx = mesh.faces[kp.triangles, kp.weights.argmax(axis=1)]
    src = tmp_path / "indices.txt"
    src.write_text("".join(f"{i}\n" for i in idx))
    assert bpy.ops.realy.load_keypoints(filepath=str(src)) == {"FINISHED"}
    out = tmp_path / "indices_out.txt"
    assert bpy.ops.realy.save_keypoints(filepath=str(out), format="INDICES") == {"FINISHED"}
    assert out.read_text() == src.read_text()

    rng = np.random.default_rng(0)
    pts = kp.evaluate(mesh.vertices, mesh.faces) + rng.normal(0, 1e-3, (85, 3))  # not on the surface
    xyz = tmp_path / "points.txt"
    xyz.write_text("".join(" ".join(repr(float(x)) for x in p) + "\n" for p in pts))
    assert bpy.ops.realy.load_keypoints(filepath=str(xyz)) == {"FINISHED"}
    out2 = tmp_path / "points_out.txt"
    assert bpy.ops.realy.save_keypoints(filepath=str(out2), format="XYZ") == {"FINISHED"}
    back = np.array([[float(x) for x in line.split()] for line in out2.read_text().splitlines()])
    assert np.array_equal(back, pts)


def test_ljson_gives_68_slots():
    obj = None
    assert bpy.ops.realy.import_mesh(filepath=str(anchor("menpo3d_data", "template.ply"))) == {"FINISHED"}
    obj = active()
    assert bpy.ops.realy.load_keypoints(filepath=str(anchor("menpo3d_data", "template.ljson"))) == {"FINISHED"}
    tri, w, xyz = meshdata.keypoints_of(obj)
    assert len(tri) == 68 == len(obj.realy.slots) and (tri >= 0).all()
    assert np.allclose(w.sum(axis=1), 1.0) and (w >= 0).all()


def test_mirror_places_the_partner_on_the_other_side():
    obj, kp_file = import_template("HIFI3D")
    bpy.ops.realy.load_keypoints(filepath=str(kp_file))
    tri, w, xyz = meshdata.keypoints_of(obj)
    truth = xyz.copy()
    for k in (36, 48, 74):
        obj.realy.active_slot = k
        assert bpy.ops.realy.mirror_keypoint() == {"FINISHED"}
        _, _, now = meshdata.keypoints_of(obj)
        partner = MIRROR[k]
        eye = np.linalg.norm(truth[36] - truth[45])
        # the template is nearly symmetric: the mirrored point lands near the file's own partner
        assert np.linalg.norm(now[partner] - truth[partner]) < 0.05 * eye
        assert np.sign(now[partner][0]) == np.sign(truth[partner][0]) != np.sign(truth[k][0])
    obj.realy.active_slot = 30  # nose tip: on the midline
    with pytest.raises(RuntimeError, match="midline"):
        bpy.ops.realy.mirror_keypoint()


def test_snap_moves_points_onto_the_surface(tmp_path):
    obj, kp_file = import_template("HIFI3D")
    mesh = read_obj(anchor("realy_data", "HIFI3D.obj"))
    pts = read_keypoint_definition(kp_file, mesh.faces).evaluate(mesh.vertices, mesh.faces)
    normals = np.cross(*(np.diff(mesh.vertices[mesh.faces[read_keypoint_definition(kp_file, mesh.faces).triangles]],
                                 axis=1).transpose(1, 0, 2)))
    off = pts + 0.01 * normals / np.linalg.norm(normals, axis=1, keepdims=True)  # 0.01 units off the surface
    src = tmp_path / "off.txt"
    src.write_text("".join(" ".join(repr(float(x)) for x in p) + "\n" for p in off))
    bpy.ops.realy.load_keypoints(filepath=str(src))
    assert bpy.ops.realy.snap_keypoints() == {"FINISHED"}
    tri, w, xyz = meshdata.keypoints_of(obj)
    V, T = meshdata.vertices_of(obj), meshdata.triangles_of(obj)
    assert np.abs(xyz - np.einsum("kc,kcd->kd", w, V[T[tri]])).max() < 1e-9  # on their triangles
    assert np.linalg.norm(xyz - pts, axis=1).max() < 0.02


@pytest.mark.parametrize("content, problem", [
    ("[[0, 0.2, 0.3]]", "wrong keypoint count: 1"),
    ("[" + ",".join(["[99999999, 0.2, 0.3]"] * 85) + "]", "triangle 99999999"),
    ("[" + ",".join(["[0, 0.2, 0.3]"] * 84 + ["[0, 5, -3]"]) + "]", "outside [0, 1]"),
    ("\n".join(["1 2 3"] * 70) + "\n", "wrong keypoint count: 70"),
    ("\n".join(["0"] * 84 + ["99999999"]) + "\n", "past the mesh"),
    ("not a keypoint file at all\n", "keypoint"),
    ("", "keypoint"),
])
def test_bad_keypoint_files_change_nothing(tmp_path, content, problem):
    obj, kp_file = import_template("HIFI3D")
    bpy.ops.realy.load_keypoints(filepath=str(kp_file))
    before = scene_state()
    bad = tmp_path / "bad.txt"
    bad.write_text(content)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.realy.load_keypoints(filepath=str(bad))
    assert problem in str(err.value) and str(bad) in str(err.value)
    assert "\n" not in str(err.value).strip()
    assert scene_state() == before


def test_saving_refuses_a_changed_topology_and_empty_slots(tmp_path):
    obj, kp_file = import_template("HIFI3D")
    with pytest.raises(RuntimeError, match="slots are empty"):
        meshdata.empty_keypoints(obj, 85)
        bpy.ops.realy.save_keypoints(filepath=str(tmp_path / "x.txt"))
    bpy.ops.realy.load_keypoints(filepath=str(kp_file))
    me = obj.data
    T = meshdata.triangles_of(obj)[::-1].copy()  # the same triangles, reordered
    me.loops.foreach_set("vertex_index", T.ravel().astype(np.int32))
    me.update()
    with pytest.raises(RuntimeError, match="topology changed"):
        bpy.ops.realy.save_keypoints(filepath=str(tmp_path / "y.txt"))
    assert not (tmp_path / "y.txt").exists()


def test_bad_meshes_and_no_active_object_are_one_report(tmp_path):
    with pytest.raises(RuntimeError, match="select a mesh"):
        bpy.ops.realy.load_keypoints(filepath=str(REALY_DATA / "HIFI3D.txt"))
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    with pytest.raises(RuntimeError, match="bad.obj"):
        bpy.ops.realy.import_mesh(filepath=str(bad))
    assert len(bpy.data.objects) == 0 and len(bpy.data.meshes) == 0


def test_new_keypoints_and_edit_mode(tmp_path):
    obj, kp_file = import_template("HIFI3D")
    assert bpy.ops.realy.new_keypoints(slots="68") == {"FINISHED"}
    tri, _, _ = meshdata.keypoints_of(obj)
    assert len(tri) == 68 == len(obj.realy.slots) and (tri < 0).all()
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.realy.load_keypoints(filepath=str(kp_file)) == {"FINISHED"}
    assert bpy.ops.realy.save_keypoints(filepath=str(tmp_path / "k.txt")) == {"FINISHED"}
    assert obj.mode == "EDIT"
    assert json.loads((tmp_path / "k.txt").read_text()) == json.loads(kp_file.read_text())


@pytest.mark.slow
def test_auto_place_runs_realy_eval_keypoints(monkeypatch):
    """The Keypoints panel's Auto button runs ``realy-eval keypoints`` in the suite's environment on
    the active mesh and loads its 85 keypoints into the slots, near REALY's own FLAME.txt."""
    from addon_helpers import ROOT

    if bpy.app.version < (4, 0, 0):  # the same operator code as under the wheel; the 3.4 run has auto_masks
        pytest.skip("run under the bpy wheel only: it is a 30 s subprocess")
    env = ROOT / ".venv"
    if not (env / "bin" / "realy-eval").is_file():
        pytest.fail(f"the suite's environment {env} has no bin/realy-eval (run scripts/setup.sh)")
    monkeypatch.setenv("REALY_SUITE_ENV", str(env))
    monkeypatch.delenv("REALY_DATA", raising=False)
    obj, kp_file = import_template("FLAME")
    bpy.context.scene.realy.realy_data = ""
    with pytest.raises(RuntimeError, match="REALY's data folder"):
        bpy.ops.realy.auto_keypoints()
    monkeypatch.setenv("REALY_DATA", str(REALY_DATA))
    assert bpy.ops.realy.auto_keypoints() == {"FINISHED"}
    assert len(obj.realy.slots) == 85 and all(s.placed for s in obj.realy.slots)
    tri, w, xyz = meshdata.keypoints_of(obj)
    mesh = read_obj(anchor("realy_data", "FLAME.obj"))
    ref = read_keypoint_definition(kp_file, mesh.faces).evaluate(mesh.vertices, mesh.faces)
    mm = 90.0 / np.linalg.norm(ref[36] - ref[45])
    from realy_blender.realy_build.core.keypoints import BarycentricKeypoints

    got = BarycentricKeypoints(tri, w).evaluate(mesh.vertices, mesh.faces)
    assert np.abs(got - xyz).max() < 1e-4  # the slots' points are their triangles' points
    d = np.linalg.norm(got - ref, axis=1) * mm
    assert np.median(d[17:68]) < 2.6, np.median(d[17:68])
