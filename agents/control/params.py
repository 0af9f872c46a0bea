"""Controller parameters shared by every controller (docs/algorithm.md sections 3-6)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from agents.errors import DrhccError
from agents.values import choice, integer, number, positive

CONTROLLERS = ("drhcc", "crhcc", "lloyd", "lqr")
QP_FORMS = ("sparse", "dense")
#: how robots with bodies are kept apart: ``bvc``, every predicted position in the
#: robot's buffered Voronoi cell (docs/algorithm.md, "Bodies"); ``none``, not at all;
#: ``auto``, ``bvc`` for robots with a radius and ``none`` for points
SAFETY = ("auto", "bvc", "none")
#: the only parameters that may be inf (inf drops their constraint)
MAY_BE_INF = ("kappa", "eps")


class ParamsError(DrhccError, ValueError):
    """Controller parameters that cannot be used; the one-line message names the key."""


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
    radius  every robot's body radius r [m]; 0: points
    safety  "auto", "bvc" or "none" (SAFETY): how bodies are kept apart
    replan_accel  in real time with bodies, how fast a robot may change the plan it
            announced [m/s^2]: a new plan moves its position at lead tau ticks by at
            most a dt^2 (tau^2 - (tau - d)^2) / 2, d ticks after the last
            (agents.control.tube)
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
    radius: float = 0.0
    safety: str = "auto"
    replan_accel: float = 1.0

    @classmethod
    def from_mapping(
        cls, raw: Mapping[str, Any], where: str | Mapping[str, str] = ""
    ) -> ControllerParams:
        """Validated parameters from plain values (a TOML table, a wire message); a key
        left out keeps its default.

        The rules, all of them: kind in CONTROLLERS, qp_form in QP_FORMS; every other
        value a positive number (int or float, never a bool), not nan, finite but for
        kappa and eps; horizon and update_every integers with horizon >= 2 and
        1 <= update_every < horizon; no unknown keys. ``where`` is the prefix of a key's
        name in messages (``"params."``), or a prefix per key (``{"dt": "timing.", ...}``).
        Raises ParamsError naming the key.
        """

        def name(key: str) -> str:
            return (where if isinstance(where, str) else where.get(key, "")) + key

        known = [f.name for f in fields(cls)]
        for key in raw:
            if key not in known:
                raise ParamsError(f"{name(key)}: unknown key (known: {', '.join(sorted(known))})")
        d = cls()
        v = {key: raw.get(key, getattr(d, key)) for key in known}
        inf_hint = f"only {name('kappa')} and {name('eps')} may be inf"
        kind = choice(v["kind"], name("kind"), ParamsError, CONTROLLERS, "controller")
        qp_form = choice(v["qp_form"], name("qp_form"), ParamsError, QP_FORMS, "form")
        safety = choice(v["safety"], name("safety"), ParamsError, SAFETY, "safety")
        radius = number(v["radius"], name("radius"), ParamsError)
        if radius < 0:
            raise ParamsError(f"{name('radius')}: must be >= 0 m, got {radius:g} (0: points)")
        numbers = {
            key: positive(
                v[key], name(key), ParamsError, allow_inf=key in MAY_BE_INF, inf_hint=inf_hint
            )
            for key in (
                "xi",
                "eta",
                "sigma",
                "kappa",
                "eps",
                "u_max",
                "lloyd_gain",
                "dt",
                "replan_accel",
            )
        }
        horizon = integer(v["horizon"], name("horizon"), ParamsError)
        if horizon < 2:
            raise ParamsError(
                f"{name('horizon')}: must be at least 2 steps, got {horizon} (set N >= 2)"
            )
        every = integer(v["update_every"], name("update_every"), ParamsError)
        if not 1 <= every < horizon:
            raise ParamsError(
                f"{name('update_every')}: must satisfy 1 <= update_every < horizon = {horizon}, "
                f"got {every} (lower it or raise {name('horizon')})"
            )
        return cls(
            kind=kind,
            qp_form=qp_form,
            horizon=horizon,
            update_every=every,
            radius=radius,
            safety=safety,
            **numbers,
        )

    @property
    def h_c(self) -> float:
        """Update period h_c = m dt [s]."""
        return self.update_every * self.dt

    @property
    def delta(self) -> float:
        """Compatibility bound delta = h_c^2 kappa [m] (inf when kappa is inf)."""
        return self.h_c**2 * self.kappa

    @property
    def buffered(self) -> bool:
        """Whether every robot keeps to its buffered Voronoi cell (``safety``)."""
        return self.safety == "bvc" or (self.safety == "auto" and self.radius > 0)

    @property
    def terminal_half_width(self) -> float:
        """Half-width sqrt(eps / (2 sigma)) [m] of the terminal box inscribed in the ellipse."""
        return math.sqrt(self.eps / (2.0 * self.sigma))
