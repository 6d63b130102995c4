"""Backend registry: a backend is chosen by name in the config ('fake', 'sim', 'barrett').

Entries are "module:Class" strings imported only when the backend is created, so naming a backend in a
config never imports what another backend needs (Zenoh for 'sim', libbarrett for 'barrett').
Every backend class takes `(config: DriverConfig, **options)`; options come from the config's
`backend_options` table, and an option the backend does not know is refused by its constructor.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from services.wam_driver.backends.base import (
    BACKEND_STATES,
    Backend,
    BackendError,
    BackendUnavailableError,
    JointReading,
    LifecycleError,
)
from services.wam_driver.backends.registry import BACKENDS, backend_names, register_backend

if TYPE_CHECKING:
    from runtime.service import Service
    from services.wam_driver.config import DriverConfig

__all__ = [
    "BACKEND_STATES",
    "Backend",
    "BackendError",
    "BackendUnavailableError",
    "JointReading",
    "LifecycleError",
    "backend_names",
    "create_backend",
    "register_backend",
]

def create_backend(config: DriverConfig, *, service: Service | None = None, lockstep: bool = False,
                   **overrides: Any) -> Backend:
    """The backend `config.backend`, built with `config.backend_options` (updated by `overrides`).

    `service` and `lockstep` (the node's bus session and run mode) go only to a backend that talks over
    the bus (`Backend.needs_bus`, the simulated arm); the others never see them.
    """
    try:
        target = BACKENDS[config.backend]
    except KeyError:
        raise ValueError(f"unknown backend {config.backend!r} (known: {', '.join(BACKENDS)})") from None
    module_name, class_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    options = {**config.backend_options, **overrides}
    if cls.needs_bus:
        options.update(service=service, lockstep=lockstep)
    return cls(config, **options)
