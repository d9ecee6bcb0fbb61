"""A subject of a built benchmark through the add-on (``realy_blender.built_ops``): imported with its
keypoints in the slots and the ones to check marked (list and overlay), a refinement moved with the
pick tool's own functions and the Mirror button and saved to ``refined/<id>.obj``; bad folders are
one report each and leave the scene as it was. The benchmark is a small fake one written by
``addon_helpers.write_built_subject`` (a dome, no reference data needed)."""

from __future__ import annotations

import json

import bpy
import numpy as np
import pytest
from addon_helpers import active, grid_face, scene_state, write_built_subject
from realy_blender import built_ops, draw, meshdata, pick
from realy_blender.realy_build.core.keypoints import read_points
from realy_blender.realy_build.core.mesh import Mesh
from realy_blender.realy_build.core.obj import write_obj, write_points_obj


@pytest.fixture
def bench(tmp_path):
    root = tmp_path / "bench"
    return root, write_built_subject(root, "1", check=(31, 35))


def _import(root, subject="1"):
    assert bpy.ops.realy.import_built_subject(directory=str(root), subject=subject) == {"FINISHED"}
    return active()


def test_import_fills_the_slots_and_marks_the_keypoints_to_check(bench, capfd):
    root, made = bench
    obj = _import(root)
    assert "imported built subject 1" in capfd.readouterr().out
    assert np.array_equal(meshdata.triangles_of(obj), made["triangles"])  # vertex order and triangles kept
    assert np.abs(meshdata.vertices_of(obj) - made["vertices"]).max() < 1e-6
    assert np.array_equal(np.array(obj.matrix_world), np.eye(4))  # object space is the benchmark's frame
    tri, w, xyz = meshdata.keypoints_of(obj)
    assert len(tri) == 85 == len(obj.realy.slots) and (tri >= 0).all()
    assert np.array_equal(xyz, made["points"])  # the file's points, exactly
    V, T = meshdata.vertices_of(obj), meshdata.triangles_of(obj)
    assert np.abs(np.einsum("kc,kcd->kd", w, V[T[tri]]) - xyz).max() < 1e-5  # attached where they are
    assert obj["realy_bench"] == str(root.resolve()) and obj["realy_subject"] == "1"
    assert obj["realy_kp_source"] == str(made["keypoints"].resolve())
    marked = [k for k, s in enumerate(obj.realy.slots) if s.check]
    assert marked == [31, 35] and list(meshdata.check_slots(obj)) == [31, 35]
    got = np.array([s.uncertainty_mm for s in obj.realy.slots])
    assert np.abs(got - made["uncertainty_mm"]).max() < 1e-6
    assert np.array_equal(np.array(obj["realy_kp_uncertainty_mm"]), made["uncertainty_mm"])
    assert obj.realy.active_slot == 31  # the first keypoint to check (the largest uncertainty)
    # the overlay: the keypoints to check are their own group of dots, in their own colour
    idx = np.arange(85)
    obj.realy.active_slot = 0
    groups = draw.point_groups(obj, idx)
    assert [list(idx[sel]) for sel, colour, _px in groups if colour == draw.CHECK_COLOUR] == [[31, 35]]
    assert [list(idx[sel]) for sel, colour, _px in groups if colour == draw.ACTIVE_COLOUR] == [[0]]
    normal = [sel for sel, colour, _px in groups if colour == draw.COLOUR][0]
    assert normal.sum() == 82 and not normal[[0, 31, 35]].any()
    assert draw.CHECK_COLOUR not in (draw.COLOUR, draw.ACTIVE_COLOUR, draw.LABEL_COLOUR)
    assert draw.label_colour(obj, 35, {31, 35}) == draw.CHECK_COLOUR
    assert draw.label_colour(obj, 36, {31, 35}) == draw.LABEL_COLOUR
    # editing keeps the marks (every edit rewrites the slot list)
    pick.clear(obj, 40)
    assert [k for k, s in enumerate(obj.realy.slots) if s.check] == [31, 35] and not obj.realy.slots[40].placed


def test_a_saved_refinement_is_imported_instead_of_the_published_keypoints(bench):
    root, made = bench
    refined = made["points"] + np.array([0.0, 0.25, 0.0])
    write_points_obj(made["refined"], refined)
    obj = _import(root)
    assert np.array_equal(meshdata.keypoints_of(obj)[2], read_points(made["refined"]))
    assert obj["realy_kp_source"] == str(made["refined"].resolve())


def test_without_an_uncertainty_file_nothing_is_marked(tmp_path):
    root = tmp_path / "bench"
    write_built_subject(root, "7", uncertainty=False)
    obj = _import(root, "7")
    assert not any(s.check for s in obj.realy.slots) and all(s.uncertainty_mm == -1.0 for s in obj.realy.slots)
    assert len(meshdata.check_slots(obj)) == 0 and "realy_kp_uncertainty_mm" not in obj


def _break(made, what):
    """Spoil one file of the fake subject; the text the error must hold besides the subject."""
    unc = made["uncertainty"]
    doc = json.loads(unc.read_text())
    if what == "no aligned.obj":
        made["aligned"].unlink()
        return str(made["aligned"]), "no aligned scan"
    if what == "aligned.obj broken":
        made["aligned"].write_text("v 0 0 0\nf 1 2 3\n")
        return str(made["aligned"]), "vert"
    if what == "84 keypoints":
        write_points_obj(made["keypoints"], made["points"][:84])
        return str(made["keypoints"]), "wrong keypoint count: 84"
    if what == "no keypoint file":
        made["keypoints"].unlink()
        return str(made["keypoints"]), "keypoint file not found"
    if what == "refined 86 keypoints":
        write_points_obj(made["refined"], np.vstack([made["points"], made["points"][:1]]))
        return str(made["refined"]), "wrong keypoint count: 86"
    if what == "malformed JSON":
        unc.write_text(unc.read_text()[:-40])
        return str(unc), "not valid JSON"
    if what == "JSON list":
        unc.write_text("[1, 2]")
        return str(unc), "expected a JSON object"
    if what == "84 uncertainties":
        doc["uncertainty_mm"] = doc["uncertainty_mm"][:84]
        unc.write_text(json.dumps(doc))
        return str(unc), "found 84 values"
    if what == "negative uncertainty":
        doc["uncertainty_mm"][3] = -1
        unc.write_text(json.dumps(doc))
        return str(unc), "keypoint 3 has -1"
    if what == "check 85":
        doc["check"] = [31, 85]
        unc.write_text(json.dumps(doc))
        return str(unc), "keypoint 85 does not exist"
    if what == "check not a list":
        doc["check"] = "31"
        unc.write_text(json.dumps(doc))
        return str(unc), "list of keypoint indices"
    if what == "another subject's":
        doc["subject"] = "2"
        unc.write_text(json.dumps(doc))
        return str(unc), "subject '2'"
    if what == "1-based":
        doc["index_base"] = 1
        unc.write_text(json.dumps(doc))
        return str(unc), "0-based"
    raise AssertionError(what)


BAD = ["no aligned.obj", "aligned.obj broken", "84 keypoints", "no keypoint file", "refined 86 keypoints",
       "malformed JSON", "JSON list", "84 uncertainties", "negative uncertainty", "check 85", "check not a list",
       "another subject's", "1-based"]


@pytest.mark.parametrize("what", BAD)
def test_a_bad_built_subject_is_one_line_and_changes_nothing(tmp_path, what):
    root = tmp_path / "bench"
    write_built_subject(root, "2")  # imported first: the scene has a built subject and its slots
    made = write_built_subject(root, "1")
    _import(root, "2")
    before = scene_state()
    file, problem = _break(made, what)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.realy.import_built_subject(directory=str(root), subject="1")
    line = str(err.value).strip()
    assert "\n" not in line and "subject 1" in line and file in line and problem in line, line
    assert scene_state() == before and len(bpy.data.meshes) == 1


def test_bad_folders_and_ids_are_one_line(tmp_path):
    root = tmp_path / "bench"
    write_built_subject(root, "1")
    before = scene_state()
    for directory, subject, problem in ((root, "9", "no aligned scan"), (root, "../1", "subject"),
                                        (root, "", "give the subject id"), (tmp_path / "nothing", "1", "not found"),
                                        (root / "work" / "1" / "align" / "aligned.obj", "1", "not a folder")):
        with pytest.raises(RuntimeError, match=problem) as err:
            bpy.ops.realy.import_built_subject(directory=str(directory), subject=subject)
        assert "\n" not in str(err.value).strip()
    assert scene_state() == before and len(bpy.data.objects) == 0


def _move_along_surface(obj, slot: int, offset) -> np.ndarray:
    """Move ``slot`` as the pick tool's drag does (the list's active slot, a view ray cast onto the
    surface, ``pick.place``): the ray comes straight down onto the point ``offset`` from it."""
    obj.realy.active_slot = slot
    start = meshdata.keypoints_of(obj)[2][slot]
    target = start + np.asarray(offset, dtype=np.float64)
    hit = pick.cast(obj, target + np.array([0.0, 0.0, 10.0]), np.array([0.0, 0.0, -1.0]))
    assert hit is not None
    pick.place(obj, obj.realy.active_slot, *hit)
    pick.push_undo("Move keypoint")
    return hit[2]


def test_save_refinement_writes_the_slots_positions(bench, capfd):
    root, made = bench
    obj = _import(root)
    p48 = _move_along_surface(obj, 48, (0.6, -0.35, 0.0))
    obj.realy.active_slot = 48  # the Mirror button: 54 goes to 48's mirror image
    assert bpy.ops.realy.mirror_keypoint() == {"FINISHED"}
    xyz = meshdata.keypoints_of(obj)[2]
    assert np.abs(xyz[54] - p48 * [-1, 1, 1]).max() < 0.05 and np.linalg.norm(xyz[54] - made["points"][54]) > 0.5
    capfd.readouterr()
    assert not made["refined"].parent.exists()
    assert bpy.ops.realy.save_refinement() == {"FINISHED"}
    out = made["refined"]
    assert f"saved 85 keypoints to {out}; run realy-build run again to republish subject 1" in capfd.readouterr().out
    text = out.read_text()
    rows = text.splitlines()
    assert len(rows) == 85 and all(r.startswith("v ") and len(r.split()) == 4 for r in rows)
    assert rows[48] == "v " + " ".join(repr(float(x)) for x in xyz[48])
    saved = read_points(out)
    assert np.array_equal(saved, xyz)  # exactly the slots
    changed = np.flatnonzero(np.abs(saved - made["points"]).max(axis=1) > 0)
    assert list(changed) == [48, 54]
    assert not [p for p in out.parent.iterdir() if p.name != out.name]  # atomic: no partial file left
    # saved again after another move: replaced; and imported again, the refinement comes back
    _move_along_surface(obj, 31, (0.0, 0.3, 0.0))
    assert bpy.ops.realy.save_refinement() == {"FINISHED"}
    again = read_points(out)
    assert list(np.flatnonzero(np.abs(again - made["points"]).max(axis=1) > 0)) == [31, 48, 54]
    obj2 = _import(root)
    assert obj2 != obj and np.array_equal(meshdata.keypoints_of(obj2)[2], again)
    assert [k for k, s in enumerate(obj2.realy.slots) if s.check] == [31, 35]


def test_save_refinement_refuses_what_is_not_a_whole_built_subject(bench, tmp_path):
    root, made = bench
    out = made["refined"]
    with pytest.raises(RuntimeError, match="select a mesh object"):
        bpy.ops.realy.save_refinement()
    V, T = grid_face()
    write_obj(tmp_path / "plain.obj", Mesh(V, T))
    assert bpy.ops.realy.import_mesh(filepath=str(tmp_path / "plain.obj")) == {"FINISHED"}
    assert bpy.ops.realy.load_keypoints(filepath=str(made["keypoints"])) == {"FINISHED"}
    with pytest.raises(RuntimeError, match="'plain' is not a built subject") as err:
        bpy.ops.realy.save_refinement()
    assert "\n" not in str(err.value).strip()
    obj = _import(root)
    pick.clear(obj, 62)
    with pytest.raises(RuntimeError, match=r"1 of 85 slots are empty \(62 inner lip 2\)"):
        bpy.ops.realy.save_refinement()
    assert bpy.ops.realy.new_keypoints(slots="68") == {"FINISHED"}
    with pytest.raises(RuntimeError, match="68 keypoint slots, 85 expected"):
        bpy.ops.realy.save_refinement()
    obj = _import(root)
    made["aligned"].write_text(made["aligned"].read_text() + "# rebuilt\n")
    with pytest.raises(RuntimeError, match="subject 1: .*aligned.obj: cannot save a refinement: the aligned scan "
                                           "changed"):
        bpy.ops.realy.save_refinement()
    assert not out.exists() and not out.parent.exists()
    assert built_ops.is_built_subject(obj) and not built_ops.is_built_subject(bpy.data.objects["plain"])
