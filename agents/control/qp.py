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

from agents.arrays import FloatArray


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


_MATRICES = ("P", "A", "G")
_VECTORS = ("c", "b", "h_l", "h_u", "x_l", "x_u")


def _shape(v: Any) -> tuple[int, ...]:
    return v.shape if type(v) is np.ndarray else np.shape(v)


def _crossed(lo: Any, hi: Any) -> bool:
    """Some lower bound above its upper bound (False if either is None)."""
    if lo is None or hi is None:
        return False
    above = lo > hi
    return bool(above.any() if type(above) is np.ndarray else np.any(above))


def _same_vector_shapes(data: QPData, last: QPData) -> bool:
    """Every vector present in both or in neither, of the same shape."""
    for k in _VECTORS:
        a, b = getattr(data, k), getattr(last, k)
        if (a is None) != (b is None) or _shape(a) != _shape(b):
            return False
    return True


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
            if type(m) is sp.csc_matrix:
                return m
            return m if isinstance(m, sp.csc_matrix) else sp.csc_matrix(m)
        return np.asfortranarray(m.toarray() if sp.issparse(m) else m)

    def _can_update(self, data: QPData) -> bool:
        last = self._last
        if self._solver is None or last is None:
            return False
        for k in _MATRICES:
            if not _same_matrix(getattr(data, k), getattr(last, k)):
                return False
        return _same_vector_shapes(data, last)

    def _updated(self, data: QPData) -> Any:
        """The held solver with data updated in place, or None if it must be set up anew.

        Only the matrices whose values changed are handed to piqp.
        """
        solver, last = self._solver, self._last
        if solver is None or last is None:
            return None
        changed: dict[str, Any]
        if data.P is last.P and data.A is last.A and data.G is last.G:
            # the usual case, the very same matrices: only the vectors may have changed
            if not _same_vector_shapes(data, last):
                return None
            changed = {"P": None, "A": None, "G": None}
        elif self._can_update(data):
            changed = {
                k: None if _same_values(getattr(data, k), getattr(last, k)) else getattr(data, k)
                for k in _MATRICES
            }
        else:
            return None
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
        if _crossed(data.x_l, data.x_u) or _crossed(data.h_l, data.h_u):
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
        if not np.isfinite(x).all():
            return QPResult(None, "non_finite", int(result.info.iter), elapsed)
        return QPResult(x, status.name, int(result.info.iter), elapsed)
