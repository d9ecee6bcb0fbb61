"""The measurements behind the geometry core's library choices (BENCHMARKS.md, "Core library choices").

1. Closest point on a triangle mesh: 60,000 query points near the HIFI3D template (40,832
   triangles) with libigl's AABB tree and with trimesh's ``proximity.closest_point``.
2. Nearest neighbour: the same queries against the template's vertices with scipy's cKDTree.
3. Sparse SPD solve: one NICP normal-equation system of a 175 x 175-vertex grid region (30,625
   vertices, 122,500 unknowns) with cholespy (CHOLMOD), scipy SuperLU (``splu``), scipy
   ``spsolve``, and qdldl / scikit-sparse when they happen to be installed.

Usage: python benchmarks/core_choices.py [--realy-data DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from realy_build.core.geometry import SurfaceQuery, TrimeshSurfaceQuery, incidence_matrix, nearest_vertex  # noqa: E402
from realy_build.core.nicp import _data_block, _homogeneous  # noqa: E402
from realy_build.core.obj import read_obj  # noqa: E402
from realy_build.core.sparse_solve import _Factor  # noqa: E402


def timed(fn, repeat=1):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def closest_points(realy_data: Path) -> None:
    mesh = read_obj(realy_data / "HIFI3D.obj")
    rng = np.random.default_rng(0)
    fi = rng.integers(0, mesh.n_faces, 60000)
    w = rng.dirichlet([1, 1, 1], 60000)
    q = np.einsum("qc,qcd->qd", w, mesh.vertices[mesh.faces[fi]]) + rng.normal(0, 0.05, (60000, 3))
    t_igl, a = timed(lambda: SurfaceQuery(mesh.vertices, mesh.faces).closest(q), 3)
    t_tm, b = timed(lambda: TrimeshSurfaceQuery(mesh.vertices, mesh.faces).closest(q))
    t_kd, _ = timed(lambda: nearest_vertex(mesh.vertices, q), 3)
    print(f"closest point, 60k queries, {mesh.n_faces} triangles: libigl AABB {t_igl:.2f} s (build + query), "
          f"trimesh {t_tm:.2f} s, ratio {t_tm / t_igl:.1f}; max |distance difference| "
          f"{np.abs(a.distances - b.distances).max():.1e}")
    print(f"nearest vertex, 60k queries, {mesh.n_vertices} vertices: scipy cKDTree {t_kd:.3f} s (build + query)")


def nicp_system(n: int = 175, alpha: float = 50.0):
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.c_[x.ravel(), y.ravel(), 0.1 * np.sin(3 * x.ravel())]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    M = incidence_matrix(f, len(v))
    K = (alpha ** 2 * sp.kron(M.T @ M, sp.eye(4)) + _data_block(_homogeneous(v), np.ones(len(v)))).tocsc()
    h = _homogeneous(v)
    rhs = (h[:, :, None] * (v + 0.01)[:, None, :]).reshape(-1, 3)
    return K, rhs


def solvers() -> None:
    K, rhs = nicp_system()
    print(f"NICP normal equations: {K.shape[0]} unknowns, {K.nnz} non-zeros, 3 right-hand sides")
    t_ref, factor = timed(lambda: _Factor(K))
    t_sol, x_ref = timed(lambda: factor.solve(rhs), 5)
    print(f"  cholespy (CHOLMOD)         {t_ref:6.2f} s factorisation, {t_sol:.3f} s per solve with it")
    t, lu = timed(lambda: sla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                   options=dict(SymmetricMode=True)))
    t_sol, x = timed(lambda: lu.solve(rhs), 5)
    print(f"  scipy splu (MMD, symmetric){t:6.2f} s factorisation, {t_sol:.3f} s per solve   "
          f"max |dx| {np.abs(x - x_ref).max():.1e}")
    t, x = timed(lambda: sla.spsolve(K, rhs))
    print(f"  scipy spsolve              {t:6.2f} s   max |dx| {np.abs(x - x_ref).max():.1e}")
    try:
        import qdldl

        t, x = timed(lambda: np.stack([s.solve(rhs[:, k]) for s in [qdldl.Solver(sp.triu(K).tocsc())]
                                       for k in range(3)], axis=1))
        print(f"  qdldl                      {t:6.2f} s   max |dx| {np.abs(x - x_ref).max():.1e}")
    except ImportError:
        print("  qdldl                      (not installed)")
    try:
        from sksparse.cholmod import cholesky

        t, x = timed(lambda: cholesky(K)(rhs))
        print(f"  scikit-sparse CHOLMOD      {t:6.2f} s   max |dx| {np.abs(x - x_ref).max():.1e}")
    except ImportError:
        print("  scikit-sparse              (not installed: needs Debian's libsuitesparse-dev)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realy-data", type=Path, default=ROOT.parent / "shared" / "anchors" / "realy_data")
    args = ap.parse_args(argv)
    if (args.realy_data / "HIFI3D.obj").is_file():
        closest_points(args.realy_data)
    else:
        print(f"(closest-point part skipped: no HIFI3D.obj in {args.realy_data})")
    solvers()
    return 0


if __name__ == "__main__":
    sys.exit(main())
