"""The sim backend's lockstep queue: a tick is answered only with its LockstepTick, a tick whose LockstepTick
was lost (a driver joining a running world) is answered, naming no trajectory, once a later tick's is here,
and a new world's ticks never take an old world's LockstepTicks."""

from __future__ import annotations

import numpy as np

from interfaces import keys
from interfaces.messages import ArmState, LockstepTick
from runtime.bus_config import BusConfig
from runtime.service import Service
from services.wam_driver.backends.sim import SimBackend
from services.wam_driver.config import DriverConfig
from tests.unit.test_graph_nodes import RecordingSession

PERIOD_NS = 2_000_000


def _backend() -> tuple[SimBackend, RecordingSession, Service]:
    session = RecordingSession()
    service = Service("wam_driver", BusConfig(), session=session)
    backend = SimBackend(DriverConfig(backend="sim"), service=service, lockstep=True)
    backend.open()
    backend.activate()
    return backend, session, service


def _state(seq: int, epoch: int = 1) -> ArmState:
    z = np.zeros(7)
    return ArmState(stamp_ns=seq * PERIOD_NS, seq=seq, q=z, qd=z, tau_applied=z, epoch=epoch)


def _tick(seq: int, trajectory_seq: int | None) -> LockstepTick:
    return LockstepTick(stamp_ns=seq * PERIOD_NS, seq=seq, trajectory_seq=trajectory_seq)


def test_a_tick_waits_for_its_lockstep_tick_and_one_lost_for_good_is_answered_naming_none():
    backend, session, service = _backend()
    session.deliver(keys.SIM_WAM_STATE, _state(10))  # its LockstepTick went out before we subscribed
    assert not backend.wait_for_state(0.05)  # nothing says yet that it is lost: wait
    session.deliver(keys.SIM_WAM_STATE, _state(11))
    assert not backend.wait_for_state(0.05)  # tick 11's LockstepTick may still be on its way, and 10's before it
    session.deliver(keys.SIM_LOCKSTEP_TICK, _tick(11, 3))
    assert backend.wait_for_state(0.05)  # tick 10's will never come: 10 is answered, naming no trajectory
    assert backend.read().stamp_ns == 10 * PERIOD_NS
    assert backend.command_barrier() == -1
    assert service.counters().get("sim_ticks_without_barrier") == 1
    assert backend.wait_for_state(0.05)
    assert backend.read().stamp_ns == 11 * PERIOD_NS
    assert backend.command_barrier() == 3
    # in order from here on: a state that comes before its LockstepTick waits for it
    session.deliver(keys.SIM_WAM_STATE, _state(12))
    assert not backend.wait_for_state(0.05)
    session.deliver(keys.SIM_LOCKSTEP_TICK, _tick(12, 4))
    assert backend.wait_for_state(0.05)
    assert backend.read().stamp_ns == 12 * PERIOD_NS
    assert backend.command_barrier() == 4
    assert service.counters().get("sim_ticks_without_barrier") == 1


def test_a_new_world_does_not_take_the_old_worlds_lockstep_ticks():
    backend, session, service = _backend()
    session.deliver(keys.SIM_LOCKSTEP_TICK, _tick(500, 7))
    session.deliver(keys.SIM_WAM_STATE, _state(500))
    assert backend.wait_for_state(0.05)
    backend.read()
    session.deliver(keys.SIM_LOCKSTEP_TICK, _tick(501, 7))  # the old world's last, never stepped
    # a restarted sim_bridge: its first states before its LockstepTicks
    session.deliver(keys.SIM_WAM_STATE, _state(0, epoch=2))
    session.deliver(keys.SIM_WAM_STATE, _state(1, epoch=2))
    assert not backend.wait_for_state(0.05)  # the old world's tick 501 says nothing about the new world's
    session.deliver(keys.SIM_LOCKSTEP_TICK, _tick(0, None))
    session.deliver(keys.SIM_LOCKSTEP_TICK, _tick(1, 2))
    for seq, barrier in ((0, -1), (1, 2)):
        assert backend.wait_for_state(0.05)
        assert backend.read().stamp_ns == seq * PERIOD_NS
        assert backend.epoch() == 2 and backend.command_barrier() == barrier
    assert not backend.wait_for_state(0.05)
    assert not service.counters().get("sim_ticks_without_barrier")
