"""Sparse Cholesky factor by Intel MKL PARDISO (through pypardiso), where it is installed.

SuperLU, scipy's direct solver, is a general LU: on our symmetric positive-definite systems (the
stiffness K, the image step's Gauss–Newton matrix) it does about twice the work of a Cholesky
factor and runs on one core. PARDISO factors them as L D L' (matrix type 2, real SPD) in a METIS
order, with supernodes on all cores: 4-9x faster than SuperLU in our nested-dissection order on
the phantom's systems (benchmarks/results/solver.md). pypardiso ships MKL as wheels for x86_64
Linux and Windows; elsewhere, or with the environment variable ``LUNGFEREG_DIRECT=superlu``,
``mechanics.LinearSolver`` uses SuperLU and gives the same answers, only slower.
"""

from __future__ import annotations

import functools
import os
import weakref

import numpy as np
import scipy.sparse as sp

#: Environment variable that chooses the direct solver: "superlu" forces SuperLU everywhere.
BACKEND_VARIABLE = "LUNGFEREG_DIRECT"


def available() -> bool:
    """True when pypardiso imports, finds MKL, and the user has not asked for SuperLU."""
    if os.environ.get(BACKEND_VARIABLE, "").strip().lower() == "superlu":
        return False
    return _mkl_library() is not None


@functools.lru_cache(maxsize=1)
def _mkl_library() -> str | None:
    """Path of MKL's mkl_rt library, found once; None when pypardiso or MKL is missing.

    pypardiso searches the whole environment for mkl_rt each time a solver is made (0.15 s);
    PYPARDISO_MKL_RT, its documented override, tells it the path found here instead."""
    try:
        from pypardiso import PyPardisoSolver

        path = PyPardisoSolver(mtype=2).libmkl._name  # raises ImportError when mkl_rt is missing
    except (ImportError, OSError):
        return None
    os.environ.setdefault("PYPARDISO_MKL_RT", path)
    return path


class CholeskyFactor:
    """PARDISO factor of a symmetric positive-definite A (n, n); ``solve(b)`` for b (n,) or (n, k).

    Only the upper triangle of A is read. The factor's memory is released when this object is
    garbage-collected. Raises RuntimeError when A is not positive definite (PARDISO's error code
    in the message), e.g. a mesh component that is not anchored.
    """

    def __init__(self, A: sp.spmatrix) -> None:
        from pypardiso import PyPardisoSolver
        from pypardiso.pardiso_wrapper import PyPardisoError

        _mkl_library()
        upper = sp.triu(sp.csr_matrix(A, dtype=np.float64), format="csr")
        upper.sort_indices()
        self._upper = upper
        self._solver = PyPardisoSolver(mtype=2)
        weakref.finalize(self, self._solver.free_memory, True)
        try:
            self._solver.factorize(upper)
        except PyPardisoError as error:
            raise RuntimeError(f"PARDISO could not factor the system ({error}): it is not positive definite; "
                               "check that every mesh component is anchored (mechanics.check_anchored)") from error

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x with A x = b; b (n,) or (n, k) float64, x of the same shape."""
        b = np.asarray(b, dtype=np.float64)
        if b.size == 0:
            return np.zeros_like(b)
        x = self._solver.solve(self._upper, b)
        return x.reshape(b.shape)
