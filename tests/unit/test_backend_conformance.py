"""Every backend that can run here obeys the same lifecycle and I/O contract (ros2_control style).

To add a backend (the lead's `sim`), add a Harness to HARNESSES: how to build it and how to let one
control period pass (for `fake` the test advances time itself; for `sim` it would wait for the next
state from sim_bridge). Each test then runs against it unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pytest

from services.arm_model import load_arm_model
from services.wam_driver.backends import Backend, JointReading, LifecycleError, create_backend
from services.wam_driver.backends.fake import FakeBackend
from services.wam_driver.config import DriverConfig

ARM = load_arm_model()


@dataclass(frozen=True)
class Harness:
    make: Callable[[], Backend]  #: a new backend, closed
    advance: Callable[[Backend], None]  #: let one control period pass


def _fake_advance(backend: Backend) -> None:
    assert isinstance(backend, FakeBackend)
    backend.advance()


HARNESSES: dict[str, Harness] = {
    "fake": Harness(make=lambda: FakeBackend(DriverConfig(), arm=ARM), advance=_fake_advance),
}


@pytest.fixture(params=sorted(HARNESSES))
def harness(request) -> Harness:
    return HARNESSES[request.param]


@pytest.fixture
def backend(harness):
    b = harness.make()
    yield b
    b.close()


def gravity(q: np.ndarray) -> np.ndarray:
    return pin.computeGeneralizedGravity(ARM.model, ARM.model.createData(), q)


def test_starts_closed_and_refuses_everything_but_open(backend):
    assert backend.state == "closed"
    for call in (backend.read, backend.activate, backend.deactivate, lambda: backend.write(np.zeros(7))):
        with pytest.raises(LifecycleError, match=r"is 'closed' \(call open\(\) first\)"):
            call()


def test_full_lifecycle(backend, harness):
    backend.open()
    assert backend.state == "open"
    with pytest.raises(LifecycleError, match="already open"):
        backend.open()
    reading = backend.read()  # reading before activation is allowed
    with pytest.raises(LifecycleError, match=r"write\(\) needs state 'active'.*call activate\(\) first"):
        backend.write(np.zeros(7))
    backend.activate()
    assert backend.state == "active"
    with pytest.raises(LifecycleError, match="already active"):
        backend.activate()
    backend.write(gravity(reading.q))
    harness.advance(backend)
    backend.deactivate()
    assert backend.state == "open"
    with pytest.raises(LifecycleError, match="call activate"):
        backend.write(np.zeros(7))
    backend.close()
    assert backend.state == "closed"
    backend.close()  # idempotent
    assert backend.state == "closed"


def test_read_shapes_and_stamps(backend, harness):
    backend.open()
    backend.activate()
    stamps = []
    for _ in range(3):
        reading = backend.read()
        assert isinstance(reading, JointReading)
        stamp_ns, q, qd = reading  # unpacks as a tuple
        assert isinstance(stamp_ns, int)
        assert q.shape == (7,) and qd.shape == (7,)
        assert q.dtype == np.float64 and np.isfinite(q).all() and np.isfinite(qd).all()
        stamps.append(stamp_ns)
        backend.write(gravity(q))
        harness.advance(backend)
    assert stamps == sorted(stamps) and stamps[-1] > stamps[0]


def test_write_returns_what_was_sent(backend):
    backend.open()
    backend.activate()
    q = backend.read().q
    rng = np.random.default_rng(0)
    for _ in range(5):
        tau = gravity(q) + rng.uniform(-0.5, 0.5, 7) * ARM.tau_max * 0.1
        sent = backend.write(tau)
        assert sent.shape == (7,) and sent.dtype == np.float64
        np.testing.assert_allclose(sent, tau, rtol=0, atol=1e-12)
        assert sent is not tau


@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros((7, 1)), np.full(7, np.nan), np.full(7, np.inf)])
def test_write_refuses_malformed_torques(backend, bad):
    backend.open()
    backend.activate()
    with pytest.raises(ValueError, match="7 finite torques"):
        backend.write(bad)
    assert backend.state == "active"


def test_close_from_active_deactivates_first(backend):
    backend.open()
    backend.activate()
    backend.close()
    assert backend.state == "closed"


def test_context_manager(harness):
    with harness.make() as b:
        assert b.state == "open"
    assert b.state == "closed"


def test_create_backend_by_name(harness):
    name = harness.make().name
    backend = create_backend(DriverConfig(backend=name), **({"arm": ARM} if name == "fake" else {}))
    assert backend.name == name and backend.state == "closed"
