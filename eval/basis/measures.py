"""The standard measures of a 3DMM: compactness, generalisation and specificity (Styner et al. 2003)."""

from __future__ import annotations

import logging

import numpy as np

from .model import Basis, pca_from_centred

log = logging.getLogger(__name__)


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
        d2 = ((c ** 2).sum(1)[:, None] + (np.einsum("ij,ij->i", coeffs, coeffs) + resid)[None, :]
              - 2 * c @ coeffs[:, :k].T)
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
