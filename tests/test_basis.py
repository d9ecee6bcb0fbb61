"""PCA 3DMM basis export (eval/basis.py, ``realy-eval basis``) and the standard 3DMM measures."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.errors import InputError
from realy_build.core.mesh import Mesh
from realy_build.core.obj import read_obj, write_obj
from realy_build.core.transforms import Similarity, random_rotation
from realy_eval import basis as B


def grid_mesh(nx: int = 15, ny: int = 12) -> Mesh:
    """A curved sheet with UVs (a stand-in face topology)."""
    x, y = np.meshgrid(np.linspace(-1, 1, nx), np.linspace(-1, 1, ny))
    v = np.stack([x.ravel() * 60, y.ravel() * 70, 30 * np.cos(x.ravel()) * np.cos(y.ravel())], axis=1)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    uv = np.stack([(x.ravel() + 1) / 2, (y.ravel() + 1) / 2], axis=1)
    return Mesh(v, f, uv, f.copy())


def smooth_shapes(base: Mesh, m: int, seed: int, modes: int = 6, amp: float = 4.0) -> np.ndarray:
    """m shapes = base + random combinations of smooth fields (so the true rank is ``modes``)."""
    rng = np.random.default_rng(seed)
    p = base.vertices / 70.0
    fields = []
    for _ in range(modes):
        w = rng.normal(size=(3, 3))
        ph = rng.uniform(0, 2 * np.pi, 3)
        fields.append(np.stack([np.sin(p @ w[i] + ph[i]) for i in range(3)], axis=1))
    F = np.stack(fields)  # (modes, n, 3)
    coef = rng.normal(size=(m, modes)) * amp * (0.6 ** np.arange(modes))
    return base.vertices[None] + np.einsum("mk,knj->mnj", coef, F)


def write_set(folder: Path, shapes: np.ndarray, base: Mesh, transforms: list[Similarity] | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(shapes):
        if transforms is not None:
            v = transforms[i].apply(v)
        write_obj(folder / f"mesh_{i:03d}.obj", Mesh(v, base.faces, base.uv, base.face_uv))


# ------------------------------------------------------------------------------------ core

def test_pca_agrees_with_numpy_svd_to_1e8():
    base = grid_mesh()
    X = smooth_shapes(base, 14, seed=1, modes=20)
    X += np.random.default_rng(2).normal(size=X.shape) * 0.05  # full rank
    basis, coeffs = B.build_basis(X.copy(), base.faces, variance=None, components=13, procrustes=None)
    A = X.reshape(14, -1) - X.reshape(14, -1).mean(axis=0)
    U, S, Vt = np.linalg.svd(A, full_matrices=False)
    lam = S[:13] ** 2 / 13
    np.testing.assert_allclose(basis.eigenvalues, lam, rtol=1e-8)
    for i in range(13):  # components equal up to sign
        sgn = np.sign(basis.components[i] @ Vt[i])
        np.testing.assert_allclose(basis.components[i], sgn * Vt[i], atol=1e-8)
    np.testing.assert_allclose(basis.components @ basis.components.T, np.eye(13), atol=1e-10)
    np.testing.assert_allclose(np.abs(coeffs), np.abs(U[:, :13] * S[:13]), atol=1e-8)
    assert basis.total_variance == pytest.approx((S ** 2).sum() / 13, rel=1e-10)


def test_eigenvalues_descend_and_are_non_negative_and_the_variance_rule_picks_k():
    base = grid_mesh()
    X = smooth_shapes(base, 30, seed=3, modes=8)
    basis, _ = B.build_basis(X.copy(), base.faces, variance=0.999, procrustes="similarity")
    lam = basis.all_eigenvalues
    assert (lam >= 0).all() and (np.diff(lam) <= 1e-12 * lam[0]).all()
    cum = np.cumsum(lam) / lam.sum()
    k = basis.k
    assert cum[k - 1] >= 0.999 - 1e-12 and (k == 1 or cum[k - 2] < 0.999)
    assert basis.explained_variance_ratio.sum() == pytest.approx(cum[k - 1])


def test_a_mesh_in_the_span_reconstructs_exactly():
    base = grid_mesh()
    X = smooth_shapes(base, 20, seed=4, modes=5)
    basis, _ = B.build_basis(X.copy(), base.faces, variance=None, components=5, procrustes=None)
    c = np.array([2.0, -1.0, 0.5, 0.3, -0.2]) * basis.std
    inside = basis.shape(c)
    f = B.fit(basis, inside, reg=0.0, align=False)
    np.testing.assert_allclose(f.coefficients, c, atol=1e-9)
    assert f.per_vertex_error.max() < 1e-9
    # moved and rescaled, with Procrustes on: still exact in the input's frame
    basis_p, _ = B.build_basis(X.copy(), base.faces, variance=None, components=5, procrustes="similarity")
    inside = basis_p.shape(np.array([1.0, 0.5, 0.0, 0.0, 0.0]) * basis_p.std)
    T = Similarity(1.7, random_rotation(np.random.default_rng(5)), np.array([10.0, -20.0, 5.0]))
    f = B.fit(basis_p, T.apply(inside), reg=0.0)
    assert f.per_vertex_error.max() < 1e-8
    # Tikhonov shrinks the coefficients by lambda / (lambda + reg)
    reg = basis.eigenvalues[0]
    f2 = B.fit(basis, basis.shape(c), reg=reg, align=False)
    np.testing.assert_allclose(f2.coefficients, c * basis.eigenvalues / (basis.eigenvalues + reg), atol=1e-9)


def test_generalized_procrustes_removes_the_pose_and_keeps_the_frame():
    base = grid_mesh()
    X = smooth_shapes(base, 12, seed=6, modes=3, amp=2.0)
    rng = np.random.default_rng(7)
    Ts = [Similarity(float(rng.uniform(0.5, 2)), random_rotation(rng), rng.normal(size=3) * 100) for _ in range(12)]
    posed = np.stack([T.apply(x) for T, x in zip(Ts, X)])
    ref = X.copy()
    B.generalized_procrustes(ref, "similarity")
    out = B.generalized_procrustes(posed, "similarity")
    assert out["iterations"] < 50
    # the same shapes, whatever their pose: equal after alignment up to one common similarity
    d = posed.reshape(12, -1) - posed.reshape(12, -1).mean(0)
    e = ref.reshape(12, -1) - ref.reshape(12, -1).mean(0)
    sd, se = np.linalg.svd(d, compute_uv=False), np.linalg.svd(e, compute_uv=False)
    big = se > 1e-6 * se[0]
    np.testing.assert_allclose(sd[big], se[big] * (np.linalg.norm(d) / np.linalg.norm(e)), rtol=1e-5)
    # the frame is kept: meshes already in one frame stay where their plain average is
    drift = np.linalg.norm(ref.mean(axis=0) - X.mean(axis=0), axis=1).max()
    assert drift < 0.05 * np.abs(X).max() * 0.1, drift


def test_measures_behave():
    base = grid_mesh()
    X = smooth_shapes(base, 25, seed=8, modes=6)
    X += np.random.default_rng(9).normal(size=X.shape) * 0.02
    basis, coeffs = B.build_basis(X, base.faces, variance=None, components=12, procrustes="similarity")
    m = B.measures(basis, X, coeffs, mm_per_unit=1.0, folds=5, samples=40)
    cum = m["compactness"]["cumulative_variance"]
    assert cum[-1] == pytest.approx(1.0) and all(a <= b + 1e-12 for a, b in zip(cum, cum[1:]))
    g = m["generalisation"]["mean_mm"]
    assert g[-1] < 0.25 * g[0]  # held-out meshes are reconstructed better with more components
    assert all(b <= a + 1e-9 for a, b in zip(g, g[1:]))
    assert m["generalisation"]["scheme"] == "5-fold"
    s = m["specificity"]["mean_mm"]
    assert all(v > 0 for v in s) and s[0] < 10 * s[-1]
    loo = B.generalisation(X, [1, 3, 6], folds=100)
    assert loo["scheme"] == "leave-one-out" and loo["folds"] == 25


# ------------------------------------------------------------------------------------- CLI

def _run(args):
    from realy_build.cli import realy_eval as main  # the realy-eval command (with the render stage's renderer)

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["basis", *args])
    return code, out.getvalue(), err.getvalue()


def test_cli_writes_npz_mat_meshes_and_plots(tmp_path):
    from scipy.io import loadmat

    base = grid_mesh()
    X = smooth_shapes(base, 16, seed=10, modes=6)
    rng = np.random.default_rng(11)
    Ts = [Similarity(float(rng.uniform(0.8, 1.2)), random_rotation(rng), rng.normal(size=3) * 30) for _ in range(16)]
    write_set(tmp_path / "meshes", X, base, Ts)
    write_obj(tmp_path / "template.obj", base)
    (tmp_path / "kp.txt").write_text("\n".join(str(i) for i in (0, 7, 90, 179)))
    code, out, err = _run(["--meshes", str(tmp_path / "meshes"), "--out", str(tmp_path / "model.npz"),
                           "--template", str(tmp_path / "template.obj"),
                           "--template-keypoints", str(tmp_path / "kp.txt"),
                           "--quiet", "--samples", "20"])
    assert code == 0, err
    assert "16 meshes x 180 vertices" in out
    z = np.load(tmp_path / "model.npz")
    k = z["components"].shape[0]
    assert z["components"].shape == (k, 540) and z["mu_shape"].shape == (1, 540)
    assert k <= 6 and (np.diff(z["eigenvalues"]) <= 0).all()
    assert z["keypoints"].tolist() == [0, 7, 90, 179] and "uv" in z.files
    mat = loadmat(tmp_path / "model.mat")
    np.testing.assert_array_equal(mat["mu_shape"], z["mu_shape"])
    np.testing.assert_array_equal(mat["basis_shape"], z["components"])
    np.testing.assert_array_equal(mat["EVs"].ravel(), z["eigenvalues"])
    np.testing.assert_array_equal(mat["tri"], z["triangles"] + 1)
    np.testing.assert_array_equal(mat["keypoints"].ravel(), z["keypoints"] + 1)
    meshes = sorted(p.name for p in (tmp_path / "model_meshes").iterdir() if not p.name.startswith("."))
    assert meshes[0] == "mean.obj" and len(meshes) == 1 + 2 * min(3, k)
    # the folder says it is this command's output (a rerun may replace it; nothing else is replaced)
    assert (tmp_path / "model_meshes" / ".realy-output").read_text() == "realy-eval basis\n"
    plus = read_obj(tmp_path / "model_meshes" / "pc1_plus3sd.obj").vertices
    np.testing.assert_allclose(plus.reshape(-1), z["mean"].reshape(-1) + 3 * z["std"][0] * z["components"][0],
                               atol=1e-5)
    report = json.loads((tmp_path / "model_report.json").read_text())
    assert report["components"] == k and "measures" in report
    import importlib.util

    want = "cycles" if importlib.util.find_spec("bpy") is not None else "projection"
    assert report["files"]["variations_rendered_with"] == want
    for png in ("model_variations.png", "model_measures.png"):
        assert (tmp_path / png).stat().st_size > 5000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cli_names_the_first_mismatching_mesh(tmp_path):
    base = grid_mesh()
    X = smooth_shapes(base, 4, seed=12)
    write_set(tmp_path / "a", X, base)
    small = grid_mesh(10, 10)
    write_obj(tmp_path / "a" / "mesh_002.obj", small)
    code, _, err = _run(["--meshes", str(tmp_path / "a"), "--out", str(tmp_path / "m.npz"), "--quiet"])
    assert code == 2 and "mesh_002.obj" in err and "100 vertices" in err and "180" in err
    assert len(err.strip().splitlines()) == 1
    write_set(tmp_path / "b", X, base)
    f = base.faces.copy()
    f[5] = f[5][[1, 0, 2]]
    write_obj(tmp_path / "b" / "mesh_001.obj", Mesh(X[1], f))
    code, _, err = _run(["--meshes", str(tmp_path / "b"), "--out", str(tmp_path / "m.npz"), "--quiet"])
    assert code == 2 and "mesh_001.obj" in err and "face 5" in err
    assert not (tmp_path / "m.npz").exists() and not (tmp_path / "m.mat").exists()
    code, _, err = _run(["--meshes", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.npz")])
    assert code == 2 and "not found" in err


def test_no_procrustes_and_fixed_components(tmp_path):
    base = grid_mesh()
    X = smooth_shapes(base, 10, seed=13, modes=6)
    write_set(tmp_path / "m", X, base)
    code, out, err = _run(["--meshes", str(tmp_path / "m"), "--out", str(tmp_path / "x.npz"), "--no-procrustes",
                           "--components", "4", "--no-measures", "--quiet", "--plot", "projection"])
    assert code == 0, err
    z = np.load(tmp_path / "x.npz")
    assert z["components"].shape[0] == 4 and str(z["procrustes"]) == "none"
    report = json.loads((tmp_path / "x_report.json").read_text())
    assert report["files"]["variations_rendered_with"] == "projection" and "measures" not in report
    assert (tmp_path / "x_variations.png").stat().st_size > 5000
    np.testing.assert_allclose(z["mean"], X.mean(axis=0), atol=1e-5)  # no alignment: the plain mean


def test_parallel_reading_gives_the_same_stack_and_the_first_mismatch(tmp_path):
    base = grid_mesh()
    X = smooth_shapes(base, 24, seed=14)
    write_set(tmp_path / "m", X, base)
    files = B.list_meshes(tmp_path / "m")
    seq, _, names = B.load_stack(files, workers=1)
    par, _, names2 = B.load_stack(files, workers=2)
    np.testing.assert_array_equal(seq, par)
    assert names == names2 and len(names) == 24
    np.testing.assert_allclose(par, X, atol=1e-5)
    for bad in (17, 9):  # two bad meshes: the first in file order is named
        write_obj(tmp_path / "m" / f"mesh_{bad:03d}.obj", grid_mesh(10, 10))
    with pytest.raises(InputError) as err:
        B.load_stack(files, workers=2)
    assert "mesh_009.obj" in err.value.line() and "100 vertices" in err.value.line()
