"""The router's access control of a secure swarm, made from its secure directory.

Zenoh's router checks every message on every link against these rules, by the common
name of the certificate the link was opened with; anything not allowed is dropped
there, before it reaches anyone (``default_permission: deny``). Who may say what:

| identity  | may put                                  | liveliness token      |
|-----------|------------------------------------------|-----------------------|
| sim       | anything of the swarm (it is the world)  | ``alive/sim/**``      |
| agent     | ``agent/<own id>/**`` only               | ``alive/<own id>/**`` |
| operator  | ``fault/request`` only                   | none                  |

and everyone may subscribe to, ask for and hear what the protocol gives it
(``agents.net.protocol``), nothing else. Keys are written for every swarm name
(``drhcc/*/...``). The rules hold on the router's links, so agents must be clients of
a router (never peers linked to each other), as they are.
"""

from __future__ import annotations

from typing import Any

from agents.net.tls import Identity, SecureDir


def _ke(*parts: str) -> str:
    return "/".join(("drhcc", "*", *parts))


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": keys,
    }


#: what every identity may hear from the router (egress): samples, replies, tokens,
#: queries for the queryables it declared, and the others' declarations. Those must
#: pass: a client's publisher sends only where it has been told of a subscriber, so
#: without them nothing published after the first samples would reach anyone
HEAR = _rule(
    "hear",
    "egress",
    [
        "put",
        "delete",
        "reply",
        "query",
        "liveliness_token",
        "liveliness_query",
        "declare_subscriber",
        "declare_queryable",
        "declare_liveliness_subscriber",
    ],
    [_ke("**")],
)
#: what everyone may declare and ask for (ingress): subscriptions and queries on the
#: protocol's keys, liveliness subscriptions
LISTEN = _rule(
    "listen",
    "ingress",
    ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
    [_ke("**")],
)


def _speak(rid: str, puts: list[str], tokens: list[str], answers: list[str]) -> list[Any]:
    """Ingress rules of one identity: where it may put, hold tokens, answer queries."""
    out = [_rule(f"{rid}-put", "ingress", ["put", "delete"], puts)]
    if tokens:
        out.append(_rule(f"{rid}-token", "ingress", ["liveliness_token"], tokens))
    if answers:
        out.append(_rule(f"{rid}-answer", "ingress", ["declare_queryable", "reply"], answers))
    return out


def _speech(ident: Identity) -> list[dict[str, Any]]:
    rid = f"id-{ident.name}"
    if ident.role == "sim":
        return _speak(rid, [_ke("**")], [_ke("alive", "sim", "**")], [_ke("**")])
    if ident.role == "operator":
        return _speak(rid, [_ke("fault", "request")], [], [])
    own = [_ke("agent", str(r), "**") for r in ident.robots]
    tokens = [_ke("alive", str(r), "**") for r in ident.robots]
    # an agent declares one queryable for every tile and one for its own process's
    # centroids, but may reply only with its own robots' samples
    queryables = [_ke("agent", "*", "tile", "**"), _ke("agent", "*", "process", "**")]
    return _speak(rid, own, tokens, []) + [
        _rule(f"{rid}-queryable", "ingress", ["declare_queryable"], queryables),
        _rule(f"{rid}-reply", "ingress", ["reply"], own),
    ]


def access_control(secure: SecureDir) -> dict[str, Any]:
    """The ``access_control`` section of the router's zenoh config."""
    rules = [HEAR, LISTEN]
    subjects = []
    policies = []
    for ident in secure.identities.values():
        subjects.append({"id": f"id-{ident.name}", "cert_common_names": [ident.cn]})
        own = _speech(ident)
        rules += own
        policies.append(
            {"rules": ["hear", "listen", *(r["id"] for r in own)], "subjects": [f"id-{ident.name}"]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
