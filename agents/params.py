"""Controller parameters shared by every controller (ALGORITHM.md sections 3-6)."""

from __future__ import annotations

import math
from dataclasses import dataclass

CONTROLLERS = ("drhcc", "crhcc", "lloyd", "lqr")
QP_FORMS = ("sparse", "dense")


@dataclass(frozen=True)
class ControllerParams:
    """Weights, limits and timing.

    xi      coupling and centroid weight [1/s]   (Q = xi T^T T)
    eta     input weight [s]                     (R_i = eta I)
    sigma   terminal weight [1]                  (G_i = sigma I)
    kappa   compatibility constant [1/s^2]: |p - phat|_inf <= delta = h_c^2 kappa [m]; inf drops it
    eps     terminal level: sigma ||p(N) - C||^2 <= eps, as the box |p(N)-C|_inf <=
            sqrt(eps / (2 sigma)) [m]; inf drops it
    u_max   input box |u|_inf <= u_max [m/s]
    dt      integration step [s]
    horizon N steps (h_p = N dt [s])
    update_every m steps (h_c = m dt [s]), 1 <= m < N
    lloyd_gain  k_p of the Lloyd/Cortes law u = -k_p (p - C) [1/s]
    qp_form "sparse" (staged, piqp.SparseSolver) or "dense" (condensed, piqp.DenseSolver)
    """

    kind: str = "drhcc"
    xi: float = 1.0
    eta: float = 0.01
    sigma: float = 1.0
    kappa: float = math.inf
    eps: float = math.inf
    u_max: float = 1.0
    dt: float = 0.01
    horizon: int = 10
    update_every: int = 1
    lloyd_gain: float = 10.0
    qp_form: str = "sparse"

    @property
    def h_c(self) -> float:
        """Update period h_c = m dt [s]."""
        return self.update_every * self.dt

    @property
    def delta(self) -> float:
        """Compatibility bound delta = h_c^2 kappa [m] (inf when kappa is inf)."""
        return self.h_c**2 * self.kappa

    @property
    def terminal_half_width(self) -> float:
        """Half-width sqrt(eps / (2 sigma)) [m] of the terminal box inscribed in the ellipse."""
        return math.sqrt(self.eps / (2.0 * self.sigma))
