"""compose.yaml, the Dockerfile, the compose deployment overlays and the pure parts of tt/compose_smoke.py.

The stack itself is brought up in containers by tests/integration/test_compose_stack.py; these tests hold
the files to what that run relies on, so a broken file fails here in a second, naming what is wrong."""

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from ruamel.yaml import YAML  # comes with check-jsonschema

from interfaces import graph, keys
from runtime.deployment import ConfigError, bus_config, load_deployment, overlay
from tt import compose_smoke as smoke

REPO = Path(__file__).resolve().parents[2]
OVERLAID = {"configs/compose/sim.toml": "configs/sim.toml", "configs/compose/lab.toml": "configs/lab.toml"}


def load() -> dict:
    return YAML(typ="safe").load((REPO / "compose.yaml").read_text())


# ---- compose.yaml ----------------------------------------------------------------------------------------
def test_compose_file_matches_the_compose_specification():
    result = subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec",
                             str(REPO / "compose.yaml")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_compose_v1_can_read_it():
    """Debian's docker-compose 1.29 has no top-level `name` and refuses unknown top-level keys."""
    assert set(load()) <= {"services", "secrets", "x-service"}


def test_every_container_is_the_projects_image_on_the_host_network():
    services = load()["services"]
    assert set(services) == {graph.ROUTER, *(s.name for s in graph.SERVICES)}
    for name, svc in services.items():
        assert svc["image"] == "tt-stack:latest", name
        assert svc["build"]["args"]["BASE"].startswith("${TT_BASE_IMAGE:-python:3.11"), name
        assert svc["network_mode"] == "host", name
        assert "ports" not in svc, f"{name}: host networking publishes nothing (compose v1 refuses both)"
        for dep in svc.get("depends_on", []):
            assert dep in services, (name, dep)
    assert services[graph.ROUTER]["command"][:2] == ["tt", "router"]
    assert "lab" not in services["sim_bridge"]["profiles"]  # in the lab the world is not started


def test_every_container_gets_only_its_own_identitys_secrets():
    doc = load()
    for name, svc in doc["services"].items():
        targets = sorted(s["target"] for s in svc["secrets"])
        expected = ["ca.pem", f"{name}.key", f"{name}.password", f"{name}.pem"]
        if name == graph.ROUTER:
            expected.append("users.txt")  # only the listener checks passwords
        assert targets == sorted(expected), name
        for secret in svc["secrets"]:
            file = doc["secrets"][secret["source"]]["file"]
            assert file == "${TT_CREDENTIALS:-./credentials}/" + secret["target"], (name, secret)


def test_every_command_and_config_referenced_exists():
    for name, svc in load()["services"].items():
        command = svc["command"]
        module = command[2] if command[:2] == ["python", "-m"] else "tt.cli"
        assert importlib.util.find_spec(module) is not None, (name, module)
        for profile in svc["profiles"]:
            config = re.sub(r"\$\{TT_DEPLOYMENT:-\w+\}", profile, command[command.index("--config") + 1])
            assert (REPO / config).is_file(), (name, config)


# ---- the Dockerfile --------------------------------------------------------------------------------------
def test_dockerfile_takes_its_base_as_an_argument_and_bakes_in_no_secret():
    text = (REPO / "Dockerfile").read_text()
    assert "ARG BASE=python:3.11-slim" in text
    assert text.count("FROM ${BASE}") == 2  # build stage and runtime stage: no wheels in the final image
    assert "/opt/venv" in text and "${PIP_ARGS}" in text
    ignored = (REPO / ".dockerignore").read_text().split()
    for pattern in ("**/*.key", "**/*.password", "**/users.txt", "credentials", ".venv", ".git"):
        assert pattern in ignored, pattern


def test_the_image_is_searched_for_every_credential_file_name_and_compose_names_it():
    names = smoke.credential_names()
    assert {"ca.pem", "users.txt", "planner.key", "planner.password", "router.key", "tt.password"} <= set(names)
    assert all(svc["image"] == smoke.IMAGE for svc in load()["services"].values())


def test_the_build_context_holds_what_the_image_installs():
    for name in smoke.CONTEXT_PATHS:
        assert (REPO / name).exists(), name


# ---- the deployment overlays -----------------------------------------------------------------------------
@pytest.mark.parametrize("compose_path,base_path", OVERLAID.items())
def test_compose_deployment_equals_its_base_outside_bus_and_router(compose_path, base_path):
    merged, base = load_deployment(REPO / compose_path), load_deployment(REPO / base_path)
    for doc in (merged, base):
        doc.pop("_path")
    assert {k: v for k, v in merged.items() if k not in ("bus", "router")} == \
        {k: v for k, v in base.items() if k not in ("bus", "router")}
    assert merged["planner"] == base["planner"]  # the fitted bounce and latencies come along


@pytest.mark.parametrize("compose_path", OVERLAID)
def test_compose_services_are_tls_clients_of_the_router_with_credentials_from_secrets(compose_path):
    doc = load_deployment(REPO / compose_path)
    bus = bus_config(doc)
    assert bus.mode == "client" and bus.listen == ()
    assert bus.connect == ("tls/127.0.0.1:7447",) and doc["router"]["listen"] == ["tls/127.0.0.1:7447"]
    assert bus.credentials == "/run/secrets"


def test_overlay_merges_tables_key_by_key_and_replaces_the_rest():
    base = {"bus": {"mode": "peer", "listen": ["tcp/127.0.0.1:0"]}, "planner": {"seed": 0, "ball": {"a": 1, "b": 2}}}
    top = {"bus": {"mode": "client", "listen": []}, "planner": {"ball": {"b": 3}}}
    assert overlay(base, top) == {"bus": {"mode": "client", "listen": []},
                                  "planner": {"seed": 0, "ball": {"a": 1, "b": 3}}}
    assert base["planner"]["ball"] == {"a": 1, "b": 2}  # the base is not changed


def test_extends_chains_and_is_relative_to_the_file(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "base.toml").write_text('[planner]\nseed = 1\nlatency_ns = 5\n[vision]\nsource = "sim"\n')
    (tmp_path / "a" / "mid.toml").write_text('extends = "../base.toml"\n[planner]\nseed = 2\n')
    (tmp_path / "a" / "top.toml").write_text(f'extends = "{tmp_path / "a" / "mid.toml"}"\n[vision]\nsource = "x"\n')
    doc = load_deployment(tmp_path / "a" / "top.toml")
    assert doc["planner"] == {"seed": 2, "latency_ns": 5} and doc["vision"] == {"source": "x"}
    assert doc["_path"] == tmp_path / "a" / "top.toml" and "extends" not in doc


def test_a_relative_credentials_folder_stays_relative_to_the_file_that_names_it(tmp_path):
    (tmp_path / "top").mkdir()
    (tmp_path / "base.toml").write_text('[bus]\ncredentials = "creds"\n')
    (tmp_path / "top" / "inherits.toml").write_text('extends = "../base.toml"\n')
    (tmp_path / "top" / "own.toml").write_text('extends = "../base.toml"\n[bus]\ncredentials = "mine"\n')
    inherited = bus_config(load_deployment(tmp_path / "top" / "inherits.toml")).credentials
    assert Path(inherited).resolve() == (tmp_path / "creds").resolve()
    assert bus_config(load_deployment(tmp_path / "top" / "own.toml")).credentials == str(tmp_path / "top" / "mine")


@pytest.mark.parametrize("text,message", [
    ('extends = "missing.toml"\n', r"extends: base deployment file .*missing.toml not found"),
    ('extends = 3\n', r"extends: expected the path of a base deployment file, got 3"),
    ('extends = "self.toml"\n', r"extends: 'self.toml' makes a cycle"),
])
def test_a_bad_extends_is_refused_naming_the_file(tmp_path, text, message):
    path = tmp_path / "self.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_deployment(path)
    assert str(path) in str(info.value)


def test_a_cycle_through_two_files_is_refused(tmp_path):
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="makes a cycle"):
        load_deployment(tmp_path / "a.toml")


# ---- tt/compose_smoke.py ---------------------------------------------------------------------------------
def test_smoke_overlay_is_the_compose_deployment_on_its_port_in_lockstep(tmp_path):
    (tmp_path / "compose").mkdir()
    shutil.copy(REPO / "configs/sim.toml", tmp_path / "sim.toml")
    shutil.copy(REPO / "configs/compose/sim.toml", tmp_path / "compose" / "sim.toml")
    path = tmp_path / "compose" / "smoke.toml"
    path.write_text(smoke.smoke_overlay(17447, "lockstep"))
    doc, compose = load_deployment(path), load_deployment(REPO / "configs/compose/sim.toml")
    assert bus_config(doc).connect == ("tls/127.0.0.1:17447",) and doc["router"]["listen"] == ["tls/127.0.0.1:17447"]
    assert doc["sim_bridge"] == {**compose["sim_bridge"], "mode": "lockstep"}
    assert doc["planner"] == compose["planner"] and doc["wam_driver"] == compose["wam_driver"]


def test_lab_overlay_is_the_compose_lab_deployment_on_its_port(tmp_path):
    (tmp_path / "compose").mkdir()
    shutil.copy(REPO / "configs/lab.toml", tmp_path / "lab.toml")
    shutil.copy(REPO / "configs/compose/lab.toml", tmp_path / "compose" / "lab.toml")
    path = tmp_path / "compose" / f"{smoke.LAB_DEPLOYMENT}.toml"
    path.write_text(smoke.lab_overlay(17447))
    doc, compose = load_deployment(path), load_deployment(REPO / "configs/compose/lab.toml")
    assert bus_config(doc).connect == ("tls/127.0.0.1:17447",) and doc["router"]["listen"] == ["tls/127.0.0.1:17447"]
    assert {k: v for k, v in doc.items() if k not in ("bus", "router", "_path")} == \
        {k: v for k, v in compose.items() if k not in ("bus", "router", "_path")}


def test_compose_override_mounts_the_smoke_deployments_into_every_service(tmp_path):
    services = [graph.ROUTER, *(s.name for s in graph.SERVICES)]
    deployments = {smoke.SMOKE_DEPLOYMENT: tmp_path / "a.toml", smoke.LAB_DEPLOYMENT: tmp_path / "b.toml"}
    override = smoke.compose_override(services, tmp_path, "tt-base:x", "--no-index", deployments)
    assert set(override["services"]) == set(services)
    for svc in override["services"].values():
        assert svc["volumes"] == [f"{tmp_path / 'a.toml'}:/app/configs/compose/smoke.toml:ro",
                                  f"{tmp_path / 'b.toml'}:/app/configs/compose/smoke_lab.toml:ro"]
        assert svc["network_mode"] == "host" and svc["build"]["args"] == {"BASE": "tt-base:x", "PIP_ARGS": "--no-index"}
        assert svc["build"]["context"] == str(tmp_path)


def test_apt_source_reads_deb822_and_one_line_sources_and_skips_security():
    deb822 = ("Types: deb\n# a comment\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\n"
              "Components: main\n\nTypes: deb\nURIs: http://mirror.example/debian-security\n"
              "Suites: bookworm-security\nComponents: main\n")
    assert smoke.apt_source([deb822]) == "http://mirror.example/debian"
    security_first = deb822.split("\n\n")[1] + "\n\n" + deb822.split("\n\n")[0]
    assert smoke.apt_source([security_first]) == "http://mirror.example/debian"
    one_line = "deb http://sec.example/debian-security bookworm-security main\n" \
               "deb [arch=amd64] http://other.example/debian bookworm main contrib\n"
    assert smoke.apt_source(["", one_line]) == "http://other.example/debian"
    with pytest.raises(smoke.SmokeError, match="no apt source for Debian bookworm"):
        smoke.apt_source(["deb http://x.example/ubuntu jammy main\n"])


def test_requirements_are_the_projects_dependencies_and_its_build_backend():
    reqs = smoke.requirements({"build-system": {"requires": ["setuptools>=68"]},
                               "project": {"dependencies": ["numpy>=1.26", "eclipse-zenoh>=1.0"]}})
    assert reqs == ["setuptools>=68", "wheel", "numpy>=1.26", "eclipse-zenoh>=1.0"]


@pytest.mark.parametrize("identity", [*(s.name for s in graph.services_in("sim")), graph.OPERATOR.name])
def test_each_control_put_is_on_a_key_its_identity_publishes_and_others_may_not(identity):
    from tt.security_check import forged_keys

    key = smoke.control_put(identity)
    participant = graph.OPERATOR if identity == graph.OPERATOR.name else graph.service(identity)
    assert keys.topic_for(key).key in {link.key for link in participant.publishes if "sim" in link.profiles}
    assert "*" not in key
    others = [i for i in (*(s.name for s in graph.SERVICES), graph.OPERATOR.name) if i != identity]
    assert any(key in forged_keys(other) for other in others)  # the same put by another identity is a forgery


def test_tally_counts_each_ball_once_and_not_the_launchers_faults():
    tally = smoke.Tally()
    for ball_id, outcome in [(1, "returned"), (1, "missed"), (2, "missed"), (3, "bad_serve"), (4, "returned")]:
        tally.add(ball_id, outcome)
    assert (tally.served, tally.returned) == (3, 2)


def test_compose_command_prefers_the_plugin_then_v1():
    assert smoke.compose_command(True, "/usr/bin/docker-compose") == ["docker", "compose"]
    assert smoke.compose_command(False, "/usr/bin/docker-compose") == ["/usr/bin/docker-compose"]
    with pytest.raises(smoke.NoEngineError, match="neither `docker compose` nor `docker-compose`"):
        smoke.compose_command(False, None)


def test_security_counts_pass_only_when_everything_was_refused_and_every_control_arrived():
    good = smoke.SecurityCounts(logins_tried=4, logins_refused=4, forgeries_sent=150, forgeries_delivered=0,
                                decode_errors_added=0, controls_tried=5, controls_arrived=5)
    assert good.ok()
    for change in ({"logins_refused": 3}, {"forgeries_delivered": 1}, {"decode_errors_added": 2},
                   {"controls_arrived": 4}, {"failures": ["x"]}, {"forgeries_sent": 0}, {"controls_tried": 0,
                                                                                          "controls_arrived": 0}):
        assert not smoke.SecurityCounts(**{**good.__dict__, **change}).ok(), change


def test_lab_counts_need_the_lab_services_only_and_both_reports():
    good = smoke.LabCounts(services=["planner", "router", "vision", "wam_driver"], driver_faults=3,
                           driver_reason="barrett backend cannot open: missing the WAM's CAN interface 'can0'",
                           vision_source_missing=True)
    assert good.failures() == []
    assert "no sim_bridge" in smoke.LabCounts(**{**good.__dict__, "services": [*good.services, "sim_bridge"]}
                                              ).failures()[0]
    assert smoke.LabCounts(**{**good.__dict__, "driver_faults": 0}).failures()
    assert smoke.LabCounts(**{**good.__dict__, "vision_source_missing": False}).failures()
