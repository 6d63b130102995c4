"""One TOML file per deployment (configs/sim.toml, configs/lab.toml): every process reads its own table
from it, and a bad file stops the process before anything starts, with the file and key in the error."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from interfaces import graph
from interfaces.graph import RUN_MODES
from runtime.bus_config import BusConfig
from runtime.config import load_config

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "sim.toml"
SECTIONS = ("bus", "router", "sim_bridge", "wam_driver", "vision", "planner", "up", "bench", "scheduling")


class ConfigError(ValueError):
    """A deployment file that cannot be used; the message names the file and what is wrong."""


def load_deployment(path: str | Path = DEFAULT_CONFIG, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The file's tables; a file with `extends = "BASE"` is BASE's tables overlaid with its own (`overlay`)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except (OSError, UnicodeDecodeError) as exc:  # a folder, no permission, not text
        raise ConfigError(f"{path}: cannot read the config file: {exc}") from None
    if "extends" in doc:
        doc = _extend(path, doc, _seen)
    unknown = sorted(set(doc) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown table(s) {unknown}; known: {list(SECTIONS)}")
    doc["_path"] = path
    return doc


def _extend(path: Path, doc: dict[str, Any], seen: tuple[Path, ...]) -> dict[str, Any]:
    """`extends = "BASE"` (relative to this file, or absolute): BASE loaded (it may extend another), then this
    file's tables overlaid on it, so a deployment such as configs/compose/sim.toml states only what differs."""
    base = doc.pop("extends")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: extends: expected the path of a base deployment file, got {base!r}")
    base_path = Path(base) if Path(base).is_absolute() else path.parent / base
    if base_path.resolve() in (*seen, path.resolve()):
        raise ConfigError(f"{path}: extends: {base!r} makes a cycle of deployment files")
    if not base_path.is_file():
        raise ConfigError(f"{path}: extends: base deployment file {base_path} not found")
    merged = load_deployment(base_path, (*seen, path.resolve()))
    merged.pop("_path")
    credentials = merged.get("bus", {}).get("credentials") if isinstance(merged.get("bus"), dict) else None
    if isinstance(credentials, str) and credentials and not Path(credentials).is_absolute():
        merged["bus"]["credentials"] = str(base_path.parent / credentials)  # relative to the file that says it
    return overlay(merged, doc)


def overlay(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """`top` over `base`: tables merge key by key, recursively; any other value of `top` (arrays included)
    replaces base's. So an overlay that sets `listen = []` removes the base's listeners."""
    merged = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            merged[key] = overlay(base[key], value)
        else:
            merged[key] = value
    return merged


def section(doc: dict[str, Any], name: str) -> dict[str, Any]:
    return dict(doc.get(name, {}))


def bus_config(doc: dict[str, Any]) -> BusConfig:
    """The [bus] table; a relative `credentials` directory is relative to the deployment file."""
    table = section(doc, "bus")
    credentials = table.get("credentials")
    if isinstance(credentials, str) and credentials and not Path(credentials).is_absolute():
        table["credentials"] = str(Path(doc["_path"]).parent / credentials)
    try:
        return BusConfig.from_toml(table)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{doc['_path']}: {exc}") from exc


def build(doc: dict[str, Any], name: str, factory: Any) -> Any:
    """`factory(table)` for table `name`, with the file's name on any error."""
    try:
        return factory(section(doc, name))
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{doc['_path']}: {exc}") from exc


#: Linux SCHED_FIFO priorities (1-99) a service may ask for.
PRIORITY_RANGE = (1, 99)


@dataclass(frozen=True)
class SchedulingConfig:
    """The [scheduling] table: Linux SCHED_FIFO priorities for realtime runs.

    `realtime_priority = { wam_driver = 50, ... }`: on a loaded machine the 500 Hz loop must not wait
    behind rendering and planning for a core; a real robot's control loop runs the same way.
    """

    realtime_priority: dict[str, int] = field(default_factory=dict)  #: service -> 0 (normal) or 1..99

    def __post_init__(self) -> None:
        unknown = sorted(set(self.realtime_priority) - {s.name for s in graph.SERVICES})
        if unknown:
            raise ValueError(f"scheduling.realtime_priority: expected a table of service = priority for services "
                             f"{[s.name for s in graph.SERVICES]}, got {unknown}")
        lo, hi = PRIORITY_RANGE
        for service, value in self.realtime_priority.items():
            if not (value == 0 or lo <= value <= hi):
                raise ValueError(f"scheduling.realtime_priority.{service}: expected 0 or an integer in [{lo}, {hi}], "
                                 f"got {value!r}")


def realtime_priority(doc: dict[str, Any], service: str) -> int:
    """The [scheduling] table's realtime priority for `service` in realtime runs (0: the normal scheduler)."""
    return build(doc, "scheduling", lambda table: load_config(SchedulingConfig, table, "scheduling")
                 ).realtime_priority.get(service, 0)


def add_run_mode_argument(parser: Any) -> None:
    parser.add_argument("--run-mode", choices=RUN_MODES, help="override the deployment's sim_bridge.mode")


def is_lockstep(doc: dict[str, Any], override: str | None) -> bool:
    """Every process must agree on the run mode: the deployment's sim_bridge.mode, or the override."""
    return (override or doc.get("sim_bridge", {}).get("mode", "realtime")) == "lockstep"
