"""Non-rigid ICP with per-vertex affine transforms (Amberg, Romdhani & Vetter, CVPR 2007).

Every source vertex i carries a 4x3 affine X_i; the deformed vertex is ``[v_i, 1] @ X_i``. Each
step minimises

    || alpha (M kron G) X ||^2  +  sum_i w_i^2 ||[v_i,1] X_i - u_i||^2  +  sum_l b_l^2 ||[v_l,1] X_l - p_l||^2

(stiffness over mesh edges M with weighting G = diag(g1, g2, g3, gamma); distance term to the
matched target points u_i with weights w_i; landmark term pulling landmark vertices to their
targets p_l), by solving the normal equations. The schedule is data: a list of
:class:`NicpStage`, each with its stiffness, landmark weight and decay, distance weight and stop
rule, iterated until the change of X falls below the stage's ``epsilon`` (Amberg's inner loop).

Two formulations are offered. ``incremental=True`` rebuilds the vertex matrix from the *current*
deformed vertices at every step, so the stiffness term regularises the step; this is what the
public REALY code does (``utils/NICP.py``). ``incremental=False`` is Amberg's original form:
the vertex matrix stays the undeformed source and X is the total deformation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .geometry import PointQuery, SurfaceQuery, incidence_matrix
from .sparse_solve import ReusingSolver, _Factor


@dataclass(frozen=True)
class NicpStage:
    """One stage of the stiffness schedule."""

    stiffness: float  # alpha
    distance_weight: float = 1.0  # weight of the distance term (0 = landmarks and stiffness only)
    landmark_weight: float = 0.0  # row weight of each landmark
    landmark_decay: float = 0.0  # landmark weight * exp(-decay * steps taken so far in all stages)
    stiffness_diag: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)  # G; the last is gamma
    epsilon: float = 1.0  # stop the stage when ||X - X_prev||_F <= epsilon
    max_steps: int | None = None  # steps at most in this stage (None: until epsilon; nicp's max_steps_cap bounds all)


@dataclass
class NicpResult:
    vertices: np.ndarray
    steps: int
    mean_distance: list[float] = field(default_factory=list)  # per step, before the solve
    n_factorizations: int = 0
    n_cg_iterations: int = 0


class PointTarget:
    """Match each vertex to the nearest point of a fixed point set (what the REALY code does)."""

    def __init__(self, points: np.ndarray):
        self._q = PointQuery(points)

    def match(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i, d = self._q.nearest(x)
        return self._q.points[i], d


class SurfaceTarget:
    """Match each vertex to its closest point on a triangle mesh."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self._q = SurfaceQuery(vertices, faces)

    def match(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cp = self._q.closest(x)
        return cp.points, cp.distances


SINGULAR_REGULARIZATION = 1e-10


def _homogeneous(v: np.ndarray) -> np.ndarray:
    return np.hstack([v, np.ones((v.shape[0], 1))])


def _vertex_matrix_apply(h: np.ndarray, X: np.ndarray) -> np.ndarray:
    """D X for the (n x 4n) vertex matrix D built from homogeneous rows h."""
    return np.einsum("na,nab->nb", h, X.reshape(-1, 4, 3))


def _data_block(h: np.ndarray, c: np.ndarray) -> sp.csr_matrix:
    """D^T diag(c) D: block diagonal with 4x4 blocks c_i h_i h_i^T."""
    n = h.shape[0]
    blocks = c[:, None, None] * h[:, :, None] * h[:, None, :]
    base = 4 * np.arange(n)
    rows = (base[:, None, None] + np.arange(4)[None, :, None]).repeat(4, axis=2)
    cols = (base[:, None, None] + np.arange(4)[None, None, :]).repeat(4, axis=1)
    return sp.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(4 * n, 4 * n))


def _landmark_only_solve(L: sp.csr_matrix, G2: tuple, alpha2: float, landmarks: np.ndarray, c: np.ndarray,
                         h: np.ndarray, rhs_points: np.ndarray) -> np.ndarray | None:
    """Exact solve of a step with no distance term (landmarks and stiffness only), or None.

    Only the m landmark vertices carry data, so the free vertices F obey the stiffness rows
    alone: ``L_FF X_F + L_FL X_L = 0`` for every row of X (G's scale cancels), i.e.
    ``X_F = -Z X_L`` with ``Z = L_FF^-1 L_FL``. What is left is a dense (4m x 4m) system on the
    landmark vertices with the Schur complement (Kron reduction) ``L_LL - L_LF Z``. One
    factorisation of the n_F x n_F Laplacian block replaces the 4n x 4n one. None when L_FF is
    singular (a connected piece without landmarks); the caller then takes the general path.
    """
    import scipy.linalg as sla

    n = L.shape[0]
    lm = np.unique(landmarks)
    free = np.ones(n, dtype=bool)
    free[lm] = False
    fr = np.flatnonzero(free)
    try:
        Z = _Factor(L[fr][:, fr]).solve(L[fr][:, lm].toarray()) if fr.size else np.zeros((0, lm.size))
    except ValueError:
        return None
    schur = L[lm][:, lm].toarray() - L[lm][:, fr] @ Z
    m = lm.size
    hl = h[lm]
    A = alpha2 * np.kron(schur, np.diag(G2))
    blocks = c[lm, None, None] * hl[:, :, None] * hl[:, None, :]
    for a in range(4):
        for b in range(4):
            A[4 * np.arange(m) + a, 4 * np.arange(m) + b] += blocks[:, a, b]
    B = (hl[:, :, None] * rhs_points[lm][:, None, :]).reshape(4 * m, 3)
    try:
        XL = sla.solve(A, B, assume_a="pos").reshape(m, 12)
    except (np.linalg.LinAlgError, sla.LinAlgError):
        return None
    X = np.empty((n, 12))
    X[lm] = XL
    X[fr] = -Z @ XL
    return X.reshape(4 * n, 3)


def nicp(source_vertices: np.ndarray, source_faces: np.ndarray, target, stages: list[NicpStage], *,
         landmark_indices: np.ndarray | None = None, landmark_targets: np.ndarray | None = None,
         reject_factor: float = 2.0, reject_min_distance: float = 1.0, incremental: bool = True,
         correspondence_filter=None, max_steps_cap: int = 200, solver: ReusingSolver | None = None,
         reuse_factorization: bool = True, solve_increment: bool = False) -> NicpResult:
    """Deform ``source`` onto ``target`` (a :class:`PointTarget`, :class:`SurfaceTarget` or any
    object with ``match(points) -> (matched, distances)``).

    Correspondences farther than ``max(reject_factor * mean distance, reject_min_distance)`` are
    dropped (the REALY code's rule); ``correspondence_filter(vertices, matched, distances)`` may
    return a further boolean mask of correspondences to keep. Landmark rows use
    ``landmark_indices`` (source vertex indices) and ``landmark_targets`` (points).
    ``solve_increment`` solves each step for X minus the identity: the iterative solver's relative
    tolerance then bounds the error of the deformation rather than of the positions, which matters
    when the source already lies close to the target (the wrap's pre-warped template: solving for X
    itself, CG stopped at once and whole stages were skipped).
    """
    V0 = np.asarray(source_vertices, dtype=np.float64)
    n = V0.shape[0]
    M = incidence_matrix(np.asarray(source_faces), n)
    L = (M.T @ M).tocsr()
    stiffness_cache: dict[tuple, sp.csr_matrix] = {}
    solver = solver or ReusingSolver(reuse=reuse_factorization)
    if landmark_indices is not None:
        landmark_indices = np.asarray(landmark_indices, dtype=np.int64)
        landmark_targets = np.asarray(landmark_targets, dtype=np.float64).reshape(-1, 3)

    identity = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))
    cur = V0.copy()
    X_prev = np.zeros((4 * n, 3))
    X = np.ones((4 * n, 3))  # as in the REALY code: the first convergence test always passes
    X_guess = None
    count = 0
    result = NicpResult(vertices=cur, steps=0)
    for stage in stages:
        G2 = tuple(float(g) ** 2 for g in stage.stiffness_diag)
        if G2 not in stiffness_cache:
            stiffness_cache[G2] = sp.kron(L, sp.diags(G2)).tocsr()
        S = stiffness_cache[G2]
        step = 0
        while True:
            if np.linalg.norm(X - X_prev) <= stage.epsilon:
                break
            if stage.max_steps is not None and step >= stage.max_steps:
                break
            if step >= max_steps_cap:
                break
            X_prev = X
            matched, dist = target.match(cur)
            result.mean_distance.append(float(dist.mean()))
            threshold = max(float(dist.mean()) * reject_factor, reject_min_distance)
            keep = dist < threshold
            if correspondence_filter is not None:
                keep &= correspondence_filter(cur, matched, dist)
            wd2 = keep.astype(np.float64) * stage.distance_weight ** 2
            rhs_points = matched * wd2[:, None]
            c = wd2.copy()
            if landmark_indices is not None and stage.landmark_weight > 0:
                wl = stage.landmark_weight * np.exp(-stage.landmark_decay * count)
                wl2 = np.zeros(n)
                wl2[landmark_indices] = wl * wl
                lmk = np.zeros((n, 3))
                lmk[landmark_indices] = landmark_targets  # duplicates: the last one wins, as in REALY
                c += wl2
                rhs_points = rhs_points + lmk * wl2[:, None]
            h = _homogeneous(cur if incremental else V0)
            K = (stage.stiffness ** 2) * S + _data_block(h, c)
            rhs = (h[:, :, None] * rhs_points[:, None, :]).reshape(4 * n, 3)
            if X_guess is None:
                X_guess = identity.copy()
            X = None
            if stage.distance_weight == 0 and landmark_indices is not None and reuse_factorization:
                X = _landmark_only_solve(L, G2, stage.stiffness ** 2, landmark_indices, c, h, rhs_points)
            try:
                if X is None and solve_increment:
                    # for the change from the identity: the solver's relative tolerance then
                    # applies to the deformation, not to the (much larger) positions
                    X = identity + solver.solve(K, rhs - K @ identity,
                                                X_guess - identity if reuse_factorization else None)
                elif X is None:
                    X = solver.solve(K, rhs, X_guess if reuse_factorization else None)
            except ValueError:
                # K is singular when a row of X is unconstrained (a planar region, a piece with no
                # correspondence or landmark): a vanishing pull of every X_i towards the identity
                # makes it definite. Only then: even 1e-10 of the diagonal moves the landmark-only
                # first stage of a near-planar landmark set (the mouth) by 0.7 % in the end.
                reg = SINGULAR_REGULARIZATION * float(K.diagonal().mean())
                X = solver.solve(K + reg * sp.eye(4 * n, format="csr"), rhs + reg * identity, None)
            X_guess = X
            cur = _vertex_matrix_apply(h, X)
            step += 1
            count += 1
    result.vertices = cur
    result.steps = count
    result.n_factorizations = solver.n_factorizations
    result.n_cg_iterations = solver.n_cg_iterations
    return result
