"""Spatial queries and mesh topology helpers.

Library choices (measured on this machine, 2 cores; see BENCHMARKS.md "Core library choices"):

* closest point on a triangle mesh: libigl's AABB tree (``igl.AABB``). 60k queries against the
  40,832-triangle HIFI3D mesh: 0.10 s, against 1.96 s for ``trimesh.proximity.closest_point``,
  the same distances (to 4e-6, trimesh's own precision).
* nearest vertex / nearest point: ``scipy.spatial.cKDTree`` with all cores.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

try:  # libigl is a hard dependency; the import is guarded only to give a clear message
    import igl
except ImportError as exc:  # pragma: no cover
    raise ImportError("realy_build needs libigl for closest-point queries: pip install libigl") from exc


@dataclass
class ClosestPoints:
    points: np.ndarray  # (q, 3) closest points on the surface
    faces: np.ndarray  # (q,) triangle index
    distances: np.ndarray  # (q,) Euclidean distance


class SurfaceQuery:
    """Closest points on a fixed triangle mesh (vertex-to-plane / point-to-surface map).

    Build once per mesh position; every query is exact (not nearest-vertex).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.faces)

    def closest(self, points: np.ndarray) -> ClosestPoints:
        q = np.ascontiguousarray(points, dtype=np.float64)
        if q.shape[0] == 0:
            return ClosestPoints(np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0))
        sqd, fid, cp = self._tree.squared_distance(self.vertices, self.faces, q)
        return ClosestPoints(np.asarray(cp), np.asarray(fid, dtype=np.int64), np.sqrt(np.maximum(sqd, 0.0)))

    def barycentric(self, cp: ClosestPoints) -> np.ndarray:
        """Barycentric weights (q, 3) of closest points in their triangles."""
        return barycentric_weights(cp.points, self.vertices[self.faces[cp.faces]])

    def intersect_rays(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays ``origin + t * direction`` (t > 0): triangle (-1 for a miss), t (nan), points.

        libigl's AABB ray query; the hit points are recomputed in float64 from t.
        """
        o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
        if o.shape[0] == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3))
        fid, t, _ = self._tree.intersect_ray_first(self.vertices, self.faces, o, d)
        fid = np.asarray(fid, dtype=np.int64)
        t = np.where(fid >= 0, np.asarray(t, dtype=np.float64), np.nan)
        hit = np.flatnonzero(fid >= 0)
        if hit.size:  # refine t on the hit triangle's plane in float64 (the query's t is less precise)
            tri = self.vertices[self.faces[fid[hit]]]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            den = np.einsum("ij,ij->i", n, d[hit])
            ok = np.abs(den) > 1e-300
            t_ref = np.einsum("ij,ij->i", n, tri[:, 0] - o[hit]) / np.where(ok, den, 1.0)
            t[hit] = np.where(ok, t_ref, t[hit])
        return fid, t, o + t[:, None] * d


#: threads of the nearest-point queries (cKDTree ``workers``): -1 = all cores
_QUERY_THREADS = -1


def set_query_threads(n: int) -> int:
    """Threads for nearest-point queries in this process (-1: all cores); a process that is one of
    several sharing the cores sets 1. Returns the previous setting."""
    global _QUERY_THREADS
    previous, _QUERY_THREADS = _QUERY_THREADS, int(n)
    return previous


class PointQuery:
    """Nearest points of a fixed point set (a KD-tree)."""

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self._tree = cKDTree(self.points)

    def nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the nearest point and the distance to it, for each query."""
        d, i = self._tree.query(np.asarray(queries, dtype=np.float64), k=1, workers=_QUERY_THREADS)
        return np.asarray(i, dtype=np.int64), np.asarray(d)


def nearest_vertex(vertices: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of (and distance to) the nearest mesh vertex for each query point."""
    return PointQuery(vertices).nearest(queries)


def barycentric_weights(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points ``p`` (q, 3) in triangles ``tri`` (q, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-300, 1.0, den)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - v - w, v, w], axis=1)


def _edge_keys(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Every triangle's three edges, smaller index first, as int64 keys ``a * n + b`` (sorting the
    keys sorts the edges lexicographically, as ``np.unique(axis=0)`` would, several times faster)."""
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    n = int(e.max()) + 1 if e.size else 1
    return e[:, 0] * n + e[:, 1], n


def _decode(keys: np.ndarray, n: int) -> np.ndarray:
    return np.stack([keys // n, keys % n], axis=1)


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges (e, 2) of a triangle mesh, each once, smaller index first, sorted."""
    keys, n = _edge_keys(faces)
    return _decode(np.unique(keys), n)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges used by exactly one triangle (sorted, smaller index first)."""
    keys, n = _edge_keys(faces)
    uniq, counts = np.unique(keys, return_counts=True)
    return _decode(uniq[counts == 1], n)


def nonmanifold_edges(faces: np.ndarray) -> np.ndarray:
    """Edges used by more than two triangles (sorted, smaller index first)."""
    keys, n = _edge_keys(faces)
    uniq, counts = np.unique(keys, return_counts=True)
    return _decode(uniq[counts > 2], n)


def nonmanifold_faces(faces: np.ndarray) -> np.ndarray:
    """Boolean mask of the triangles with an edge that more than two triangles use."""
    keys, _ = _edge_keys(faces)
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    # _edge_keys lists every triangle's (0, 1) edges, then its (1, 2), then its (2, 0) ones
    return (counts[inv.ravel()] > 2).reshape(3, -1).any(axis=0)


def boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Boolean mask of vertices on a boundary edge."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


def incidence_matrix(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Edge-vertex incidence matrix (e x n): +1 at the first, -1 at the second vertex of each edge."""
    edges = unique_edges(faces)
    ne = edges.shape[0]
    rows = np.repeat(np.arange(ne), 2)
    data = np.tile([1.0, -1.0], ne)
    return sp.csr_matrix((data, (rows, edges.ravel())), shape=(ne, n_vertices))


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency matrix."""
    e = unique_edges(faces)
    a = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n_vertices, n_vertices))
    return a.tocsr()


def connected_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Number of vertex components and a label per vertex (isolated vertices count too).

    Two edges of each triangle connect all three corners; repeated edges do not change
    connectivity, so they are not de-duplicated (that sort is the slow part).
    """
    from scipy.sparse.csgraph import connected_components as cc

    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = sp.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    return cc(graph.tocsr(), directed=False)


def largest_piece(faces: np.ndarray, n_vertices: int, face_mask: np.ndarray | None = None,
                  count: str = "faces") -> np.ndarray:
    """Boolean mask over ``faces``: the connected piece (of the faces ``face_mask`` selects, all by
    default) with the most faces (``count="faces"``) or the most vertices (``count="vertices"``).
    Pieces connect through shared vertices; a tie goes to the piece of the lowest-numbered vertex."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    sel = np.arange(faces.shape[0]) if face_mask is None else np.flatnonzero(face_mask)
    out = np.zeros(faces.shape[0], dtype=bool)
    if sel.size == 0:
        return out
    _, labels = connected_components(faces[sel], n_vertices)
    face_label = labels[faces[sel, 0]]
    if count == "faces":
        sizes = np.bincount(face_label)
    elif count == "vertices":
        sizes = np.bincount(labels[np.unique(faces[sel])])
    else:
        raise ValueError(f"count must be 'faces' or 'vertices', not {count!r}")
    out[sel[face_label == int(np.argmax(sizes))]] = True
    return out


def grow_rings(mask: np.ndarray, adjacency: sp.spmatrix, rings: int) -> np.ndarray:
    """``mask`` (boolean over vertices) grown by ``rings`` rings of edge neighbours."""
    out = np.array(mask, dtype=bool)
    for _ in range(int(rings)):
        out = out | (adjacency @ out.astype(np.float64) > 0)
    return out


def ring_distance(faces: np.ndarray, n_vertices: int, seeds: np.ndarray, max_rings: int) -> np.ndarray:
    """Edge-ring distance of every vertex from the ``seeds`` set (0 inside; ``max_rings+1`` = farther)."""
    adj = vertex_adjacency(faces, n_vertices)
    dist = np.full(n_vertices, max_rings + 1, dtype=np.int64)
    reached = np.zeros(n_vertices, dtype=bool)
    reached[np.asarray(seeds, dtype=np.int64)] = True
    dist[reached] = 0
    for r in range(1, max_rings + 1):
        grown = grow_rings(reached, adj, 1)
        dist[grown & ~reached] = r
        reached = grown
    return dist


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    vn = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(vn, faces[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


class TrimeshSurfaceQuery(SurfaceQuery):
    """The same queries through ``trimesh.proximity.closest_point`` (the REALY code's choice; the
    slow baseline in benchmarks/eval_speed.py)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import trimesh

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self._mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)

    def closest(self, points: np.ndarray) -> ClosestPoints:
        cp, dist, fid = self._mesh.nearest.on_surface(np.asarray(points, dtype=np.float64))
        return ClosestPoints(np.asarray(cp), np.asarray(fid, dtype=np.int64), np.asarray(dist))
