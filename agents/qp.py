"""The one module that imports piqp.

Solves  min 1/2 x^T P x + c^T x  s.t.  A x = b,  h_l <= G x <= h_u,  x_l <= x <= x_u
(piqp >= 0.6 API). A ``QPSolver`` keeps its piqp solver between calls and only
``update()``s the data while the structure (shapes, sparsity) is unchanged; a failed
``setup()`` marks it unusable so ``solve()`` is never called on it (that crashes piqp 0.7).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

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


def _same_matrix(a: Any, b: Any) -> bool:
    """Same object, or equal shape and sparsity pattern (values may differ)."""
    if a is b:
        return True
    if a is None or b is None:
        return False
    if sp.issparse(a) and sp.issparse(b):
        return bool(
            a.shape == b.shape
            and np.array_equal(a.indptr, b.indptr)
            and np.array_equal(a.indices, b.indices)
        )
    return bool(np.shape(a) == np.shape(b))


def _same_values(a: Any, b: Any) -> bool:
    if a is b:
        return True
    if sp.issparse(a):
        return bool(np.array_equal(a.data, b.data))
    return bool(np.array_equal(a, b))


class QPSolver:
    """A reusable PIQP solver of one form: ``"sparse"`` or ``"dense"``."""

    def __init__(
        self,
        form: str = "sparse",
        eps_abs: float = 1e-9,
        eps_rel: float = 1e-10,
        max_iter: int = 200,
    ) -> None:
        if form not in ("sparse", "dense"):
            raise ValueError(f"qp form must be 'sparse' or 'dense', got {form!r}")
        self.form = form
        self._eps = (eps_abs, eps_rel, max_iter)
        self._solver: piqp.SparseSolver | piqp.DenseSolver | None = None
        self._last: QPData | None = None  # the data the solver holds now

    def _new_solver(self) -> piqp.SparseSolver | piqp.DenseSolver:
        s = piqp.SparseSolver() if self.form == "sparse" else piqp.DenseSolver()
        s.settings.eps_abs, s.settings.eps_rel, s.settings.max_iter = self._eps
        s.settings.verbose = False
        return s

    def _convert(self, m: Any) -> Any:
        if m is None:
            return None
        if self.form == "sparse":
            return m if isinstance(m, sp.csc_matrix) else sp.csc_matrix(m)
        return np.asfortranarray(m.toarray() if sp.issparse(m) else m)

    def _can_update(self, data: QPData) -> bool:
        last = self._last
        if self._solver is None or last is None:
            return False
        same = all(_same_matrix(getattr(data, k), getattr(last, k)) for k in ("P", "A", "G"))
        vectors = ("c", "b", "h_l", "h_u", "x_l", "x_u")
        return same and all(
            (getattr(data, k) is None) == (getattr(last, k) is None)
            and np.shape(getattr(data, k)) == np.shape(getattr(last, k))
            for k in vectors
        )

    def _updated(self, data: QPData) -> Any:
        """The held solver with data updated in place, or None if it must be set up anew.

        Only the matrices whose values changed are handed to piqp.
        """
        solver, last = self._solver, self._last
        if solver is None or last is None or not self._can_update(data):
            return None
        changed = {
            k: None if _same_values(getattr(data, k), getattr(last, k)) else getattr(data, k)
            for k in ("P", "A", "G")
        }
        try:
            solver.update(
                c=data.c,
                b=data.b,
                h_l=data.h_l,
                h_u=data.h_u,
                x_l=data.x_l,
                x_u=data.x_u,
                **changed,
            )
        except (ValueError, RuntimeError):
            return None  # piqp refused the update: set up afresh
        return solver

    def _set_up(self, data: QPData) -> Any:
        """A new solver set up with data; on failure none is kept (never solve() it)."""
        self._solver, self._last = None, None
        solver = self._new_solver()
        solver.setup(
            P=data.P,
            c=data.c,
            A=data.A,
            b=data.b,
            G=data.G,
            h_l=data.h_l,
            h_u=data.h_u,
            x_l=data.x_l,
            x_u=data.x_u,
        )
        self._solver = solver
        return solver

    def solve(self, data: QPData) -> QPResult:
        """Solve, reusing the set-up solver when only the numbers changed."""
        t0 = time.perf_counter()
        if data.x_l is not None and data.x_u is not None and np.any(data.x_l > data.x_u):
            return QPResult(None, "infeasible_bounds", 0, time.perf_counter() - t0)
        if data.h_l is not None and data.h_u is not None and np.any(data.h_l > data.h_u):
            return QPResult(None, "infeasible_bounds", 0, time.perf_counter() - t0)
        data = QPData(
            P=self._convert(data.P),
            c=data.c,
            A=self._convert(data.A),
            b=data.b,
            G=self._convert(data.G),
            h_l=data.h_l,
            h_u=data.h_u,
            x_l=data.x_l,
            x_u=data.x_u,
        )
        try:
            solver = self._updated(data) or self._set_up(data)
            self._last = data
            status = solver.solve()
        except (ValueError, RuntimeError, TypeError) as err:
            self._solver, self._last = None, None
            return QPResult(None, f"error: {err}", 0, time.perf_counter() - t0)
        result = solver.result
        elapsed = time.perf_counter() - t0
        if status != piqp.PIQP_SOLVED:
            return QPResult(None, status.name, int(result.info.iter), elapsed)
        x = np.array(result.x, dtype=float)
        if not np.all(np.isfinite(x)):
            return QPResult(None, "non_finite", int(result.info.iter), elapsed)
        return QPResult(x, status.name, int(result.info.iter), elapsed)
