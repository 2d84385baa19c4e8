"""The one Zenoh configuration builder of every node, tool, test and benchmark.

A Zenoh configuration is a set of settings, config paths to values
(``"listen/endpoints": ["tcp/127.0.0.1:7447"]``):

- :func:`settings`: the base every spp session shares: its mode, explicit
  ``listen`` and ``connect`` endpoints (a peer's default would listen on every
  interface, so the listen list is always written, empty or not), multicast
  scouting off unless asked, optionally gossip scouting off and
  ``listen/exit_on_failure`` (a session whose port is taken fails loudly).
- :func:`session_config`: a :class:`zenoh.Config` of those settings plus
  ``extra`` ones, inserted in order (the security layer's TLS and access
  control, :meth:`~spp_service.security.zenoh_security.ZenohSecurity.settings`).
- :func:`insert`: more settings into a config.
- :func:`document`: the same settings as one nested JSON document (a file for
  ``zenohd -c`` or ``ZENOH_CONFIG``); :func:`from_document` opens one as a config.

Every refusal by Zenoh is a :class:`~spp_service.errors.ConfigError` naming the
path it refused. Nothing here knows a PKI or a cell: those layers sit above.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any, Literal

import zenoh

from spp_service.errors import ConfigError

#: The session modes spp uses.
ZenohMode = Literal["peer", "client", "router"]

__all__ = [
    "ZenohMode",
    "document",
    "from_document",
    "insert",
    "session_config",
    "settings",
]


def settings(
    mode: ZenohMode | str,
    *,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast_scouting: bool = False,
    gossip_scouting: bool | None = None,
    exit_on_failure: bool = False,
) -> dict[str, Any]:
    """The base settings (config path → value) of a session in ``mode``.

    ``listen``/``connect``: Zenoh locators (``tcp/HOST:PORT``, ``tls/HOST:PORT``);
    ``gossip_scouting``: None leaves Zenoh's default; ``exit_on_failure``: a
    listener that cannot bind ends the session's opening with an error.
    """
    out: dict[str, Any] = {
        "mode": str(mode),
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "scouting/multicast/enabled": bool(multicast_scouting),
    }
    if gossip_scouting is not None:
        out["scouting/gossip/enabled"] = bool(gossip_scouting)
    if exit_on_failure:
        out["listen/exit_on_failure"] = True
    return out


def insert(conf: zenoh.Config, values: Mapping[str, Any]) -> zenoh.Config:
    """Insert ``values`` (config path → JSON-able value) into ``conf`` in order and
    return it; ConfigError naming the first path Zenoh refuses."""
    for path, value in values.items():
        try:
            conf.insert_json5(path, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh refused {path}: {exc}") from exc
    return conf


def session_config(
    mode: ZenohMode | str,
    *,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    multicast_scouting: bool = False,
    gossip_scouting: bool | None = None,
    exit_on_failure: bool = False,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A :class:`zenoh.Config` of :func:`settings` and then ``extra`` (e.g. TLS and
    access control); ConfigError naming a path Zenoh refuses."""
    base = settings(
        mode,
        listen=listen,
        connect=connect,
        multicast_scouting=multicast_scouting,
        gossip_scouting=gossip_scouting,
        exit_on_failure=exit_on_failure,
    )
    conf = insert(zenoh.Config(), base)
    return insert(conf, extra or {})


def document(*parts: Mapping[str, Any]) -> dict[str, Any]:
    """The settings of ``parts`` (later ones win) as one nested JSON document:
    ``{"listen/endpoints": [...]}`` becomes ``{"listen": {"endpoints": [...]}}``;
    a path into a value that is not an object raises ConfigError."""
    doc: dict[str, Any] = {}
    for part in parts:
        for path, value in part.items():
            *parents, leaf = path.split("/")
            node = doc
            for name in parents:
                child = node.setdefault(name, {})
                if not isinstance(child, dict):
                    raise ConfigError(f"zenoh config path {path}: {name} is not an object")
                node = child
            if isinstance(value, Mapping) and isinstance(node.get(leaf), dict):
                node[leaf] = {**node[leaf], **value}
            else:
                node[leaf] = json.loads(json.dumps(value))  # a copy, JSON-able or TypeError
    return doc


def from_document(doc: Mapping[str, Any] | str) -> zenoh.Config:
    """A :class:`zenoh.Config` of a whole document (a mapping, or JSON5 text as in a
    config file); ConfigError if Zenoh refuses it."""
    text = doc if isinstance(doc, str) else json.dumps(doc)
    try:
        return zenoh.Config.from_json5(text)
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh refused the config document: {exc}") from exc
