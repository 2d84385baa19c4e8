"""A Zenoh router for a cell: the hub every node reaches, with the cell's TLS and access control.

In a cell of many arms a full mesh of peers grows as N²; with a router each
robot PC, operator tool and observer holds one link, to the router
(``mode = "client"``, ``connect = ["tls/<router>:7447"]``), and the router
forwards. It runs Zenoh's own router mode (``zenoh.open`` with ``mode:
"router"``) with:

- mutual TLS with the cell's CA, TLS links only (the same transport settings
  as every node: :class:`~spp_service.security.zenoh_security.ZenohSecurity`);
- the cell's access control (:func:`~spp_service.security.zenoh_security.acl_config`,
  default deny, subjects by ``cert_common_names``), enforced at the router on
  every link: what a client may send is checked on ingress by its
  certificate's name (a robot puts only its own state, an observer cannot
  query ``jobs`` or put ``estop``), what it is sent on egress (an observer
  gets states, events, status replies and liveliness only).

The router's identity (default ``router``) is an identity of the cell's PKI
like any other (``spp pki issue DIR router --role observer --host <its
address>``). Make it an **observer**: the nodes behind the router are
clients that run TLS without access control of their own (their one link
goes to the node that filtered everything, as for an operator tool in client
mode, docs/design.md §8), while any node that does check the router's name
— a peer running the cell's access control — grants it no more than an
observer's rights. The router forwards under its own identity, so a second
router or a peer-mode robot behind it would refuse robot states from it:
one router, clients behind it.

Without a PKI (``insecure``) the router speaks plain TCP with no access
control (debugging only, like ``spp cell --insecure``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from spp_service.errors import ConfigError, ServiceError
from spp_service.security.pki import Pki
from spp_service.security.zenoh_security import ZenohSecurity, check_endpoints, zenoh_file
from spp_service.wire import zenoh_config

__all__ = ["DEFAULT_ROUTER_IDENTITY", "open_router", "router_config"]

#: The router's identity in the cell's PKI unless told otherwise.
DEFAULT_ROUTER_IDENTITY = "router"


def router_config(
    cell: str,
    listen: Sequence[str],
    connect: Sequence[str] = (),
    pki_dir: Path | None = None,
    identity: str = DEFAULT_ROUTER_IDENTITY,
    folder_as: str | None = None,
) -> dict[str, Any]:
    """The whole Zenoh config of the cell's router (JSON-able; ``zenohd -c`` takes it too).

    ``listen``: where clients connect (at least one; ``tls/HOST:PORT`` with a
    PKI); ``connect``: endpoints the router dials itself (usually none);
    ``pki_dir``: the cell's PKI folder (None: plain TCP, no access control);
    ``identity``: the router's certificate there; ``folder_as``: the PKI
    folder's path as written into the config (e.g. ``/etc/spp/pki``).
    Multicast and gossip scouting are off: clients name the router. Raises
    ConfigError for no listen endpoint, a plain endpoint with a PKI, a PKI of
    another cell or a missing identity.
    """
    listen, connect = list(listen), list(connect)
    if not listen:
        raise ConfigError("a router needs at least one listen endpoint (--listen)")
    if pki_dir is None:
        # gossip off too: clients name the router; exit_on_failure: a stopped router
        # must free its port at once for its restart (systemd Restart=)
        base = zenoh_config.settings(
            "router", listen=listen, connect=connect, gossip_scouting=False, exit_on_failure=True
        )
        return zenoh_config.document(base)
    check_endpoints([*listen, *connect], True, "endpoint")
    pki = Pki.open(pki_dir)
    if pki.cell != cell:
        raise ConfigError(f"--pki {pki_dir} is for cell {pki.cell!r}, not {cell!r}")
    security = ZenohSecurity(Path(pki_dir), identity, cell, access_control=True)
    return zenoh_file(
        security,
        "router",
        listen,
        connect,
        folder_as=folder_as,
        gossip_scouting=False,
        exit_on_failure=True,
    )


def open_router(doc: dict[str, Any]) -> zenoh.Session:
    """Open the router session of a :func:`router_config` document.

    Raises ServiceError when Zenoh refuses the config or cannot listen (a
    taken port, a missing certificate file).
    """
    try:
        conf = zenoh_config.from_document(doc)
    except ConfigError as exc:
        raise ServiceError(f"router config: {exc}") from exc
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(doc["listen"]["endpoints"])
        raise ServiceError(f"cannot open the Zenoh router on {where}: {exc}") from exc
