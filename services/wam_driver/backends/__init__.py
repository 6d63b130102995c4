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

if TYPE_CHECKING:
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

_REGISTRY: dict[str, str] = {
    "fake": "services.wam_driver.backends.fake:FakeBackend",
    "barrett": "services.wam_driver.backends.barrett:BarrettBackend",
    "sim": "services.wam_driver.backends.sim:SimBackend",
}


def backend_names() -> tuple[str, ...]:
    """Names a config may use for `backend`."""
    return tuple(_REGISTRY)


def register_backend(name: str, target: str) -> None:
    """Add a backend as "package.module:ClassName" (imported lazily by create_backend)."""
    if not name or ":" not in target:
        raise ValueError(f"register_backend: need a name and a 'module:Class' target, got {name!r}, {target!r}")
    _REGISTRY[name] = target


def create_backend(config: DriverConfig, **overrides: Any) -> Backend:
    """The backend `config.backend`, built with `config.backend_options` (updated by `overrides`)."""
    try:
        target = _REGISTRY[config.backend]
    except KeyError:
        raise ValueError(f"unknown backend {config.backend!r} (known: {', '.join(_REGISTRY)})") from None
    module_name, class_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(config, **{**config.backend_options, **overrides})
