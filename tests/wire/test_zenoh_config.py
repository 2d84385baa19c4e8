"""The one Zenoh config builder: its settings, its documents, and two real sessions."""

from __future__ import annotations

import queue

import pytest
import zenoh

from spp_service.errors import ConfigError
from spp_service.wire.zenoh_config import (
    document,
    from_document,
    insert,
    session_config,
    settings,
)


def test_the_base_settings_always_name_both_endpoint_lists_and_scouting() -> None:
    base = settings("peer")
    assert base == {
        "mode": "peer",
        "listen/endpoints": [],  # a peer's default would listen on every interface
        "connect/endpoints": [],
        "scouting/multicast/enabled": False,
    }
    router = settings(
        "router", listen=("tls/127.0.0.1:1",), gossip_scouting=False, exit_on_failure=True
    )
    assert router["listen/endpoints"] == ["tls/127.0.0.1:1"]
    assert router["scouting/gossip/enabled"] is False and router["listen/exit_on_failure"]


def test_a_document_nests_the_paths_and_later_parts_win() -> None:
    doc = document(
        settings("client", connect=["tcp/127.0.0.1:9"]),
        {"transport/link/tls": {"enable_mtls": True}, "scouting/multicast/enabled": True},
        {"transport/link/tls": {"verify_name_on_connect": True}},
    )
    assert doc == {
        "mode": "client",
        "listen": {"endpoints": []},
        "connect": {"endpoints": ["tcp/127.0.0.1:9"]},
        "scouting": {"multicast": {"enabled": True}},
        "transport": {"link": {"tls": {"enable_mtls": True, "verify_name_on_connect": True}}},
    }
    with pytest.raises(ConfigError, match="mode is not an object"):
        document({"mode": "peer"}, {"mode/x": 1})
    assert isinstance(from_document(doc), zenoh.Config)


def test_zenoh_refusals_name_the_path() -> None:
    with pytest.raises(ConfigError, match="zenoh refused mode"):
        session_config("no-such-mode")
    with pytest.raises(ConfigError, match="zenoh refused scouting/multicast/enabled"):
        insert(zenoh.Config(), {"scouting/multicast/enabled": "yes"})
    with pytest.raises(ConfigError, match="config document"):
        from_document('{"mode": 5}')


def _first(got: queue.Queue[bytes], pub: zenoh.Publisher) -> bytes:
    """Put until the subscriber has one sample (its declaration travels first)."""
    for _ in range(200):
        pub.put(b"ping")
        try:
            return got.get(timeout=0.05)
        except queue.Empty:
            continue
    raise AssertionError("no sample reached the listener")


def test_two_sessions_built_here_meet_without_multicast(endpoint: str) -> None:
    got: queue.Queue[bytes] = queue.Queue()
    listener = zenoh.open(session_config("peer", listen=[endpoint], exit_on_failure=True))
    try:
        sub = listener.declare_subscriber("spp/t/probe", lambda s: got.put(s.payload.to_bytes()))
        talker = zenoh.open(session_config("peer", connect=[endpoint]))
        try:
            pub = talker.declare_publisher("spp/t/probe")
            assert _first(got, pub) == b"ping"
            pub.undeclare()
        finally:
            talker.close()
        sub.undeclare()
    finally:
        listener.close()
