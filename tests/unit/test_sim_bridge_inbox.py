"""sim_bridge's realtime choice of torque: the newest answer to a tick at or before the one due."""

import numpy as np

from interfaces.messages import JointTorque
from runtime.lockstep import FrameBarrier
from sim_bridge.node import _Inbox


def torque(seq: int, value: float, brake: bool = False) -> JointTorque:
    return JointTorque(stamp_ns=2_000_000 * seq, seq=seq, tau=np.full(7, value), brake=brake)


def test_the_newest_answer_at_or_before_the_tick_is_taken_and_older_ones_dropped():
    inbox = _Inbox(FrameBarrier(0))
    assert inbox.take_answer(5) is None  # nothing yet: the caller brakes
    for seq in (3, 4, 6):
        inbox.on_torque("k", torque(seq, float(seq)))
    tick, tau = inbox.take_answer(5)
    assert tick == 4 and np.all(tau == 4.0)  # 6 answers a later tick: not yet
    assert sorted(inbox.torques) == [4, 6]  # 3 is gone; 4 stays in force until a newer one comes
    tick, tau = inbox.take_answer(5)
    assert tick == 4  # no newer answer: the same one again (a deadline miss for tick 5)
    tick, tau = inbox.take_answer(6)
    assert tick == 6 and sorted(inbox.torques) == [6]


def test_a_brake_answer_is_none():
    inbox = _Inbox(FrameBarrier(0))
    inbox.on_torque("k", torque(0, 1.0, brake=True))
    assert inbox.take_answer(0) == (0, None)
