"""The cell PKI (generations, own hosts) and the access control built from it (no network)."""

from __future__ import annotations

import datetime as dt
import json
import shutil
import stat
from pathlib import Path
from typing import Any

import pytest
import zenoh

from spp_service.cli.main import main
from spp_service.errors import ConfigError
from spp_service.security.pki import CA_KEY_MARK, Pki, Role, cert_info
from spp_service.security.zenoh_security import ZenohSecurity, acl_config
from spp_service.wire.zenoh_config import from_document

VERBS = ("jobs", "status", "cancel", "reset")


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_init_writes_ca_identities_roles_and_private_keys(tmp_path: Path) -> None:
    folder = tmp_path / "pki"
    status = main(
        ["pki", "init", str(folder), "--cell", "lab", "--robots", "r1,r2", "--operators",
         "alice", "--observers", "bob", "--hosts", "r1=10.10.0.11,r1=robot1.lab,r2=10.10.0.12"]
    )  # fmt: skip
    assert status == 0
    pki = Pki.open(folder)
    assert pki.cell == "lab"
    assert pki.roles() == {
        "r1": Role.ROBOT,
        "r2": Role.ROBOT,
        "alice": Role.OPERATOR,
        "bob": Role.OBSERVER,
    }
    assert pki.relays() == ["alice"]  # the first operator, by default
    assert pki.ca_key.read_bytes().startswith(CA_KEY_MARK)
    assert _mode(pki.ca_key) == 0o600
    own = {"r1": {"10.10.0.11", "robot1.lab"}, "r2": {"10.10.0.12"}, "alice": set(), "bob": set()}
    for name, hosts in own.items():
        assert _mode(folder / f"{name}.key") == 0o600
        info = cert_info(folder / f"{name}.pem", None)
        assert info.name == f"{name}+1" and not info.expired()  # generation 1
        assert set(info.hosts) == {"localhost", "127.0.0.1", *hosts}  # its own hosts only
    # a second init over it is refused: it would orphan every issued certificate
    with pytest.raises(ConfigError, match="already holds a PKI"):
        Pki.init(folder, "lab", [("r3", Role.ROBOT)])
    # hosts without their identity are refused (they would go into every certificate)
    argv = ["pki", "init", str(tmp_path / "p2"), "--cell", "lab", "--robots", "r1"]
    assert main([*argv, "--operators", "a", "--hosts", "10.10.0.11"]) == 2
    assert main([*argv, "--operators", "a", "--relays", "r1"]) == 2  # a robot never relays


def test_rotation_is_a_new_generation_that_keeps_the_hosts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pki = Pki.init(tmp_path, "lab", [("r1", Role.ROBOT), ("op", Role.OPERATOR)], {"r1": ["h1"]})
    started_with = pki.fingerprint()
    old = tmp_path / "old"
    old.mkdir()
    for f in ("r1.pem", "r1.key"):
        shutil.copy(tmp_path / f, old / f)
    assert main(["pki", "issue", str(tmp_path), "r1", "--role", "robot"]) == 0
    out = capsys.readouterr().out
    assert "generation 2" in out and "r1+2" in out and "systemctl restart spp@" in out
    ident = pki.identity("r1")
    assert ident.generation == 2 and ident.common_name == "r1+2"
    assert pki.fingerprint() != started_with  # a node started before enforces the old ACL
    assert set(cert_info(ident.cert, None).hosts) == {"localhost", "127.0.0.1", "h1"}  # kept
    assert pki.common_names() == {"r1": "r1+2", "op": "op+1"}
    # the access control lists only the current generation
    acl = ZenohSecurity(tmp_path, "op", "lab").settings()["access_control"]
    assert {n for s in acl["subjects"] for n in s["cert_common_names"]} == {"r1+2", "op+1"}
    # new hosts replace the old ones
    pki.issue("r1", Role.ROBOT, ["h2"])
    assert set(cert_info(pki.identity("r1").cert, None).hosts) == {"localhost", "127.0.0.1", "h2"}
    # a node with the new roles.json and the old certificate says so instead of failing later
    for f in ("r1.pem", "r1.key"):
        shutil.copy(old / f, tmp_path / f)
    with pytest.raises(ConfigError, match=r"is 'r1\+1' but roles.json says 'r1\+3'"):
        pki.identity("r1")


def test_show_reports_generation_and_expiry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pki = Pki.init(tmp_path, "lab", [("r1", Role.ROBOT), ("op", Role.OPERATOR)])
    before = cert_info(pki.identity("op").cert, None).serial
    assert main(["pki", "issue", str(tmp_path), "op", "--role", "operator"]) == 0
    assert cert_info(pki.identity("op").cert, None).serial != before  # rotated
    past = dt.datetime.now(dt.UTC) - dt.timedelta(days=30)
    pki.issue("old", Role.OBSERVER, days=1, not_before=past)
    capsys.readouterr()
    assert main(["pki", "show", str(tmp_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    certs = {c["name"]: c for c in doc["certificates"]}
    assert certs["old"]["expired"] and not certs["op"]["expired"]
    assert certs["old"]["role"] == "observer" and certs["r1"]["role"] == "robot"
    assert certs["op"]["generation"] == 2 and certs["op"]["common_name"] == "op+2"
    assert certs["op"]["relay"] is True and certs["r1"]["relay"] is False
    with pytest.raises(ConfigError, match="identity name"):
        pki.issue("a/b", Role.ROBOT)
    with pytest.raises(ConfigError, match="no identity 'ghost'"):
        pki.identity("ghost")
    with pytest.raises(ConfigError, match="only an operator may relay"):
        pki.issue("r1", Role.ROBOT, relay=True)


def test_revocation_retires_the_generation_and_a_reissue_never_repeats_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    Pki.init(tmp_path, "lab", [("r1", Role.ROBOT), ("op", Role.OPERATOR), ("eve", Role.OPERATOR)])
    pki = Pki.open(tmp_path)
    pki.issue("eve", Role.OPERATOR)  # generation 2
    assert main(["pki", "revoke", str(tmp_path), "eve"]) == 0
    out = capsys.readouterr().out
    assert "revoked eve (generation 2" in out and "restart" in out
    assert pki.retired() == {"eve": 2} and not (tmp_path / "eve.key").exists()
    acl = ZenohSecurity(tmp_path, "op", "lab").settings()["access_control"]
    names = {n for s in acl["subjects"] for n in s["cert_common_names"]}
    assert names == {"r1+1", "op+1"}
    assert pki.issue("eve", Role.OPERATOR).common_name == "eve+3"
    assert pki.retired() == {}
    # the whole Zenoh config of an identity, as the deploy files are made, is one Zenoh takes
    capsys.readouterr()
    argv = ["pki", "zenoh-config", str(tmp_path), "--as", "r1", "--listen", "tls/0.0.0.0:7447"]
    assert main([*argv, "--folder-as", "/etc/spp/pki"]) == 0
    text = capsys.readouterr().out
    doc = json.loads(text)
    assert doc["transport"]["link"]["tls"]["connect_certificate"] == "/etc/spp/pki/r1.pem"
    assert doc["access_control"]["default_permission"] == "deny"
    from_document(text)  # raises if Zenoh does not take it
    assert main(["pki", "zenoh-config", str(tmp_path), "--as", "r1", "--listen", "tcp/x:1"]) == 2


def test_a_first_format_roles_file_is_generation_zero(tmp_path: Path) -> None:
    pki = Pki.init(tmp_path, "lab", [("r1", Role.ROBOT), ("op", Role.OPERATOR)], {"r1": ["h1"]})
    # what a PKI of the first format held: common name = name, roles by name
    for name, role in (("r1", Role.ROBOT), ("op", Role.OPERATOR)):
        pki.issue(name, role)
    doc = {"format": "spp-pki/1", "cell": "lab", "identities": {"r1": "robot", "op": "operator"}}
    (tmp_path / "roles.json").write_text(json.dumps(doc))
    assert pki.records()["r1"].generation == 0 and pki.records()["r1"].hosts == ("h1",)
    assert pki.common_names() == {"r1": "r1", "op": "op"}
    rotated = pki.issue("r1", Role.ROBOT)  # written in the new format, hosts kept
    assert rotated.common_name == "r1+1" and rotated.hosts == ("h1",)
    assert json.loads((tmp_path / "roles.json").read_text())["format"] == "spp-pki/2"


# --- the access-control rules, by Zenoh's own key-expression inclusion ------------------


class Acl:
    """What the ACL lets a subject do: Zenoh allows a message if an allow rule's key
    expression *includes* the message's key (default deny)."""

    def __init__(self, acl: dict[str, Any]) -> None:
        self.rules = {r["id"]: r for r in acl["rules"]}
        self.policies = acl["policies"]
        self.subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}

    def allows(self, cn: str, message: str, flow: str, key: str) -> bool:
        for p in self.policies:
            if not any(cn in self.subjects[s] for s in p["subjects"]):
                continue
            for rid in p["rules"]:
                r = self.rules[rid]
                if message not in r["messages"] or flow not in r["flows"]:
                    continue
                if any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
                    return True
        return False


ROLES = {
    "r1": Role.ROBOT,
    "r2": Role.ROBOT,
    "alice": Role.OPERATOR,
    "bob": Role.OPERATOR,
    "cell": Role.OPERATOR,
    "eye": Role.OBSERVER,
}
CNS = {n: f"{n}+4" for n in ROLES}


def test_requests_are_allowed_on_the_requesters_own_sub_key_only() -> None:
    acl = Acl(acl_config("lab", ROLES, CNS, relays=["cell"]))
    P = "spp/lab/robots"

    def query(who: str, key: str) -> bool:
        return acl.allows(CNS[who], "query", "ingress", key)

    for verb in VERBS:
        assert query("alice", f"{P}/r1/{verb}/alice")
        assert not query("alice", f"{P}/r1/{verb}/bob")  # another's identity
        assert not query("alice", f"{P}/r1/{verb}")  # a bare key: no identity
        assert not query("alice", f"{P}/r1/{verb}/*")  # a wildcard is not an identity
        assert not query("alice", f"{P}/*/{verb}/**")
        assert query("cell", f"{P}/r1/{verb}/alice")  # the relay forwards anyone's
        assert not query("cell", f"{P}/r1/{verb}")
        assert query("eye", f"{P}/r2/{verb}/eye") is (verb == "status")
        assert query("r1", f"{P}/r2/{verb}/r1") is (verb == "status")
        assert not query("r1", f"{P}/r2/{verb}/alice")
    assert not query("eye", f"{P}/r1/status/alice")
    assert not query("eye", f"{P}/r1/status")
    # a generation that is not the current one is nobody
    assert not acl.allows("alice+3", "query", "ingress", f"{P}/r1/jobs/alice")
    assert not acl.allows("alice", "query", "ingress", f"{P}/r1/jobs/alice")


def test_estop_puts_and_the_robots_own_keys() -> None:
    acl = Acl(acl_config("lab", ROLES, CNS, relays=["cell"]))

    def put(who: str, key: str) -> bool:
        return acl.allows(CNS[who], "put", "ingress", key)

    assert put("alice", "spp/lab/estop") and put("alice", "spp/lab/estop/alice")
    assert not put("alice", "spp/lab/estop/bob") and not put("alice", "spp/lab/estop/*")
    assert put("cell", "spp/lab/estop/alice")  # forwarded for a client
    for who in ("eye", "r1"):
        assert not put(who, "spp/lab/estop") and not put(who, f"spp/lab/estop/{who}")
    assert put("r1", "spp/lab/robots/r1/estop") and not put("r1", "spp/lab/robots/r2/estop")
    for leaf in ("state", "events"):
        assert put("r1", f"spp/lab/robots/r1/{leaf}") and not put("r1", f"spp/lab/robots/r2/{leaf}")
        assert not put("alice", f"spp/lab/robots/r1/{leaf}")
    # a robot serves its own queryables, in any form, and replies on them only
    r1 = CNS["r1"]
    for form in ("", "/*", "/**"):
        assert acl.allows(r1, "declare_queryable", "ingress", f"spp/lab/robots/r1/jobs{form}")
        assert not acl.allows(r1, "declare_queryable", "ingress", f"spp/lab/robots/r2/jobs{form}")
    assert acl.allows(r1, "reply", "ingress", "spp/lab/robots/r1/status/alice")
    assert not acl.allows(r1, "reply", "ingress", "spp/lab/robots/r2/status/alice")
    # services and operators may subscribe both e-stop keys; observers neither
    for who in ("r1", "alice"):
        for key in ("spp/lab/estop", "spp/lab/estop/*", "spp/lab/estop/**"):
            assert acl.allows(CNS[who], "declare_subscriber", "ingress", key)
    assert not acl.allows(CNS["eye"], "declare_subscriber", "ingress", "spp/lab/estop/*")
    # observers are sent what they may read, and their own status replies only
    eye = CNS["eye"]
    assert acl.allows(eye, "put", "egress", "spp/lab/robots/r1/state")
    assert not acl.allows(eye, "put", "egress", "spp/lab/estop")
    assert acl.allows(eye, "declare_queryable", "egress", "spp/lab/robots/r1/status/*")
    assert acl.allows(eye, "reply", "egress", "spp/lab/robots/r1/status/eye")
    assert not acl.allows(eye, "reply", "egress", "spp/lab/robots/r1/status/alice")
    assert not acl.allows(eye, "reply", "egress", "spp/lab/robots/r1/jobs/eye")


def test_acl_refuses_a_relay_that_is_no_operator() -> None:
    with pytest.raises(ConfigError, match="only an operator may relay"):
        acl_config("lab", ROLES, CNS, relays=["r1"])
    with pytest.raises(ConfigError, match="no identity"):
        acl_config("lab", {})


def test_security_settings_need_the_identity_files(tmp_path: Path) -> None:
    pki = Pki.init(tmp_path, "lab", [("r1", Role.ROBOT)])
    tls = ZenohSecurity(tmp_path, "r1", "lab").settings()["transport/link/tls"]
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert Path(tls["root_ca_certificate"]) == pki.ca_cert.resolve()
    (tmp_path / "r1.key").unlink()
    with pytest.raises(ConfigError, match=r"r1\.key is missing"):
        ZenohSecurity(tmp_path, "r1", "lab").settings()
