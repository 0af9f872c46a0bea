"""CRHCC: Problem 1, one sparse QP over all robots (docs/algorithm.md section 5).

    H = sum_{k=1..N} dt [ sum_{(i,j) in E} xi ||p_i(k) - p_j(k) + d_ij||^2
                          + sum_i xi ||p_i(k) - C_i||^2 ]
      + sum_{i,k} dt eta ||u_i(k)||^2 + sum_i sigma ||p_i(N) - C_i||^2

with each Delaunay edge of E counted once. With e_i = p_i - C_i and d_ij = C_j - C_i the
stage term is dt xi e^T (L + I) e, L the graph Laplacian: a banded sparse Hessian.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from agents.arrays import FloatArray
from agents.control.bodies import buffered_rows
from agents.control.params import ControllerParams
from agents.control.qp import QPData, QPResult, QPSolver
from agents.geometry.region import ConvexRegion


def centralised_cost(
    params: ControllerParams,
    p0: FloatArray,
    controls: FloatArray,
    centroids: FloatArray,
    edges: Sequence[tuple[int, int]],
) -> float:
    """H of controls (n,N,2) [m/s] from positions p0 (n,2) [m], by the formula above."""
    p = p0[:, None, :] + params.dt * np.cumsum(controls, axis=1)  # (n,N,2)
    e = p - centroids[:, None, :]
    stage = params.xi * np.sum(e**2)
    for i, j in edges:
        stage += params.xi * np.sum((e[i] - e[j]) ** 2)
    return float(
        params.dt * stage
        + params.dt * params.eta * np.sum(controls**2)
        + params.sigma * np.sum(e[:, -1, :] ** 2)
    )


def build_centralised(
    params: ControllerParams,
    region: ConvexRegion,
    p0: FloatArray,
    centroids: FloatArray,
    edges: Sequence[tuple[int, int]],
) -> QPData:
    """Staged QP: x = [u(k,i,axis) for k<N, then p(k,i,axis) for k=1..N]."""
    n_rob, n = len(p0), params.horizon
    size = 2 * n_rob * n
    lap = sp.lil_matrix((n_rob, n_rob))
    for i, j in edges:
        lap[i, i] += 1.0
        lap[j, j] += 1.0
        lap[i, j] -= 1.0
        lap[j, i] -= 1.0
    q_stage = params.dt * params.xi * sp.kron(lap.tocsr() + sp.identity(n_rob), sp.identity(2))
    q_last = q_stage + params.sigma * sp.identity(2 * n_rob)
    q_p = sp.block_diag([q_stage] * (n - 1) + [q_last])
    hess = sp.block_diag(
        [2.0 * params.dt * params.eta * sp.identity(size), 2.0 * q_p], format="csc"
    )
    c_flat = np.tile(centroids.ravel(), n)
    c = np.concatenate([np.zeros(size), -2.0 * (q_p @ c_flat)])
    block = 2 * n_rob
    a_eq = sp.hstack(
        [
            -params.dt * sp.identity(size),
            sp.identity(size) - sp.kron(sp.eye(n, k=-1), sp.identity(block)),
        ],
        format="csc",
    )
    b_eq = np.zeros(size)
    b_eq[:block] = p0.ravel()
    g_mat = sp.hstack(
        [
            sp.csc_matrix((n * n_rob * len(region.b), size)),
            sp.kron(sp.identity(n * n_rob), region.A),
        ],
        format="csc",
    )
    h_u = np.tile(region.b, n * n_rob)
    if params.buffered:  # every robot's buffered cell, as in its own Problem 2
        safe_g, safe_h = _buffered_block(p0, edges, n, params.radius)
        g_mat = sp.vstack([g_mat, safe_g], format="csc")
        h_u = np.concatenate([h_u, safe_h])
    x_l = np.concatenate([np.full(size, -params.u_max), np.full(size, -np.inf)])
    x_u = np.concatenate([np.full(size, params.u_max), np.full(size, np.inf)])
    if math.isfinite(params.terminal_half_width):
        last = slice(size + (n - 1) * block, 2 * size)
        x_l[last] = centroids.ravel() - params.terminal_half_width
        x_u[last] = centroids.ravel() + params.terminal_half_width
    return QPData(
        P=hess,
        c=c,
        A=a_eq,
        b=b_eq,
        G=g_mat,
        h_l=np.full(len(h_u), -np.inf),
        h_u=h_u,
        x_l=x_l,
        x_u=x_u,
    )


def _buffered_block(
    p0: FloatArray, edges: Sequence[tuple[int, int]], n: int, radius: float
) -> tuple[sp.csc_matrix, FloatArray]:
    """Rows a^T p_i(k) <= b, k = 1..N, of every robot's buffered cell against each of its
    neighbours (``agents.control.bodies.buffered_rows``; both directions of every edge), on the
    staged variables: p_i(k) is 2 n_rob N + 2 n_rob k + 2 i (+1 for y)."""
    n_rob = len(p0)
    size = 2 * n_rob * n
    pairs = [(i, j) for i, j in edges] + [(j, i) for i, j in edges]
    a = np.zeros((len(pairs), 2))
    b = np.zeros(len(pairs))
    for r, (i, j) in enumerate(pairs):
        rows_a, rows_b = buffered_rows(p0[i], p0[j : j + 1], radius)
        a[r], b[r] = rows_a[0], rows_b[0]
    owners = np.array([i for i, _ in pairs], dtype=np.int64)
    q = len(pairs)
    ks = np.repeat(np.arange(n), q)
    rows = np.repeat(np.arange(n * q), 2)
    cols = size + 2 * n_rob * np.repeat(ks, 2) + 2 * np.repeat(np.tile(owners, n), 2)
    cols = cols + np.tile([0, 1], n * q)
    vals = np.tile(a.ravel(), n)
    block = sp.csc_matrix((vals, (rows, cols)), shape=(n * q, 2 * size))
    return block, np.tile(b, n)


def solve_centralised(
    params: ControllerParams,
    region: ConvexRegion,
    p0: FloatArray,
    centroids: FloatArray,
    edges: Sequence[tuple[int, int]],
    solver: QPSolver | None = None,
) -> tuple[FloatArray | None, QPResult]:
    """Plans (n,N,2) [m/s] for all robots, or None with the failed result."""
    data = build_centralised(params, region, p0, centroids, edges)
    result = (solver or QPSolver("sparse")).solve(data)
    if result.x is None:
        return None, result
    n_rob, n = len(p0), params.horizon
    u = result.x[: 2 * n_rob * n].reshape(n, n_rob, 2).transpose(1, 0, 2).copy()
    return u, result
