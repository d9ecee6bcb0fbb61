"""Sparse symmetric positive-definite solves for the non-rigid ICP normal equations.

Library choice (benchmarks/core_choices.py; BENCHMARKS.md "Core library choices"): on a
122,500-unknown NICP system (a 30,625-vertex region, 1.2 M non-zeros) ``cholespy`` (CHOLMOD inside
a pip wheel) factorises in 3.5 s and solves with the factor in 0.050 s; SuperLU takes 3.1 s and
0.105 s, ``spsolve`` 6.4 s, ``qdldl`` 7.1 s; scikit-sparse's CHOLMOD needs Debian's SuiteSparse.
The solver below reuses a factor for many solves, so cholespy's fast solves decide it.

NICP solves a sequence of systems that change little from one step to the next. The
:class:`ReusingSolver` keeps the last factorisation and uses it as the preconditioner of a
conjugate-gradient solve warm-started from the previous solution; only when CG does not reach
the tolerance within a few iterations is the matrix factorised again. Results agree with a fresh
direct solve to the CG tolerance (relative residual 1e-6 by default: on a 78k-vertex subject the
REALY errors moved by at most 4e-6 relative against 1e-10, while the run took 15-30 % less). The
solver also refactorises after a CG solve that needed more than ``refactor_after`` iterations, so
the preconditioner follows the matrix as it drifts. Every decision depends on the numbers only,
never on timings, so results are identical from run to run.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

try:
    from cholespy import CholeskySolverD, MatrixType
except ImportError:  # pragma: no cover
    CholeskySolverD = None


class _Factor:
    def __init__(self, K: sp.spmatrix):
        n = K.shape[0]
        if CholeskySolverD is not None:
            coo = sp.coo_matrix(K)
            self._chol = CholeskySolverD(n, coo.row.astype(np.int32), coo.col.astype(np.int32),
                                         coo.data.astype(np.float64), MatrixType.COO)
            self._lu = None
        else:  # pragma: no cover - fallback when cholespy is unavailable
            import scipy.sparse.linalg as sla

            self._chol = None
            self._lu = sla.splu(sp.csc_matrix(K), permc_spec="MMD_AT_PLUS_A")

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        if self._chol is not None:
            x = np.zeros_like(b)
            self._chol.solve(b, x)
            return x
        return self._lu.solve(b)  # pragma: no cover


def solve_spd(K: sp.spmatrix, rhs: np.ndarray) -> np.ndarray:
    """Solve ``K x = rhs`` directly (K symmetric positive definite)."""
    return _Factor(K).solve(rhs)


class ReusingSolver:
    """Solve a sequence of nearby SPD systems, reusing a factorisation as CG preconditioner."""

    def __init__(self, rtol: float = 1e-6, max_cg: int = 60, refactor_after: int = 12, reuse: bool = True):
        self.rtol = rtol
        self.max_cg = max_cg
        self.refactor_after = refactor_after
        self.reuse = reuse
        self._factor: _Factor | None = None
        self._stale = False
        self.n_factorizations = 0
        self.n_cg_iterations = 0

    def _refactor(self, K):
        self._factor = _Factor(K)
        self._stale = False
        self.n_factorizations += 1

    def solve(self, K: sp.spmatrix, rhs: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        K = sp.csr_matrix(K)
        rhs = np.asarray(rhs, dtype=np.float64)
        if not self.reuse or self._factor is None or self._stale or x0 is None or x0.shape != rhs.shape:
            self._refactor(K)
            return self._factor.solve(rhs)
        before = self.n_cg_iterations
        x = self._block_pcg(K, rhs, np.array(x0, dtype=np.float64))
        if self.n_cg_iterations - before > self.refactor_after:
            self._stale = True
        if x is None:
            self._refactor(K)
            return self._factor.solve(rhs)
        return x

    def _block_pcg(self, K, b, x):
        """Preconditioned CG on every column at once; None if not converged in ``max_cg`` steps."""
        bnorm = np.linalg.norm(b, axis=0)
        bnorm[bnorm == 0] = 1.0
        r = b - K @ x
        if (np.linalg.norm(r, axis=0) <= self.rtol * bnorm).all():
            return x
        z = self._factor.solve(r)
        p = z.copy()
        rz = np.einsum("ij,ij->j", r, z)
        for _ in range(1, self.max_cg + 1):
            Kp = K @ p
            pKp = np.einsum("ij,ij->j", p, Kp)
            pKp[pKp == 0] = 1.0
            alpha = rz / pKp
            x += p * alpha
            r -= Kp * alpha
            self.n_cg_iterations += 1
            if (np.linalg.norm(r, axis=0) <= self.rtol * bnorm).all():
                return x
            z = self._factor.solve(r)
            rz_new = np.einsum("ij,ij->j", r, z)
            beta = rz_new / np.where(rz == 0, 1.0, rz)
            rz = rz_new
            p = z + p * beta
        return None


class SpsolveSolver:
    """The straightforward baseline: ``scipy.sparse.linalg.spsolve`` on every system, no reuse."""

    def __init__(self):
        self.n_factorizations = 0
        self.n_cg_iterations = 0

    def solve(self, K: sp.spmatrix, rhs: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        import scipy.sparse.linalg as sla

        self.n_factorizations += 1
        return np.asarray(sla.spsolve(sp.csc_matrix(K), rhs)).reshape(rhs.shape)
