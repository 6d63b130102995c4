"""Before a tool starts anything: every process's config built from the deployment, with the run's overrides.

`tt up` and `tt bench` start several processes; each would refuse a bad value of its own table, but only
after the others are up (and a process that exits at once looks like a crash). Building every table here
first makes a bad file stop the tool before anything runs, with one line naming the file and the field.
"""

from __future__ import annotations

from typing import Any

from interfaces import graph
from runtime.bus_config import RouterConfig
from runtime.deployment import ConfigError, build, bus_config, realtime_priority
from sim_bridge.config import SimBridgeConfig


def sim_bridge_config(doc: dict[str, Any], overrides: dict[str, Any] | None = None) -> SimBridgeConfig:
    """The [sim_bridge] table with a tool's overrides (None values: not overridden), checked."""
    table = dict(doc.get("sim_bridge", {}))
    table.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return build({"sim_bridge": table, "_path": doc["_path"]}, "sim_bridge", SimBridgeConfig.from_toml)


def check_deployment(doc: dict[str, Any], services: tuple[str, ...] | None = None,
                     sim_overrides: dict[str, Any] | None = None, lockstep: bool | None = None) -> None:
    """Build the bus, router and scheduling tables and the config of each of `services` (default: every
    service of the sim profile); ConfigError naming the file and the field for the first bad one.
    `lockstep`: also check that the planner's latency exceeds sim_bridge's decision latency."""
    from runtime.lockstep import check_latencies
    from services.planner.config import split_config
    from services.vision.config import VisionNodeConfig
    from services.wam_driver.config import DriverConfig

    names = services if services is not None else tuple(s.name for s in graph.services_in("sim"))
    bus_config(doc)
    build(doc, "router", RouterConfig.from_toml)
    for name in names:
        realtime_priority(doc, name)
    sim = sim_bridge_config(doc, sim_overrides) if "sim_bridge" in names else None
    factories = {"wam_driver": DriverConfig.from_toml, "vision": VisionNodeConfig.from_toml,
                 "planner": split_config}
    built = {name: build(doc, name, factory) for name, factory in factories.items() if name in names}
    if lockstep is None:
        lockstep = sim is not None and sim.mode == "lockstep"
    if lockstep and sim is not None and "planner" in built:
        try:
            check_latencies(built["planner"][1].latency_ns, sim.decision_latency_ns)
        except ValueError as exc:
            raise ConfigError(f"{doc['_path']}: {exc}") from exc
