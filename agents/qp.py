"""The one module that imports piqp.

Solves  min 1/2 x^T P x + c^T x  s.t.  A x = b,  h_l <= G x <= h_u,  x_l <= x <= x_u
(piqp >= 0.6 API). A ``QPSolver`` keeps its piqp solver between calls and only
``update()``s the data while the structure (shapes, sparsity) is unchanged; a failed
``setup()`` marks it unusable so ``solve()`` is never called on it (that crashes piqp 0.7).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import piqp
import scipy.sparse as sp
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass
class QPData:
    """One QP. Matrices are dense arrays (dense form) or scipy CSC matrices (sparse form)."""

    P: FloatArray | sp.csc_matrix
    c: FloatArray
    A: FloatArray | sp.csc_matrix | None
    b: FloatArray | None
    G: FloatArray | sp.csc_matrix | None
    h_l: FloatArray | None
    h_u: FloatArray | None
    x_l: FloatArray | None
    x_u: FloatArray | None


@dataclass(frozen=True)
class QPResult:
    """x is None unless solved; status is piqp's status name or our reason."""

    x: FloatArray | None
    status: str
    iterations: int
    solve_time: float  # [s] wall time of setup/update + solve

    @property
    def solved(self) -> bool:
        return self.x is not None


def _structure(data: QPData) -> tuple[object, ...]:
    """Shapes and sparsity patterns: what must match for ``update()`` instead of ``setup()``."""

    def sig(m: object) -> object:
        if m is None:
            return None
        if sp.issparse(m):
            csc = sp.csc_matrix(m)
            return (csc.shape, hash(csc.indptr.tobytes()), hash(csc.indices.tobytes()))
        return np.shape(m)  # type: ignore[arg-type]

    return (sig(data.P), sig(data.A), sig(data.G), data.c.shape,
            data.x_l is None, data.x_u is None, data.h_l is None, data.h_u is None)


class QPSolver:
    """A reusable PIQP solver of one form: ``"sparse"`` or ``"dense"``."""

    def __init__(self, form: str = "sparse", eps_abs: float = 1e-9, eps_rel: float = 1e-10,
                 max_iter: int = 200) -> None:
        if form not in ("sparse", "dense"):
            raise ValueError(f"qp form must be 'sparse' or 'dense', got {form!r}")
        self.form = form
        self._eps = (eps_abs, eps_rel, max_iter)
        self._solver: piqp.SparseSolver | piqp.DenseSolver | None = None
        self._structure: tuple[object, ...] | None = None

    def _new_solver(self) -> piqp.SparseSolver | piqp.DenseSolver:
        s = piqp.SparseSolver() if self.form == "sparse" else piqp.DenseSolver()
        s.settings.eps_abs, s.settings.eps_rel, s.settings.max_iter = self._eps
        s.settings.verbose = False
        return s

    def _convert(self, m: object) -> object:
        if m is None:
            return None
        if self.form == "sparse":
            return sp.csc_matrix(m)
        return np.asfortranarray(m.toarray() if sp.issparse(m) else m)  # type: ignore[union-attr]

    def solve(self, data: QPData) -> QPResult:
        """Solve, reusing the set-up solver when only the numbers changed."""
        t0 = time.perf_counter()
        if data.x_l is not None and data.x_u is not None and np.any(data.x_l > data.x_u):
            return QPResult(None, "infeasible_bounds", 0, time.perf_counter() - t0)
        if data.h_l is not None and data.h_u is not None and np.any(data.h_l > data.h_u):
            return QPResult(None, "infeasible_bounds", 0, time.perf_counter() - t0)
        args = dict(
            P=self._convert(data.P), c=data.c, A=self._convert(data.A), b=data.b,
            G=self._convert(data.G), h_l=data.h_l, h_u=data.h_u, x_l=data.x_l, x_u=data.x_u,
        )
        structure = _structure(data)
        try:
            updated = False
            if self._solver is not None and structure == self._structure:
                try:
                    self._solver.update(**args)
                    updated = True
                except (ValueError, RuntimeError):
                    updated = False  # a changed sparsity pattern: set up afresh
            if not updated:
                self._solver, self._structure = None, None
                solver = self._new_solver()
                solver.setup(**args)
                self._solver, self._structure = solver, structure
            assert self._solver is not None
            status = self._solver.solve()
        except (ValueError, RuntimeError, TypeError) as err:
            self._solver, self._structure = None, None
            return QPResult(None, f"error: {err}", 0, time.perf_counter() - t0)
        result = self._solver.result
        elapsed = time.perf_counter() - t0
        if status != piqp.PIQP_SOLVED:
            return QPResult(None, status.name, int(result.info.iter), elapsed)
        x = np.array(result.x, dtype=float)
        if not np.all(np.isfinite(x)):
            return QPResult(None, "non_finite", int(result.info.iter), elapsed)
        return QPResult(x, status.name, int(result.info.iter), elapsed)
