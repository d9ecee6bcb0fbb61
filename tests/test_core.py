"""The geometry core: OBJ IO, keypoints, closest points, similarity solves, rigid and non-rigid ICP."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp

from realy_build.core.errors import InputError
from realy_build.core.geometry import SurfaceQuery, barycentric_weights, incidence_matrix, nearest_vertex
from realy_build.core.keypoints import BarycentricKeypoints, read_barycentric, read_points
from realy_build.core.mesh import Mesh
from realy_build.core.nicp import NicpStage, PointTarget, SurfaceTarget, nicp
from realy_build.core.obj import read_obj, write_obj
from realy_build.core.ply import read_ply_vertices, write_ply
from realy_build.core.sparse_solve import ReusingSolver, solve_spd
from realy_build.core.transforms import Similarity, random_rotation, realy_similarity, umeyama


def grid_mesh(n=20, size=1.0, z=lambda x, y: 0.0 * x):
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.c_[x.ravel(), y.ravel(), z(x.ravel(), y.ravel())]
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    return Mesh(v, f)


# ------------------------------------------------------------------------------------ OBJ IO


def test_obj_quads_split_fan_and_uv_kept(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n")
    m = read_obj(p)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert m.face_uv.tolist() == [[0, 1, 2], [0, 2, 3]]
    write_obj(tmp_path / "out.obj", m)
    m2 = read_obj(tmp_path / "out.obj")
    np.testing.assert_allclose(m2.vertices, m.vertices)
    assert m2.faces.tolist() == m.faces.tolist() and m2.uv.shape == (4, 2)


def test_obj_negative_indices_and_vertex_colors(tmp_path):
    p = tmp_path / "c.obj"
    p.write_text("v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\nf -3 -2 -1\n")
    m = read_obj(p)
    assert m.faces.tolist() == [[0, 1, 2]]
    np.testing.assert_allclose(m.vertex_colors[0], [1, 0, 0])


@pytest.mark.parametrize("text, needle", [
    ("v 0 0 0\nv 1 0\nf 1 2 3\n", "vertex needs 3 coordinates"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "references vertex 9"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 nan\nf 1 2 3\n", "NaN or infinite"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 inf\nf 1 2 3\n", "NaN or infinite"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    ("", "no vertices"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "at least 3 corners"),
    ("v 0 0 0\nv 1 0 x\nv 0 1 0\nf 1 2 3\n", "unparsable"),
])
def test_obj_errors_are_one_line_and_name_the_file(tmp_path, text, needle):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        read_obj(p, subject="7")
    msg = str(exc.value)
    assert needle in msg and "bad.obj" in msg and msg.startswith("subject 7: ") and "\n" not in msg


def test_obj_degenerate_triangles_rejected_on_request(tmp_path):
    p = tmp_path / "d.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\n")
    assert read_obj(p).n_faces == 2
    with pytest.raises(InputError, match="1 degenerate"):
        read_obj(p, allow_degenerate=False)


def test_ply_roundtrip(tmp_path):
    m = grid_mesh(5)
    err = np.linspace(0, 1, m.n_vertices)
    write_ply(tmp_path / "e.ply", m, vertex_colors_u8=np.zeros((m.n_vertices, 3), np.uint8),
              vertex_scalars={"error_mm": err})
    v, props = read_ply_vertices(tmp_path / "e.ply")
    np.testing.assert_allclose(v, m.vertices, atol=1e-6)
    np.testing.assert_allclose(props["error_mm"], err, atol=1e-6)


# -------------------------------------------------------------------------------- keypoints


def test_barycentric_file_evaluates_like_the_formula(tmp_path):
    m = grid_mesh(4)
    rows = [[3, 0.2, 0.3], [0, 1.0, 0.0]]
    (tmp_path / "k.txt").write_text(json.dumps(rows))
    kp = read_barycentric(tmp_path / "k.txt")
    pts = kp.evaluate(m.vertices, m.faces)
    f = m.faces[3]
    np.testing.assert_allclose(pts[0], 0.2 * m.vertices[f[0]] + 0.3 * m.vertices[f[1]] + 0.5 * m.vertices[f[2]])
    np.testing.assert_allclose(pts[1], m.vertices[m.faces[0][0]])
    with pytest.raises(InputError, match="does not match"):
        kp.check_topology(2, "k.txt")


def test_vertex_index_keypoints():
    m = grid_mesh(4)
    kp = BarycentricKeypoints.from_vertex_indices(np.array([0, 5, 15]), m.faces)
    np.testing.assert_allclose(kp.evaluate(m.vertices, m.faces), m.vertices[[0, 5, 15]])


def test_read_points_counts(tmp_path):
    np.savetxt(tmp_path / "k.txt", np.zeros((67, 3)))
    with pytest.raises(InputError, match="wrong keypoint count: 67"):
        read_points(tmp_path / "k.txt", expected=(68, 85))
    np.save(tmp_path / "k.npy", np.ones((85, 3)))
    assert read_points(tmp_path / "k.npy", expected=(68, 85)).shape == (85, 3)


# --------------------------------------------------------------------------- spatial queries


def _brute_closest(p, v, f):
    """Closest point by dense sampling of every triangle (reference for tests)."""
    s = np.linspace(0, 1, 41)
    a, b = np.meshgrid(s, s)
    keep = a + b <= 1
    w = np.c_[1 - a[keep] - b[keep], a[keep], b[keep]]
    samples = np.einsum("sc,fcd->fsd", w, v[f]).reshape(-1, 3)
    d = np.linalg.norm(samples[None] - p[:, None], axis=2)
    return d.min(axis=1)


def test_closest_point_matches_dense_sampling():
    rng = np.random.default_rng(1)
    m = grid_mesh(6, z=lambda x, y: 0.3 * np.sin(3 * x) * np.cos(2 * y))
    q = rng.uniform(-0.2, 1.2, (50, 3))
    cp = SurfaceQuery(m.vertices, m.faces).closest(q)
    ref = _brute_closest(q, m.vertices, m.faces)
    assert np.all(cp.distances <= ref + 1e-12)
    assert np.max(ref - cp.distances) < 0.01  # the sampling is only that fine
    np.testing.assert_allclose(np.linalg.norm(cp.points - q, axis=1), cp.distances, atol=1e-12)
    bary = barycentric_weights(cp.points, m.vertices[m.faces[cp.faces]])
    assert bary.min() > -1e-9
    np.testing.assert_allclose(np.einsum("qc,qcd->qd", bary, m.vertices[m.faces[cp.faces]]), cp.points, atol=1e-12)


def test_nearest_vertex():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0.0]])
    idx, d = nearest_vertex(v, np.array([[0.9, 0.1, 0], [0, 1.8, 0]]))
    assert idx.tolist() == [1, 2]
    np.testing.assert_allclose(d, [np.hypot(0.1, 0.1), 0.2])


# --------------------------------------------------------------------------------- transforms


@pytest.mark.parametrize("with_scale", [True, False])
def test_umeyama_recovers_a_known_similarity(with_scale):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(30, 3))
    T = Similarity(1.7 if with_scale else 1.0, random_rotation(rng), rng.normal(size=3))
    est = umeyama(x, T.apply(x), with_scale=with_scale)
    np.testing.assert_allclose(est.R, T.R, atol=1e-10)
    np.testing.assert_allclose(est.t, T.t, atol=1e-10)
    assert est.scale == pytest.approx(T.scale, abs=1e-10)


def test_umeyama_weights_equal_repetition_and_no_reflection():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(10, 3))
    y = x + rng.normal(scale=0.1, size=x.shape)
    w = rng.integers(1, 4, size=10)
    a = umeyama(x, y, weights=w)
    b = umeyama(np.repeat(x, w, axis=0), np.repeat(y, w, axis=0))
    np.testing.assert_allclose(a.matrix(), b.matrix(), atol=1e-12)
    mirrored = x * np.array([-1, 1, 1])
    r = umeyama(x, mirrored)
    assert np.linalg.det(r.R) == pytest.approx(1.0)


def test_realy_similarity_is_the_l1_scale_solve():
    """fit_icp_RT of the REALY code: R = U V^T, scale = sum|t - mean| / sum|R (s - mean)|."""
    rng = np.random.default_rng(4)
    s = rng.normal(size=(7, 3))
    t = 1.3 * s @ random_rotation(rng).T + 0.05 * rng.normal(size=(7, 3)) + 2.0
    est = realy_similarity(s, t)
    s1, t1 = s - s.mean(0), t - t.mean(0)
    U, _, Vt = np.linalg.svd(t1.T @ s1)
    R = U @ Vt
    scale = np.abs(t1).sum() / np.abs(s1 @ R.T).sum()
    np.testing.assert_allclose(est.R, R, atol=1e-12)
    assert est.scale == pytest.approx(scale, rel=1e-12)
    np.testing.assert_allclose(est.t, (t - scale * s @ R.T).mean(0), atol=1e-12)
    assert est.scale != pytest.approx(umeyama(s, t).scale, rel=1e-6)


def test_similarity_inverse_and_compose():
    rng = np.random.default_rng(5)
    A = Similarity(2.0, random_rotation(rng), rng.normal(size=3))
    B = Similarity(0.5, random_rotation(rng), rng.normal(size=3))
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose(A.inverse().apply(A.apply(x)), x, atol=1e-12)
    np.testing.assert_allclose(A.compose(B).apply(x), A.apply(B.apply(x)), atol=1e-12)


# ------------------------------------------------------------------------------- sparse solves


def test_reusing_solver_agrees_with_direct_solve():
    m = grid_mesh(15)
    M = incidence_matrix(m.faces, m.n_vertices)
    K0 = (M.T @ M + sp.eye(m.n_vertices)).tocsr()
    rng = np.random.default_rng(6)
    b = rng.normal(size=(m.n_vertices, 3))
    s = ReusingSolver(rtol=1e-12)
    x0 = s.solve(K0, b)
    np.testing.assert_allclose(K0 @ x0, b, atol=1e-9)
    K1 = (K0 + sp.diags(rng.uniform(0, 0.05, m.n_vertices))).tocsr()
    x1 = s.solve(K1, b, x0)
    np.testing.assert_allclose(x1, solve_spd(K1, b), rtol=1e-8, atol=1e-9)
    assert s.n_factorizations == 1 and s.n_cg_iterations > 0
    # the default tolerance (relative residual 1e-6) still solves to about 1e-6
    loose = ReusingSolver()
    loose.solve(K0, b)
    x2 = loose.solve(K1, b, x0)
    assert np.abs(x2 - solve_spd(K1, b)).max() < 1e-5 * np.abs(x1).max()


def test_supernodal_cholmod_factor_reuses_its_analysis_and_refuses_an_indefinite_matrix():
    """The CHOLMOD binding (cvxopt's library through ctypes): the same answers as SuperLU, the
    symbolic analysis kept for new values on the same pattern, block (METIS) ordering, several
    right-hand sides at once, and a ValueError, not a crash, for a matrix that is not definite."""
    import scipy.sparse.linalg as sla

    from realy_build.core.sparse_solve import _Cholmod, _Factor, block_ordering

    if _Cholmod.get() is None:
        pytest.skip("cvxopt's CHOLMOD is not installed (cholespy is used)")
    m = grid_mesh(12)
    M = incidence_matrix(m.faces, m.n_vertices)
    K = sp.kron((M.T @ M + 0.1 * sp.eye(m.n_vertices)), np.eye(4) + 0.2).tocsr()  # 4x4 blocks
    rng = np.random.default_rng(2)
    b = rng.normal(size=(K.shape[0], 3))
    order = block_ordering(K, 4)
    assert sorted(order.tolist()) == list(range(K.shape[0])) and (order[1::4] == order[::4] + 1).all()
    f = _Factor(K, None, 4)
    np.testing.assert_allclose(f.solve(b), sla.splu(K.tocsc()).solve(b), rtol=1e-9, atol=1e-12)
    K2 = K.copy()
    K2.data *= 1.0 + rng.uniform(0, 0.5, K2.nnz) * (K2.indices == np.repeat(np.arange(K2.shape[0]), np.diff(K2.indptr)))
    f2 = _Factor(K2, f.symbolic, 4)
    assert f2.symbolic is f.symbolic  # same pattern: analysis kept
    np.testing.assert_allclose(f2.solve(b[:, 0]), sla.splu(K2.tocsc()).solve(b[:, 0]), rtol=1e-9, atol=1e-12)
    other = _Factor((K2 + sp.eye(K.shape[0], k=8)).tocsr() + (sp.eye(K.shape[0], k=-8)), f.symbolic, 4)
    assert other.symbolic is not f.symbolic  # a different pattern is analysed anew
    indefinite = (K - 10.0 * sp.eye(K.shape[0])).tocsr()
    with pytest.raises(ValueError, match="not positive definite"):
        _Factor(indefinite, None, 4)


def test_nicp_normal_matrix_on_its_fixed_pattern_equals_scipys_sum():
    """The NICP matrix assembled in place on one pattern has exactly the values of
    ``stiffness**2 * kron(L, diag(G2)) + D^T diag(c) D``, isolated vertices and rejected rows included."""
    from realy_build.core.nicp import _data_block, _FixedPattern

    m = grid_mesh(9)
    n = m.n_vertices + 1  # one vertex in no triangle
    M = incidence_matrix(m.faces, n)
    L = (M.T @ M).tocsr()
    rng = np.random.default_rng(5)
    h = np.hstack([rng.normal(size=(n, 3)), np.ones((n, 1))])
    c = (rng.random(n) > 0.3) * rng.uniform(0.5, 2.0, n)
    pattern = _FixedPattern(L)
    for G2 in [(4.0, 4.0, 9.0, 4.0), (1.0, 1.0, 1.0, 1.0)]:
        K = pattern.matrix(37.0, G2, h, c)
        ref = 37.0 * sp.kron(L, sp.diags(G2)).tocsr() + _data_block(h, c)
        assert abs(K - ref).max() == 0.0
        assert K.has_sorted_indices and (K.indptr == pattern.indptr).all()


# ---------------------------------------------------------------------------------------- NICP


def test_nicp_fits_a_smoothly_deformed_surface():
    src = grid_mesh(25)
    tgt = grid_mesh(40, z=lambda x, y: 0.15 * np.sin(2 * x) + 0.1 * y)
    stages = [NicpStage(stiffness=s, epsilon=1e-3, max_steps=20) for s in (10.0, 3.0, 1.0)]
    res = nicp(src.vertices, src.faces, SurfaceTarget(tgt.vertices, tgt.faces), stages, incremental=False,
               reject_min_distance=1.0)
    d = SurfaceQuery(tgt.vertices, tgt.faces).closest(res.vertices).distances
    before = SurfaceQuery(tgt.vertices, tgt.faces).closest(src.vertices).distances
    assert before.mean() > 0.05
    assert d.mean() < 0.1 * before.mean()


def test_nicp_landmarks_pull_vertices():
    src = grid_mesh(12)
    shifted = src.vertices + np.array([0.0, 0.0, 0.2])
    lmk = np.array([0, 143])
    res = nicp(src.vertices, src.faces, PointTarget(shifted), [
        NicpStage(stiffness=5.0, distance_weight=0.0, landmark_weight=50.0, max_steps=1)],
        landmark_indices=lmk, landmark_targets=shifted[lmk])
    np.testing.assert_allclose(res.vertices[lmk], shifted[lmk], atol=2e-3)
    # stiffness carries the rest along
    assert np.abs(res.vertices[:, 2] - 0.2).max() < 0.02


def test_nicp_reuse_matches_direct_factorisation():
    src = grid_mesh(20)
    tgt = grid_mesh(30, z=lambda x, y: 0.1 * np.cos(3 * y))
    stages = [NicpStage(stiffness=s, epsilon=1e-4, max_steps=6) for s in (20.0, 8.0)]
    a = nicp(src.vertices, src.faces, SurfaceTarget(tgt.vertices, tgt.faces), stages,
             solver=ReusingSolver(rtol=1e-12))
    b = nicp(src.vertices, src.faces, SurfaceTarget(tgt.vertices, tgt.faces), stages, reuse_factorization=False)
    assert a.steps == b.steps
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-7)
    assert a.n_factorizations < b.n_factorizations


def test_nicp_solving_for_the_increment_keeps_small_steps_accurate():
    """A source already within 1e-3 of its target: solved for X itself, the iterative solver's
    relative tolerance (against the positions) would let CG stop at once; solved for X minus the
    identity, the result equals the direct factorisation's."""
    src = grid_mesh(20)
    tgt = Mesh(src.vertices + [0.0, 0.0, 1e-3] * np.cos(2 * src.vertices[:, :1]), src.faces)
    stages = [NicpStage(stiffness=s, epsilon=1e-12, max_steps=3) for s in (20.0, 5.0, 1.0)]
    exact = nicp(src.vertices, src.faces, SurfaceTarget(tgt.vertices, tgt.faces), stages, incremental=False,
                 reuse_factorization=False)
    inc = nicp(src.vertices, src.faces, SurfaceTarget(tgt.vertices, tgt.faces), stages, incremental=False,
               solve_increment=True)
    assert inc.steps == exact.steps == 9 and inc.n_factorizations < exact.n_factorizations
    moved = np.abs(exact.vertices - src.vertices).max()
    assert moved > 1e-4
    assert np.abs(inc.vertices - exact.vertices).max() < 1e-3 * moved


@pytest.mark.parametrize("with_island", [False, True])
def test_nicp_landmark_stage_shortcut_matches_the_full_solve(with_island):
    """The landmarks-and-stiffness step is solved on the landmark vertices alone (Kron reduction);
    it must give the full 4n x 4n solve's answer, and fall back to it when a piece has no landmark."""
    src = grid_mesh(15, z=lambda x, y: 0.2 * np.sin(3 * x) * y)
    v, f = src.vertices, src.faces
    if with_island:  # a second sheet with no landmark on it: the reduced Laplacian is singular
        v, f = np.r_[v, v + [2.0, 0.0, 0.0]], np.r_[f, f + len(src.vertices)]
    rng = np.random.default_rng(4)
    lmk = np.array([0, 14, 112, 112, 200, 224])  # a duplicate, as REALY's keypoint lists have
    targets = v[lmk] + rng.normal(0, 0.05, (len(lmk), 3))
    stages = [NicpStage(stiffness=150.0, distance_weight=0.0, landmark_weight=50.0,
                        stiffness_diag=(2.0, 2.0, 3.0, 2.0), max_steps=1),
              NicpStage(stiffness=20.0, landmark_weight=5.0, landmark_decay=0.9, epsilon=1e-4, max_steps=3)]
    tgt = SurfaceTarget(v + [0.0, 0.0, 0.05], f)
    fast = nicp(v, f, tgt, stages, landmark_indices=lmk, landmark_targets=targets,
                solver=ReusingSolver(rtol=1e-12, refactor_after=12, block=4))  # the same ordering as the full solve
    full = nicp(v, f, tgt, stages, landmark_indices=lmk, landmark_targets=targets, reuse_factorization=False)
    assert fast.steps == full.steps == 4
    np.testing.assert_allclose(fast.vertices, full.vertices, atol=1e-8)
    # the first stage alone moved the landmarks most of the way
    one = nicp(v, f, tgt, stages[:1], landmark_indices=lmk, landmark_targets=targets)
    assert (np.linalg.norm(one.vertices[lmk] - targets, axis=1).mean()
            < 0.5 * np.linalg.norm(v[lmk] - targets, axis=1).mean())
    assert (fast.n_factorizations == 1) != with_island  # the shortcut needs no 4n x 4n factor


def test_the_numpy_colour_map_is_matplotlibs_jet():
    """The error maps' colours (realy-eval's PLY files and the add-on's heat-map) come from
    core.colormap, which must sample jet exactly as matplotlib does (256-entry table)."""
    from matplotlib import colormaps

    from realy_build.core.colormap import error_colors_u8, jet

    t = np.concatenate([np.linspace(-0.2, 1.2, 20001), np.arange(257) / 256, [np.nan]])
    want = colormaps["jet"](np.nan_to_num(t, nan=0.0))[:, :3]
    assert np.abs(jet(t) - want).max() < 1e-12
    err = np.linspace(0, 6, 1001)
    assert np.array_equal(error_colors_u8(err, 4.0), (colormaps["jet"](np.clip(err / 4.0, 0, 1))[:, :3] * 255)
                          .round().astype(np.uint8))
