"""REALY subjects and whole benchmark folders imported through the add-on's readers."""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from addon_helpers import anchor, scene_state
from realy_blender import meshdata
from realy_blender.realy_build.core.layout import KEYPOINT_DIR, REGION_DIR, REGIONS
from realy_blender.realy_build.core.mesh import Mesh
from realy_blender.realy_build.core.obj import read_obj, write_obj, write_points_obj


def _benchmark(root, subjects=("001", "002")):
    """A small benchmark in REALY's layout cut from FLAME: regions by position, 85 keypoints."""
    mesh = read_obj(anchor("realy_data", "FLAME.obj"))
    V, T = mesh.vertices, mesh.faces
    c = np.median(V, axis=0)
    cuts = {r: np.flatnonzero(((V[T].mean(axis=1) - c) @ d) > 0) for r, d in
            zip(REGIONS, np.eye(3)[[0, 1, 2, 0]] * [[1], [1], [1], [-1]])}
    made = {}
    for k, sid in enumerate(subjects):
        shift = np.array([0.3 * k, 0.0, 0.0])
        write_points_obj(root / KEYPOINT_DIR / f"{sid}.obj", V[:85] + shift)
        for region, faces in cuts.items():
            used, inverse = np.unique(T[faces], return_inverse=True)
            sub = Mesh(V[used] + shift, inverse.reshape(-1, 3))
            write_obj(root / REGION_DIR / sid / f"{region}.obj", sub, precision=9)
            made[sid, region] = sub
    return made


def test_subject_import_keeps_every_region_exactly(tmp_path):
    made = _benchmark(tmp_path)
    assert bpy.ops.realy.import_subject(directory=str(tmp_path), subject="002") == {"FINISHED"}
    coll = bpy.data.collections["REALY 002"]
    names = sorted(o.name for o in coll.objects)
    assert names == sorted([f"002 {r}" for r in REGIONS] + ["002 keypoints"])
    for region in REGIONS:
        obj = bpy.data.objects[f"002 {region}"]
        sub = made["002", region]
        assert np.array_equal(meshdata.triangles_of(obj), sub.faces)
        assert np.abs(meshdata.vertices_of(obj) - sub.vertices).max() < 1e-5
        assert obj["realy_region"] == region and obj["realy_subject"] == "002"
    assert len(bpy.data.objects["002 keypoints"].data.vertices) == 85


def test_whole_benchmark_import(tmp_path):
    _benchmark(tmp_path, ("a", "b", "c"))
    assert bpy.ops.realy.import_subject(directory=str(tmp_path), subject="") == {"FINISHED"}
    assert sorted(c.name for c in bpy.data.collections) == ["REALY a", "REALY b", "REALY c"]
    assert len(bpy.data.objects) == 15


def test_a_bad_subject_in_a_benchmark_adds_nothing(tmp_path):
    _benchmark(tmp_path, ("a", "b"))
    (tmp_path / REGION_DIR / "b" / "mouth.obj").write_text("v 0 0 0\nf 1 2 3\n")
    before = scene_state()
    with pytest.raises(RuntimeError, match="subject b: .*mouth.obj"):
        bpy.ops.realy.import_subject(directory=str(tmp_path), subject="")
    with pytest.raises(RuntimeError, match="no subject 'zz'"):
        bpy.ops.realy.import_subject(directory=str(tmp_path), subject="zz")
    with pytest.raises(RuntimeError, match="not a REALY benchmark folder"):
        bpy.ops.realy.import_subject(directory=str(tmp_path / REGION_DIR), subject="")
    with pytest.raises(RuntimeError, match="subject"):
        bpy.ops.realy.import_subject(directory=str(tmp_path), subject="../a")
    assert scene_state() == before
