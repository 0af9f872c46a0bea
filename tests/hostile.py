"""Hostile traffic: payloads a stranger on the router can put on every key of the protocol.

Each payload is a ``Hostile(key, payload, kind)``; ``kind`` says what it is (``garbage``:
random bytes; ``truncated`` and ``mutated`` msgpack; ``wrong_type``; ``non_finite``;
``huge``; ``deep``; ``oversize``; or a well-formed ``lie``: the right key and plausible
values, the wrong content). ``Barrage(swarm, ids, grid)`` makes them, seeded, for the
step ``k`` the swarm is at.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import msgpack

from agents.net import protocol

#: the message kinds a stranger forges, by key (``{id}``, ``{tx}``, ``{ty}`` filled in)
KEYS = {
    "position": "agent/{id}/tile/{tx}/{ty}/position",
    "centroid": "agent/{id}/tile/{tx}/{ty}/centroid",
    "plan": "agent/{id}/plan",
    "bye": "agent/{id}/bye",
    "pose": "robot/{id}/pose",
    "world": "sim/world",
    "control": "sim/control",
    "scenario": "sim/scenario",
    "metrics": "sim/metrics",
    "faults": "sim/faults",
    "inject": "fault/request",
    "injected": "fault/reply/{nonce}",
}
#: kinds whose payload the stranger mangles; "lie" payloads are well-formed
MANGLED = ("garbage", "truncated", "mutated", "wrong_type", "non_finite", "deep", "oversize")


@dataclass(frozen=True)
class Hostile:
    key: str
    payload: bytes
    kind: str  # one of MANGLED, "huge" or "lie"
    message: str  # the message kind of the key (KEYS)


class Barrage:
    """Seeded hostile payloads against swarm ``swarm`` whose robots are ``ids`` (the
    robots lied about are ``victims``), with horizon ``horizon`` and input bound
    ``u_max`` [m/s]."""

    def __init__(
        self,
        swarm: str,
        ids: list[int],
        victims: list[int],
        horizon: int,
        u_max: float,
        grid_side: int,
        seed: int = 0,
    ) -> None:
        self.swarm = swarm
        self.ids = ids
        self.victims = victims
        self.horizon = horizon
        self.u_max = u_max
        self.grid_side = grid_side
        self.rng = random.Random(seed)

    # -- keys ------------------------------------------------------------------------

    def _key(self, message: str, rid: int | None = None) -> str:
        rng = self.rng
        if rid is None:
            rid = rng.choice([*self.ids, *self.ids, 42, 10**6])  # mostly members
        fields = {
            "id": rid,
            "tx": rng.randrange(self.grid_side),
            "ty": rng.randrange(self.grid_side),
            "nonce": f"n{rng.randrange(10**6)}",
        }
        return protocol.key(self.swarm, KEYS[message].format(**fields))

    @staticmethod
    def _id_of(key: str) -> int | None:
        parts = key.split("/")
        return int(parts[3]) if len(parts) > 3 and parts[2] in ("agent", "robot") else None

    # -- well-formed messages -------------------------------------------------------

    def _message(self, message: str, k: int, rid: int | None) -> dict[str, Any]:
        """A plausible, well-formed message of kind ``message`` about robot rid."""
        rng = self.rng
        p = [rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0)]
        u = [[self.u_max, -self.u_max]] * self.horizon
        bodies: dict[str, dict[str, Any]] = {
            "position": {"id": rid, "p": p, "u": u, "uk": k},
            "centroid": {"id": rid, "c": p, "neighbours": [0, 1], "mass": 0.1, "cost": 0.0},
            "plan": {
                "id": rid,
                "u": u,
                "fallback": False,
                "cost": 0.0,
                "status": "solved",
                "dropped": 0,
                "compute": 0.001,
            },
            "bye": {"id": rid, "holder": "999-forged-elsewhere"},
            "pose": {"id": rid, "p": p},
            "world": {"ids": self.ids[:-1], "tiles": [0] * (len(self.ids) - 1)},
            "control": {"cmd": "stop"},
            "scenario": {
                "swarm": self.swarm,
                "region": [[0, 0], [1, 0], [1, 1]],
                "density": {"kind": "uniform"},
                "params": {},
                "ids": self.ids,
                "positions": [p] * len(self.ids),
                "step_timeout": 1.0,
                "tiles": {},
            },
            "metrics": {"residual": 0.0, "J": 0.0, "H_star": None, "missed": [], "dropped": {}},
            "faults": {"faults": {}},
            "inject": {
                "event": {"kind": "kill", "robots": [rng.choice([42, *self.ids])]},
                "after": 0.0,
                "nonce": f"n{rng.randrange(10**6)}",
                "host": "elsewhere",
            },
            "injected": {"ok": True, "text": "done", "event": {"kind": "kill"}},
        }
        body = bodies[message]
        return {"v": protocol.VERSION, "k": k, "t": k * 0.01, **body}

    def lie(self, k: int) -> Hostile:
        """A well-formed lie: positions off by metres, centroids far away, plans at the
        input bound, steps from the future, a stop, a fault request, a departure."""
        rng = self.rng
        message = rng.choice(["position", "centroid", "plan", "bye", "control", "inject", "pose"])
        rid = rng.choice(self.victims)
        key = self._key(message, rid)
        future = rng.random() < 0.3
        msg = self._message(message, k + (rng.randrange(1, 1000) if future else 0), rid)
        if message in ("position", "pose"):
            msg["p"] = [msg["p"][0] + rng.uniform(1.0, 5.0), msg["p"][1]]  # metres off
        elif message == "centroid":
            msg["c"] = [rng.uniform(-50, 50), rng.uniform(-50, 50)]  # far away
        return Hostile(key, msgpack.packb(msg), "lie", message)

    # -- mangled messages -----------------------------------------------------------

    def mangled(self, k: int, kind: str) -> Hostile:
        rng = self.rng
        message = rng.choice(list(KEYS))
        key = self._key(message)
        good = self._message(message, k, self._id_of(key))
        packed = msgpack.packb(good)
        if kind == "garbage":
            payload = rng.randbytes(rng.randrange(0, 200))
        elif kind == "truncated":
            payload = packed[: rng.randrange(0, len(packed))]
        elif kind == "mutated":
            data = bytearray(packed)
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            payload = bytes(data)
        elif kind == "wrong_type":
            field = rng.choice(list(good))
            good[field] = rng.choice(["seven", [1, "x"], True, {"a": 1}, None, b"\x00"])
            payload = msgpack.packb(good, use_bin_type=True)
        elif kind == "non_finite":
            bad = rng.choice([float("inf"), float("-inf"), float("nan")])
            good["t"] = bad
            for name in ("p", "c"):
                if name in good:
                    good[name] = [bad, 0.5]
            payload = msgpack.packb(good)
        elif kind == "deep":
            payload = b"\x91" * rng.randrange(200, 5000) + b"\xc0"
        elif kind == "oversize":  # an array past msgpack's limit, within the size cap
            good["u" if "u" in good else "extra"] = [0] * (protocol.MAX_ARRAY + 1)
            payload = msgpack.packb(good)
        else:
            raise ValueError(kind)
        return Hostile(key, payload, kind, message)

    def huge(self) -> Hostile:
        message = self.rng.choice(list(KEYS))
        return Hostile(self._key(message), b"\x00" * (protocol.MAX_PAYLOAD + 1), "huge", message)

    def payloads(self, k: int, count: int, huge_every: int = 500) -> Iterator[Hostile]:
        """``count`` payloads about step k: mangled ones of every kind and lies, in a
        seeded mix; one in ``huge_every`` is over the size limit."""
        for i in range(count):
            if i % huge_every == huge_every - 1:
                yield self.huge()
            elif self.rng.random() < 0.25:
                yield self.lie(k)
            else:
                yield self.mangled(k, self.rng.choice(MANGLED))
