"""The keypoint pick tool's ray casting and edits (``realy_blender.pick``), without a window.

A camera of the suite's own convention (``core.camera``: ``fit_camera``/``look_at``, ``pixel_rays``)
looks at HIFI3D; for a grid of pixels over the face the tool's own ray cast (``pick.cast``) must
give the point on the surface (on its triangle's plane, inside it, and on the pixel's ray: it
reprojects onto the pixel) and the triangle seen through that pixel (an independent numpy
ray/triangle intersection over every triangle, nearest hit). The edits (place, clear, next empty
slot) and their undo steps, a drag (successive placements of one slot) and the BVH cache's
invalidation (:mod:`realy_blender.surface`) are checked through the same functions the modal tool
calls. The modal tool itself, in a real window, is ``tests/test_addon_gui.py``.
"""

from __future__ import annotations

import bpy
import numpy as np
import pytest
from addon_helpers import import_template
from mathutils import Matrix
from realy_blender import meshdata, pick, surface
from realy_blender.realy_build.core import camera as cam_mod

SIZE = 240  # camera image side (pixels)
GRID = 15  # pixels per side of the grid cast over the face


@pytest.fixture
def hifi():
    return import_template("HIFI3D")[0]


class _Triangles:
    """Möller-Trumbore over every triangle at once, in float64 (the independent check)."""

    def __init__(self, V, T):
        self.a = V[T[:, 0]]
        self.e1, self.e2 = V[T[:, 1]] - self.a, V[T[:, 2]] - self.a

    def hits(self, origin, direction):
        """(triangle, distance) of the nearest hit (None, ...) and every triangle's hit distance (inf: none)."""
        p = np.cross(direction, self.e2)
        det = (self.e1 * p).sum(1)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - self.a
        u = (s * p).sum(1) * inv
        q = np.cross(s, self.e1)
        v = (q @ direction) * inv
        t = (self.e2 * q).sum(1) * inv
        dist = np.where(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0), t, np.inf)
        k = int(np.argmin(dist))
        return (k if np.isfinite(dist[k]) else None), dist


def _camera(V_world):
    K = cam_mod.centred_intrinsics(1.8 * SIZE, SIZE)
    cam, _target = cam_mod.fit_camera(V_world, K, SIZE, SIZE, forward=np.array([0.0, 0.0, -1.0]),
                                      up=np.array([0.0, 1.0, 0.0]), fill=0.9)
    return cam


@pytest.mark.parametrize("moved", [False, True], ids=["identity", "moved-object"])
def test_cast_hits_the_pixel_s_triangle_on_the_surface(hifi, moved):
    obj = hifi
    if moved:  # the ray is taken into object space by the inverse world matrix
        obj.matrix_world = Matrix.Translation((3.0, -2.0, 1.5)) @ Matrix.Rotation(0.3, 4, "Y") @ Matrix.Scale(1.7, 4)
    M = np.array(obj.matrix_world, dtype=np.float64)
    V, T = meshdata.vertices_of(obj), meshdata.triangles_of(obj)
    Vw = V @ M[:3, :3].T + M[:3, 3]
    cam = _camera(Vw)
    # the grid covers the face's projected bounding box (some pixels miss: the grid checks misses too)
    uv_all, _ = cam.project(Vw)
    lo, hi = uv_all.min(0), uv_all.max(0)
    us, vs = np.meshgrid(np.linspace(lo[0], hi[0], GRID), np.linspace(lo[1], hi[1], GRID))
    uv = np.stack([us.ravel(), vs.ravel()], 1) + 0.37  # off the vertices' exact projections
    origins, dirs = cam_mod.pixel_rays(cam, uv)
    tris = _Triangles(Vw, T)  # the independent check works in world space, on the mesh Blender holds
    stats = {"hits": 0, "misses": 0, "same_triangle": 0, "shared_edge": 0, "plane": 0.0, "px": 0.0, "outside": 0.0}
    for i in range(len(uv)):
        got = pick.cast(obj, origins[i], dirs[i])
        want, dist = tris.hits(origins[i], dirs[i])
        if want is None:
            # a ray missing every triangle misses in the tool too, unless it grazes a silhouette edge
            assert got is None or np.isfinite(tris.hits(origins[i], dirs[i] + 1e-7)[1]).any()
            stats["misses"] += 1
            continue
        assert got is not None, f"pixel {uv[i]}: numpy hits triangle {want}, the tool hits nothing"
        tri, w, p_obj = got
        stats["hits"] += 1
        if tri == want:
            stats["same_triangle"] += 1
        else:  # two triangles at the same distance: the ray passes through their shared edge
            assert abs(dist[tri] - dist[want]) < 1e-6 * dist[want], (tri, want, dist[tri], dist[want])
            stats["shared_edge"] += 1
        corners = V[T[tri]]
        assert w.shape == (3,) and abs(w.sum() - 1) < 1e-12 and (w >= 0).all()
        np.testing.assert_allclose(w @ corners, p_obj, atol=1e-12)
        # on the triangle's plane (object space) and inside the triangle (unclamped weights)
        n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        n /= np.linalg.norm(n)
        plane = abs((p_obj - corners[0]) @ n)
        e = np.linalg.lstsq(np.stack([corners[0] - corners[2], corners[1] - corners[2]], 1), p_obj - corners[2],
                            rcond=None)[0]
        stats["outside"] = max(stats["outside"], float(-min(e[0], e[1], 1 - e.sum())))
        stats["plane"] = max(stats["plane"], plane)
        # reprojected through the camera (world space) onto the pixel
        p_world = M[:3, :3] @ p_obj + M[:3, 3]
        px = float(np.linalg.norm(cam.project(p_world[None])[0][0] - uv[i]))
        stats["px"] = max(stats["px"], px)
    print(f"pick accuracy ({'moved' if moved else 'identity'}): {stats}")
    assert stats["hits"] >= 0.3 * len(uv) and stats["misses"] > 0  # the grid covers the face and its outside
    assert stats["shared_edge"] <= 0.02 * stats["hits"]
    assert stats["plane"] < 1e-5, stats
    assert stats["outside"] < 1e-9, stats
    assert stats["px"] < 1e-3, stats


def _centre_hit(obj, du=0.0, dv=0.0):
    cam = _camera(meshdata.vertices_of(obj))
    o, d = cam_mod.pixel_rays(cam, np.array([[SIZE / 2 + du, SIZE / 2 + dv]]))
    return pick.cast(obj, o[0], d[0])


def test_place_clear_next_slot_and_undo(hifi):
    name = hifi.name
    assert "realy_kp_tri" not in hifi
    pick.push_undo("imported")
    hit = _centre_hit(hifi)
    assert hit is not None
    tri, w, p = hit
    pick.place(hifi, 0, tri, w, p)  # no slots yet: the 85 REALY slots are made
    assert len(hifi.realy.slots) == 85 and meshdata.slot_count(hifi) == 85
    t, ws, xyz = meshdata.keypoints_of(hifi)
    assert t[0] == tri and (t[1:] == -1).all()
    assert list(hifi["realy_kp_w"][:2]) == [float(w[0]), float(w[1])]  # stored b1 = w0, b2 = w1
    np.testing.assert_allclose(ws[0], w, atol=1e-15)
    np.testing.assert_array_equal(xyz[0], p)
    assert hifi.realy.slots[0].placed and not hifi.realy.slots[1].placed
    assert pick.next_empty(hifi, 0) == 1
    pick.place(hifi, 1, tri, w, p)
    assert pick.next_empty(hifi, 0) == 2 and pick.next_empty(hifi, 84) == 2  # wraps round
    pick.push_undo("place")
    assert pick.clear(hifi, 0) and not pick.clear(hifi, 0)  # the second: already empty
    assert not hifi.realy.slots[0].placed and pick.next_empty(hifi, 84) == 0
    pick.push_undo("clear")
    with pytest.raises(ValueError, match="no keypoint slot 85"):
        pick.place(hifi, 85, tri, w, p)
    with pytest.raises(ValueError, match="no triangle"):
        pick.place(hifi, 3, 10**7, w, p)

    bpy.ops.ed.undo()  # back to both placed (objects are replaced by an undo step: look it up again)
    obj = bpy.data.objects[name]
    t = meshdata.keypoints_of(obj)[0]
    assert t[0] == tri and t[1] == tri and obj.realy.slots[0].placed
    bpy.ops.ed.undo()  # back to the imported mesh without keypoints
    obj = bpy.data.objects[name]
    assert "realy_kp_tri" not in obj and (meshdata.keypoints_of(obj)[0] == -1).all()
    bpy.ops.ed.redo()
    assert meshdata.keypoints_of(bpy.data.objects[name])[0][0] == tri


def test_drag_moves_the_point_along_the_surface(hifi):
    """A drag is the slot placed again at each mouse position: every position is on the surface."""
    V, T = meshdata.vertices_of(hifi), meshdata.triangles_of(hifi)
    tris = []
    for step in np.linspace(-30, 30, 13):
        hit = _centre_hit(hifi, du=step, dv=0.5 * step)
        assert hit is not None
        pick.place(hifi, 5, *hit)
        t, w, xyz = meshdata.keypoints_of(hifi)
        c = V[T[t[5]]]
        n = np.cross(c[1] - c[0], c[2] - c[0])
        assert abs((xyz[5] - c[0]) @ n / np.linalg.norm(n)) < 1e-9
        np.testing.assert_allclose(w[5] @ c, xyz[5], atol=1e-12)
        tris.append(int(t[5]))
    assert len(set(tris)) == len(tris)  # it moved over 13 different triangles
    assert int((meshdata.keypoints_of(hifi)[0] >= 0).sum()) == 1  # one slot only


def test_bvh_follows_shape_and_topology_changes(hifi):
    tree1, _V, T1 = surface.tree(hifi)
    assert surface.tree(hifi)[0] is tree1  # cached
    before = _centre_hit(hifi)
    co = meshdata.vertices_of(hifi)
    co[:, 2] += 0.25  # the whole face moves towards the camera
    hifi.data.vertices.foreach_set("co", co.astype(np.float32).ravel())
    hifi.data.update()
    assert surface.tree(hifi)[0] is not tree1
    after = _centre_hit(hifi)
    assert after[0] == before[0]  # the camera ray is along z: the same triangle, 0.25 nearer
    assert abs(after[2][2] - before[2][2] - 0.25) < 1e-5
    # a face removed: the tree is rebuilt with the new triangle count
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(hifi.data)
    bm.faces.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.faces[0]], context="FACES_ONLY")
    bm.to_mesh(hifi.data)
    bm.free()
    assert len(surface.tree(hifi)[2]) == len(meshdata.triangles_of(hifi)) == len(T1) - 1
