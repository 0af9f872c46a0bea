"""The wire protocol: every key and message of a swarm, in one place.

All keys live under ``drhcc/<swarm>/``. Payloads are msgpack maps carrying the schema
version ``v``, the step ``k``, the sim time ``t`` [s] and the sender ``id``; vectors are
lists of floats [m] or [m/s].

| key (under drhcc/<swarm>/)     | from  | fields (besides v, k, t)                              |
|--------------------------------|-------|-------------------------------------------------------|
| ``robot/<id>/pose``            | sim   | id, p [m]                                             |
| ``sim/world``                  | sim   | ids (robots in the world at step k, world order),     |
|                                |       | tiles (the tile index of each one's position)         |
| ``agent/<id>/tile/<tx>/<ty>/`` | agent | id, p [m]; u, uk: its plan of step uk (B1, C3); under |
| ``position``                   |       | the tile of p (``agents.geometry.tiles``)             |
| ``agent/<id>/process/<p>/``    | agent | id, c [m], neighbours, mass, cost (B4); <p>: the      |
| ``centroid``                   |       | process's token <pid>-<nonce>-<host>; to neighbours'  |
| ``agent/<id>/plan``            | agent | id, u (N x 2) [m/s], fallback, cost, status, dropped,  |
|                                |       | compute [s], stale, timings     (C2, C3)              |
| ``agent/<id>/bye``             | agent | id, holder (its token's <pid>-<nonce>-<host>): a     |
|                                |       | graceful departure, just before the token goes        |
| ``sim/scenario``               | sim   | region, density, params, ids, positions, step_timeout,|
|                                |       | tiles (the grid: x0, y0 [m], side [m], nx, ny); sim:  |
|                                |       | the nonce of the simulator's token alive/sim/<nonce>  |
| ``sim/control``                | sim   | cmd ("stop"), sim: the sender's token nonce; agents   |
|                                |       | obey only the scenario's simulator, at a plausible k  |
| ``sim/metrics``                | sim   | residual [m], J, H_star, missed, dropped              |
| ``sim/faults``                 | sim   | faults: the link-fault table in force (runtime faults)|
| ``fault/request``              | any   | event (a plan entry), after [s], span [s], nonce      |
| ``fault/reply/<nonce>``        | sim   | ok, text, event (as stamped with its sim time)        |
| ``alive/<id>/<nonce>``         | both  | liveliness tokens (no payload); the sim's id is "sim" |

A ``pose``, ``position``, ``centroid`` or ``plan`` payload may also be a batch: a list
of such maps, for robots of one process, the key's robot first (``batches``,
``unpack_batch``; docs/architecture.md, "Batches").

Everything from the network is untrusted: ``decode`` refuses payloads over
``MAX_PAYLOAD`` bytes, unpacks with msgpack's size limits, checks the schema and that
every number is finite, and that the id in the payload is the one in the key. A refused
payload raises ``ProtocolError`` with a short ``reason`` that callers count. A
well-formed message is then checked against what the receiver knows
(``agents.net.trust``: its reasons, such as ``wrong_position`` and ``forged_control``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import msgpack

from agents.errors import DrhccError
from agents.values import boolean, integer, number, string

VERSION = 1
MAX_PAYLOAD = 64 * 1024  # [bytes]
MAX_ARRAY = 4096
MAX_MAP = 64
MAX_STR = 256
#: at most this many robots' messages in one payload (a batch; ``batches``)
BATCH_ENTRIES = 32
#: the kinds a process sends for all the robots it hosts at once, as batches
BATCHED = ("pose", "position", "centroid", "plan")


class ProtocolError(DrhccError, ValueError):
    """A payload that is dropped; ``reason`` is one of the counted drop reasons."""

    exit_code = 1  # the sender's fault, not the user's input

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def key(swarm: str, *parts: object) -> str:
    """``drhcc/<swarm>/<part>/<part>...``."""
    return "/".join(["drhcc", swarm, *(str(p) for p in parts)])


# --- field checkers: (value, field name) -> the value, or ProtocolError("schema") ---------
# --- ("non_finite" for a nan or inf); the scalar rules are agents.values' ------------


def _schema(message: str) -> ProtocolError:
    return ProtocolError("schema", message)


def _non_finite(message: str) -> ProtocolError:
    return ProtocolError("non_finite", message)


def _int(v: Any, name: str) -> int:
    if type(v) is int:  # fast path: the common case, checked on every sample
        return v
    return integer(v, name, _schema)


def _num(v: Any, name: str) -> float:
    if type(v) is float and math.isfinite(v):  # fast path, as for _int
        return v
    return number(v, name, _schema, non_finite=_non_finite)


def _opt_num(v: Any, name: str) -> float | None:
    return None if v is None else _num(v, name)


def _bool(v: Any, name: str) -> bool:
    return boolean(v, name, _schema)


def _str(v: Any, name: str) -> str:
    return string(v, name, _schema)


def _point(v: Any, name: str) -> list[float]:
    if type(v) is list and len(v) == 2 and type(v[0]) is float and type(v[1]) is float:
        if math.isfinite(v[0]) and math.isfinite(v[1]):  # fast path, as for _int
            return v
    if not isinstance(v, list) or len(v) != 2:
        raise ProtocolError("schema", f"{name}: expected a point [x, y]")
    return [_num(v[0], f"{name}[0]"), _num(v[1], f"{name}[1]")]


def _points(v: Any, name: str) -> list[list[float]]:
    if not isinstance(v, list):
        raise ProtocolError("schema", f"{name}: expected a list of points")
    # fast path: msgpack gives floats as float; one pass over the flat values
    if all(
        type(p) is list and len(p) == 2 and type(p[0]) is float and type(p[1]) is float for p in v
    ):
        if not all(math.isfinite(p[0]) and math.isfinite(p[1]) for p in v):
            raise ProtocolError("non_finite", f"{name}: a point has nan or inf")
        return v
    return [_point(p, f"{name}[{i}]") for i, p in enumerate(v)]


def points(v: Any, name: str) -> list[list[float]]:
    """A list of points [[x, y], ...] of finite floats, checked (``schema``,
    ``non_finite``): for a position's plan ``u``, which the schema takes as any list and
    whoever uses it checks (most receivers do not: only neighbours' plans are used)."""
    return _points(v, name)


def _list(v: Any, name: str) -> list[Any]:
    if type(v) is not list:
        raise ProtocolError("schema", f"{name}: expected a list")
    return v


def _nums(v: Any, name: str) -> list[float]:
    if not isinstance(v, list):
        raise ProtocolError("schema", f"{name}: expected a list of numbers")
    return [_num(x, f"{name}[{i}]") for i, x in enumerate(v)]


def _ids(v: Any, name: str) -> list[int]:
    if not isinstance(v, list):
        raise ProtocolError("schema", f"{name}: expected a list of ids")
    if all(type(rid) is int for rid in v):  # fast path: a world's ids every step
        return v
    return [_int(rid, f"{name}[{i}]") for i, rid in enumerate(v)]


def _map(v: Any, name: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ProtocolError("schema", f"{name}: expected a map")
    return v


def _fault_log(v: Any, name: str) -> list[list[Any]]:
    """Link-fault decisions: [kind, key relative to drhcc/<swarm>/, step k] each."""
    if not isinstance(v, list):
        raise ProtocolError("schema", f"{name}: expected a list of decisions")
    for i, d in enumerate(v):
        if not (isinstance(d, list) and len(d) == 3):
            raise ProtocolError("schema", f"{name}[{i}]: a decision is [kind, key, k]")
        _str(d[0], f"{name}[{i}][0]"), _str(d[1], f"{name}[{i}][1]"), _int(d[2], f"{name}[{i}][2]")
    return v


def _counts(v: Any, name: str) -> dict[str, int]:
    return {_str(k, name): _int(n, f"{name}.{k}") for k, n in _map(v, name).items()}


def _timings(v: Any, name: str) -> dict[str, float]:
    return {_str(k, name): _num(n, f"{name}.{k}") for k, n in _map(v, name).items()}


Checker = Callable[[Any, str], Any]
_HEAD: dict[str, Checker] = {"v": _int, "k": _int, "t": _num}

SCHEMAS: dict[str, dict[str, Checker]] = {
    "pose": {"id": _int, "p": _point},
    "world": {"ids": _ids, "tiles": _ids},
    "position": {"id": _int, "p": _point},
    "centroid": {"id": _int, "c": _point, "neighbours": _ids, "mass": _num, "cost": _num},
    "plan": {
        "id": _int,
        "u": _points,
        "fallback": _bool,
        "cost": _opt_num,
        "status": _str,
        "dropped": _int,
        "compute": _num,
    },
    "control": {"cmd": _str},
    "bye": {"id": _int, "holder": _str},
    "scenario": {
        "swarm": _str,
        "region": _points,
        "density": _map,
        "params": _map,
        "ids": _ids,
        "positions": _points,
        "step_timeout": _num,
        "tiles": _map,
    },
    "faults": {"faults": _map},
    "inject": {"event": _map, "after": _num, "nonce": _str},
    "injected": {"ok": _bool, "text": _str, "event": _map},
    "metrics": {
        "residual": _num,
        "J": _num,
        "H_star": _opt_num,
        "missed": _ids,
        "dropped": _counts,
    },
}
#: fields a sender may add that receivers ignore unless they know them
OPTIONAL: dict[str, dict[str, Checker]] = {
    # rx, rx_bytes: samples and bytes the robot's process has received so far, divided
    # by the robots it hosts (the simulator takes their rate per step)
    "plan": {
        "timings": _timings,
        "stale": _int,
        "faults": _counts,
        "fault_log": _fault_log,
        "rx": _num,
        "rx_bytes": _num,
        # real time: the ages [s of sim time] of the neighbours' data the plan used, and
        # the robot's timer so far: ticks due, and those skipped (overruns)
        "ages": _nums,
        "ticks": _int,
        "overruns": _int,
    },
    # the window's length [s] from the stamped start (absent: to the end of the run)
    "inject": {"span": _num, "host": _str},  # host: the requester's (signals need it)
    # robot id -> [pid, host] of the process holding its token (process faults)
    "injected": {"pids": _map},
    # sim: the nonce of the simulator's token (alive/sim/<sim>), whose controls count
    # clock: "lockstep" (absent) or "realtime", at ``speed`` sim seconds per wall second
    "scenario": {"faults": _map, "stale_limit": _int, "sim": _str, "clock": _str, "speed": _num},
    # the simulator names itself in everything only it publishes to agents
    # due: in a close, the robots whose centroids of step k are still to come
    "control": {"sim": _str, "due": _ids},
    "pose": {"sim": _str},
    "world": {"sim": _str},
    "faults": {"sim": _str},
    # the cell was cut from this step's position of every robot in the world
    "centroid": {"exact": _bool},
    # a position also carries the robot's latest plan (made at step uk), so neighbours
    # need not subscribe to plans at all: one message fewer per robot and step. Its
    # points are checked where it is used (``points``): most receivers never use it
    "position": {"u": _list, "uk": _int},
}
#: optional fields that come together or not at all
TOGETHER: dict[str, tuple[str, ...]] = {"position": ("u", "uk")}


#: every kind's required fields, the head's first
_FIELDS = {kind: {**_HEAD, **schema} for kind, schema in SCHEMAS.items()}


def message(kind: str, k: int, t: float, **fields: Any) -> dict[str, Any]:
    """One message of ``kind`` as a map; fields must match SCHEMAS[kind] (checked)."""
    msg = {"v": VERSION, "k": int(k), "t": float(t), **fields}
    _validate(kind, msg)
    return msg


def encode(kind: str, k: int, t: float, **fields: Any) -> bytes:
    """msgpack bytes of one message; fields must match SCHEMAS[kind] (checked)."""
    return pack(message(kind, k, t, **fields))


def pack(msg: Mapping[str, Any] | list[dict[str, Any]]) -> bytes:
    """msgpack bytes of a message made by ``message``, or of a batch of them."""
    return msgpack.packb(msg, use_bin_type=True)


def batches(msgs: list[dict[str, Any]]) -> list[tuple[int, bytes]]:
    """(first robot id, payload) per payload carrying msgs (made by ``message``, of one
    kind, robots of one process), at most BATCH_ENTRIES each: a lone message goes as
    itself, more as a batch; its key names the first robot (``unpack_batch``)."""
    chunks = [msgs[i : i + BATCH_ENTRIES] for i in range(0, len(msgs), BATCH_ENTRIES)]
    return [(c[0]["id"], pack(c[0] if len(c) == 1 else c)) for c in chunks]


def unpack_batch(raw: bytes | bytearray | memoryview, key_id: int) -> list[Any]:
    """The entries of a payload that may be a batch (``batches``), not yet checked (see
    ``check``): the payload's one message, or the batch's messages. A batch has at most
    BATCH_ENTRIES entries, each robot once; the key's robot is the first entry, or the
    one message (``id_mismatch``)."""
    data = unpack(raw)
    if type(data) is dict:  # fast path: one message (every sample of a lone robot)
        if data.get("id") != key_id:
            raise ProtocolError("id_mismatch", f"key says {key_id}, payload {data.get('id')}")
        return [data]
    entries = data if isinstance(data, list) else [data]
    if not 0 < len(entries) <= BATCH_ENTRIES:
        raise ProtocolError("schema", f"a batch of {len(entries)} (1 to {BATCH_ENTRIES})")
    ids = [m.get("id") if isinstance(m, dict) else None for m in entries]
    if ids[0] != key_id:
        raise ProtocolError("id_mismatch", f"key says {key_id}, payload {ids[0]}")
    if len(set(map(repr, ids))) != len(ids):
        raise ProtocolError("schema", "a robot twice in a batch")
    return entries


def check(kind: str, msg: Any) -> dict[str, Any]:
    """A message unpacked by ``unpack_batch``, checked against SCHEMAS[kind]."""
    return _validate(kind, msg)


def decode_batch(
    kind: str, raw: bytes | bytearray | memoryview, key_id: int
) -> list[dict[str, Any]]:
    """Every message of a payload that may be a batch, checked (one bad: ProtocolError)."""
    return [check(kind, entry) for entry in unpack_batch(raw, key_id)]


def unpack(raw: bytes | bytearray | memoryview) -> Any:
    """Hardened msgpack unpack: size cap first, then msgpack's own limits."""
    data = bytes(raw)
    if len(data) > MAX_PAYLOAD:
        raise ProtocolError("too_large", f"{len(data)} bytes > {MAX_PAYLOAD}")
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_array_len=MAX_ARRAY,
            max_map_len=MAX_MAP,
            max_str_len=MAX_STR,
            max_bin_len=0,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        # ValueError covers ExtraData, FormatError, StackError (nesting) and size limits
        raise ProtocolError("not_msgpack", type(err).__name__) from err


def _validate(kind: str, msg: Mapping[str, Any]) -> dict[str, Any]:
    """msg checked against _FIELDS[kind] and OPTIONAL[kind]: its fields, required first
    then the optional ones it has, in its order; ProtocolError for a missing field, an
    unknown one, or a value its checker refuses."""
    if not isinstance(msg, dict):
        raise ProtocolError("schema", "payload is not a map")
    if msg.get("v") != VERSION:
        raise ProtocolError("version", f"v = {msg.get('v')!r}, expected {VERSION}")
    fields = _FIELDS[kind]
    try:  # a comprehension: this runs for every message a process hears
        out = {name: check(msg[name], name) for name, check in fields.items()}
    except KeyError as err:  # the checkers raise ProtocolError only
        raise ProtocolError("schema", f"missing field {err.args[0]!r}") from None
    if len(out) < len(msg):
        optional = OPTIONAL.get(kind, {})
        for name, value in msg.items():
            if name in out:
                continue
            if name in optional:
                out[name] = optional[name](value, name)
            else:
                raise ProtocolError("schema", f"unknown field {name!r}")
        together = TOGETHER.get(kind, ())
        if together and len({name in out for name in together}) > 1:
            raise ProtocolError("schema", f"{' and '.join(together)} come together")
    return out


def decode(
    kind: str, raw: bytes | bytearray | memoryview, key_id: int | None = None
) -> dict[str, Any]:
    """Check and return one message of ``kind``; ``key_id`` is the id in the key."""
    msg = _validate(kind, unpack(raw))
    if key_id is not None and msg.get("id") != key_id:
        raise ProtocolError("id_mismatch", f"key says {key_id}, payload {msg.get('id')}")
    return msg


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style match of a key against a key expression: ``*`` one chunk, ``**`` any
    number of chunks."""
    pat, parts = pattern.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(parts)
        if pat[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(parts) + 1))
        if j == len(parts):
            return False
        return (pat[i] == "*" or pat[i] == parts[j]) and match(i + 1, j + 1)

    return match(0, 0)


def tile_key(swarm: str, rid: int, tile: tuple[int, int], kind: str) -> str:
    """Where robot rid publishes its ``position`` or ``centroid``: under its tile."""
    return key(swarm, "agent", rid, "tile", tile[0], tile[1], kind)


def tile_selector(swarm: str, tile: tuple[int, int]) -> str:
    """Every robot's positions and centroids published in one tile (``tile_key``)."""
    return key(swarm, "agent", "*", "tile", tile[0], tile[1], "*")


def selector_tile(swarm: str, selector: str) -> tuple[int, int] | None:
    """The tile a ``tile_selector`` names; None for any other selector."""
    parts = selector.split("/")
    if len(parts) != 8:
        return None
    try:
        tile = (int(parts[5]), int(parts[6]))
    except ValueError:
        return None
    return tile if tile_selector(swarm, tile) == selector else None


def process_key(swarm: str, rid: int, process: str) -> str:
    """Where the process ``process`` (its tokens' ``<pid>-<nonce>-<host>``) publishes the
    centroids of the robots it hosts, robot rid's first: heard by the processes hosting
    their neighbours (``process_selector``)."""
    return key(swarm, "agent", rid, "process", process, "centroid")


def process_selector(swarm: str, process: str) -> str:
    """Every centroid the process ``process`` publishes (``process_key``)."""
    return key(swarm, "agent", "*", "process", process, "centroid")


def key_process(full_key: str) -> str | None:
    """The process a ``process_key`` names; None for any other key."""
    parts = full_key.split("/")
    return parts[5] if len(parts) == 7 and parts[4] == "process" else None


def parse_key(swarm: str, full_key: str) -> tuple[str, int | None] | None:
    """(kind, robot id) of a swarm key: ``agent/3/plan`` -> ("plan", 3),
    ``agent/3/tile/1/2/position`` -> ("position", 3), ``agent/3/process/<p>/centroid``
    -> ("centroid", 3); None if foreign.

    Raises ProtocolError("bad_key") for a key under the swarm with a malformed id.
    """
    parts = full_key.split("/")
    if len(parts) < 3 or parts[0] != "drhcc" or parts[1] != swarm:
        return None
    rest = parts[2:]
    if len(rest) == 6 and rest[0] == "agent" and rest[2] == "tile":
        rest = [rest[0], rest[1], rest[5]]  # agent/<id>/tile/<tx>/<ty>/<kind>
    elif len(rest) == 5 and rest[0] == "agent" and rest[2] == "process" and rest[4] == "centroid":
        rest = [rest[0], rest[1], rest[4]]  # agent/<id>/process/<process>/centroid
    if len(rest) == 3 and rest[0] in ("agent", "robot"):
        try:
            rid = int(rest[1])
        except ValueError as err:
            raise ProtocolError("bad_key", full_key) from err
        if rid < 0 or (rest[0] == "robot") != (rest[2] == "pose"):  # robot/<id>/ has poses only
            raise ProtocolError("bad_key", full_key)
        return rest[2], rid
    if len(rest) == 2 and rest[0] == "sim":
        return rest[1], None
    return None


class DropCounter(Counter[str]):
    """Dropped payloads by reason (``too_large``, ``not_msgpack``, ``schema``, ...)."""

    def drop(self, reason: str) -> None:
        self[reason] += 1
