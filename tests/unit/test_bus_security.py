"""The bus's security settings: credentials on disk, the checks of [bus], and access rules that give each
identity exactly the keys interfaces/graph.py declares for it."""

from __future__ import annotations

import stat
import tomllib
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import NameOID

from interfaces import graph, keys
from runtime.bus_config import IDENTITIES, BusConfig, access_control, session_config
from runtime.credentials import CredentialsError, identity_from
from tt.credentials import write_credentials

REPO = Path(__file__).resolve().parents[2]


def test_credentials_are_private_and_name_their_identity(tmp_path):
    directory = tmp_path / "creds"
    write_credentials(directory, IDENTITIES)
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    files = sorted(p.name for p in directory.iterdir())
    assert "ca.key" not in files and not any("ca" in f and f.endswith(".key") for f in files)
    for path in directory.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    users = dict(line.split(":", 1) for line in (directory / "users.txt").read_text().split())
    assert sorted(users) == sorted(IDENTITIES)
    for name in IDENTITIES:
        identity = identity_from(directory, name)
        assert identity.password == users[name]
        cert = x509.load_pem_x509_certificate(identity.certificate.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
    assert len(set(users.values())) == len(users), "every identity has its own password"


def test_missing_credentials_name_what_is_missing(tmp_path):
    with pytest.raises(CredentialsError, match="no credentials for 'planner'.*--credentials DIR"):
        BusConfig(connect=("tls/127.0.0.1:7447",)).identity("planner")
    write_credentials(tmp_path, ("planner",))
    (tmp_path / "planner.key").unlink()
    with pytest.raises(CredentialsError, match=r"planner\.key is missing"):
        identity_from(tmp_path, "planner")
    with pytest.raises(CredentialsError, match="vision"):
        identity_from(tmp_path, "vision")


def test_a_secured_bus_takes_only_tls_endpoints():
    with pytest.raises(ValueError, match="carries no identity"):
        BusConfig(connect=("tcp/127.0.0.1:7447",))
    assert BusConfig(connect=("tcp/127.0.0.1:7447",), auth="none").auth == "none"
    with pytest.raises(ValueError, match="bus.auth"):
        BusConfig(auth="password")


@pytest.mark.parametrize("path", ["configs/sim.toml", "configs/lab.toml"])
def test_every_shipped_deployment_authenticates(path):
    bus = tomllib.loads((REPO / path).read_text())["bus"]
    assert bus.get("auth", "tls") == "tls"
    assert all(e.startswith("tls/") for e in bus["connect"] + bus.get("listen", []))


def test_access_rules_deny_by_default_and_grant_each_identity_its_declared_keys():
    acl = access_control()
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    granted: dict[str, dict[str, set[str]]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            for rule_id in policy["rules"]:
                rule = rules[rule_id]
                if "ingress" in rule["flows"] and rule["permission"] == "allow":
                    for message in rule["messages"]:
                        granted.setdefault(subject, {}).setdefault(message, set()).update(rule["key_exprs"])
    assert all(s["cert_common_names"] == [s["id"]] for s in acl["subjects"])
    assert granted["router"]["put"] == {"**"}, "the router forwards only what its own ingress rules passed"
    for participant in (*graph.SERVICES, graph.OPERATOR):
        assert granted[participant.name]["put"] == {link.key for link in participant.publishes}
        if participant is not graph.OPERATOR:
            assert granted[participant.name]["declare_subscriber"] == {link.key for link in participant.subscribes}
            assert granted[participant.name]["liveliness_token"] == {keys.alive_key(participant.name)}
    assert granted["tt"]["put"] == {keys.SIM_SERVE}, "the operator's tools never command the arm"
    assert [n for n, g in granted.items() if keys.SIM_WAM_TORQUE in g.get("put", ())] == ["wam_driver"]


def test_a_listening_session_checks_passwords_and_every_session_applies_the_rules(tmp_path):
    write_credentials(tmp_path, IDENTITIES)
    bus = BusConfig(mode="peer", connect=("tls/127.0.0.1:7447",), listen=("tls/127.0.0.1:0",),
                    credentials=str(tmp_path))
    cfg = session_config(bus, bus.identity("vision"))
    tls = cfg["transport"]["link"]["tls"]
    assert tls["enable_mtls"] and tls["connect_certificate"].endswith("vision.pem")
    assert cfg["transport"]["auth"]["usrpwd"]["user"] == "vision"
    assert cfg["transport"]["auth"]["usrpwd"]["dictionary_file"].endswith("users.txt")
    assert cfg["access_control"] == access_control()
    open_bus = BusConfig(connect=("tcp/127.0.0.1:7447",), auth="none")
    assert "transport" not in session_config(open_bus, None)
