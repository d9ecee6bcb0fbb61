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


class _FixedPattern:
    """The NICP normal matrix ``stiffness**2 * kron(L, diag(G2)) + D^T diag(c) D`` assembled on one
    fixed pattern (every 4x4 diagonal block full, the Laplacian's pattern elsewhere), so that every
    step gives the solver the same pattern (its symbolic analysis is kept) and no sparse sum or
    Kronecker product is formed per step. Values as scipy's ``stiffness**2 * S + _data_block(h, c)``."""

    def __init__(self, L: sp.csr_matrix):
        L = L.tocoo()
        n = L.shape[0]
        # every row with its diagonal stored (an isolated vertex has none in M^T M); COO -> CSR keeps it
        idx = np.arange(n)
        L = sp.csr_matrix((np.r_[L.data, np.zeros(n)], (np.r_[L.row, idx], np.r_[L.col, idx])), shape=(n, n))
        L.sum_duplicates()
        L.sort_indices()
        lrow = np.repeat(np.arange(n), np.diff(L.indptr))
        lcol = L.indices
        # row 4i+a: the off-diagonal entries (4j+a) of L's row i, then the full block 4i..4i+3, in
        # column order; L's entries left of the diagonal come first
        per_row = np.diff(L.indptr) - 1 + 4  # L's off-diagonal entries of the row + the 4x4 block's row
        counts = np.repeat(per_row, 4)
        indptr = np.zeros(4 * n + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        n_left = np.zeros(n, dtype=np.int64)  # off-diagonal entries left of the diagonal, per row of L
        np.add.at(n_left, lrow[lcol < lrow], 1)
        off = lcol != lrow
        orow, ocol = lrow[off], lcol[off]
        n_off = np.diff(L.indptr) - 1  # off-diagonal entries per row of L (every row has its diagonal)
        rank = np.arange(orow.size) - np.repeat(np.cumsum(n_off) - n_off, n_off)  # index within its row
        shift = np.where(ocol > orow, 4, 0)  # entries right of the diagonal come after the block
        a = np.arange(4)
        # positions of L's off-diagonal entry (i, j) in row 4i+a
        self._off_pos = (indptr[4 * orow[:, None] + a] + rank[:, None] + shift[:, None])  # (m, 4)
        self._off_val = L.data[off]
        diag = L.diagonal()
        self._diag_val = diag
        blk = indptr[4 * np.arange(n)[:, None] + a] + n_left[:, None]  # (n, 4): start of the block in row 4i+a
        blk_pos = blk[:, :, None] + a[None, None, :]  # (n, 4, 4)
        indices = np.empty(indptr[-1], dtype=np.int32)
        indices[self._off_pos] = 4 * ocol[:, None] + a
        indices[blk_pos] = (4 * np.arange(n))[:, None, None] + a[None, None, :]
        self.indptr, self.indices = indptr.astype(np.int32), indices
        self.shape = (4 * n, 4 * n)
        self._blk_flat = blk_pos.ravel()
        self._diag_idx = (np.arange(n)[:, None] * 16 + a * 5).ravel()  # (i, a, a) in the flat blocks
        self._stiff: tuple | None = None  # (key, values with the off-diagonal stiffness, block diagonals)

    def matrix(self, stiffness2: float, G2: tuple, h: np.ndarray, c: np.ndarray) -> sp.csr_matrix:
        key = (float(stiffness2), tuple(G2))
        if self._stiff is None or self._stiff[0] != key:  # the stiffness part changes once a stage
            g = np.asarray(G2, dtype=np.float64)
            base = np.zeros(self.indices.size)
            base[self._off_pos] = stiffness2 * (self._off_val[:, None] * g)
            self._stiff = (key, base, (stiffness2 * (self._diag_val[:, None] * g)).ravel())
        _, base, diag = self._stiff
        data = base.copy()
        blocks = (c[:, None, None] * h[:, :, None] * h[:, None, :]).ravel()
        blocks[self._diag_idx] += diag
        data[self._blk_flat] = blocks
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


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
        LFF = L[fr][:, fr]
        Z = _Factor(LFF).solve_checked(LFF, L[fr][:, lm].toarray(), 1e-8) if fr.size else np.zeros((0, lm.size))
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
    solver = solver or ReusingSolver(reuse=reuse_factorization, block=4)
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
    pattern = None
    for k_stage, stage in enumerate(stages):
        G2 = tuple(float(g) ** 2 for g in stage.stiffness_diag)
        if k_stage and reuse_factorization and hasattr(solver, "mark_stale"):
            solver.mark_stale()  # a new stiffness: the last factor would cost more CG iterations than a new one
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
            if pattern is None:
                pattern = _FixedPattern(L)
            K = pattern.matrix(stage.stiffness ** 2, G2, h, c)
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
