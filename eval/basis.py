"""A PCA 3DMM shape basis from same-topology meshes (the HIFI3D++ procedure), and its measures.

REALY's HIFI3D++ is PCA over 1,957 retopologized meshes of 20,481 vertices, keeping 526 components
for 99.9 % cumulative explained variance. Here any folder of meshes in one topology (the S_L that
``realy-build wrap`` writes) gives such a basis:

1. every mesh must have the first mesh's vertex count and faces;
2. generalized Procrustes alignment (similarity or rigid; optional): each mesh is aligned to the
   running mean until the mean stops changing, the mean kept in the frame and size of the plain
   average of the inputs;
3. PCA of the stacked coordinates (x, y, z interleaved per vertex, as HIFI3D's ``mu_shape``): the
   eigen-decomposition of the m x m Gram matrix of the centred data (m meshes << 3n coordinates),
   whose eigenvectors give the principal directions; eigenvalues are variances (divided by m - 1),
   descending; each component's largest-magnitude coordinate is positive (a deterministic sign).

A shape of the model is ``mean + sum_i c_i * components[i]`` with orthonormal components, and
``c_i ~ N(0, eigenvalues[i])`` (``std = sqrt(eigenvalues)``).

Fitting (:func:`fit`) projects a mesh of the same topology with Tikhonov regularisation:
``c = argmin |d - B^T c|^2 + reg * sum_i c_i^2 / eigenvalues_i`` for ``d = x - mean``, i.e.
``c_i = (b_i . d) * eigenvalues_i / (eigenvalues_i + reg)``; ``reg = 0`` is the orthogonal
projection.

The standard measures of a 3DMM (Styner et al. 2003, "Evaluation of 3D correspondence methods
for model building"): compactness (cumulative explained variance against components),
generalisation (mean per-vertex distance of held-out meshes to their reconstruction, k-fold or
leave-one-out, against components), specificity (mean per-vertex distance of random model samples
to their nearest training mesh, against components). Distances are mean per-vertex Euclidean
distances in the meshes' units times ``mm_per_unit``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from realy_build.core.errors import InputError
from realy_build.core.mesh_io import Mesh, atomic_path, read_mesh, staged_outputs, write_obj

MESH_SUFFIXES = (".obj", ".ply")


# ------------------------------------------------------------------------------------- loading

def list_meshes(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("mesh folder not found", folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if not files:
        raise InputError("no meshes (.obj, .ply) in the folder", folder)
    return files


_FIRST: dict = {}


def _init_reader(first_name: str, n: int, faces: np.ndarray) -> None:
    _FIRST.update(name=first_name, n=n, faces=faces)


def _read_checked(path: Path) -> tuple[str, object]:
    """("ok", vertices) or ("error", problem) for one mesh against the first (in a worker)."""
    try:
        mesh = read_mesh(path, path.stem)
    except InputError as exc:
        return "error", exc.line()
    n, faces, name = _FIRST["n"], _FIRST["faces"], _FIRST["name"]
    if mesh.n_vertices != n:
        return "error", f"{path}: {mesh.n_vertices} vertices, but {name} has {n}: not the same topology"
    if mesh.faces.shape != faces.shape or not np.array_equal(mesh.faces, faces):
        if mesh.faces.shape != faces.shape:
            what = f"{mesh.n_faces} faces, {name} has {faces.shape[0]}"
        else:
            k = int(np.flatnonzero((mesh.faces != faces).any(axis=1))[0])
            what = f"face {k} is {mesh.faces[k].tolist()}, in {name} {faces[k].tolist()}"
        return "error", f"{path}: the faces differ from {name}'s ({what}): not the same topology"
    if not np.isfinite(mesh.vertices).all():
        return "error", f"{path}: non-finite vertex coordinates"
    return "ok", mesh.vertices


def load_stack(files: list[Path], progress: bool = False, workers: int | None = None
               ) -> tuple[np.ndarray, Mesh, list[str]]:
    """All meshes as one (m, n, 3) float64 array; the first mesh (faces, UVs) and the names.

    Every mesh must have the first one's vertex count and faces: the first (in file order) that
    does not is a one-line error naming it. OBJ parsing is the cost (~80 ms per 20k-vertex mesh):
    ``workers`` processes read in parallel (default: the CPU count, up to 8; 1 for small sets).
    """
    first = read_mesh(files[0], files[0].stem)
    n = first.n_vertices
    if n == 0 or first.n_faces == 0:
        raise InputError("the mesh is empty", files[0])
    if not np.isfinite(first.vertices).all():
        raise InputError("non-finite vertex coordinates", files[0])
    stack = np.empty((len(files), n, 3), dtype=np.float64)
    stack[0] = first.vertices
    rest = files[1:]
    if workers is None:
        workers = min(os.cpu_count() or 1, 8) if len(rest) >= 16 else 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(files), initial=1, desc="reading meshes", unit="mesh")
    try:
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            pool = ProcessPoolExecutor(workers, initializer=_init_reader, initargs=(files[0].name, n, first.faces))
            results = pool.map(_read_checked, rest, chunksize=8)
        else:
            pool = None
            _init_reader(files[0].name, n, first.faces)
            results = map(_read_checked, rest)
        try:
            for i, (status, value) in enumerate(results, 1):
                if status != "ok":
                    raise InputError(str(value))
                stack[i] = value
                if bar is not None:
                    bar.update()
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
    finally:
        if bar is not None:
            bar.close()
    return stack, first, [p.stem for p in files]


# ---------------------------------------------------------------------------------- Procrustes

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
    for it in range(1, max_iterations + 1):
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


# ------------------------------------------------------------------------------------------ PCA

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
        raise ValueError("PCA needs at least two meshes")
    if m <= d:
        w, U = _eigh_descending(_gram(A))
    else:  # more meshes than coordinates: the d x d covariance instead
        w, V = _eigh_descending(A.T @ A)
    rank = int(np.sum(w > w[0] * 1e-12)) if w[0] > 0 else 0
    rank = min(rank, m - 1)
    if rank == 0:
        raise ValueError("all meshes are identical: no variation to model")
    lam_all = w[:rank] / (m - 1)
    if components is not None:
        if components < 1:
            raise ValueError("--components must be at least 1")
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
        gpa = generalized_procrustes(X, procrustes)
        info["procrustes_iterations"] = gpa["iterations"]
    info["procrustes_s"] = round(time.perf_counter() - t0, 3)
    m, n, _ = X.shape
    A = X.reshape(m, 3 * n)  # a view: the centring below is in place on X
    mean = A.mean(axis=0)
    A -= mean
    t1 = time.perf_counter()
    comps, lam, lam_all, coeffs = pca_from_centred(A, variance, components)
    info["pca_s"] = round(time.perf_counter() - t1, 3)
    A += mean  # X back to the aligned meshes
    total = float(lam_all.sum())
    basis = Basis(mean.reshape(n, 3), comps, lam, lam / total, total, lam_all, np.asarray(faces, dtype=np.int64), m,
                  list(names or []), procrustes or "none", info=info)
    return basis, coeffs


# -------------------------------------------------------------------------------------- fitting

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


# ------------------------------------------------------------------------------------- measures

def _k_grid(kmax: int, points: int = 12) -> list[int]:
    g = np.unique(np.round(np.geomspace(1, max(kmax, 1), points)).astype(int))
    return [int(v) for v in g if 1 <= v <= kmax]


def _mean_vertex_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean per-vertex distance between flat (.., 3n) shapes."""
    return np.linalg.norm((a - b).reshape(*a.shape[:-1], -1, 3), axis=-1).mean(axis=-1)


def generalisation(X: np.ndarray, ks: list[int], folds: int = 5, seed: int = 0) -> dict:
    """Held-out reconstruction error against components: k-fold (leave-one-out when ``folds`` >= m).

    X (m, n, 3) are the Procrustes-aligned meshes; each fold's model is built from the others
    (their own mean) and a held-out mesh is reconstructed by orthogonal projection."""
    m = X.shape[0]
    A_all = X.reshape(m, -1)
    folds = min(folds, m)
    order = np.random.default_rng(seed).permutation(m)
    parts = np.array_split(order, folds)
    errs = {k: [] for k in ks}
    for held in parts:
        train = np.setdiff1d(np.arange(m), held)
        mu = A_all[train].mean(axis=0)
        A = A_all[train] - mu
        kmax = min(max(ks), len(train) - 1)
        comps, _, _, _ = pca_from_centred(A, None, kmax)
        del A
        D = A_all[held] - mu  # (h, d)
        C = D @ comps.T  # (h, kk)
        rec = np.zeros_like(D)
        prev = 0
        for k in ks:
            kk = min(k, comps.shape[0])
            if kk > prev:
                rec += C[:, prev:kk] @ comps[prev:kk]
                prev = kk
            errs[k].extend(_mean_vertex_distance(D, rec).tolist())
    return {"ks": ks, "mean": [float(np.mean(errs[k])) for k in ks], "std": [float(np.std(errs[k])) for k in ks],
            "folds": folds, "scheme": "leave-one-out" if folds == m else f"{folds}-fold"}


def specificity(basis: Basis, X: np.ndarray, coeffs: np.ndarray, ks: list[int], samples: int = 100, seed: int = 0,
                shortlist: int = 5) -> dict:
    """Mean distance of random model samples to their nearest training mesh, against components.

    Samples draw c_i ~ N(0, eigenvalue_i). The nearest training mesh (by mean per-vertex distance)
    is searched among the ``shortlist`` nearest by RMS distance, which the training coefficients
    give without touching the meshes."""
    rng = np.random.default_rng(seed)
    m = X.shape[0]
    A_all = X.reshape(m, -1)
    mu = basis.mean.reshape(-1)
    resid = np.einsum("ij,ij->i", A_all - mu, A_all - mu) - np.einsum("ij,ij->i", coeffs, coeffs)  # |x-mu|^2 - |c|^2
    z = rng.standard_normal((samples, basis.k))
    out_mean, out_std = [], []
    for k in ks:
        c = z[:, :k] * basis.std[:k]  # (s, k)
        # |s - x_j|^2 = |c|^2 + |x_j - mu|^2 - 2 c . c_j  (s - mu lies in the span of the first k components)
        d2 = (c ** 2).sum(1)[:, None] + (np.einsum("ij,ij->i", coeffs, coeffs) + resid)[None, :] - 2 * c @ coeffs[:, :k].T
        near = np.argsort(d2, axis=1)[:, :min(shortlist, m)]
        S = mu + c @ basis.components[:k]
        best = np.array([_mean_vertex_distance(S[i][None], A_all[near[i]]).min() for i in range(samples)])
        out_mean.append(float(best.mean()))
        out_std.append(float(best.std()))
    return {"ks": ks, "mean": out_mean, "std": out_std, "samples": samples}


def measures(basis: Basis, X: np.ndarray, coeffs: np.ndarray, mm_per_unit: float = 1.0, folds: int = 5,
             samples: int = 100, seed: int = 0) -> dict:
    """Compactness, generalisation and specificity (distances in mm via ``mm_per_unit``)."""
    kmax = basis.k
    ks = _k_grid(kmax)
    cum = np.cumsum(basis.all_eigenvalues) / basis.total_variance
    gen = generalisation(X, ks, folds, seed)
    spec = specificity(basis, X, coeffs, ks, samples, seed)
    for d in (gen, spec):
        d["mean_mm"] = [v * mm_per_unit for v in d.pop("mean")]
        d["std_mm"] = [v * mm_per_unit for v in d.pop("std")]
    return {"compactness": {"components": list(range(1, len(cum) + 1)), "cumulative_variance": cum.tolist()},
            "generalisation": gen, "specificity": spec, "mm_per_unit": mm_per_unit}


# --------------------------------------------------------------------------------------- output

def save_npz(basis: Basis, path: Path) -> None:
    arrays = {"mean": basis.mean, "mu_shape": basis.mean.reshape(1, -1), "components": basis.components,
              "eigenvalues": basis.eigenvalues, "std": basis.std,
              "explained_variance_ratio": basis.explained_variance_ratio,
              "all_eigenvalues": basis.all_eigenvalues, "total_variance": np.array(basis.total_variance),
              "triangles": basis.triangles, "n_meshes": np.array(basis.n_meshes),
              "procrustes": np.array(basis.procrustes), "names": np.array(basis.names)}
    for name in ("uv", "face_uv", "keypoints", "keypoint_triangles", "keypoint_bary"):
        v = getattr(basis, name)
        if v is not None:
            arrays[name] = v
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def save_mat(basis: Basis, path: Path) -> None:
    """HIFI3D-style keys: mu_shape 1 x 3n, basis_shape k x 3n, EVs k, tri (1-based), keypoints (1-based)."""
    from scipy.io import savemat

    d = {"mu_shape": basis.mean.reshape(1, -1), "basis_shape": basis.components, "EVs": basis.eigenvalues,
         "tri": basis.triangles + 1, "explained_variance_ratio": basis.explained_variance_ratio}
    if basis.keypoints is not None:
        d["keypoints"] = basis.keypoints + 1
    if basis.uv is not None:
        d["uv"] = basis.uv
    if basis.face_uv is not None:
        d["tri_uv"] = basis.face_uv + 1
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            savemat(fh, d, do_compression=False, oned_as="row")


def load_npz(path: str | Path) -> Basis:
    z = np.load(path, allow_pickle=False)
    get = lambda k: z[k] if k in z.files else None  # noqa: E731
    return Basis(z["mean"], z["components"], z["eigenvalues"], z["explained_variance_ratio"],
                 float(z["total_variance"]), z["all_eigenvalues"], z["triangles"], int(z["n_meshes"]),
                 [str(s) for s in z["names"]], str(z["procrustes"]), get("uv"), get("face_uv"), get("keypoints"),
                 get("keypoint_triangles"), get("keypoint_bary"))


def write_variation_meshes(basis: Basis, folder: Path, k: int = 3, sigmas: float = 3.0) -> list[tuple[str, Path]]:
    """mean.obj and pc{i}_plus3sd.obj / pc{i}_minus3sd.obj for the first k components (with UVs)."""
    folder.mkdir(parents=True, exist_ok=True)
    made = []

    def mesh(v):
        return Mesh(v, basis.triangles, basis.uv, basis.face_uv)

    write_obj(folder / "mean.obj", mesh(basis.mean))
    made.append(("mean", folder / "mean.obj"))
    for i in range(min(k, basis.k)):
        for sign, tag in ((1, "plus"), (-1, "minus")):
            c = np.zeros(i + 1)
            c[i] = sign * sigmas * basis.std[i]
            p = folder / f"pc{i + 1}_{tag}{sigmas:g}sd.obj"
            write_obj(p, mesh(basis.shape(c)))
            made.append((f"PC{i + 1} {'+' if sign > 0 else '-'}{sigmas:g} sd", p))
    return made


def _view_frame(basis: Basis, template_keypoints: np.ndarray | None):
    """A viewing rotation (rows: image right, image up, towards the viewer) for the mean face."""
    if template_keypoints is not None and len(template_keypoints) >= 68:
        try:
            from realy_build.template_masks import face_frame

            return face_frame(template_keypoints).axes
        except InputError:
            pass
    return np.eye(3)


def plot_variations(basis: Basis, meshes: list[tuple[str, Path]], path: Path, keypoint_positions=None,
                    renderer: str = "auto") -> str:
    """A PNG of the mean and the +-3 sd shapes: Cycles renders (the render stage) when bpy is
    importable, otherwise a shaded orthographic projection. Returns which was used."""
    import importlib.util

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = _view_frame(basis, keypoint_positions)
    images, how = [], "projection"
    if renderer != "projection" and importlib.util.find_spec("bpy") is not None:
        try:
            images = _render_cycles(basis, meshes, axes)
            how = "cycles"
        except Exception as exc:  # pragma: no cover - a broken Blender: fall back, say so
            print(f"realy-eval basis: note: rendering with bpy failed ({exc}); using a projection plot")
            images = []
    if not images:
        images = [_project_shaded(read_mesh(p).vertices, basis.triangles, axes) for _, p in meshes]
    n_pc = (len(meshes) - 1) // 2
    rows = max(1, n_pc)
    fig, ax = plt.subplots(rows, 3, figsize=(9, 3 * rows), squeeze=False)
    for r in range(rows):
        trio = [meshes[1 + 2 * r + 1], meshes[0], meshes[1 + 2 * r]] if n_pc else [meshes[0]] * 3
        imgs = [images[1 + 2 * r + 1], images[0], images[1 + 2 * r]] if n_pc else [images[0]] * 3
        for c in range(3):
            ax[r, c].imshow(imgs[c])
            ax[r, c].set_title(trio[c][0], fontsize=9)
            ax[r, c].axis("off")
    fig.suptitle(f"PCA basis: {basis.k} components from {basis.n_meshes} meshes ({how})", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return how


def _project_shaded(v: np.ndarray, f: np.ndarray, axes: np.ndarray, size: int = 300) -> np.ndarray:
    """Orthographic, Lambert-shaded, painter's-algorithm image of a mesh (no Blender needed)."""
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    p = (v - v.mean(0)) @ axes.T
    tri = p[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    light = np.array([0.3, 0.4, 0.87])
    shade = np.clip(n @ (light / np.linalg.norm(light)), 0, 1) * 0.8 + 0.15
    front = n[:, 2] > 0
    order = np.argsort(tri[:, :, 2].mean(1))
    order = order[front[order]]
    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes([0, 0, 1, 1])
    col = np.stack([shade * 0.93, shade * 0.78, shade * 0.70], axis=1)
    ax.add_collection(PolyCollection(tri[order][:, :, :2], facecolors=col[order], edgecolors="none"))
    r = np.abs(p[:, :2]).max() * 1.05
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_facecolor("black")
    fig.patch.set_facecolor("black")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _render_cycles(basis: Basis, meshes: list[tuple[str, Path]], axes: np.ndarray) -> list[np.ndarray]:
    from realy_build.core.camera import intrinsics, look_at
    from realy_build.render import PreviewScene
    from realy_build.render_config import load_config

    size = 320
    cfg = load_config("preview", [f"image.width={size}", f"image.height={size}", "cycles.samples=8",
                                  "cycles.denoise_quality=FAST"])
    images = []
    for _, p in meshes:
        mesh = read_mesh(p)
        v = mesh.vertices
        centre = (v.min(0) + v.max(0)) / 2
        radius = float(np.linalg.norm(v - centre, axis=1).max())
        f = 2.44 * size
        dist = radius * f / (0.45 * size) + radius
        cam = look_at(intrinsics(f, f, (size - 1) / 2, (size - 1) / 2), size, size, centre + axes[2] * dist, centre,
                      axes[1])
        with PreviewScene(mesh, None, cfg, shaded=True, subject=p.stem) as scene:
            images.append(scene.render(cam))
    return images


def plot_measures(meas: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    comp = meas["compactness"]
    ax[0].plot(comp["components"], comp["cumulative_variance"], "-", color="tab:blue")
    ax[0].axhline(0.999, color="grey", lw=0.8, ls="--")
    ax[0].set(xlabel="components", ylabel="cumulative explained variance", title="compactness", xscale="log")
    for a, key, title in ((ax[1], "generalisation", "generalisation (held-out)"),
                          (ax[2], "specificity", "specificity (random samples)")):
        d = meas[key]
        a.errorbar(d["ks"], d["mean_mm"], yerr=d["std_mm"], fmt="o-", ms=3, capsize=2)
        a.set(xlabel="components", ylabel="mean vertex distance (mm)", title=title, xscale="log")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_all(basis: Basis, out: Path, meas: dict | None, k_vis: int = 3, keypoint_positions=None,
              renderer: str = "auto") -> dict:
    """NAME.npz, NAME.mat, NAME_meshes/ (mean, +-3 sd), NAME_variations.png, NAME_report.json and
    NAME_measures.png beside ``out``: written into a hidden staging folder, then moved into place."""
    out = Path(out)
    if out.suffix != ".npz":
        out = out.with_suffix(".npz")
    name = out.stem
    with staged_outputs(out.parent, name) as stage:
        save_npz(basis, stage / f"{name}.npz")
        save_mat(basis, stage / f"{name}.mat")
        meshes = write_variation_meshes(basis, stage / f"{name}_meshes", k_vis)
        how = plot_variations(basis, meshes, stage / f"{name}_variations.png", keypoint_positions, renderer)
        report = {"n_meshes": basis.n_meshes, "n_vertices": int(basis.mean.shape[0]), "components": basis.k,
                  "explained_variance": float(basis.explained_variance_ratio.sum()),
                  "total_variance": basis.total_variance, "procrustes": basis.procrustes,
                  "eigenvalues": basis.eigenvalues.tolist(), "std": basis.std.tolist(),
                  "explained_variance_ratio": basis.explained_variance_ratio.tolist(),
                  "files": {"npz": f"{name}.npz", "mat": f"{name}.mat", "meshes": f"{name}_meshes/",
                            "variations_png": f"{name}_variations.png", "variations_rendered_with": how},
                  "timing_s": basis.info}
        if meas is not None:
            report["measures"] = meas
            plot_measures(meas, stage / f"{name}_measures.png")
            report["files"]["measures_png"] = f"{name}_measures.png"
        (stage / f"{name}_report.json").write_text(json.dumps(report, indent=1))
    return report


__all__ = ["Basis", "Fit", "build_basis", "fit", "generalized_procrustes", "pca_from_centred", "measures",
           "generalisation", "specificity", "load_stack", "list_meshes", "save_npz", "save_mat", "load_npz",
           "write_all"]
