"""Closest points and rays on an object's surface, through the add-on's own BVH of its fan triangles.

``mathutils.bvhtree.BVHTree.FromPolygons(vertices, fan_triangles)`` returns the fan triangle's index
directly (the triangle REALY's files count); ``Object.ray_cast`` would answer on the evaluated mesh
(wrong under modifiers). Everything here is in object space. The tree is cached per object and
rebuilt when the mesh's vertices or triangles change.
"""

from __future__ import annotations

import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree

from . import meshdata

_CACHE: dict[str, tuple[BVHTree, np.ndarray, np.ndarray]] = {}


def tree(obj) -> tuple[BVHTree, np.ndarray, np.ndarray]:
    """``(bvh, vertices (n, 3) float64, triangles (m, 3) int64)`` of the object's mesh (the cached
    tree while the vertices and triangles are those it was built from)."""
    V, T = meshdata.vertices_of(obj), meshdata.triangles_of(obj)
    hit = _CACHE.get(obj.name_full)
    if hit is not None and hit[1].shape == V.shape and hit[2].shape == T.shape \
            and np.array_equal(hit[1], V) and np.array_equal(hit[2], T):
        return hit
    bvh = BVHTree.FromPolygons(V.tolist(), T.tolist(), all_triangles=True)
    _CACHE[obj.name_full] = (bvh, V, T)
    return bvh, V, T


def forget(obj=None) -> None:
    if obj is None:
        _CACHE.clear()
    else:
        _CACHE.pop(obj.name_full, None)


def on_triangle(V: np.ndarray, T: np.ndarray, tri: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (k, 3) of ``points`` in their triangles and the points they give (float64, on the
    triangles exactly)."""
    corners = V[T[tri]]
    w = meshdata.barycentric(points, corners)
    return w, np.einsum("kc,kcd->kd", w, corners)


def nearest(obj, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest surface point to each of ``points`` (k, 3): triangles, weights and points."""
    bvh, V, T = tree(obj)
    tri = np.empty(len(points), dtype=np.int64)
    hit = np.empty((len(points), 3))
    for k, p in enumerate(np.asarray(points, dtype=np.float64)):
        loc, _normal, index, _dist = bvh.find_nearest(Vector(p.tolist()))
        if index is None:
            raise ValueError("the mesh has no triangles")
        tri[k], hit[k] = index, loc
    w, xyz = on_triangle(V, T, tri, hit)
    return tri, w, xyz


def ray(obj, origin: np.ndarray, direction: np.ndarray):
    """First hit of a ray given in object space: ``(triangle, weights (3,), point (3,))`` or None."""
    bvh, V, T = tree(obj)
    loc, _normal, index, _dist = bvh.ray_cast(Vector(np.asarray(origin, float).tolist()),
                                              Vector(np.asarray(direction, float).tolist()))
    if index is None:
        return None
    # the hit point in float64: the ray's own intersection with the triangle's plane
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    a, b, c = V[T[index]]
    n = np.cross(b - a, c - a)
    denom = float(n @ d)
    p = o + d * (float(n @ (a - o)) / denom) if abs(denom) > 1e-300 else np.asarray(loc, np.float64)
    w, xyz = on_triangle(V, T, np.array([index]), p[None])
    return int(index), w[0], xyz[0]
