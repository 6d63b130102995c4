"""Every backend that can run here obeys the same lifecycle and I/O contract (ros2_control style).

A Harness says how to build a backend and how to let one control period pass: for `fake` the test
advances time itself; for `sim` it waits for the next tick of a real sim_bridge process (realtime, no
rendering) on a private loopback port; for `barrett` the simulated pucks of sim_bridge/pucks.py over an ideal
arm answer on python-can's virtual bus, and a period passes when the arm has stepped and the backend has read
the new positions. Each test runs against every harness unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pytest

from runtime.service import Service
from services.arm_model import load_arm_model
from services.wam_driver.backends import Backend, JointReading, LifecycleError, create_backend
from services.wam_driver.backends.fake import FakeBackend
from services.wam_driver.config import DriverConfig
from tests.integration.bus_harness import Processes, bus_for, free_port, session_when_up, wait_alive, write_config

ARM = load_arm_model()


@dataclass(frozen=True)
class Harness:
    make: Callable[[], Backend]  #: a new backend, closed
    advance: Callable[[Backend], None]  #: let one control period pass
    tau_resolution: float = 1e-12  #: how exactly write() sends a torque [N m] (barrett: one puck current unit)


def _fake_advance(backend: Backend) -> None:
    assert isinstance(backend, FakeBackend)
    backend.advance()


def _sim_advance(backend: Backend) -> None:
    assert backend.wait_for_state(2.0), "no tick from sim_bridge within 2 s"


@pytest.fixture(scope="module")
def sim_service(tmp_path_factory):
    """A router and a sim_bridge as real processes, and a bus service for the backend to use."""
    tmp = tmp_path_factory.mktemp("sim_backend")
    port = free_port()
    cfg = write_config(tmp, port, '[sim_bridge]\nmode = "realtime"\nrender = false\n')
    procs = Processes(tmp)
    procs.start("router", "tt.router", "--config", str(cfg))
    service = None
    try:
        probe = session_when_up(port)
        wait_alive(probe, "router")
        probe.close()
        service = Service("wam_driver", bus_for(port))  # the backend runs as the driver's identity
        procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        wait_alive(service.session, "sim_bridge")
        yield service
    finally:
        if service is not None:
            service.close()
        procs.stop_all()


HARNESSES = ("fake", "sim", "barrett")


@pytest.fixture(scope="module")
def puck_rig():
    """barrett: simulated pucks over an ideal arm on python-can's virtual bus (tests/unit/barrett_rig.py)."""
    from tests.unit.barrett_rig import PuckRig

    rig = PuckRig()
    yield rig
    rig.close()


@pytest.fixture(params=HARNESSES)
def harness(request) -> Harness:
    if request.param == "fake":
        return Harness(make=lambda: FakeBackend(DriverConfig(), arm=ARM), advance=_fake_advance)
    if request.param == "barrett":
        from tests.unit.barrett_rig import advance

        rig = request.getfixturevalue("puck_rig")
        return Harness(make=rig.backend, advance=lambda b: advance(rig, b), tau_resolution=0.02)
    service = request.getfixturevalue("sim_service")
    return Harness(make=lambda: create_backend(DriverConfig(backend="sim"), service=service), advance=_sim_advance)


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


def test_write_returns_what_was_sent(backend, harness):
    backend.open()
    backend.activate()
    q = backend.read().q
    rng = np.random.default_rng(0)
    for _ in range(5):
        tau = gravity(q) + rng.uniform(-0.5, 0.5, 7) * ARM.tau_max * 0.1
        sent = backend.write(tau)
        assert sent.shape == (7,) and sent.dtype == np.float64
        np.testing.assert_allclose(sent, tau, rtol=0, atol=harness.tau_resolution)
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


def test_create_backend_by_name(harness, request):
    name = harness.make().name
    if name == "barrett":
        options = {"bus": request.getfixturevalue("puck_rig").host_bus}
    else:
        options = {"arm": ARM} if name == "fake" else {"service": request.getfixturevalue("sim_service")}
    backend = create_backend(DriverConfig(backend=name), **options)
    assert backend.name == name and backend.state == "closed"
