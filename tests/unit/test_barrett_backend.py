"""The barrett backend against simulated pucks over an ideal arm (tests/unit/barrett_rig.py, python-can's
virtual bus): start-up, control, and the faults the WAM can have, each seen within the tick it happens."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest

from interfaces import barrett_can as bc
from interfaces.messages import LockstepTick
from services.wam_driver import tick_with_backend
from services.wam_driver.backends import BackendUnavailableError, create_backend
from services.wam_driver.backends.barrett import BarrettBackend, BarrettFaultError
from services.wam_driver.config import BarrettConfig, DriverConfig
from services.wam_driver.core import DriverCore
from tests.unit.barrett_rig import ARM, PuckRig, advance


@pytest.fixture
def rig():
    r = PuckRig()
    yield r
    r.close()


def settled(condition, timeout_s: float = 2.0) -> bool:
    """Whether condition() holds once the puck thread has taken in the frames sent so far."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def gravity(q: np.ndarray) -> np.ndarray:
    return pin.computeGeneralizedGravity(ARM.model, ARM.model.createData(), q)


def test_open_wakes_the_pucks_and_reads_the_arm_through_the_transmission(rig):
    assert all(p.stat == bc.STATUS_RESET for p in rig.pucks.pucks.values())  # asleep, as after power-on
    backend = rig.backend()
    backend.open()
    assert all(p.stat == bc.STATUS_READY for p in rig.pucks.pucks.values())
    assert backend.transmission.cts == (4096,) * 7 and backend.transmission.ipnm == (bc.DEFAULT_IPNM,) * 7
    q_step = np.abs(backend.transmission.m2jp) @ np.full(7, 2 * np.pi / 4096)
    assert np.all(np.abs(backend.read().q - rig.arm.read().q) <= q_step)
    assert all(p.mode == bc.MODE_IDLE for p in rig.pucks.pucks.values())  # nothing commanded yet
    backend.activate()
    assert all(p.mode == bc.MODE_TORQUE for p in rig.pucks.pucks.values())
    backend.close()
    assert settled(lambda: all(p.mode == bc.MODE_IDLE for p in rig.pucks.pucks.values()))


def test_the_driver_core_holds_the_arm_through_the_pucks(rig):
    backend = rig.backend()
    core = DriverCore(DriverConfig(), arm=ARM)
    backend.open()
    backend.activate()
    q0 = rig.arm.read().q
    for _ in range(250):  # 0.5 s of holding: gravity compensation plus PD through currents and encoders
        command, sent = tick_with_backend(core, backend, backend.read().stamp_ns)
        assert command.tau is not None and sent is not None
        advance(rig, backend)
    assert np.max(np.abs(rig.arm.read().q - q0)) < 0.01
    assert command.state == "holding"
    assert backend.counters["torque_packets"] == 2 * 250


def test_brake_idles_the_motors_and_write_resumes_torque_mode(rig):
    backend = rig.backend()
    backend.open()
    backend.activate()
    q = backend.read().q
    backend.write(gravity(q))
    assert settled(lambda: rig.pucks.joint_torque() is not None)
    backend.brake()
    assert settled(lambda: rig.pucks.joint_torque() is None)  # every puck idle: the arm holds on its brakes
    backend.write(gravity(q))
    assert all(p.mode == bc.MODE_TORQUE for p in rig.pucks.pucks.values())  # write() checked each puck's mode
    assert settled(lambda: rig.pucks.counters["torque_packets"] == 4)
    np.testing.assert_allclose(rig.pucks.joint_torque(), gravity(q), atol=0.02)


@pytest.mark.parametrize("inject, kind, words", [
    (lambda p: p.silence(3), "no_answer", ["puck 3", "did not answer"]),
    (lambda p: p.estop(), "estop", ["E-stop"]),
    (lambda p: p.velocity_fault(3.2), "velocity", ["velocity fault"]),
])
def test_a_fault_is_seen_in_the_tick_it_happens_and_idles_the_arm(rig, inject, kind, words):
    backend = rig.backend(reply_timeout_ms=200.0)
    backend.open()
    backend.activate()
    for _ in range(5):
        backend.write(gravity(backend.read().q))
        advance(rig, backend)
    inject(rig.pucks)
    rig.step()
    with pytest.raises(BarrettFaultError) as info:
        backend.wait_for_state(1.0)  # the first tick after the fault
    assert info.value.kind == kind
    for word in words:
        assert word in str(info.value)
    # every puck the host still reaches is idle (what a puck cut off the bus does is for the real arm to show)
    assert settled(lambda: all(p.mode == bc.MODE_IDLE for i, p in rig.pucks.pucks.items() if i not in rig.pucks.silent))
    with pytest.raises(BarrettFaultError):  # and it stays a fault
        backend.wait_for_state(0.1)
    backend.close()


def test_the_simulated_safety_module_faults_on_a_fast_arm(rig):
    backend = rig.backend(velocity_limit_m_s=0.5)
    backend.open()
    assert rig.pucks.velocity_limit_m_s == pytest.approx(0.5, abs=1e-3)  # VL2 set as libbarrett sets it
    backend.activate()
    rig.arm.set_state(rig.arm.read().q, np.full(7, 2.0))  # swung: the elbow moves faster than 0.5 m/s
    rig.step()
    with pytest.raises(BarrettFaultError, match="velocity fault") as info:
        backend.wait_for_state(1.0)
    assert info.value.kind == "velocity"


def test_activate_needs_shift_activate():
    rig = PuckRig(auto_activate=False)
    try:
        backend = rig.backend()
        backend.open()
        with pytest.raises(BackendUnavailableError, match="Shift-idle: press Shift-activate"):
            backend.activate()
        assert backend.state == "open"
        rig.pucks.press_activate()
        backend.activate()
        assert backend.state == "active"
        backend.close()
    finally:
        rig.close()


def test_an_arm_that_is_not_zeroed_is_refused(rig):
    rig.pucks.zeroed = False
    with pytest.raises(BackendUnavailableError, match="not zeroed"):
        rig.backend().open()


def test_no_pucks_is_refused_naming_the_bus():
    rig = PuckRig()
    rig.server.stop()  # nobody answers
    rig._thread.join(2.0)
    try:
        with pytest.raises(BackendUnavailableError, match="no answer from puck 1"):
            rig.backend(reply_timeout_ms=20.0).open()
    finally:
        rig.close()


def test_without_the_can_interface_open_names_what_is_missing():
    backend = create_backend(DriverConfig(backend="barrett", barrett=BarrettConfig(channel="can7")))
    assert isinstance(backend, BarrettBackend)
    with pytest.raises(BackendUnavailableError) as info:
        backend.open()
    assert "'can7'" in str(info.value) and "/sys/class/net/can7" in str(info.value)
    assert backend.state == "closed"


def test_the_config_table_is_checked():
    cfg = DriverConfig.from_toml({"backend": "barrett", "barrett": {"interface": "unix", "channel": "out/pucks"}})
    assert cfg.barrett.interface == "unix" and cfg.barrett.reply_timeout_ms == 1.5
    with pytest.raises(ValueError, match=r"wam_driver\.barrett: interface: 'vcan'"):
        DriverConfig.from_toml({"barrett": {"interface": "vcan"}})
    with pytest.raises(ValueError, match="reply_timeout_ms"):
        DriverConfig.from_toml({"barrett": {"reply_timeout_ms": 0}})


class _TickBus:
    """The node's bus service as far as the lockstep backend uses it: the LockstepTick subscription."""

    def __init__(self) -> None:
        self.callbacks = {}

    def subscribe(self, key, callback):
        self.callbacks[key] = callback

    def count(self, name, n=1):
        pass


def _lockstep_run(ticks: int) -> list[tuple[int, np.ndarray, np.ndarray, int | None]]:
    """The backend in lockstep: tick n's positions from the n-th request, its stamp and barrier from the bus."""
    rig = PuckRig(lockstep=True)
    bus = _TickBus()
    try:
        backend = rig.backend(lockstep=True, service=bus)
        backend.open()
        (on_tick,) = bus.callbacks.values()
        out = []
        for k in range(ticks):
            on_tick("tt/sim/lockstep/tick", LockstepTick(stamp_ns=k * 2_000_000, seq=k, trajectory_seq=k // 10 or None))
            assert backend.wait_for_state(2.0)
            reading = backend.read()
            out.append((reading.stamp_ns, reading.q, reading.qd, backend.command_barrier()))
            if k == 0:
                backend.activate()
            backend.write(gravity(reading.q) * 1.01)
            rig.step()
        backend.close()
        assert [a.seq for a in rig.answers[:ticks]] == list(range(ticks))  # every tick answered, in order
        assert not any(a.brake for a in rig.answers[1:ticks])
        return out
    finally:
        rig.close()


def test_lockstep_pairs_positions_with_their_tick_and_is_deterministic():
    first, second = _lockstep_run(30), _lockstep_run(30)
    assert [r[0] for r in first] == [k * 2_000_000 for k in range(30)]
    assert [r[3] for r in first] == [-1 if k < 10 else k // 10 for k in range(30)]
    for a, b in zip(first, second, strict=True):
        assert a[0] == b[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert np.any(first[-1][2] != 0)  # the arm moved: velocities from the differentiated encoders
