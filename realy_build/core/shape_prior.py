"""A smooth deformation prior on a template, and the fit of the template onto a surface under it.

Why. The wrap's non-rigid ICP pulls every template vertex to its closest scan point: that fixes
the surface but not where along it a vertex lies. Between landmarks the template may slide, and
the landmarks themselves are the detector's (1-1.5 mm off on shaded renders, BENCHMARKS.md
"Keypoints on the scan"). Sliding is what moves the scan's keypoints, and REALY's regional
errors with them. Here the tangential placement is decided by a prior on the whole deformation
instead.

The prior (:class:`DeformationPrior`). The displacement of the template's rest positions is a
Gaussian process with the kernel ``k(x, y) = sum_s a_s**2 exp(-|x - y|**2 / (2 s**2)) I_3``
(length scales ``s`` and amplitudes ``a_s`` in mm, :class:`PriorOptions`), plus an affine map
without prior. It is used in its low-rank form: the kernel's leading eigenfunctions on the face
part, computed by the Nystrom method on a grid sample of it, as in Luthi, Gerig, Jud & Vetter,
"Gaussian Process Morphable Models" (TPAMI 2018), eq. 11-13. A deformation is then
``y(x) = A [x, 1] + sum_j c_j phi_j(x)`` with ``c_j ~ N(0, lambda_j I_3)``.

The fit (:func:`fit_surface`). Maximum a posteriori under that prior, with a point-to-plane data
term: each fitted template point's distance to its closest scan point along the scan's normal
there. Gauss-Newton steps, new closest points each time. Point-to-plane leaves a point free to
slide, so at every step the prior alone decides where along the surface each point lies, for the
whole face at once: a tangential offset of the nose is only possible together with a shape change
that the scan does not show, so it is seen; on the forehead the smooth kernel carries what the
eyes, nose and brow ridge show across it. The residual scale is estimated from the fit (never
below ``noise_mm``), so a scan whose surface the prior cannot follow in detail (a real face)
trusts its geometry less, and the landmarks (if given) more. The posterior covariance of the
coefficients gives every template point a covariance (:meth:`SurfaceFit.point_covariance`): large
where the scan does not show where a point lies (a flat cheek, the rim of the scan).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .geometry import SurfaceQuery, barycentric_weights, vertex_normals

#: rows of the kernel matrices evaluated at once (memory: rows x sample points doubles)
_KERNEL_BLOCK = 2048

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PriorOptions:
    """The kernel: length scales and amplitudes (mm), and how finely it is represented."""

    scales_mm: tuple[float, ...] = (50.0, 25.0, 12.0, 6.0)
    amplitudes_mm: tuple[float, ...] = (1.0, 1.0, 1.0, 0.7)
    nystrom_spacing_mm: float = 5.0  # grid spacing of the sample the eigenfunctions are computed on
    variance_kept: float = 0.999  # the leading eigenfunctions that hold this fraction of the variance ...
    max_rank: int = 600  # ... at most this many

    def check(self) -> PriorOptions:
        from .guard import check_number

        if not self.scales_mm or len(self.scales_mm) != len(self.amplitudes_mm):
            from .errors import UsageError

            raise UsageError("the prior needs one amplitude per length scale")
        for s in (*self.scales_mm, *self.amplitudes_mm, self.nystrom_spacing_mm):
            check_number(s, "a prior length", minimum=0.0, min_open=True)
        check_number(self.variance_kept, "variance_kept", minimum=0.0, maximum=1.0, min_open=True)
        check_number(self.max_rank, "max_rank", minimum=1, integer=True)
        return self


def grid_sample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of one point per occupied cell of a cubic grid of ``spacing`` (the first in
    order), sorted: an even sample of a surface."""
    key = np.floor(np.asarray(points, dtype=np.float64) / spacing).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def gaussian_kernel(x: np.ndarray, y: np.ndarray, scales: tuple[float, ...], amplitudes: tuple[float, ...]
                    ) -> np.ndarray:
    """``sum_s a_s**2 exp(-|x_i - y_j|**2 / (2 s**2))`` for every pair (rows in blocks)."""
    out = np.empty((x.shape[0], y.shape[0]))
    yy = (y * y).sum(axis=1)
    for lo in range(0, x.shape[0], _KERNEL_BLOCK):
        xb = x[lo:lo + _KERNEL_BLOCK]
        d2 = (xb * xb).sum(axis=1)[:, None] + yy[None, :] - 2.0 * xb @ y.T
        np.maximum(d2, 0.0, out=d2)
        block = np.zeros_like(d2)
        for s, a in zip(scales, amplitudes):
            block += a * a * np.exp(d2 * (-0.5 / (s * s)))
        out[lo:lo + _KERNEL_BLOCK] = block
    return out


class DeformationPrior:
    """The low-rank Gaussian-process prior on a template's deformation (module docstring).

    ``rest_vertices`` are the template's (its units), ``support`` the vertices the eigenfunctions
    are computed on (the face part), ``mm_per_unit`` the template's millimetres per unit. Made
    once per template (about 5 s for HIFI3D); :attr:`basis` holds every eigenfunction at every
    vertex, so a fit only reads rows of it."""

    def __init__(self, rest_vertices: np.ndarray, support: np.ndarray, mm_per_unit: float,
                 options: PriorOptions = PriorOptions()):
        self.options = options.check()
        rest_mm = np.asarray(rest_vertices, dtype=np.float64) * float(mm_per_unit)
        support = np.asarray(support, dtype=np.int64)
        self.origin = rest_mm[support].mean(axis=0)
        self.rest_mm = rest_mm - self.origin  # centred: the affine columns are well conditioned
        sample = support[grid_sample(self.rest_mm[support], options.nystrom_spacing_mm)]
        xs = self.rest_mm[sample]
        lam, U = np.linalg.eigh(gaussian_kernel(xs, xs, options.scales_mm, options.amplitudes_mm))
        lam, U = lam[::-1], U[:, ::-1]
        lam = np.maximum(lam, 0.0)
        kept = np.cumsum(lam) / lam.sum()
        rank = int(min(np.searchsorted(kept, options.variance_kept) + 1, options.max_rank, lam.size))
        m = xs.shape[0]
        # Nystrom: phi_j(x) = sqrt(m) / lam_j sum_i k(x, x_i) U_ij, orthonormal on the sample; eigenvalue lam_j / m
        proj = U[:, :rank] * (np.sqrt(m) / lam[:rank])
        self.basis = (gaussian_kernel(self.rest_mm, xs, options.scales_mm, options.amplitudes_mm) @ proj
                      ).astype(np.float32)
        self.variances = lam[:rank] / m
        self.rank = rank
        self.sample_size = m
        self.variance_fraction = float(kept[rank - 1])

    @property
    def n_columns(self) -> int:
        """Columns of a design row: the affine part [x, y, z, 1] and the eigenfunctions."""
        return 4 + self.rank

    def rows(self, vertices: np.ndarray) -> np.ndarray:
        """Design rows (k, 4 + rank) of template vertices."""
        v = np.asarray(vertices, dtype=np.int64)
        return np.hstack([self.rest_mm[v], np.ones((v.size, 1)), self.basis[v].astype(np.float64)])

    def point_rows(self, faces: np.ndarray, triangles: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Design rows of points given by triangle and barycentric weights (k, 3)."""
        corners = np.asarray(faces)[np.asarray(triangles, dtype=np.int64)]  # (k, 3)
        w = np.asarray(weights, dtype=np.float64)
        return np.einsum("kc,kcn->kn", w, self.rows(corners.ravel()).reshape(corners.shape[0], 3, -1))

    def penalty(self) -> np.ndarray:
        """The prior's inverse variances per column (the affine part: none, a vanishing ridge)."""
        return np.concatenate([np.full(4, 1e-12), 1.0 / self.variances])


@dataclass(frozen=True)
class FitOptions:
    sample_spacing_mm: float = 3.0  # the fitted template vertices, one per grid cell of this size
    # ... and this finer one among fit_surface's fine_vertices (the mouth: at 3 mm the lips are too few
    # samples to say where the mouth corners are; BENCHMARKS.md "The demo's table")
    fine_spacing_mm: float = 2.0
    iterations: int = 16  # on a real scan the fit still slides after 8 steps, and for the better (james: 2.1 -> 1.9 mm)
    tolerance_mm: float = 0.01  # stop when the fitted points moved less than this in a step (RMS)
    noise_mm: float = 0.05  # the smallest residual scale (a scanner's noise); the fit estimates its own above it
    reject_distance_mm: float = 5.0  # correspondences farther apart are dropped
    reject_normal_deg: float = 60.0  # ... and those whose normals disagree more
    huber: float = 2.5  # residuals beyond this many residual scales weigh less (Huber)
    landmark_sd_mm: float = 1.5  # the landmarks' error (standard deviation per axis), when landmarks are given
    init_sd_mm: float = 0.1  # how closely the start follows the initial vertices
    refactor_every: int = 1  # steps between factorisations of the normal matrix (between them, the last one)

    def check(self) -> FitOptions:
        from .guard import check_number

        for name in ("sample_spacing_mm", "fine_spacing_mm", "noise_mm", "reject_distance_mm", "huber",
                     "landmark_sd_mm", "init_sd_mm"):
            check_number(getattr(self, name), name, minimum=0.0, min_open=True)
        check_number(self.iterations, "iterations", minimum=1, maximum=1000, integer=True)
        check_number(self.refactor_every, "refactor_every", minimum=1, integer=True)
        check_number(self.tolerance_mm, "tolerance_mm", minimum=0.0)
        check_number(self.reject_normal_deg, "reject_normal_deg", minimum=0.0, maximum=180.0, min_open=True)
        return self


@dataclass
class SurfaceFit:
    """The fitted template (``vertices``, in the target's units) and what the fit learnt."""

    vertices: np.ndarray
    iterations: int
    converged: bool
    residual_mm: float  # mean |point-to-plane residual| of the kept correspondences, last step
    noise_mm: float  # the residual scale the last step used
    correspondences: int
    fitted_points: int
    last_step_mm: float
    _prior: DeformationPrior
    _factor: tuple  # Cholesky factor of the last step's normal matrix (the posterior precision)

    def point_covariance(self, faces: np.ndarray, triangles: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Posterior covariance (k, 3, 3), in mm^2, of template points (triangle, barycentric weights)."""
        rows = self._prior.point_rows(faces, triangles, weights)  # (k, nb)
        nb = rows.shape[1]
        k = rows.shape[0]
        out = np.empty((k, 3, 3))
        for a in range(3):
            e = np.zeros((3 * nb, k))
            e[a * nb:(a + 1) * nb] = rows.T
            s = sla.cho_solve(self._factor, e)  # (3nb, k)
            for b in range(3):
                out[:, a, b] = np.einsum("nk,nk->k", rows.T, s[b * nb:(b + 1) * nb])
        return out


def _interpolated_normals(vertex_normals_: np.ndarray, faces: np.ndarray, points: np.ndarray, vertices: np.ndarray,
                          face_ids: np.ndarray) -> np.ndarray:
    tri = faces[face_ids]
    w = barycentric_weights(points, vertices[tri])
    n = np.einsum("qk,qkd->qd", w, vertex_normals_[tri])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def fit_surface(prior: DeformationPrior, faces: np.ndarray, init_vertices: np.ndarray, fit_vertices: np.ndarray,
                target: SurfaceQuery, target_normals: np.ndarray, target_boundary_faces: np.ndarray,
                mm_per_unit: float, options: FitOptions = FitOptions(), *, landmark_rows: np.ndarray | None = None,
                landmark_targets: np.ndarray | None = None, flip_normals: bool = False,
                fine_vertices: np.ndarray | None = None) -> SurfaceFit:
    """Fit the template (``faces``, the prior's vertices) onto ``target`` under ``prior``.

    Positions (``init_vertices``, the target, ``landmark_targets``) are in one frame whose unit is
    ``mm_per_unit`` millimetres. ``fit_vertices`` are the template vertices with a data term (the
    facial region; one per grid cell of ``options.sample_spacing_mm`` is used, and of
    ``options.fine_spacing_mm`` among those also in ``fine_vertices``). ``target_normals``
    are the target's vertex normals, ``target_boundary_faces`` its triangles on a hole or its rim
    (a closest point there is no correspondence). ``landmark_rows`` (design rows of template
    points, :meth:`DeformationPrior.point_rows`) with their ``landmark_targets`` add a landmark
    term of ``options.landmark_sd_mm``."""
    options = options.check()
    mm = float(mm_per_unit)
    faces = np.asarray(faces, dtype=np.int64)
    fit_vertices = np.asarray(fit_vertices, dtype=np.int64)
    is_fine = np.zeros(prior.rest_mm.shape[0], dtype=bool)
    if fine_vertices is not None:
        is_fine[np.asarray(fine_vertices, dtype=np.int64)] = True
    coarse, fine = fit_vertices[~is_fine[fit_vertices]], fit_vertices[is_fine[fit_vertices]]
    fit_vertices = np.sort(np.concatenate([coarse[grid_sample(prior.rest_mm[coarse], options.sample_spacing_mm)],
                                           fine[grid_sample(prior.rest_mm[fine], options.fine_spacing_mm)]]))
    B = prior.rows(fit_vertices)  # (m, nb)
    all_rows = prior.rows(np.arange(prior.rest_mm.shape[0]))
    nb = B.shape[1]
    penalty = prior.penalty()
    R = np.tile(penalty, 3)
    # the start: the coefficients closest to the initial vertices (point to point, under the prior)
    init_mm = np.asarray(init_vertices, dtype=np.float64) * mm
    A0 = B.T @ B + np.diag(penalty * options.init_sd_mm ** 2)
    coef = sla.cho_solve(sla.cho_factor(A0), B.T @ init_mm[fit_vertices])  # (nb, 3)
    cos_max = np.cos(np.radians(options.reject_normal_deg))
    sign = -1.0 if flip_normals else 1.0
    lm_gram = None
    if landmark_rows is not None and len(landmark_rows):
        lw = 1.0 / options.landmark_sd_mm ** 2
        lm_gram = lw * landmark_rows.T @ landmark_rows
        lm_targets_mm = np.asarray(landmark_targets, dtype=np.float64) * mm
    factor = None
    step_mm, converged, it = np.inf, False, 0
    residual, scale, n_kept = float("nan"), options.noise_mm, 0
    for it in range(1, options.iterations + 1):
        Y_all = all_rows @ coef
        Y = Y_all[fit_vertices]
        cp = target.closest(Y / mm)
        q = cp.points * mm
        n = sign * _interpolated_normals(target_normals, target.faces, cp.points, target.vertices, cp.faces)
        own = vertex_normals(Y_all, faces)[fit_vertices]
        keep = (cp.distances * mm < options.reject_distance_mm) & ~target_boundary_faces[cp.faces]
        keep &= np.einsum("ij,ij->i", own, n) > cos_max
        r = np.einsum("ij,ij->i", n, q - Y)
        n_kept = int(keep.sum())
        if n_kept < 3 * 4:
            break
        scale = max(options.noise_mm, 1.4826 * float(np.median(np.abs(r[keep]))))
        a = np.abs(r) / (options.huber * scale)
        w = np.where(keep, np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-300)), 0.0) / scale ** 2
        residual = float(np.abs(r[keep]).mean())
        sw = np.sqrt(w)
        G = ((sw[:, None] * n)[:, :, None] * B[:, None, :]).reshape(B.shape[0], 3 * nb)
        g = G.T @ (sw * r)
        if lm_gram is not None:
            res_l = lm_targets_mm - landmark_rows @ coef
            for c in range(3):
                g[c * nb:(c + 1) * nb] += lw * landmark_rows.T @ res_l[:, c]
        if factor is None or (it - 1) % options.refactor_every == 0:
            # the Gauss-Newton matrix changes slowly (normals, weights): between factorisations
            # the last one is used, with the exact gradient; the fixed point is the same. It is
            # summed in single precision (twice as fast; a step is only the next iterate's start)
            G32 = G.astype(np.float32)
            H = (G32.T @ G32).astype(np.float64)
            if lm_gram is not None:
                for c in range(3):
                    H[c * nb:(c + 1) * nb, c * nb:(c + 1) * nb] += lm_gram
            H[np.diag_indices_from(H)] += R
            factor = sla.cho_factor(H)
        delta = sla.cho_solve(factor, g - R * coef.T.ravel()).reshape(3, nb).T
        coef = coef + delta
        step_mm = float(np.sqrt(np.mean(np.sum((B @ delta) ** 2, axis=1))))
        if log.isEnabledFor(logging.DEBUG):
            moved = np.linalg.norm(B @ delta, axis=1)
            log.debug("shape-prior fit step %d: %.4f mm RMS (median %.4f, p95 %.4f), residual %.4f mm, scale %.4f "
                      "mm, %d correspondences", it, step_mm, float(np.median(moved)), float(np.quantile(moved, 0.95)),
                      residual, scale, n_kept)
        if step_mm < options.tolerance_mm:
            converged = True
            break
    if factor is None:
        from .errors import InputError

        raise InputError(f"the shape-prior fit found only {n_kept} correspondences on the scan: is the template "
                         "near the scan?")
    return SurfaceFit((all_rows @ coef) / mm, it, converged, residual, scale, n_kept, int(fit_vertices.size), step_mm,
                      prior, factor)
