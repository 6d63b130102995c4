"""One TOML file per deployment (configs/sim.toml, configs/lab.toml): every process reads its own table
from it, and a bad file stops the process before anything starts, with the file and key in the error."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from runtime.bus import BusConfig

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "sim.toml"
SECTIONS = ("bus", "router", "sim_bridge", "wam_driver", "vision", "planner", "up", "bench", "scheduling")


class ConfigError(ValueError):
    """A deployment file that cannot be used; the message names the file and what is wrong."""


def load_deployment(path: str | Path = DEFAULT_CONFIG) -> dict[str, Any]:
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    unknown = sorted(set(doc) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown table(s) {unknown}; known: {list(SECTIONS)}")
    doc["_path"] = path
    return doc


def section(doc: dict[str, Any], name: str) -> dict[str, Any]:
    return dict(doc.get(name, {}))


def bus_config(doc: dict[str, Any]) -> BusConfig:
    try:
        return BusConfig.from_toml(section(doc, "bus"))
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{doc['_path']}: {exc}") from exc


def build(doc: dict[str, Any], name: str, factory: Any) -> Any:
    """`factory(table)` for table `name`, with the file's name on any error."""
    try:
        return factory(section(doc, name))
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{doc['_path']}: {exc}") from exc


#: The stack's services in start order, and the module each runs as (`python -m <module>`).
SERVICES = {"sim_bridge": "sim_bridge", "wam_driver": "services.wam_driver", "vision": "services.vision",
            "planner": "services.planner"}
#: Linux SCHED_FIFO priorities (1-99) a service may ask for.
PRIORITY_RANGE = (1, 99)


def realtime_priority(doc: dict[str, Any], service: str) -> int:
    """The [scheduling] table's realtime priority for `service` in realtime runs (0: the normal scheduler).

    `[scheduling] realtime_priority = { wam_driver = 50, ... }`: on a loaded machine the 500 Hz loop must
    not wait behind rendering and planning for a core; a real robot's control loop runs the same way.
    """
    table = section(doc, "scheduling")
    unknown = sorted(set(table) - {"realtime_priority"})
    if unknown:
        raise ConfigError(f"{doc['_path']}: [scheduling]: unknown key(s) {unknown}; known: ['realtime_priority']")
    priorities = table.get("realtime_priority", {})
    if not isinstance(priorities, dict) or sorted(set(priorities) - set(SERVICES)):
        raise ConfigError(f"{doc['_path']}: scheduling.realtime_priority: expected a table of service = priority "
                          f"for services {list(SERVICES)}, got {priorities!r}")
    value = priorities.get(service, 0)
    lo, hi = PRIORITY_RANGE
    if isinstance(value, bool) or not isinstance(value, int) or not (value == 0 or lo <= value <= hi):
        raise ConfigError(f"{doc['_path']}: scheduling.realtime_priority.{service}: expected 0 or an integer "
                          f"in [{lo}, {hi}], got {value!r}")
    return value


RUN_MODES = ("realtime", "lockstep")


def add_run_mode_argument(parser: Any) -> None:
    parser.add_argument("--run-mode", choices=RUN_MODES, help="override the deployment's sim_bridge.mode")


def is_lockstep(doc: dict[str, Any], override: str | None) -> bool:
    """Every process must agree on the run mode: the deployment's sim_bridge.mode, or the override."""
    return (override or doc.get("sim_bridge", {}).get("mode", "realtime")) == "lockstep"
