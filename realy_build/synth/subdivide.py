"""The scan S_H from S_L: every face-part triangle split into ``density**2`` jittered
sub-triangles, each scan vertex with its exact S_L triangle and weights."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import InputError
from ..core.geometry import unique_edges


@dataclass(frozen=True)
class Subdivision:
    """Topology of the scan: template triangles ``faces`` each split into ``n**2`` (edges in ``n``).

    Scan vertices are ordered: template corners, then ``n-1`` points per template edge (from its
    smaller to its larger vertex), then interior points per triangle. The topology is the same for
    every subject; only the jitter (and so the barycentric weights) differs.
    """

    n: int
    faces: np.ndarray  # (m,) template triangle indices
    corner_vertices: np.ndarray  # (c,) template vertex of scan vertices 0..c-1
    n_edges: int
    sub_faces: np.ndarray  # (m * n**2, 3) scan faces
    sub_source: np.ndarray  # (m * n**2,) template triangle each scan face lies in
    src_face: np.ndarray  # (V,) template triangle holding each scan vertex
    kind: np.ndarray  # (V,) 0 corner, 1 edge point, 2 interior point
    corner: np.ndarray  # (V,) corner 0..2 in src_face for corners
    edge_pq: np.ndarray  # (V, 2) local corners (p, q) in src_face of an edge point's edge
    edge_forward: np.ndarray  # (V,) True if template vertex p < q (the global edge runs p -> q)
    edge_slot: np.ndarray  # (V,) global edge id * (n-1) + k-1
    lattice: np.ndarray  # (V, 2) integer lattice coordinates (i, j) of interior points
    interior_slot: np.ndarray  # (V,) row * n_interior + local id, for interior points

    @property
    def n_vertices(self) -> int:
        return int(self.src_face.shape[0])

    def barycentric(self, rng: np.random.Generator | None, jitter: float) -> np.ndarray:
        """Weights (V, 3) of every scan vertex in its ``src_face``, new vertices jittered in-surface."""
        n = self.n
        nv = self.n_vertices
        w = np.zeros((nv, 3))
        c = self.kind == 0
        w[np.flatnonzero(c), self.corner[c]] = 1.0

        e = self.kind == 1
        n_int = (n - 1) * (n - 2) // 2
        if rng is not None and jitter > 0:
            edge_jit = rng.uniform(-jitter, jitter, size=self.n_edges * (n - 1))
            int_jit = rng.uniform(-jitter, jitter, size=(self.faces.shape[0] * n_int, 2))
        else:
            edge_jit = np.zeros(self.n_edges * (n - 1))
            int_jit = np.zeros((self.faces.shape[0] * n_int, 2))
        k = (self.edge_slot[e] % max(n - 1, 1)) + 1
        t = (k + edge_jit[self.edge_slot[e]]) / n  # from the edge's smaller vertex
        t_from_p = np.where(self.edge_forward[e], t, 1.0 - t)
        rows = np.flatnonzero(e)
        w[rows, self.edge_pq[e, 0]] = 1.0 - t_from_p
        w[rows, self.edge_pq[e, 1]] = t_from_p

        i = self.kind == 2
        ij = self.lattice[i] + int_jit[self.interior_slot[i]]
        w[i, 1] = ij[:, 0] / n
        w[i, 2] = ij[:, 1] / n
        w[i, 0] = 1.0 - w[i, 1] - w[i, 2]
        return w


def build_subdivision(template_faces: np.ndarray, faces: np.ndarray, n: int) -> Subdivision:
    """Split each template triangle in ``faces`` into ``n**2`` triangles (welded along shared edges)."""
    if n < 1:
        raise InputError(f"density must be >= 1, got {n}")
    tri = template_faces[faces]  # (m, 3) template vertex ids
    m = tri.shape[0]
    corner_vertices = np.unique(tri)
    remap = np.full(int(template_faces.max()) + 1, -1, dtype=np.int64)
    remap[corner_vertices] = np.arange(corner_vertices.size)
    edges = unique_edges(tri)
    n_edges = edges.shape[0]
    big = int(template_faces.max()) + 1
    edge_keys = edges[:, 0] * big + edges[:, 1]
    n_int = (n - 1) * (n - 2) // 2
    c0 = corner_vertices.size
    e0 = c0 + n_edges * (n - 1)

    lat = [(i, j) for j in range(n + 1) for i in range(n + 1 - j)]
    lat_id = {p: k for k, p in enumerate(lat)}
    L = len(lat)
    index = np.zeros((m, L), dtype=np.int64)
    kinds = np.zeros(L, dtype=np.int64)
    corner_of = np.zeros(L, dtype=np.int64)
    pq_of = np.zeros((L, 2), dtype=np.int64)
    int_local = np.full(L, -1, dtype=np.int64)
    next_int = 0
    for k, (i, j) in enumerate(lat):
        if (i, j) == (0, 0) or i == n or j == n:
            c = 0 if (i, j) == (0, 0) else (1 if i == n else 2)
            kinds[k], corner_of[k] = 0, c
            index[:, k] = remap[tri[:, c]]
            continue
        if j == 0:
            p, q, kl = 0, 1, i
        elif i + j == n:
            p, q, kl = 1, 2, j
        elif i == 0:
            p, q, kl = 0, 2, j
        else:
            kinds[k], int_local[k] = 2, next_int
            index[:, k] = e0 + np.arange(m) * n_int + next_int
            next_int += 1
            continue
        kinds[k], pq_of[k] = 1, (p, q)
        a, b = tri[:, p], tri[:, q]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        eid = np.searchsorted(edge_keys, lo * big + hi)
        kg = np.where(a < b, kl, n - kl)
        index[:, k] = c0 + eid * (n - 1) + kg - 1

    sub = []
    for j in range(n):
        for i in range(n - j):
            sub.append((lat_id[(i, j)], lat_id[(i + 1, j)], lat_id[(i, j + 1)]))
            if i + j <= n - 2:
                sub.append((lat_id[(i + 1, j)], lat_id[(i + 1, j + 1)], lat_id[(i, j + 1)]))
    sub = np.array(sub, dtype=np.int64)  # (n**2, 3) lattice ids
    sub_faces = index[:, sub].reshape(-1, 3)
    sub_source = np.repeat(faces, sub.shape[0])

    uniq, first = np.unique(index.ravel(), return_index=True)
    if uniq.size != e0 + m * n_int or uniq[-1] != uniq.size - 1:  # pragma: no cover - internal check
        raise AssertionError("subdivision indices are not contiguous")
    row, lk = np.divmod(first, L)
    kind = kinds[lk]
    pq = pq_of[lk]
    forward = tri[row, pq[:, 0]] < tri[row, pq[:, 1]]
    edge_slot = np.where(kind == 1, uniq - c0, 0)
    lattice = np.array(lat, dtype=np.float64)[lk]
    interior_slot = np.where(kind == 2, row * n_int + np.maximum(int_local[lk], 0), 0)
    return Subdivision(n=n, faces=faces, corner_vertices=corner_vertices, n_edges=n_edges,
                       sub_faces=sub_faces, sub_source=sub_source, src_face=faces[row], kind=kind,
                       corner=corner_of[lk], edge_pq=pq, edge_forward=forward, edge_slot=edge_slot,
                       lattice=lattice, interior_slot=interior_slot)
