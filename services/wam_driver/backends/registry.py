"""The names of the arm backends a config may choose, and where each lives ("module:Class").

Its own module, importing nothing, so that the driver's config can check a backend's name and the
backends can import the config without an import circle. `create_backend` (backends/__init__.py)
imports an entry only when that backend is created, so naming a backend never imports what another needs.
"""

from __future__ import annotations

BACKENDS: dict[str, str] = {
    "fake": "services.wam_driver.backends.fake:FakeBackend",
    "barrett": "services.wam_driver.backends.barrett:BarrettBackend",
    "sim": "services.wam_driver.backends.sim:SimBackend",
}


def backend_names() -> tuple[str, ...]:
    """Names a config may use for `backend`."""
    return tuple(BACKENDS)


def register_backend(name: str, target: str) -> None:
    """Add a backend as "package.module:ClassName" (imported lazily by create_backend)."""
    if not name or ":" not in target:
        raise ValueError(f"register_backend: need a name and a 'module:Class' target, got {name!r}, {target!r}")
    BACKENDS[name] = target
