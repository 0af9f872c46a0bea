"""Problem 2 of one robot, as data (docs/algorithm.md section 4), and its two QP forms.

Predicted positions p(k) = p0 + dt sum_{l<k} u(l), k = 1..N. The cost

    H_i = sum_{k=1..N} dt [ sum_j xi/2 ||p(k) - phat_j(k) + d_ij||^2 + xi ||p(k) - C_i||^2 ]
        + sum_{k=0..N-1} dt eta ||u(k)||^2 + sigma ||p(N) - C_i||^2

is, up to a constant, sum_k w_k ||p(k) - r_k||^2 + dt eta ||u||^2 with
w_k = dt xi (n_i/2 + 1) (+ sigma at k = N) and r_k the w-weighted mean of the targets
phat_j(k) - d_ij (weight dt xi/2 each), C_i (dt xi) and, at k = N, C_i (sigma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from agents.arrays import FloatArray
from agents.control.qp import QPData
from agents.geometry.region import ConvexRegion


def shift_and_pad(plan: FloatArray | None, m: int, horizon: int) -> FloatArray:
    """Estimated control uhat (N,2): the previous plan shifted by m steps, zero-padded."""
    out = np.zeros((horizon, 2))
    if plan is not None:
        rest = np.asarray(plan, dtype=float)[m:horizon]
        out[: len(rest)] = rest
    return out


def rollout(p0: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
    """Positions p(1..N) (N,2) [m] from p0 [m] under zero-order-hold controls (N,2) [m/s]."""
    return np.asarray(p0, dtype=float) + dt * np.asarray(controls).cumsum(axis=0)


@dataclass(frozen=True)
class LocalProblem:
    """Everything robot i's QP depends on at one update.

    p0 (2,) [m]; centroid C_i (2,) [m]; neighbour_traj (n_i,N,2) estimated phat_j [m];
    offsets d_ij = C_j - C_i (n_i,2) [m]; compat_lo/hi (N,2) [m] or None; terminal box
    half-width [m] (inf: none); region half-planes; ``safe``: the buffered Voronoi cell
    as rows (A_s (q,2), b_s (q,)) that every p(k), k = 1..N, obeys (None: none). In
    real time with bodies: ``step_rows`` (A (N,q,2), b (N,q)), rows A_k p(k) <= b_k of
    each step's own (inactive: b = inf), and the nesting box nest_lo/hi (N,2) [m] on
    p(1..N), which no fallback drops (agents.control.tube).
    """

    p0: FloatArray
    centroid: FloatArray
    neighbour_traj: FloatArray
    offsets: FloatArray
    xi: float
    eta: float
    sigma: float
    dt: float
    u_max: float
    region: ConvexRegion
    compat_lo: FloatArray | None
    compat_hi: FloatArray | None
    terminal_half_width: float
    safe: tuple[FloatArray, FloatArray] | None = None
    step_rows: tuple[FloatArray, FloatArray] | None = None
    nest_lo: FloatArray | None = None
    nest_hi: FloatArray | None = None

    @property
    def horizon(self) -> int:
        return int(self.neighbour_traj.shape[1]) if self.neighbour_traj.ndim == 3 else 0

    def cost(self, u: FloatArray) -> float:
        """H_i of a control sequence u (N,2) [m/s], straight from the formula above."""
        u = np.asarray(u, dtype=float).reshape(-1, 2)
        p = rollout(self.p0, u, self.dt)
        coupling = p[None, :, :] - self.neighbour_traj + self.offsets[:, None, :]
        total = np.add.reduce  # np.sum over all elements, without its dispatch
        stage = 0.5 * self.xi * total(coupling**2, axis=None) + self.xi * total(
            (p - self.centroid) ** 2, axis=None
        )
        return float(
            self.dt * stage
            + self.dt * self.eta * total(u**2, axis=None)
            + self.sigma * total((p[-1] - self.centroid) ** 2, axis=None)
        )

    def tracking(self, n_steps: int) -> tuple[FloatArray, FloatArray]:
        """Weights w (N,) and targets r (N,2) of sum_k w_k ||p(k) - r_k||^2."""
        n_j = len(self.offsets)
        w_c = self.dt * self.xi
        w_j = 0.5 * self.dt * self.xi
        weights = _weights(n_steps, n_j, self.dt, self.xi, self.sigma, self.eta)
        acc = np.empty((n_steps, 2))
        acc[:] = w_c * self.centroid
        if n_j:
            acc += w_j * np.add.reduce(self.neighbour_traj - self.offsets[:, None, :], axis=0)
        acc[-1] += self.sigma * self.centroid
        return weights.w.copy(), acc / weights.w_col

    def position_bounds(self) -> tuple[FloatArray, FloatArray]:
        """Box on p(1..N) (N,2) [m]: compatibility and, at N, the terminal box."""
        n = self.horizon
        lo = np.full((n, 2), -np.inf)
        hi = np.full((n, 2), np.inf)
        if self.compat_lo is not None and self.compat_hi is not None:
            lo, hi = self.compat_lo.copy(), self.compat_hi.copy()
        if math.isfinite(self.terminal_half_width):
            lo[-1] = np.maximum(lo[-1], self.centroid - self.terminal_half_width)
            hi[-1] = np.minimum(hi[-1], self.centroid + self.terminal_half_width)
        if self.nest_lo is not None and self.nest_hi is not None:
            lo, hi = np.maximum(lo, self.nest_lo), np.minimum(hi, self.nest_hi)
        return lo, hi

    def staged(self) -> QPData:
        """Inputs and positions as variables x = [u(0..N-1), p(1..N)] (interleaved x,y).

        Dynamics p(k+1) - p(k) - dt u(k) = 0 as equalities; region rows A p(k) <= b; input
        box and compatibility/terminal boxes as bounds. P is diagonal, all else banded.
        """
        n = self.horizon
        _, r = self.tracking(n)
        weights = _weights(n, len(self.offsets), self.dt, self.xi, self.sigma, self.eta)
        nu = 2 * n
        fixed = _staged_fixed(n, self.dt, self.eta, self.u_max, self.region)
        c = np.zeros(2 * nu)
        c[nu:] = -2.0 * (weights.w_col * r).ravel()
        b_eq = np.zeros(nu)
        b_eq[:2] = self.p0
        if (
            self.compat_lo is not None
            and self.compat_hi is not None
            and not math.isfinite(self.terminal_half_width)
            and self.nest_lo is None
        ):
            lo, hi = self.compat_lo, self.compat_hi  # position_bounds() without its copies
        else:
            lo, hi = self.position_bounds()
        g_mat, h_l, h_u = fixed.g_mat, fixed.h_l, fixed.h_u
        if self.safe is not None:  # A_s p(k) <= b_s, k = 1..N, below the region rows
            a_s, b_s = self.safe
            g_mat = _with_rows(self.region, n, a_s)
            h_u = np.concatenate([h_u, np.tile(b_s, n)])
            h_l = np.full(len(h_u), -np.inf)
        if self.step_rows is not None:  # A_k p(k) <= b_k, each step its own rows
            g_steps, b_steps = _staged_step_rows(n, *self.step_rows)
            g_mat = sp.vstack([g_mat, g_steps], format="csc")
            h_u = np.concatenate([h_u, b_steps])
            h_l = np.full(len(h_u), -np.inf)
        return QPData(
            P=weights.hessian,
            c=c,
            A=fixed.a_eq,
            b=b_eq,
            G=g_mat,
            h_l=h_l,
            h_u=h_u,
            x_l=np.concatenate([fixed.u_lo, lo.ravel()]),
            x_u=np.concatenate([fixed.u_hi, hi.ravel()]),
        )

    def condensed(self) -> QPData:
        """Only the inputs u (2N,) as variables; p = P0 + dt T u with T = L (x) I_2.

        P = 2 (dt^2 T^T W T + dt eta I), c = 2 dt T^T W (P0 - r). Region and box rows on p
        become dense rows of G.
        """
        n = self.horizon
        w, r = self.tracking(n)
        t_mat = _lower_ones(n)
        wd = np.repeat(w, 2)
        p0 = np.tile(self.p0, n)
        hess = 2.0 * (self.dt**2 * (t_mat.T * wd) @ t_mat + self.dt * self.eta * np.eye(2 * n))
        c = 2.0 * self.dt * t_mat.T @ (wd * (p0 - r.ravel()))
        g_rows, h_u, h_l = [], [], []
        halfplanes = [(self.region.A, self.region.b)]
        if self.safe is not None:
            halfplanes.append(self.safe)
        for a_rows, b_rows in halfplanes:  # A p(k) <= b, k = 1..N
            a_blk = np.kron(np.eye(n), a_rows)
            g_rows.append(self.dt * a_blk @ t_mat)
            h_u.append(np.tile(b_rows, n) - a_blk @ p0)
            h_l.append(np.full(len(h_u[-1]), -np.inf))
        if self.step_rows is not None:  # A_k p(k) <= b_k: p(k) = p0 + dt T_k u
            a_k, b_k = self.step_rows
            active = np.isfinite(b_k)
            steps, _ = np.nonzero(active)
            a_rows = a_k[active]  # (r, 2), row r on p(steps[r])
            t_rows = t_mat.reshape(n, 2, 2 * n)[steps]  # (r, 2, 2N)
            g_rows.append(self.dt * np.einsum("rd,rdc->rc", a_rows, t_rows))
            h_u.append(b_k[active] - a_rows @ self.p0)
            h_l.append(np.full(len(h_u[-1]), -np.inf))
        lo, hi = self.position_bounds()
        lo, hi = lo.ravel(), hi.ravel()
        box = np.isfinite(lo) | np.isfinite(hi)
        if box.any():
            g_rows.append(self.dt * t_mat[box])
            h_l.append(lo[box] - p0[box])
            h_u.append(hi[box] - p0[box])
        return QPData(
            P=hess,
            c=c,
            A=None,
            b=None,
            G=np.vstack(g_rows),
            h_l=np.concatenate(h_l),
            h_u=np.concatenate(h_u),
            x_l=np.full(2 * n, -self.u_max),
            x_u=np.full(2 * n, self.u_max),
        )

    def without_gates(self) -> LocalProblem:
        """The same problem without the compatibility and terminal constraints: with the
        input box, S and the buffered cell only, u = 0 is always feasible (a safe stop)."""
        return replace(self, compat_lo=None, compat_hi=None, terminal_half_width=math.inf)

    def unconstrained(self) -> FloatArray:
        """Closed-form minimiser of H_i with no constraint: u = -P^-1 c (N,2) [m/s]."""
        data = self.condensed()
        u = np.linalg.solve(np.asarray(data.P), -data.c).reshape(-1, 2)
        return np.asarray(u, dtype=np.float64)


@lru_cache(maxsize=4)
def _lower_ones(n: int) -> FloatArray:
    """T = L (x) I_2 with L[k, l] = 1 for l <= k: p(k+1) - p0 = dt sum_{l<=k} u(l)."""
    t: FloatArray = np.kron(np.tril(np.ones((n, n))), np.eye(2)).astype(np.float64)
    t.setflags(write=False)
    return t


@lru_cache(maxsize=8)
def _diagonal_pattern(size: int) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    idx = np.arange(size, dtype=np.int32)
    ptr = np.arange(size + 1, dtype=np.int32)
    return idx, ptr  # writeable: piqp maps them as Eigen arrays


#: most diagonal matrices kept by _diagonal_csc (a robot's P changes with its neighbour count)
_DIAGONAL_CACHE_SIZE = 256
_diagonal_cache: dict[bytes, sp.csc_matrix] = {}


def _diagonal_csc(values: FloatArray) -> sp.csc_matrix:
    """diag(values) as CSC, built straight from its (cached) index arrays; one matrix per
    distinct values, shared (never write to it: piqp only takes writeable arrays)."""
    key = values.tobytes()
    hit = _diagonal_cache.get(key)
    if hit is None:
        if len(_diagonal_cache) >= _DIAGONAL_CACHE_SIZE:
            _diagonal_cache.clear()
        idx, ptr = _diagonal_pattern(len(values))
        hit = sp.csc_matrix((values, idx, ptr), shape=(len(values), len(values)))
        _diagonal_cache[key] = hit
    return hit


@dataclass(frozen=True)
class _Weights:
    """tracking's weights w (N,) and w[:, None], and the staged QP's P = diag(2 dt eta
    on the inputs, 2 w on the positions): they depend only on (N, n_j, dt, xi, sigma,
    eta). Shared, never written."""

    w: FloatArray
    w_col: FloatArray
    hessian: sp.csc_matrix


_weights_cache: dict[tuple[int, int, float, float, float, float], _Weights] = {}


def _weights(n: int, n_j: int, dt: float, xi: float, sigma: float, eta: float) -> _Weights:
    key = (n, n_j, dt, xi, sigma, eta)
    hit = _weights_cache.get(key)
    if hit is None:
        w_c = dt * xi
        w_j = 0.5 * dt * xi
        w = np.full(n, w_c + n_j * w_j)
        w[-1] += sigma
        p_diag = np.concatenate([np.full(2 * n, 2.0 * dt * eta), 2.0 * np.repeat(w, 2)])
        w_col = w[:, None]
        w.setflags(write=False)
        hit = _Weights(w, w_col, _diagonal_csc(p_diag))
        if len(_weights_cache) >= _DIAGONAL_CACHE_SIZE:
            _weights_cache.clear()
        _weights_cache[key] = hit
    return hit


@dataclass(frozen=True)
class _StagedFixed:
    """The parts of the staged QP that depend only on (N, dt, eta, u_max, region); shared
    between robots and steps, never written."""

    a_eq: sp.csc_matrix
    g_mat: sp.csc_matrix
    p_inputs: FloatArray  # P's diagonal on the inputs: 2 dt eta
    u_lo: FloatArray  # input box -u_max, u_max
    u_hi: FloatArray
    h_l: FloatArray  # region rows: -inf <= A p(k) <= b
    h_u: FloatArray


_fixed_cache: dict[tuple[int, float, float, float, bytes], _StagedFixed] = {}


def _staged_fixed(
    n: int, dt: float, eta: float, u_max: float, region: ConvexRegion
) -> _StagedFixed:
    key = (n, dt, eta, u_max, region.A.tobytes() + region.b.tobytes())
    hit = _fixed_cache.get(key)
    if hit is None:
        nu = 2 * n
        a_eq, g_mat = _staged_matrices(n, dt, region)
        h_u = np.tile(region.b, n)
        vectors = (
            np.full(nu, 2.0 * dt * eta),
            np.full(nu, -u_max),
            np.full(nu, u_max),
            np.full(len(h_u), -np.inf),
            h_u,
        )
        for v in vectors:
            v.setflags(write=False)
        hit = _StagedFixed(a_eq, g_mat, *vectors)
        if len(_fixed_cache) >= _DIAGONAL_CACHE_SIZE:
            _fixed_cache.clear()
        _fixed_cache[key] = hit
    return hit


def _with_rows(region: ConvexRegion, n: int, a_s: FloatArray) -> sp.csc_matrix:
    """The staged G with rows A_s p(k), k = 1..N, below the region's rows A p(k) (p(k) is
    variable 2N + 2k, 2N + 2k + 1), built straight as CSC: column (k, d) of p holds
    A[:, d] at rows k E.. and A_s[:, d] at rows N E + k q.. (E region rows, q safe ones)."""
    e, q = len(region.b), len(a_s)
    ks = np.repeat(np.arange(n), 2)  # the step k of each p column, x and y
    ds = np.tile([0, 1], n)  # its coordinate d
    rows = np.concatenate(
        [ks[:, None] * e + np.arange(e), n * e + ks[:, None] * q + np.arange(q)], axis=1
    )
    vals = np.concatenate([region.A.T[ds], np.asarray(a_s, dtype=float).T[ds]], axis=1)
    indptr = np.concatenate([np.zeros(2 * n, dtype=np.int64), np.arange(2 * n + 1) * (e + q)])
    return sp.csc_matrix((vals.ravel(), rows.ravel(), indptr), shape=(n * (e + q), 4 * n))


def _staged_step_rows(n: int, a_k: FloatArray, b_k: FloatArray) -> tuple[sp.csc_matrix, FloatArray]:
    """The staged G's rows A_k p(k) <= b_k of each step k = 1..N (a_k (N,q,2), b_k
    (N,q); the inactive ones, b = inf, left out): rows (r, 4N) on the variables of p(k),
    2N + 2(k - 1) and the next, and their right-hand sides."""
    active = np.isfinite(b_k)
    steps, _ = np.nonzero(active)
    a_rows = a_k[active]
    r = len(steps)
    rows = np.repeat(np.arange(r), 2)
    cols = (2 * n + 2 * steps[:, None] + np.arange(2)).ravel()
    g = sp.csc_matrix((a_rows.ravel(), (rows, cols)), shape=(r, 4 * n))
    return g, b_k[active]


_staged_cache: dict[tuple[int, float, bytes], tuple[sp.csc_matrix, sp.csc_matrix]] = {}


def _staged_matrices(
    n: int, dt: float, region: ConvexRegion
) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """Dynamics equality matrix (2N x 4N) and region rows (N E x 4N); cached per shape."""
    key = (n, dt, region.A.tobytes() + region.b.tobytes())
    hit = _staged_cache.get(key)
    if hit is not None:
        return hit
    nu = 2 * n
    eye2 = sp.identity(2)
    # rows k: p(k+1) - p(k) - dt u(k) = 0 (p(0) = p0 moves to the right-hand side)
    du = -dt * sp.identity(nu)
    dp = sp.identity(nu) - sp.kron(sp.eye(n, k=-1), eye2)
    a_eq = sp.hstack([du, dp], format="csc")
    g_mat = sp.hstack(
        [sp.csc_matrix((n * len(region.b), nu)), sp.kron(sp.identity(n), region.A)], format="csc"
    )
    _staged_cache[key] = (a_eq, g_mat)
    return a_eq, g_mat
