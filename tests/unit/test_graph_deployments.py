"""compose.yaml and the deployment files agree with interfaces/graph.py.

Neither can import Python, so this test holds them to the graph: the compose services are the graph's
services (plus the router), each runs its participant's module in the profiles the graph runs it in; each
deployment file's [up] table starts its profile's services, and a profile's deployments configure the
driver and vision the way the graph's links for that profile assume.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import pytest
from ruamel.yaml import YAML  # comes with check-jsonschema (as in tests/unit/test_compose.py)

from interfaces import graph
from runtime.deployment import build, load_deployment
from services.vision.config import VisionNodeConfig
from services.wam_driver.backends.registry import BACKENDS
from services.wam_driver.config import DriverConfig
from sim_bridge.config import SimBridgeConfig
from tt.up import UpConfig

REPO = Path(__file__).resolve().parents[2]
#: Every deployment file and the profile it is for.
DEPLOYMENTS = {"configs/sim.toml": "sim", "configs/lab.toml": "lab", "configs/hil.toml": "sim",
               "configs/compose/sim.toml": "sim", "configs/compose/lab.toml": "lab"}


@functools.cache
def compose_services() -> dict:
    return YAML(typ="safe").load((REPO / "compose.yaml").read_text())["services"]


def _names(participants: tuple[graph.Participant, ...]) -> list[str]:
    return [p.name for p in participants]


# ---- compose.yaml --------------------------------------------------------------------------------------
def test_compose_runs_exactly_the_graphs_services():
    services = compose_services()
    assert graph.ROUTER in services
    assert set(services) - {graph.ROUTER} == set(_names(graph.SERVICES))


@pytest.mark.parametrize("name", _names(graph.SERVICES))
def test_compose_service_runs_its_module_in_the_graphs_profiles(name):
    service = compose_services().get(name)
    assert service is not None, f"compose.yaml has no service {name}"
    participant = graph.service(name)
    command = service.get("command", [])
    assert command[:3] == ["python", "-m", participant.module], (
        f"compose service {name} runs {command}, the graph says python -m {participant.module}")
    profiles = service.get("profiles", [])
    assert sorted(profiles) == sorted(participant.profiles), (
        f"compose service {name} is in profiles {profiles}, the graph runs it in {list(participant.profiles)}")


def test_compose_router_is_in_every_profile():
    profiles = compose_services()[graph.ROUTER].get("profiles", [])
    assert sorted(profiles) == sorted(graph.PROFILES)


def _compose_config(command: list[str], profile: str) -> str:
    """The deployment file a compose command reads when the stack is brought up for `profile`
    (`TT_DEPLOYMENT=<profile> docker compose --profile <profile> up`)."""
    path = command[command.index("--config") + 1]
    return re.sub(r"\$\{TT_DEPLOYMENT:-\w+\}", profile, path)


@pytest.mark.parametrize("name", _names(graph.SERVICES))
def test_compose_service_reads_the_deployment_of_each_profile_it_runs_in(name):
    service = compose_services()[name]
    for profile in service.get("profiles", []):
        path = _compose_config(service["command"], profile)
        assert DEPLOYMENTS.get(path) == profile, (
            f"compose service {name} in profile {profile} reads {path}, which is not a {profile} deployment "
            f"({DEPLOYMENTS})")


# ---- the deployment files ------------------------------------------------------------------------------
def test_every_deployment_file_is_listed():
    shipped = {str(p.relative_to(REPO)) for p in (REPO / "configs").rglob("*.toml")}
    assert shipped == set(DEPLOYMENTS)


@pytest.mark.parametrize("path,profile", DEPLOYMENTS.items())
def test_deployment_up_table_starts_its_profiles_services(path, profile, monkeypatch):
    monkeypatch.chdir(REPO)  # relative paths in a deployment are relative to the repository
    doc = load_deployment(REPO / path)
    up = build(doc, "up", UpConfig.from_toml)
    assert up.profile == profile, f"{path}: [up] profile is {up.profile!r}"
    assert up.started() == tuple(_names(graph.services_in(profile)))


def test_lab_toml_names_the_lab_profile():
    assert load_deployment(REPO / "configs/lab.toml").get("up", {}).get("profile") == "lab"


@pytest.mark.parametrize("path", [p for p, profile in DEPLOYMENTS.items() if profile == "sim"])
def test_sim_bridge_waits_only_for_lockstep_participants(path, monkeypatch):
    monkeypatch.chdir(REPO)
    doc = load_deployment(REPO / path)
    table = doc.get("sim_bridge", {})
    assert set(table.get("wait_for", ())) <= set(graph.LOCKSTEP_PARTICIPANTS), path
    config = build(doc, "sim_bridge", SimBridgeConfig.from_toml)
    assert set(config.wait_for) <= set(graph.LOCKSTEP_PARTICIPANTS), path


@pytest.mark.parametrize("path,profile", DEPLOYMENTS.items())
def test_deployment_configures_the_links_of_its_profile(path, profile, monkeypatch):
    """In sim the driver talks to the simulated arm over the bus and vision reads sim_bridge's frames (the
    graph's sim-only links); in the lab neither: the driver commands a real arm, vision real cameras."""
    monkeypatch.chdir(REPO)
    doc = load_deployment(REPO / path)
    driver = build(doc, "wam_driver", DriverConfig.from_toml)
    assert driver.backend in BACKENDS
    pucks = doc.get("sim_bridge", {}).get("pucks_dir")
    if profile == "lab":
        assert driver.backend != "sim", f"{path} (lab): the driver talks to a simulated arm the lab does not run"
    else:  # the simulated arm: over the bus, or over CAN through sim_bridge's simulated pucks
        assert driver.backend == "sim" or (driver.backend == "barrett" and pucks), (
            f"{path} (sim): wam_driver backend {driver.backend!r} has no simulated arm to talk to")
    source = doc.get("vision", {}).get("source", VisionNodeConfig.source)
    assert (source == "sim") == (profile == "sim"), f"{path} ({profile}): vision source {source!r}"
