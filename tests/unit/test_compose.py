"""compose.yaml is validated (Docker has no engine here): the compose specification schema, and every
file, module and config it names exists."""

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

from ruamel.yaml import YAML  # comes with check-jsonschema

REPO = Path(__file__).resolve().parents[2]


def load() -> dict:
    return YAML(typ="safe").load((REPO / "compose.yaml").read_text())


def test_compose_file_matches_the_compose_specification():
    result = subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec",
                             str(REPO / "compose.yaml")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_profiles_and_services():
    services = load()["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh")
    assert set(services) == {"router", "sim_bridge", "wam_driver", "vision", "planner"}
    assert "lab" not in services["sim_bridge"]["profiles"]  # in the lab the world is not started
    for name, svc in services.items():
        assert set(svc["profiles"]) <= {"sim", "lab"}, name
        for dep in svc.get("depends_on", []):
            assert dep in services, (name, dep)


def test_everything_referenced_exists():
    doc = load()
    for name, svc in doc["services"].items():
        for volume in svc.get("volumes", []):
            host = volume.split(":")[0]
            assert (REPO / host).exists(), (name, host)
        command = svc.get("command", [])
        if command[:2] == ["python", "-m"]:
            module = command[2]
            assert importlib.util.find_spec(module) is not None or (REPO / module.replace(".", "/")).is_dir(), module
            config = re.sub(r"\$\{TT_DEPLOYMENT:-(\w+)\}", r"\1", command[command.index("--config") + 1])
            assert (REPO / config).is_file(), (name, config)
    assert (REPO / "Dockerfile").is_file()
