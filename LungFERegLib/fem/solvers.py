"""Linear solvers for the FE systems: ``LinearSolver`` condenses the Dirichlet dofs, then either
a sparse factor (MKL PARDISO's Cholesky where pypardiso is installed, ``pardiso.py``, else
SuperLU's LU in a nested-dissection order, ``ordering.py``) that is reused for every load case,
or conjugate gradients preconditioned by smoothed-aggregation AMG with the rigid-body modes as
near-null space. Because the model is linear in the loads, build the solver once and solve one
load pattern per column. Matrices are (3n, 3n) on interleaved dofs (``elasticity.py``).

``LowRank`` is a term V' diag(w) V added to the matrix without forming it (matched points: each
couples every dof of its neighbourhood, tens of millions of entries as a sparse matrix): the
factor is of the sparse part alone and the solve adds the update by the Woodbury identity; AMG-CG
forms it where that is cheap, else runs on the sum as an operator, preconditioned by the sparse
part's hierarchy.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from ..io import InputError
from ..progress import Progress
from . import pardiso
from .elasticity import rigid_body_modes
from .ordering import factor_with_order, order_free_dofs

logger = logging.getLogger(__name__)

#: Above this many free dofs ``method="auto"`` switches from SuperLU to AMG-CG. Measured on the
#: busy 2-core machine (benchmarks/results/solver.md): SuperLU (COLAMD) factors 3.6 k free dofs in
#: 0.3 s, 9.5 k in 2 s, 26 k in 7-35 s (then 0.01-0.06 s per solve); AMG-CG takes 0.2-0.6 s setup
#: and 0.1-0.3 s per load case there, so the factor only pays off below ~10 k dofs.
DIRECT_MAX_DOFS = 10_000

#: The same switch when the factor is PARDISO's Cholesky (``pardiso.py``): on a 1 mm box
#: (benchmarks/solver_benchmark.py) it factors 105 k free dofs in 3.6 s on an Intel Xeon, about
#: AMG-CG's setup plus one solve (4.2 s), and 517 k in 71 s at 9.2 GB peak, where AMG-CG takes
#: 22 s. MKL is 2-2.4x slower on an AMD EPYC (105 k dofs: 7.4 s against AMG-CG's 3 s), so there
#: a single solve near this limit would be faster with AMG; the fits' many load cases are not.
PARDISO_DIRECT_MAX_DOFS = 150_000

#: AMG-CG forms a ``LowRank`` term into its matrix when that adds at most this many times the
#: matrix's own nonzeros (``LowRank.entries``, a bound), and else keeps it beside the matrix (CG on
#: the sum, the sparse part's cycle as preconditioner). COPD 1, graded mesh, 247 k dofs (8.7 M
#: nonzeros), 30 landmarks over 232 nodes each (4.8 M entries): formed, setup + solve 1.5 + 3.5 s;
#: beside, 0.3 + 6.2 s (33 CG iterations; 150 landmarks: 56 and 10.1 s). Over all their nodes
#: within 2R (about 2500 each there) the 30 would add 560 M entries: beside. The direct factors
#: always keep it beside (its dense blocks fill the factor: COPD 1's lattice fit with 30 landmarks
#: 80 -> 28 s).
AMG_FORMED_LOW_RANK = 1.0

#: The AMG-CG preconditioners of ``LinearSolver`` (``amg_preconditioner``): "smoothed" where one
#: hierarchy serves many load cases, "plain" where it serves one solve (a Newton step).
AMG_KINDS = ("smoothed", "plain")


# --------------------------------------------------------------------------------------------
# Linear solvers
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LowRank:
    """The symmetric positive semi-definite matrix V' diag(w) V (N, N), kept as its factor V
    (c, N) sparse and weights w (c,) > 0, for a system A + V' W V whose V' W V is dense where V's
    rows are (a matched point's mean over the nodes around it: ``fit.terms.LinearResiduals``).
    Units are the system's (mN/mm on displacement dofs)."""

    factor: sp.csr_matrix
    weights: np.ndarray

    def __post_init__(self) -> None:
        if self.factor.shape[0] != np.shape(self.weights)[0]:
            raise ValueError(f"a low-rank term needs one weight per row of its factor: {self.factor.shape[0]} rows, "
                             f"{np.shape(self.weights)[0]} weights")
        if np.any(~(np.asarray(self.weights) > 0)):
            raise ValueError("a low-rank term needs positive weights")

    def times(self, x: np.ndarray) -> np.ndarray:
        """V' W V x for x (N,) or (N, k)."""
        w = self.weights if np.ndim(x) == 1 else self.weights[:, None]
        return self.factor.T @ (w * (self.factor @ x))

    def entries(self) -> int:
        """A bound on the nonzeros of V' W V: the sum over V's rows of their nonzeros squared."""
        return int(np.sum(np.diff(sp.csr_matrix(self.factor).indptr).astype(np.int64) ** 2))

    def matrix(self) -> sp.csr_matrix:
        """V' W V (N, N) as a sparse matrix (dense where rows overlap: for tests and small terms)."""
        return (self.factor.T @ self.factor.multiply(self.weights[:, None])).tocsr()

    def scaled(self, scale: float) -> LowRank:
        """scale V' W V."""
        return LowRank(self.factor, scale * np.asarray(self.weights, dtype=float))

    def projected(self, basis: sp.spmatrix) -> LowRank:
        """B' V' W V B for the unknowns dv of du = B dv (B (N, m))."""
        return LowRank(sp.csr_matrix(self.factor @ basis), self.weights)


def stacked_low_rank(parts) -> LowRank | None:
    """One ``LowRank`` for the sum of several (None entries ignored); None when there is none."""
    parts = [part for part in parts if part is not None and part.factor.shape[0]]
    if not parts:
        return None
    return LowRank(sp.vstack([part.factor for part in parts], format="csr"),
                   np.concatenate([np.asarray(part.weights, dtype=float) for part in parts]))


class _Woodbury:
    """(A + V' W V)^-1 r = M r - Z S^-1 V M r with M = A^-1 (applied by ``apply``: a factor's
    solve), Z = M V' (N, c) and S = W^-1 + V Z (c, c): the Woodbury identity, c + 1 solves with
    A's factor where the sum's factor would fill with V' W V's dense blocks."""

    def __init__(self, apply, term: LowRank) -> None:
        factor = term.factor
        self._apply, self._factor = apply, factor
        self._Z = apply(factor.T.toarray()) if factor.shape[0] else np.zeros((factor.shape[1], 0))
        capacitance = np.diag(1.0 / term.weights) + factor @ self._Z
        self._capacitance = la.cho_factor(0.5 * (capacitance + capacitance.T))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        y = self._apply(rhs)
        return y - self._Z @ la.cho_solve(self._capacitance, self._factor @ y)


def _direct_backend(requested: str, have_points: bool) -> str:
    """The factor a direct LinearSolver uses: "pardiso", "superlu-nd" or "superlu-colamd"."""
    if requested not in ("auto", "pardiso", "superlu"):
        raise InputError(f"unknown direct backend {requested!r}; use 'auto', 'pardiso' or 'superlu'")
    if requested == "pardiso" and not pardiso.available():
        raise InputError("the PARDISO backend needs pypardiso (pip install pypardiso; x86_64 only) and "
                         f"{pardiso.BACKEND_VARIABLE} not set to superlu")
    if requested != "superlu" and pardiso.available():
        return "pardiso"
    return "superlu-nd" if have_points else "superlu-colamd"


class LinearSolver:
    """Solver for A u = rhs with Dirichlet dofs, built once and reused for many load cases.

    A: (3n, 3n) symmetric positive definite on the free dofs (e.g. K or K + springs), interleaved
    dofs. fixed_dofs: indices (or boolean mask (3n,)) of the prescribed dofs. method: "direct"
    (a factor of A_ff: the MKL PARDISO Cholesky factor where pypardiso is installed, see
    ``pardiso.py``; else SuperLU, in a nested-dissection order from ``ordering.py`` when ``points``
    are given, else COLAMD), "amg" (CG preconditioned by smoothed-aggregation AMG with rigid-body
    modes; needs ``points``) or "auto" (direct up to ``direct_max_dofs`` free dofs; default
    ``PARDISO_DIRECT_MAX_DOFS`` with PARDISO, ``DIRECT_MAX_DOFS`` with SuperLU).
    direct_backend: "auto" (PARDISO where available), "pardiso" or "superlu".
    rtol, maxiter: AMG-CG stops at a relative residual of rtol (default 1e-6: on the 1 M-tet phantom
    mesh the displacement then differs from a 1e-8 solve by under 1e-7 of its maximum, with 17
    instead of 22 iterations; benchmarks/solver_benchmark.py --amg-rtol compares tolerances).
    single_precision (SuperLU with points only; PARDISO is fast enough in float64): factor in
    float32, 1.6x faster, and refine every solve in float64 until the relative residual is below
    1e-10; worth it when a factor serves few solves (the image step), not for hundreds of load cases.
    amg_kind: the AMG preconditioner (``amg_preconditioner``): "smoothed" (smoothed aggregation,
    for a solver that serves many load cases) or "plain" (plain aggregation in a W-cycle, a sixth
    of the setup: for a solver that serves one solve, a Newton step).
    low_rank: a term V' W V of the system kept outside A (``LowRank``): the solver solves
    (A + V' W V) u = rhs, by the Woodbury identity on A's factor, or AMG-CG on the sum (formed into
    the matrix where that is cheap: ``AMG_FORMED_LOW_RANK``, ``low_rank_formed``), its coupling to
    the prescribed dofs included; a ``refactor`` keeps it.
    Attributes: ``method`` (resolved), ``backend`` (which factor or "amg"), ``setup_seconds``,
    ``last_iterations`` (CG iterations per column of the last AMG solve, empty for direct;
    refinement steps of a single-precision solve), ``reused_analysis`` (whether the last
    ``refactor`` kept PARDISO's symbolic analysis).
    """

    def __init__(self, A: sp.spmatrix, fixed_dofs: np.ndarray, method: str = "auto",
                 points: np.ndarray | None = None, rtol: float = 1e-6, maxiter: int = 500,
                 direct_max_dofs: int | None = None, progress: Progress = None,
                 single_precision: bool = False, direct_backend: str = "auto", amg_kind: str = "smoothed",
                 low_rank: LowRank | None = None) -> None:
        A = sp.csr_matrix(A)
        n_dofs = A.shape[0]
        if A.shape != (n_dofs, n_dofs) or n_dofs % 3:
            raise InputError(f"system matrix must be square with 3 dofs per node; got shape {A.shape}")
        fixed = np.zeros(n_dofs, dtype=bool)
        fd = np.asarray(fixed_dofs)
        if fd.dtype == bool:
            if fd.shape != (n_dofs,):
                raise InputError(f"fixed dof mask must have shape ({n_dofs},), got {fd.shape}")
            fixed = fd.copy()
        else:
            fixed[fd.astype(np.int64).ravel()] = True
        self.n_dofs = n_dofs
        self.fixed_dofs = np.flatnonzero(fixed)
        self.free_dofs = np.flatnonzero(~fixed)
        n_free = self.free_dofs.size
        direct = None if method == "amg" else _direct_backend(direct_backend, points is not None)
        if method == "auto":
            if direct_max_dofs is None:
                direct_max_dofs = PARDISO_DIRECT_MAX_DOFS if direct == "pardiso" else DIRECT_MAX_DOFS
            method = "direct" if n_free <= direct_max_dofs or points is None else "amg"
            if n_free > direct_max_dofs and points is None:
                logger.warning("%d free dofs but no points given: using the slow direct solver; pass "
                               "points=mesh.points to allow AMG", n_free)
        if method not in ("direct", "amg"):
            raise InputError(f"unknown solver method {method!r}; use 'auto', 'direct' or 'amg'")
        if method == "amg" and points is None:
            raise InputError("the AMG solver needs the node coordinates (points=...) for its rigid-body modes")
        self.method = method
        #: "pardiso" (MKL Cholesky, when pypardiso is installed), "superlu-nd" (SuperLU in a
        #: nested-dissection order), "superlu-colamd" (no points given) or "amg".
        self.backend = "amg" if method == "amg" else direct
        self.single_precision = bool(single_precision) and self.backend == "superlu-nd"
        self.amg_kind = _checked_amg_kind(amg_kind)
        self.rtol = float(rtol)
        self.maxiter = int(maxiter)
        self.last_iterations: list[int] = []
        self.reused_analysis = False  # set by refactor() with PARDISO
        self._lu = None
        self._points = points
        if low_rank is not None and low_rank.factor.shape[1] != n_dofs:
            raise InputError(f"the low-rank term has {low_rank.factor.shape[1]} columns, the system {n_dofs} dofs")
        self.low_rank = low_rank
        #: whether the low-rank term is formed into the matrix (AMG, ``AMG_FORMED_LOW_RANK``) or kept beside it
        self.low_rank_formed = (low_rank is not None and method == "amg"
                                and low_rank.entries() <= AMG_FORMED_LOW_RANK * A.nnz)
        self._set_up(self._with_formed(A), fixed, progress)

    def _set_up(self, A: sp.csr_matrix, fixed: np.ndarray, progress: Progress = None) -> None:
        self._A_ff = A[self.free_dofs][:, self.free_dofs].tocsr()
        self._A_fc = A[self.free_dofs][:, self.fixed_dofs].tocsr()
        self._woodbury = None  # a direct factor's low-rank update (_Woodbury), made at its first solve
        start = time.perf_counter()
        if progress is not None:
            progress(0.0, f"setting up {self.backend} solver ({self.n_free} free dofs)")
        if self.backend == "pardiso":  # all cores: no thread limit
            if self._lu is not None:
                self.reused_analysis = self._lu.refactor(self._A_ff)
            else:
                self._lu = pardiso.CholeskyFactor(self._A_ff)
        else:
            self._setup_one_thread(A, fixed, self._points)
        self.setup_seconds = time.perf_counter() - start
        logger.info("%s solver (%s): %d free dofs, setup %.2f s", self.method, self.backend, self.n_free,
                    self.setup_seconds)

    def refactor(self, A: sp.spmatrix) -> None:
        """Replace the matrix by A (same size and fixed dofs, e.g. the next Gauss–Newton matrix) and
        set the solver up for it. With PARDISO, a matrix of the same sparsity pattern keeps the
        ordering and symbolic analysis (``pardiso.CholeskyFactor.refactor``; ``reused_analysis``
        says whether it did); the other backends are set up anew."""
        A = sp.csr_matrix(A)
        if A.shape != (self.n_dofs, self.n_dofs):
            raise InputError(f"refactor needs a ({self.n_dofs}, {self.n_dofs}) matrix, got {A.shape}")
        fixed = np.zeros(self.n_dofs, dtype=bool)
        fixed[self.fixed_dofs] = True
        self._set_up(self._with_formed(A), fixed)

    def _with_formed(self, A: sp.csr_matrix) -> sp.csr_matrix:
        """A, plus the low-rank term where it is formed into the matrix."""
        return (A + self.low_rank.matrix()).tocsr() if self.low_rank_formed else A

    @property
    def _beside(self) -> bool:
        """Whether a low-rank term is kept beside the matrix (Woodbury, or CG on the sum) rather than
        formed into it."""
        return self.low_rank is not None and not self.low_rank_formed

    def _setup_one_thread(self, A: sp.csr_matrix, fixed: np.ndarray, points: np.ndarray | None) -> None:
        """SuperLU or AMG setup with one BLAS thread (faster for their many small dense blocks)."""
        with threadpool_limits(limits=1):
            if self.backend == "superlu-nd":  # nested dissection: ~1.7x faster than COLAMD
                perm = order_free_dofs(A, self.free_dofs, np.asarray(points, dtype=float))
                self._lu = factor_with_order(self._A_ff.astype(np.float32) if self.single_precision else self._A_ff,
                                             perm)
            elif self.backend == "superlu-colamd":
                self._lu = spla.splu(self._A_ff.tocsc(), permc_spec="COLAMD")
            else:
                self._setup_amg(A, fixed, np.asarray(points, dtype=float))

    def _setup_amg(self, A: sp.csr_matrix, fixed: np.ndarray, points: np.ndarray) -> None:
        if points.shape != (self.n_dofs // 3, 3):
            raise InputError(f"points must have shape ({self.n_dofs // 3}, 3), got {points.shape}")
        modes = rigid_body_modes(points)
        whole_nodes = np.all(fixed.reshape(-1, 3) == fixed.reshape(-1, 3)[:, :1])
        if whole_nodes:
            # condensed system keeps complete nodes: 3x3 blocks, B = rigid modes of the free nodes
            system = self._A_ff.tobsr(blocksize=(3, 3))
            B = modes[self.free_dofs]
            self._padded = False
        else:
            # some nodes are only partly fixed (rollers): keep the full size, zero the fixed rows and
            # columns and put a scaled identity on their diagonal so the 3x3 block layout survives
            scale = float(np.median(A.diagonal()[~fixed])) if (~fixed).any() else 1.0
            keep = sp.diags((~fixed).astype(float))
            system = (keep @ A @ keep + sp.diags(scale * fixed.astype(float))).tocsr().tobsr(blocksize=(3, 3))
            B = modes
            self._padded = True
        self._amg, self._preconditioner = amg_preconditioner(system, B, kind=self.amg_kind)
        self._amg_system = system.tocsr()
        self._amg_term = self._term_on_free_dofs(self._padded) if self._beside else None  # on the system's dofs

    @property
    def n_free(self) -> int:
        return int(self.free_dofs.size)

    def solve(self, rhs: np.ndarray, prescribed: np.ndarray | None = None) -> np.ndarray:
        """Solve for the full displacement.

        rhs: (3n,) or (3n, k) load vectors (mN); prescribed: same shape (or (3n,) for all columns),
        Dirichlet values in mm, only the fixed dofs are read (default 0). Returns u (3n,) / (3n, k)
        in mm with the fixed dofs equal to their prescribed values.
        """
        rhs = np.asarray(rhs, dtype=float)
        single = rhs.ndim == 1
        if rhs.shape[0] != self.n_dofs or rhs.ndim > 2:
            raise InputError(f"rhs must have shape ({self.n_dofs},) or ({self.n_dofs}, k); got {rhs.shape}")
        R = rhs.reshape(self.n_dofs, -1)
        k = R.shape[1]
        U = np.zeros((self.n_dofs, k))
        if prescribed is not None:
            P = np.asarray(prescribed, dtype=float)
            P = np.broadcast_to(P.reshape(self.n_dofs, -1), (self.n_dofs, k))
            U[self.fixed_dofs] = P[self.fixed_dofs]
        b = R[self.free_dofs] - self._A_fc @ U[self.fixed_dofs]
        if self._beside and prescribed is not None:  # the term's coupling to the prescribed dofs
            b -= self.low_rank.times(U)[self.free_dofs]
        if self.backend == "pardiso":
            U[self.free_dofs] = self._solve_free(b)
        else:
            with threadpool_limits(limits=1):
                U[self.free_dofs] = self._solve_free(b)
        return U[:, 0] if single else U

    def _solve_free(self, b: np.ndarray) -> np.ndarray:
        """The free dofs' solution of (A_ff + the low-rank term's free part) x = b (n_free, k)."""
        if self.method == "amg":
            return self._solve_amg(b)
        if not self._beside:
            return self._solve_direct(b)
        if self._woodbury is None:
            self._woodbury = _Woodbury(self._solve_direct, self._term_on_free_dofs(padded=False))
        return self._woodbury.solve(b)

    def _term_on_free_dofs(self, padded: bool) -> LowRank:
        """The low-rank term on the free dofs (n_free), or with padded on every dof with the fixed
        dofs' columns left out (the AMG system of partly fixed nodes)."""
        factor = self.low_rank.factor.tocsc()
        if padded:
            keep = np.zeros(self.n_dofs)
            keep[self.free_dofs] = 1.0
            return LowRank((factor @ sp.diags(keep)).tocsr(), self.low_rank.weights)
        return LowRank(factor[:, self.free_dofs].tocsr(), self.low_rank.weights)

    def _solve_direct(self, b: np.ndarray) -> np.ndarray:
        x = self._lu.solve(b)
        scale = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
        residual = b - self._A_ff @ x
        self.last_iterations = []
        while self.single_precision and len(self.last_iterations) < 6 and b.size and np.all(np.isfinite(x)):
            if np.max(np.linalg.norm(residual, axis=0) / scale) <= 1e-10:
                break
            x = x + self._lu.solve(residual)  # iterative refinement in float64
            residual = b - self._A_ff @ x
            self.last_iterations.append(1)
        worst = float(np.max(np.linalg.norm(residual, axis=0) / scale)) if b.size else 0.0
        if not np.all(np.isfinite(x)) or worst > 1e-6:
            raise RuntimeError(f"direct solve failed (relative residual {worst:.2e}): the system is singular "
                               "or ill-conditioned; check that every mesh component is anchored "
                               "(mechanics.check_anchored) and that E and nu are sensible")
        return x

    def _solve_amg(self, b: np.ndarray) -> np.ndarray:
        self.last_iterations = []
        out = np.zeros_like(b)
        for col in range(b.shape[1]):
            rhs = b[:, col]
            if self._padded:
                full = np.zeros(self.n_dofs)
                full[self.free_dofs] = rhs
                rhs = full
            norm_b = np.linalg.norm(rhs)
            if norm_b == 0.0:
                self.last_iterations.append(0)
                continue
            iterations = [0]

            def count(_x: np.ndarray) -> None:
                iterations[0] += 1

            system, preconditioner = self._amg_operators()
            x, info = spla.cg(system, rhs, rtol=self.rtol, atol=0.0, maxiter=self.maxiter,
                              M=preconditioner, callback=count)
            rel = np.linalg.norm(system @ x - rhs) / norm_b
            self.last_iterations.append(iterations[0])
            if info != 0 or not np.isfinite(rel) or rel > 10 * self.rtol:
                raise RuntimeError(f"AMG-CG did not converge: {iterations[0]} iterations, relative residual "
                                   f"{rel:.2e} (target {self.rtol:.0e}); check that every mesh component is "
                                   "anchored (mechanics.check_anchored), or use method='direct'")
            out[:, col] = x[self.free_dofs] if self._padded else x
        logger.debug("AMG-CG iterations %s", self.last_iterations)
        return out

    def _amg_operators(self) -> tuple:
        """AMG-CG's system and preconditioner: the sparse matrix and its hierarchy's cycle; with a
        low-rank term beside it, their sum as an operator and the sparse part's cycle (COPD 1,
        247 k dofs: 33 CG iterations with 30 landmarks, 56 with 150, against 18 for the cycle
        updated by the Woodbury identity, which costs one cycle per row of V: 90 and 450)."""
        if not self._beside:
            return self._amg_system, self._preconditioner
        matrix, term = self._amg_system, self._amg_term
        system = spla.LinearOperator(matrix.shape, dtype=float, matvec=lambda x: matrix @ x + term.times(x))
        return system, self._preconditioner


def _checked_amg_kind(kind: str) -> str:
    if kind not in AMG_KINDS:
        raise InputError(f"unknown AMG kind {kind!r}; use one of {', '.join(AMG_KINDS)}")
    return kind


def amg_preconditioner(system: sp.bsr_matrix, modes: np.ndarray, kind: str = "smoothed"):
    """pyamg aggregation hierarchy and CG preconditioner (a ``LinearOperator``) for an SPD
    elasticity system (BSR 3 x 3) with its rigid-body modes (k, 6) as near-null space: symmetric
    strength, block Gauss-Seidel, a direct solve below 300 unknowns. Returns (hierarchy, M).

    kind "smoothed": smoothed aggregation with pyamg's defaults (the modes improved by four
    Gauss-Seidel sweeps, Jacobi-smoothed prolongation), symmetric sweeps before and after the coarse
    correction, a V-cycle. The fewest CG iterations, for the fits whose hierarchy serves many
    load cases.
    kind "plain": plain aggregation of the modes as they are (tentative prolongation, not
    smoothed), one forward sweep before and one backward sweep after the coarse correction (still
    a symmetric preconditioner), a W-cycle. The setup is a sixth of the other's and each CG
    iteration cheaper (sparser coarse levels, half the sweeps), for a few more iterations: for a
    hierarchy that serves one solve (a Newton step). COPD 3's projected neo-Hookean Hessians
    with springs (``fine_hyperelastic``, 249 k dofs), setup + solve to 1e-6: 13.8 -> 5.3 s (11 ->
    15 CG iterations) at the first Newton step, 8.9 -> 3.8 s (6 -> 9) at the sixth; more in
    ``benchmarks/results/amg.md``."""
    import pyamg

    _checked_amg_kind(kind)
    common = {"B": modes, "symmetry": "hermitian", "strength": "symmetric", "max_coarse": 300, "coarse_solver": "splu"}
    if kind == "smoothed":
        sweeps = ("block_gauss_seidel", {"sweep": "symmetric"})
        hierarchy = pyamg.smoothed_aggregation_solver(system, presmoother=sweeps, postsmoother=sweeps, **common)
        return hierarchy, hierarchy.aspreconditioner(cycle="V")
    hierarchy = pyamg.smoothed_aggregation_solver(system, smooth=None, improve_candidates=None,
                                                  presmoother=("block_gauss_seidel", {"sweep": "forward"}),
                                                  postsmoother=("block_gauss_seidel", {"sweep": "backward"}), **common)
    return hierarchy, hierarchy.aspreconditioner(cycle="W")


def make_solver(A: sp.spmatrix, fixed_dofs: np.ndarray, method: str = "auto",
                points: np.ndarray | None = None, **kwargs) -> LinearSolver:
    """Build a ``LinearSolver`` for A (3n, 3n) with the given fixed dofs (indices or mask).

    method: "auto" (direct up to ``PARDISO_DIRECT_MAX_DOFS`` free dofs with PARDISO,
    ``DIRECT_MAX_DOFS`` with SuperLU, AMG-CG above), "direct" or "amg".
    points (n, 3) LPS mm are needed for AMG (rigid-body modes) and for "auto" to choose AMG.
    Extra keyword arguments (rtol, maxiter, direct_max_dofs, progress, single_precision,
    direct_backend, amg_kind, low_rank) go to ``LinearSolver``.
    """
    return LinearSolver(A, fixed_dofs, method=method, points=points, **kwargs)


def newton_step_solver(solver: LinearSolver | None, A: sp.spmatrix, fixed_dofs: np.ndarray, method: str = "auto",
                       points: np.ndarray | None = None, low_rank: LowRank | None = None) -> LinearSolver:
    """The solver for a Newton step's matrix A (3n, 3n), given the last step's solver (None at the
    first step; same mesh, so the same sparsity, and the same fixed dofs). PARDISO refactors A in
    the symbolic analysis it kept; the other backends are set up anew, AMG with plain aggregation
    (``amg_preconditioner``: its hierarchy serves one solve). points (n, 3) LPS mm: AMG's
    rigid-body modes. low_rank: a term of the system kept outside A (``LowRank``), the same at every
    step."""
    if solver is not None and solver.backend == "pardiso":
        solver.refactor(A)
        return solver
    return make_solver(A, fixed_dofs, method=method, points=points, amg_kind="plain", low_rank=low_rank)
