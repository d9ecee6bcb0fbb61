"""The basis itself: generalized Procrustes alignment, PCA through the Gram matrix, and fitting a mesh to the basis."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from realy_build.core.errors import InputError

log = logging.getLogger(__name__)

#: meshes that differ by less than this fraction of their size (rounding in the alignment) are the same
IDENTICAL_TOLERANCE = 1e-9


def _batched_similarity(X: np.ndarray, ref: np.ndarray, with_scale: bool):
    """Umeyama similarities (reflection-safe) of every X[i] onto ``ref``: scale (m,), R (m, 3, 3),
    t (m, 3) with aligned = s R x + t."""
    m, n, _ = X.shape
    mu_x = np.matmul(np.full((1, n), 1.0 / n), X)[:, 0]  # (m, 3), batched BLAS (faster than X.mean(1))
    mu_r = ref.mean(axis=0)
    R0 = ref - mu_r
    # (ref - mu_r)^T (X_i - mu_x,i) for every i; R0 sums to zero, so mu_x drops out
    cov = np.matmul(R0.T, X)
    U, S, Vt = np.linalg.svd(cov)
    d = np.ones((X.shape[0], 3))
    d[np.linalg.det(U) * np.linalg.det(Vt) < 0, 2] = -1.0
    R = np.einsum("mij,mj,mjk->mik", U, d, Vt)
    if with_scale:
        var = np.einsum("mk,mk->m", X.reshape(m, -1), X.reshape(m, -1)) / n - np.einsum("mi,mi->m", mu_x, mu_x)
        s = (S * d).sum(axis=1) / X.shape[1] / var
    else:
        s = np.ones(X.shape[0])
    t = mu_r - s[:, None] * np.einsum("mij,mj->mi", R, mu_x)
    return s, R, t


def _apply_inplace(X: np.ndarray, s, R, t, chunk: int = 64) -> None:
    for a in range(0, X.shape[0], chunk):
        b = min(a + chunk, X.shape[0])
        M = s[a:b, None, None] * R[a:b].transpose(0, 2, 1)  # x @ (s R)^T
        X[a:b] = np.matmul(X[a:b], M) + t[a:b, None, :]


def generalized_procrustes(X: np.ndarray, mode: str = "similarity", tol: float = 1e-9, max_iterations: int = 50
                           ) -> dict:
    """Align the meshes X (m, n, 3) to their mean, in place. Returns the per-mesh transforms
    (composed over the iterations) and the iteration count.

    The mean is kept in the frame of the plain average of the inputs (rigidly aligned to it) and,
    for ``similarity``, with the average centroid size of the inputs, so the units do not change.
    """
    if mode not in ("similarity", "rigid"):
        raise ValueError(f"unknown Procrustes mode {mode!r}")
    with_scale = mode == "similarity"
    m = X.shape[0]
    plain = X.mean(axis=0)
    size = float(np.mean(np.sqrt(((X - X.mean(axis=1, keepdims=True)) ** 2).sum(axis=(1, 2)) / X.shape[1])))
    S = np.ones(m)
    Rt = np.repeat(np.eye(3)[None], m, axis=0)
    T = np.zeros((m, 3))
    ref = X[0].copy()
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - `it` is the iteration count returned below
        s, R, t = _batched_similarity(X, ref, with_scale)
        _apply_inplace(X, s, R, t)
        S, Rt, T = s * S, np.einsum("mij,mjk->mik", R, Rt), s[:, None] * np.einsum("mij,mj->mi", R, T) + t
        mean = X.mean(axis=0)
        # keep the mean in the inputs' frame and size: a rigid fit of the mean onto the plain average
        s2, R2, t2 = _batched_similarity(mean[None], plain, False)
        mean = mean @ R2[0].T + t2[0]
        if with_scale:
            c = mean.mean(axis=0)
            cur = float(np.sqrt(((mean - c) ** 2).sum() / mean.shape[0]))
            mean = c + (mean - c) * (size / cur)
        change = float(np.sqrt(((mean - ref) ** 2).sum(axis=1).mean()))
        ref = mean
        if change <= tol * size:
            break
    s, R, t = _batched_similarity(X, ref, with_scale)  # the last alignment onto the final mean
    _apply_inplace(X, s, R, t)
    S, Rt, T = s * S, np.einsum("mij,mjk->mik", R, Rt), s[:, None] * np.einsum("mij,mj->mi", R, T) + t
    return {"mode": mode, "iterations": it, "scale": S, "R": Rt, "t": T}


@dataclass
class Basis:
    mean: np.ndarray  # (n, 3)
    components: np.ndarray  # (k, 3n), orthonormal rows, x y z interleaved per vertex
    eigenvalues: np.ndarray  # (k,) variances, descending
    explained_variance_ratio: np.ndarray  # (k,)
    total_variance: float
    all_eigenvalues: np.ndarray  # (r,) the whole spectrum (compactness)
    triangles: np.ndarray  # (f, 3) 0-based
    n_meshes: int
    names: list[str] = field(default_factory=list)
    procrustes: str = "similarity"
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    keypoints: np.ndarray | None = None  # vertex indices
    keypoint_triangles: np.ndarray | None = None
    keypoint_bary: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.eigenvalues)

    @property
    def k(self) -> int:
        return int(self.components.shape[0])

    def shape(self, coefficients: np.ndarray) -> np.ndarray:
        c = np.asarray(coefficients, dtype=np.float64)
        return self.mean + (c @ self.components[: c.shape[-1]]).reshape(-1, 3)


def _eigh_descending(G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, U = np.linalg.eigh(G)
    order = np.argsort(w)[::-1]
    return np.clip(w[order], 0.0, None), U[:, order]


def _gram(A: np.ndarray) -> np.ndarray:
    """A A^T (symmetric) with one BLAS syrk call: half the work of A @ A.T and no copy of A."""
    from scipy.linalg.blas import dsyrk

    G = dsyrk(1.0, A, lower=False)  # upper triangle
    return np.triu(G) + np.triu(G, 1).T


def pca_from_centred(A: np.ndarray, variance: float | None = 0.999, components: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCA of the centred rows of A (m, d): (components (k, d), eigenvalues (k,), all eigenvalues,
    the training coefficients (m, k)). ``components`` fixes k; else the smallest k whose cumulative
    explained variance reaches ``variance``."""
    m, d = A.shape
    if m < 2:
        raise InputError("PCA needs at least two meshes")
    if m <= d:
        w, U = _eigh_descending(_gram(A))
    else:  # more meshes than coordinates: the d x d covariance instead
        w, V = _eigh_descending(A.T @ A)
    rank = int(np.sum(w > w[0] * 1e-12)) if w[0] > 0 else 0
    rank = min(rank, m - 1)
    if rank == 0:
        raise InputError("all meshes are identical (after the alignment): no variation to model")
    lam_all = w[:rank] / (m - 1)
    if components is not None:
        if components < 1:
            raise InputError("--components must be at least 1")
        k = min(int(components), rank)
    else:
        cum = np.cumsum(lam_all) / lam_all.sum()
        k = int(min(np.searchsorted(cum, variance - 1e-12) + 1, rank))
    if m <= d:
        sig = np.sqrt(w[:k])
        comps = (U[:, :k].T @ A) / sig[:, None]
        coeffs = U[:, :k] * sig
    else:
        comps = V[:, :k].T.copy()
        coeffs = A @ comps.T
    # a deterministic sign: each component's largest-magnitude coordinate positive
    flip = np.sign(comps[np.arange(k), np.abs(comps).argmax(axis=1)])
    flip[flip == 0] = 1.0
    comps *= flip[:, None]
    coeffs *= flip[None, :]
    return comps, lam_all[:k].copy(), lam_all, coeffs


def build_basis(X: np.ndarray, faces: np.ndarray, variance: float | None = 0.999, components: int | None = None,
                procrustes: str | None = "similarity", names: list[str] | None = None) -> tuple[Basis, np.ndarray]:
    """Procrustes (in place on X) and PCA. Returns the basis and the training coefficients."""
    info: dict = {}
    t0 = time.perf_counter()
    if procrustes:
        with np.errstate(all="ignore"):  # a mesh of zero size gives NaN: said below, in one line
            gpa = generalized_procrustes(X, procrustes)
        if not np.isfinite(X).all():
            bad = int(np.flatnonzero(~np.isfinite(X).reshape(X.shape[0], -1).all(axis=1))[0])
            raise InputError(f"the Procrustes alignment failed for mesh {(names or [bad])[bad]} (are all its "
                             "vertices in one point?); try --no-procrustes")
        info["procrustes_iterations"] = gpa["iterations"]
    info["procrustes_s"] = round(time.perf_counter() - t0, 3)
    m, n, _ = X.shape
    A = X.reshape(m, 3 * n)  # a view: the centring below is in place on X
    mean = A.mean(axis=0)
    A -= mean
    if float(np.abs(A).max()) <= IDENTICAL_TOLERANCE * max(float(np.abs(mean).max()), np.finfo(float).tiny):
        raise InputError("all meshes are identical (after the alignment): no variation to model")
    t1 = time.perf_counter()
    comps, lam, lam_all, coeffs = pca_from_centred(A, variance, components)
    info["pca_s"] = round(time.perf_counter() - t1, 3)
    A += mean  # X back to the aligned meshes
    total = float(lam_all.sum())
    basis = Basis(mean.reshape(n, 3), comps, lam, lam / total, total, lam_all, np.asarray(faces, dtype=np.int64), m,
                  list(names or []), procrustes or "none", info=info)
    return basis, coeffs


@dataclass
class Fit:
    coefficients: np.ndarray  # (k,)
    reconstruction: np.ndarray  # (n, 3) in the input mesh's frame
    per_vertex_error: np.ndarray  # (n,) distance between input and reconstruction, input units
    transform: dict | None  # the Procrustes alignment of the input onto the mean, when used


def fit(basis: Basis, vertices: np.ndarray, reg: float = 0.0, k: int | None = None, align: bool = True,
        iterations: int = 20) -> Fit:
    """Project a mesh of the basis' topology onto the basis (Tikhonov-regularised, see the module).

    With ``align`` (and a Procrustes basis) the mesh's pose is solved with its shape: the similarity
    (or rigid transform) that brings the mesh closest to the span, by Gauss-Newton."""
    x = np.asarray(vertices, dtype=np.float64)
    if x.shape != basis.mean.shape:
        raise InputError(f"the mesh has {x.shape[0]} vertices, the basis {basis.mean.shape[0]}")
    k = basis.k if k is None else min(int(k), basis.k)
    B = basis.components[:k]
    lam = basis.eigenvalues[:k]
    shrink = lam / (lam + reg) if reg > 0 else np.ones(k)

    def project(xa):
        c = (B @ (xa - basis.mean).reshape(-1)) * shrink
        return c, basis.mean + (c @ B).reshape(-1, 3)

    transform = None
    if align and basis.procrustes != "none":
        # pose and shape together (Gauss-Newton on the pose, the coefficients eliminated): the pose
        # minimises the distance of the aligned mesh to the span of the components
        from realy_build.core.camera import rotation_about

        with_scale = basis.procrustes == "similarity"
        s, R, t = _batched_similarity(x[None], basis.mean, with_scale)
        s, R, t = float(s[0]), R[0], t[0]
        for _ in range(iterations):
            xa = s * x @ R.T + t
            d = (xa - basis.mean).reshape(-1)
            cols = [np.cross(np.eye(3)[i], xa).reshape(-1) for i in range(3)]  # rotation about x, y, z
            cols += [np.tile(np.eye(3)[i], len(xa)) for i in range(3)]  # translation
            if with_scale:
                cols.append(xa.reshape(-1))
            J = np.stack(cols, axis=1)
            Jp = J - B.T @ (B @ J)  # the part of each pose direction outside the span
            dp = d - B.T @ (B @ d)
            delta = np.linalg.lstsq(Jp, -dp, rcond=None)[0]
            w, dt = delta[:3], delta[3:6]
            ds = delta[6] if with_scale else 0.0
            ang = float(np.linalg.norm(w))
            Rw = rotation_about(w / ang, ang) if ang > 0 else np.eye(3)
            s, R, t = s * (1 + ds), Rw @ R, (1 + ds) * Rw @ t + dt
            size = 1.0 + float(np.abs(xa).max())
            if max(ang, abs(ds)) < 1e-14 and np.abs(dt).max() < 1e-13 * size:
                break
        c, rec = project(s * x @ R.T + t)
        transform = {"scale": s, "R": R, "t": t}
        rec = ((rec - t) @ R) / s  # back into the input's frame
    else:
        c, rec = project(x)
    return Fit(c, rec, np.linalg.norm(rec - x, axis=1), transform)
