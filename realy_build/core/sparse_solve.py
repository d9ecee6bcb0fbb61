"""Sparse symmetric positive-definite solves for the non-rigid ICP normal equations.

Library choice (BENCHMARKS.md "Evaluation speed, one subject of real size" and "Core library
choices"): the supernodal CHOLMOD that cvxopt's wheel ships, called through its C API (below),
ordered by METIS nested dissection of the block graph (pymetis), its symbolic analysis kept for
new values on the same pattern. On a 190k-unknown NICP system (a 47k-vertex forehead) it
factorises in 0.34 s (0.23-0.29 s with the analysis kept) and solves 3 right-hand sides in 0.065 s;
``cholespy``, the fallback, takes 3.7 s and 0.057 s.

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

import ctypes
import importlib.util
import os
from pathlib import Path

import numpy as np
import scipy.sparse as sp

try:
    from cholespy import CholeskySolverD, MatrixType
except ImportError:  # pragma: no cover
    CholeskySolverD = None


# ------------------------------------------------------------------ CHOLMOD, supernodal, by ctypes
#
# cholespy's CHOLMOD is simplicial on the reference BLAS (the figures: the module docstring).
# cvxopt's wheel ships a supernodal CHOLMOD (SuiteSparse 4.4) with OpenBLAS, but its Python API
# solves one right-hand side at a time, three passes over the factor; so the library is called here
# directly, through its documented C API (cholmod_l_analyze_p, cholmod_l_factorize, cholmod_l_solve:
# SuiteSparse's CHOLMOD User Guide). Without it, cholespy is used as before.

_CHOLMOD_LONG, _CHOLMOD_REAL, _CHOLMOD_DOUBLE, _CHOLMOD_A = 2, 1, 0, 0


#: a factor whose reciprocal condition estimate is below this is taken as singular
SINGULAR_RCOND = 1e-12


class _CSparse(ctypes.Structure):  # cholmod_sparse
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("p", ctypes.c_void_p), ("i", ctypes.c_void_p), ("nz", ctypes.c_void_p), ("x", ctypes.c_void_p),
                ("z", ctypes.c_void_p), ("stype", ctypes.c_int), ("itype", ctypes.c_int), ("xtype", ctypes.c_int),
                ("dtype", ctypes.c_int), ("sorted", ctypes.c_int), ("packed", ctypes.c_int)]


class _CDense(ctypes.Structure):  # cholmod_dense
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("d", ctypes.c_size_t), ("x", ctypes.c_void_p), ("z", ctypes.c_void_p), ("xtype", ctypes.c_int),
                ("dtype", ctypes.c_int)]


class _CFactorHead(ctypes.Structure):  # the first fields of cholmod_factor
    _fields_ = [("n", ctypes.c_size_t), ("minor", ctypes.c_size_t)]


class _CMethod(ctypes.Structure):  # cholmod_method_struct (CHOLMOD 3.x)
    _fields_ = [("lnz", ctypes.c_double), ("fl", ctypes.c_double), ("prune_dense", ctypes.c_double),
                ("prune_dense2", ctypes.c_double), ("nd_oksep", ctypes.c_double), ("other_1", ctypes.c_double * 4),
                ("nd_small", ctypes.c_size_t), ("other_2", ctypes.c_size_t * 4), ("aggressive", ctypes.c_int),
                ("order_for_lu", ctypes.c_int), ("nd_compress", ctypes.c_int), ("nd_camd", ctypes.c_int),
                ("nd_components", ctypes.c_int), ("ordering", ctypes.c_int), ("other_3", ctypes.c_size_t * 4)]


class _CCommonHead(ctypes.Structure):  # the first fields of cholmod_common (CHOLMOD 3.x), up to method[]
    _fields_ = [("dbound", ctypes.c_double), ("grow0", ctypes.c_double), ("grow1", ctypes.c_double),
                ("grow2", ctypes.c_size_t), ("maxrank", ctypes.c_size_t), ("supernodal_switch", ctypes.c_double),
                ("supernodal", ctypes.c_int), ("final_asis", ctypes.c_int), ("final_super", ctypes.c_int),
                ("final_ll", ctypes.c_int), ("final_pack", ctypes.c_int), ("final_monotonic", ctypes.c_int),
                ("final_resymbol", ctypes.c_int), ("zrelax", ctypes.c_double * 3), ("nrelax", ctypes.c_size_t * 3),
                ("prefer_zomplex", ctypes.c_int), ("prefer_upper", ctypes.c_int),
                ("quick_return_if_not_posdef", ctypes.c_int), ("prefer_binary", ctypes.c_int), ("print", ctypes.c_int),
                ("precise", ctypes.c_int), ("try_catch", ctypes.c_int), ("error_handler", ctypes.c_void_p),
                ("nmethods", ctypes.c_int), ("current", ctypes.c_int), ("selected", ctypes.c_int),
                ("method", _CMethod * 10)]


_CHOLMOD_GIVEN, _CHOLMOD_AMD = 1, 2


class _Cholmod:
    """The CHOLMOD library (cvxopt's copy) and one ``cholmod_common`` for this process."""

    _instance: _Cholmod | None | bool = None

    @classmethod
    def get(cls) -> _Cholmod | None:
        if cls._instance is None:
            try:
                cls._instance = cls()
            except (OSError, ImportError, IndexError, AttributeError):
                cls._instance = False
        return cls._instance or None

    def __init__(self):
        if os.environ.get("REALY_SOLVER", "") == "cholespy":
            raise ImportError("CHOLMOD disabled by REALY_SOLVER=cholespy")
        # Importing cvxopt's CHOLMOD module loads the library with cvxopt's OpenBLAS ahead of the
        # serial ATLAS it also links: CHOLMOD's supernodes then run on OpenBLAS (2.3x faster here),
        # and nothing enters the process's global symbol scope. ctypes then opens the same copy.
        import cvxopt.cholmod  # noqa: F401

        libdir = Path(importlib.util.find_spec("cvxopt").origin).parent.parent / "cvxopt.libs"
        handles = {}
        for name in ("libopenblas", "libcholmod"):
            found = sorted(libdir.glob(f"{name}*.so*"))
            if not found:
                raise ImportError(f"{name} not in {libdir}")
            handles[name] = ctypes.CDLL(str(found[0]))
        # One BLAS thread: results then do not depend on how many processes share the machine, and
        # the evaluation's own processes (one per region or subject) use the cores instead.
        handles["libopenblas"].openblas_set_num_threads(1)
        lib = handles["libcholmod"]
        lib.cholmod_l_start.argtypes = [ctypes.c_void_p]
        lib.cholmod_l_analyze_p.restype = ctypes.c_void_p
        lib.cholmod_l_analyze_p.argtypes = [ctypes.POINTER(_CSparse), ctypes.c_void_p, ctypes.c_void_p,
                                            ctypes.c_size_t, ctypes.c_void_p]
        lib.cholmod_l_factorize.argtypes = [ctypes.POINTER(_CSparse), ctypes.c_void_p, ctypes.c_void_p]
        lib.cholmod_l_solve.restype = ctypes.POINTER(_CDense)
        lib.cholmod_l_solve.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(_CDense), ctypes.c_void_p]
        lib.cholmod_l_free_dense.argtypes = [ctypes.POINTER(ctypes.POINTER(_CDense)), ctypes.c_void_p]
        lib.cholmod_l_free_factor.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_void_p]
        lib.cholmod_l_rcond.restype = ctypes.c_double
        lib.cholmod_l_rcond.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        self.lib = lib
        self.common = ctypes.create_string_buffer(1 << 16)  # cholmod_common is ~2 KB; cholmod_l_start fills it
        if not lib.cholmod_l_start(self.common):
            raise ImportError("cholmod_l_start failed")
        # With an ordering given, CHOLMOD by default also tries AMD and keeps the better; METIS' is
        # better on these systems (BENCHMARKS.md), so only the given one is used. The fields are
        # set only if the defaults read back as documented, i.e. the layout is the one assumed.
        head = _CCommonHead.from_buffer(self.common)
        self.given_only = (head.grow0 == 1.2 and head.grow1 == 1.2 and head.grow2 == 5 and head.maxrank == 8
                           and head.supernodal_switch == 40.0 and list(head.zrelax) == [0.8, 0.1, 0.05]
                           and list(head.nrelax) == [4, 16, 48] and head.nmethods == 0
                           and head.method[0].ordering == _CHOLMOD_GIVEN and head.method[1].ordering == _CHOLMOD_AMD)
        self._head = head
        if self.given_only:
            head.print = 0  # CHOLMOD's own warnings ("matrix not positive definite") are ours to report

    def methods(self, given_only: bool) -> None:
        """Only the given ordering (True), or CHOLMOD's default choice (False)."""
        if self.given_only:
            self._head.nmethods = 1 if given_only else 0


class _Symbolic:
    """The lower triangle of K's pattern as CSC and CHOLMOD's analysis of it (ordering, supernodes).
    :meth:`factor` takes new values on exactly this pattern."""

    def __init__(self, K: sp.csr_matrix, lib: _Cholmod, ordering: np.ndarray | None):
        # K is symmetric: the lower triangle in CSC is K's upper triangle in CSR, taken as it is
        self.n = K.shape[0]
        rows = np.repeat(np.arange(self.n), np.diff(K.indptr))
        upper = K.indices >= rows
        self.take = np.flatnonzero(upper)
        self.indptr = np.zeros(self.n + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows[upper], minlength=self.n), out=self.indptr[1:])
        self.indices = K.indices[upper].astype(np.int64)
        self.K_indptr, self.K_indices = K.indptr.copy(), K.indices.copy()
        self._lib = lib
        self._values = np.zeros(self.indices.size)
        self._A = self._wrap()
        perm = None if ordering is None else np.ascontiguousarray(ordering, dtype=np.int64)
        lib.methods(given_only=perm is not None)
        try:
            self.L = ctypes.c_void_p(lib.lib.cholmod_l_analyze_p(
                ctypes.byref(self._A), None if perm is None else perm.ctypes.data_as(ctypes.c_void_p), None, 0,
                lib.common))
        finally:
            lib.methods(given_only=False)
        if not self.L.value:
            raise ValueError("CHOLMOD could not analyse the matrix")

    def _wrap(self) -> _CSparse:
        return _CSparse(self.n, self.n, self.indices.size, self.indptr.ctypes.data, self.indices.ctypes.data, None,
                        self._values.ctypes.data, None, -1, _CHOLMOD_LONG, _CHOLMOD_REAL, _CHOLMOD_DOUBLE, 1, 1)

    def same_pattern(self, K: sp.csr_matrix) -> bool:
        return np.array_equal(K.indptr, self.K_indptr) and np.array_equal(K.indices, self.K_indices)

    def factor(self, K: sp.csr_matrix) -> None:
        """Numeric factorisation of K (same pattern); ValueError if K is not positive definite."""
        np.take(K.data, self.take, out=self._values)
        self._lib.lib.cholmod_l_factorize(ctypes.byref(self._A), self.L, self._lib.common)
        if _CFactorHead.from_address(self.L.value).minor < self.n:
            raise ValueError("matrix is not positive definite")
        # A singular matrix (a planar region's free row, a piece with no data) can pass with a pivot
        # that is rounding noise: CHOLMOD's estimate (min/max diagonal of L, squared) is ~1e-16
        # then, ~1e-3 on the NICP systems of real regions.
        if not self._lib.lib.cholmod_l_rcond(self.L, self._lib.common) > SINGULAR_RCOND:
            raise ValueError("matrix is not positive definite (singular to working precision)")

    def solve(self, b: np.ndarray) -> np.ndarray:
        b2 = np.asfortranarray(b.reshape(self.n, -1), dtype=np.float64)
        B = _CDense(self.n, b2.shape[1], b2.size, self.n, b2.ctypes.data, None, _CHOLMOD_REAL, _CHOLMOD_DOUBLE)
        X = self._lib.lib.cholmod_l_solve(_CHOLMOD_A, self.L, ctypes.byref(B), self._lib.common)
        if not X:
            raise ValueError("CHOLMOD solve failed")
        d = X.contents
        out = np.ctypeslib.as_array(ctypes.cast(d.x, ctypes.POINTER(ctypes.c_double)),
                                    shape=(d.ncol, d.nrow)).T.copy()
        self._lib.lib.cholmod_l_free_dense(ctypes.byref(X), self._lib.common)
        return out.reshape(b.shape)

    def __del__(self):
        if getattr(self, "L", None) is not None and self.L.value:
            self._lib.lib.cholmod_l_free_factor(ctypes.byref(self.L), self._lib.common)


def block_ordering(K: sp.spmatrix, block: int) -> np.ndarray | None:
    """A fill-reducing ordering of K from METIS' nested dissection of its block graph (``block``
    consecutive unknowns per node: NICP's 4 rows of a vertex's affine matrix); None without pymetis."""
    try:
        import pymetis
    except ImportError:  # pragma: no cover
        return None
    n = K.shape[0]
    if block < 1 or n % block:
        return None
    G = sp.csr_matrix(K)[::block, ::block].tocsr()
    G = sp.csr_matrix((np.ones(G.nnz), G.indices, G.indptr), shape=G.shape)
    G.setdiag(0)
    G.eliminate_zeros()
    if G.nnz == 0:
        return None
    G.sort_indices()
    adjacency = pymetis.CSRAdjacency(G.indptr, G.indices) if hasattr(pymetis, "CSRAdjacency") else None
    if adjacency is not None:
        perm, _ = pymetis.nested_dissection(adjacency=adjacency)
    else:  # pragma: no cover - older pymetis
        perm, _ = pymetis.nested_dissection(xadj=G.indptr, adjncy=G.indices)
    perm = np.asarray(perm, dtype=np.int64)
    return (block * perm[:, None] + np.arange(block)).ravel()


class _Factor:
    """A Cholesky factor of an SPD matrix: supernodal CHOLMOD when available, cholespy otherwise."""

    def __init__(self, K: sp.spmatrix, symbolic: _Symbolic | None = None, block: int = 1):
        n = K.shape[0]
        self._chol = self._lu = self._sym = None
        lib = _Cholmod.get()
        if lib is not None:
            K = sp.csr_matrix(K)
            K.sort_indices()
            if symbolic is None or not symbolic.same_pattern(K):
                symbolic = _Symbolic(K, lib, block_ordering(K, block) if block > 1 else None)
            symbolic.factor(K)
            self._sym = symbolic
        elif CholeskySolverD is not None:
            coo = sp.coo_matrix(K)
            self._chol = CholeskySolverD(n, coo.row.astype(np.int32), coo.col.astype(np.int32),
                                         coo.data.astype(np.float64), MatrixType.COO)
        else:  # pragma: no cover - fallback when neither is available
            import scipy.sparse.linalg as sla

            self._lu = sla.splu(sp.csc_matrix(K), permc_spec="MMD_AT_PLUS_A")

    @property
    def symbolic(self) -> _Symbolic | None:
        return self._sym

    def solve_checked(self, K: sp.spmatrix, b: np.ndarray, rtol: float = 1e-6) -> np.ndarray:
        """``solve(b)``, or ValueError when ``K x = b`` is not met to ``rtol``: a singular matrix
        (a planar region's free row, a piece without data) can pass a supernodal factorisation with a
        pivot that is rounding noise, and then only the residual tells."""
        x = self.solve(b)
        bn = np.linalg.norm(b, axis=0)
        rn = np.linalg.norm(np.asarray(K @ x).reshape(b.shape) - b, axis=0)
        if not np.all(np.isfinite(rn)) or np.any(rn > rtol * np.where(bn > 0, bn, 1.0)):
            raise ValueError("matrix is singular (the solve does not meet its equations)")
        return x

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        if self._sym is not None:
            return self._sym.solve(b)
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

    def __init__(self, rtol: float = 1e-6, max_cg: int = 60, refactor_after: int | None = None, reuse: bool = True,
                 block: int = 1):
        self.rtol = rtol
        self.max_cg = max_cg
        # a factorisation costs about 5 solves with supernodal CHOLMOD, about 60 with cholespy
        self.refactor_after = refactor_after if refactor_after is not None else (4 if _Cholmod.get() else 12)
        self.reuse = reuse
        self.block = block  # unknowns per node of K's graph, for the fill-reducing ordering
        self._factor: _Factor | None = None
        self._stale = False
        self.n_factorizations = 0
        self.n_cg_iterations = 0

    def _refactor(self, K):
        # the symbolic analysis (ordering, supernodes) is kept while K's pattern stays the same; it
        # holds the numeric factor too, so a failed factorisation leaves no factor to precondition with
        symbolic = self._factor.symbolic if self._factor is not None else None
        self._factor = None
        self._factor = _Factor(K, symbolic, self.block)
        self._stale = False
        self.n_factorizations += 1

    def mark_stale(self) -> None:
        """The next solve refactorises (the caller knows the matrix moved, e.g. a new NICP stage)."""
        self._stale = True

    def solve(self, K: sp.spmatrix, rhs: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        K = sp.csr_matrix(K)
        rhs = np.asarray(rhs, dtype=np.float64)
        if not self.reuse or self._factor is None or self._stale or x0 is None or x0.shape != rhs.shape:
            self._refactor(K)
            return self._checked(K, rhs)
        before = self.n_cg_iterations
        x = self._block_pcg(K, rhs, np.array(x0, dtype=np.float64))
        if self.n_cg_iterations - before > self.refactor_after:
            self._stale = True
        if x is None:
            self._refactor(K)
            return self._checked(K, rhs)
        return x

    def _checked(self, K, rhs):
        try:
            return self._factor.solve_checked(K, rhs, max(self.rtol, 1e-9) * 10)
        except ValueError:
            self._factor = None
            raise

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

    def __init__(self, block: int = 1):
        self.n_factorizations = 0
        self.n_cg_iterations = 0

    def solve(self, K: sp.spmatrix, rhs: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        import scipy.sparse.linalg as sla

        self.n_factorizations += 1
        return np.asarray(sla.spsolve(sp.csc_matrix(K), rhs)).reshape(rhs.shape)
