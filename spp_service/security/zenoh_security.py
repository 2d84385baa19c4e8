"""Zenoh mutual TLS and access control for a cell, built from its PKI folder.

Transport: every link is ``tls/`` with mutual authentication (``enable_mtls``):
the listener asks for the connecting side's certificate, both sides check the
other's chain against the cell's CA (``root_ca_certificate``) and its validity
window, and the connecting side checks the listener's name (the
certificate's subject alternative names). A link whose remote certificate
expires is closed (``close_link_on_expiration``).

Access control (Zenoh's ``access_control``, checked on every node for every
link, by the common name of the certificate at the other end):
``default_permission`` is deny; each role gets allow rules, on *ingress* for
what a subject of that role may send to us (including its declarations:
subscribers, queryables, liveliness tokens and subscribers, queries — without
them nothing is routed to it), and on *egress* for what we may send to it.
Keys (all under ``spp/<cell>/``, docs/design.md §8, the robots' fail-safe
key included):

=========  ==================================================================
robot R    put ``robots/R/state``, ``robots/R/events``, ``robots/R/estop``
           (engage only; the services ignore a release there); liveliness
           token ``robots/R/alive``; queryables and replies on
           ``robots/R/{jobs,status,cancel,reset}``; subscribes to
           ``robots/*/state``, ``robots/*/estop``, ``estop``; watches
           ``robots/*/alive``; queries ``robots/*/status``
operator   queries ``robots/*/{jobs,status,cancel,reset}``; puts ``estop``;
           subscribes to states, events and both e-stop keys; watches alive
observer   queries ``robots/*/status``; subscribes to states and events;
           watches alive. It is sent states, events, status replies and
           liveliness tokens, nothing else
=========  ==================================================================

The config is the same on every node of the cell (the roles file lists every
identity), so a node that routes for others (the ``spp cell`` runner routes
for outside clients) filters what they send exactly as a robot would. What
such a node forwards carries *its* identity on the next link: a robot only
takes states, tokens and replies from the robots themselves (a robot-identity
client's state forwarded by the runner is refused there), while the runner's
own operator rights cover what it forwards of operators' and observers'
requests after its own ingress check. A client-mode session (an operator
tool behind such a node) therefore runs TLS without access control of its
own (``access_control=False``): its one link is to a node that already
filtered everything, and what it forwards would all look like that node's.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from spp_service.errors import ConfigError
from spp_service.security.pki import Identity, Pki, Role
from spp_service.wire import messages as msg
from spp_service.wire import zenoh_config

#: The nine message kinds of Zenoh 1.x access control.
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)

#: The queryables of a robot (cancel and reset: operator-only commands).
ROBOT_QUERYABLES = ("jobs", "status", "cancel", "reset")
#: The request verbs, each asked on ``robots/<robot>/<verb>/<identity>``.
REQUEST_VERBS = ROBOT_QUERYABLES
#: The leaves a robot puts under its own robots/<id>/.
ROBOT_PUTS = ("state", "events", "estop")


def robot_estop_key(cell: str, robot: str) -> str:
    """``spp/<cell>/robots/<robot>/estop``: the robot's fail-safe engage (never a release)."""
    return f"{msg.cell_prefix(cell)}/robots/{robot}/estop"


def all_robot_estops_key(cell: str) -> str:
    """Selector of every robot's fail-safe engage key: ``spp/<cell>/robots/*/estop``."""
    return f"{msg.cell_prefix(cell)}/robots/*/estop"


def _rule(rule_id: str, messages: Iterable[str], flow: str, keys: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": list(keys),
    }


def _watch_rules(prefix: str, who: str, reads: Iterable[str]) -> list[dict[str, Any]]:
    """Ingress rules of a subject that reads ``reads`` leaves and watches liveliness."""
    return [
        _rule(
            f"{who}-subscribes",
            ["declare_subscriber"],
            "ingress",
            [f"{prefix}/{leaf}" for leaf in reads],
        ),
        _rule(
            f"{who}-watches-alive",
            ["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            [f"{prefix}/robots/*/alive"],
        ),
    ]


def acl_config(
    cell: str,
    roles: Mapping[str, Role],
    common_names: Mapping[str, str] | None = None,
    relays: Iterable[str] = (),
) -> dict[str, Any]:
    """The ``access_control`` section for a cell whose identities have ``roles``.

    ``common_names`` gives each identity's current certificate common name
    (default: the name itself); only those are subjects, so no other
    certificate of the CA gets anything. ``relays`` are operators that may
    forward every identity's requests (module docstring). Rules are keyed to
    the identity *name*. Raises ConfigError if the cell name cannot be a key
    chunk, no identity exists, or a relay is no operator.
    """
    try:
        prefix = msg.cell_prefix(cell)
    except ValueError as exc:
        raise ConfigError(f"cell: {exc}") from exc
    if not roles:
        raise ConfigError("the PKI lists no identity: nobody could talk to anybody")
    cns = dict(common_names or {})
    relay_names = sorted(set(relays))
    for name in relay_names:
        if roles.get(name) is not Role.OPERATOR:
            raise ConfigError(f"relay {name!r}: only an operator may relay")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def policy(pid: str, own: list[dict[str, Any]], shared: list[str], sids: list[str]) -> None:
        rules.extend(own)
        policies.append({"id": pid, "rules": [r["id"] for r in own] + shared, "subjects": sids})

    def subject(name: str) -> str:
        sid = f"id-{name}"
        subjects.append({"id": sid, "cert_common_names": [cns.get(name, name)]})
        return sid

    sids = {name: subject(name) for name in sorted(roles)}
    robots = sorted(n for n, r in roles.items() if r is Role.ROBOT)
    operators = sorted(n for n, r in roles.items() if r is Role.OPERATOR)
    observers = sorted(n for n, r in roles.items() if r is Role.OBSERVER)

    # What a node may send to robots and operators: everything of the cell
    # (what reaches them was checked on ingress where it entered the cell).
    rules.append(_rule("to-members", ALL_MESSAGES, "egress", [f"{prefix}/**"]))
    # What a node may send to observers: what they may read, and the robots'
    # status queryables (so that their queries are routed at all).
    rules.append(
        _rule(
            "to-observers-data",
            ["put"],
            "egress",
            [f"{prefix}/robots/*/{x}" for x in ("state", "events")],
        )
    )
    rules.append(
        _rule(
            "to-observers-status",
            ["declare_queryable"],
            "egress",
            [f"{prefix}/robots/*/status/**"],
        )
    )
    rules.append(
        _rule(
            "to-observers-alive",
            ["liveliness_token", "reply"],
            "egress",
            [f"{prefix}/robots/*/alive"],
        )
    )

    for robot in robots:
        own = f"{prefix}/robots/{robot}"
        policy(
            f"robot-{robot}",
            [
                _rule(
                    f"robot-{robot}-puts",
                    ["put"],
                    "ingress",
                    [f"{own}/{leaf}" for leaf in ROBOT_PUTS],
                ),
                _rule(f"robot-{robot}-alive", ["liveliness_token"], "ingress", [f"{own}/alive"]),
                # its queryables in any form (bare, /* or /**) and its replies to them
                _rule(
                    f"robot-{robot}-serves",
                    ["declare_queryable", "reply"],
                    "ingress",
                    [f"{own}/{leaf}/**" for leaf in REQUEST_VERBS],
                ),
                _rule(
                    f"robot-{robot}-asks-status",
                    ["query"],
                    "ingress",
                    [f"{prefix}/robots/*/status/{robot}"],
                ),
            ],
            [],
            [sids[robot]],
        )
    if robots:
        reads = ["robots/*/state", "robots/*/estop", "estop/**"]
        policy(
            "robots",
            _watch_rules(prefix, "robots", reads),
            ["to-members"],
            [sids[r] for r in robots],
        )
    for op in operators:
        policy(
            f"operator-{op}",
            [
                _rule(
                    f"operator-{op}-commands",
                    ["query"],
                    "ingress",
                    [f"{prefix}/robots/*/{verb}/{op}" for verb in REQUEST_VERBS],
                ),
                _rule(
                    f"operator-{op}-estop",
                    ["put"],
                    "ingress",
                    [f"{prefix}/estop", f"{prefix}/estop/{op}"],
                ),
            ],
            [],
            [sids[op]],
        )
    if operators:
        reads = ["robots/*/state", "robots/*/events", "robots/*/estop", "estop/**"]
        policy(
            "operators",
            _watch_rules(prefix, "operators", reads),
            ["to-members"],
            [sids[o] for o in operators],
        )
    if relay_names:
        policy(
            "relays",
            [
                _rule(
                    "relays-forward",
                    ["query"],
                    "ingress",
                    [f"{prefix}/robots/*/{verb}/*" for verb in REQUEST_VERBS],
                ),
                _rule("relays-forward-estop", ["put"], "ingress", [f"{prefix}/estop/*"]),
            ],
            [],
            [sids[r] for r in relay_names],
        )
    for obs in observers:
        policy(
            f"observer-{obs}",
            [
                _rule(
                    f"observer-{obs}-asks-status",
                    ["query"],
                    "ingress",
                    [f"{prefix}/robots/*/status/{obs}"],
                ),
                _rule(
                    f"to-observer-{obs}-replies",
                    ["reply"],
                    "egress",
                    [f"{prefix}/robots/*/status/{obs}"],
                ),
            ],
            [],
            [sids[obs]],
        )
    if observers:
        policy(
            "observers",
            _watch_rules(prefix, "observers", ["robots/*/state", "robots/*/events"]),
            ["to-observers-data", "to-observers-status", "to-observers-alive"],
            [sids[o] for o in observers],
        )
    used = {rid for p in policies for rid in p["rules"]}
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [r for r in rules if r["id"] in used],
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class ZenohSecurity:
    """Mutual TLS and access control of one identity of a cell's PKI.

    ``pki_dir`` needs ``ca.pem``, ``roles.json`` and the identity's
    ``<name>.pem``/``<name>.key`` (the CA key is not needed).
    ``access_control``: False only for a client-mode session (see above).
    """

    pki_dir: Path
    identity: str
    cell: str
    access_control: bool = True

    def load(self) -> tuple[Identity, dict[str, Role]]:
        """The identity and every role; ConfigError naming what is missing."""
        pki = Pki(Path(self.pki_dir), self.cell)
        return pki.identity(self.identity), pki.roles()

    def settings(self) -> dict[str, Any]:
        """Zenoh config paths → values (for ``insert_json5`` or a JSON5 file)."""
        pki = Pki(Path(self.pki_dir), self.cell)
        ident = pki.identity(self.identity)
        records = pki.records()
        ca = str(Path(self.pki_dir).resolve() / "ca.pem")
        cert, key = str(ident.cert.resolve()), str(ident.key.resolve())
        out: dict[str, Any] = {
            # TLS links only: no plain TCP listener (a peer's default) that gossip
            # could advertise, and no plain link that stands in for a TLS one
            "transport/link/protocols": ["tls"],
            "transport/link/tls": {
                "root_ca_certificate": ca,
                "listen_certificate": cert,
                "listen_private_key": key,
                "connect_certificate": cert,
                "connect_private_key": key,
                "enable_mtls": True,
                "verify_name_on_connect": True,
                "close_link_on_expiration": True,
            },
        }
        if self.access_control:
            out["access_control"] = acl_config(
                self.cell,
                {n: r.role for n, r in records.items()},
                pki.common_names(),
                pki.relays(),
            )
        return out

    def apply(self, zconf: zenoh.Config) -> None:
        """Insert TLS and access control into ``zconf``; ConfigError if Zenoh refuses.

        A whole session's config is
        ``session_config(mode, listen=..., connect=..., extra=security.settings())``
        (:func:`spp_service.wire.zenoh_config.session_config`)."""
        zenoh_config.insert(zconf, self.settings())


def zenoh_file(
    security: ZenohSecurity,
    mode: str,
    listen: Iterable[str],
    connect: Iterable[str],
    folder_as: str | None = None,
    *,
    gossip_scouting: bool | None = None,
    exit_on_failure: bool = False,
) -> dict[str, Any]:
    """A whole Zenoh config (for ``zenohd -c``, ``ZENOH_CONFIG``, the Zenoh tools) of one
    identity: mode, ``tls/`` endpoints, multicast scouting off, TLS and access control
    (:func:`spp_service.wire.zenoh_config.document`; ``gossip_scouting`` and
    ``exit_on_failure`` as in :func:`~spp_service.wire.zenoh_config.settings`).

    ``folder_as`` writes the PKI folder's path as it will be on the target
    machine (e.g. ``/etc/spp/pki``) instead of where it is read now.
    """
    listen, connect = list(listen), list(connect)
    check_endpoints([*listen, *connect], True, "endpoint")
    secure = security.settings()
    tls = dict(secure["transport/link/tls"])
    if folder_as is not None:
        here = str(Path(security.pki_dir).resolve())
        tls = {k: v.replace(here, folder_as) if isinstance(v, str) else v for k, v in tls.items()}
    base = zenoh_config.settings(
        mode,
        listen=listen,
        connect=connect,
        gossip_scouting=gossip_scouting,
        exit_on_failure=exit_on_failure,
    )
    return zenoh_config.document(base, {**secure, "transport/link/tls": tls})


def check_endpoints(endpoints: Iterable[str], secure: bool, what: str) -> None:
    """A secured session uses ``tls/`` endpoints only; ConfigError naming the first other."""
    if not secure:
        return
    for ep in endpoints:
        if not ep.startswith("tls/"):
            raise ConfigError(
                f"{what} {ep!r}: a session with a PKI speaks TLS only (tls/HOST:PORT); "
                "plain endpoints would let anyone in"
            )
