"""sim_bridge's realtime choice of torque: the newest answer to a tick at or before the one due."""

import numpy as np

from interfaces.codec import encode
from interfaces.messages import JointTorque
from runtime.lockstep import FrameBarrier
from sim_bridge.node import JOINT_TORQUE, _Inbox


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


def test_the_flat_values_off_the_bus_give_the_torque_a_message_gives():
    """sim_bridge takes the driver's torques in as FlatCodec values (on the network thread): the same tick and
    the same torque, bit for bit, as the decoded JointTorque."""
    sent = JointTorque(stamp_ns=6_000_000, seq=3, tau=np.array([0.1, -2.5, 1e-9, 3.0, -0.0, 7.25, -1.0 / 3.0]),
                       brake=False)
    from_message, from_values = _Inbox(FrameBarrier(0)), _Inbox(FrameBarrier(0))
    from_message.on_torque("k", sent)
    from_values.on_torque("k", JOINT_TORQUE.unpack(encode(sent)))
    (tick_m, tau_m), (tick_v, tau_v) = from_message.take_answer(3), from_values.take_answer(3)
    assert tick_m == tick_v == 3 and tau_v.dtype == np.float64 and tau_v.tobytes() == tau_m.tobytes()
    braking = _Inbox(FrameBarrier(0))
    braking.on_torque("k", JOINT_TORQUE.unpack(encode(JointTorque(stamp_ns=0, seq=0, tau=np.ones(7), brake=True))))
    assert braking.take_answer(0) == (0, None)


def test_a_brake_answer_is_none():
    inbox = _Inbox(FrameBarrier(0))
    inbox.on_torque("k", torque(0, 1.0, brake=True))
    assert inbox.take_answer(0) == (0, None)


def test_a_token_counts_at_once_and_is_gone_only_after_two_looks_without_it():
    inbox = _Inbox(FrameBarrier(0))
    assert inbox.alive is None  # nothing looked at yet: nobody is judged
    assert inbox.looked({"wam_driver", "planner"})
    assert inbox.alive == {"wam_driver", "planner"}  # the first look is taken as it is: vision is not there
    assert not inbox.looked({"wam_driver"})  # one look without the planner: maybe a racing reply
    assert "planner" in inbox.alive
    assert inbox.looked({"wam_driver"})
    assert inbox.alive == {"wam_driver"}  # two looks: gone
    assert inbox.looked({"wam_driver", "planner", "vision"})  # back at once
    assert inbox.alive == {"wam_driver", "planner", "vision"}


def test_the_newest_answered_tick_and_the_planners_idle_statuses_are_kept():
    from interfaces.messages import PlannerStatus

    inbox = _Inbox(FrameBarrier(0))
    for seq in (4, 2):
        inbox.on_torque("k", torque(seq, 0.0))
    assert inbox.newest_torque_seq == 4

    def status(obs_seq):
        return PlannerStatus(stamp_ns=0, obs_seq=obs_seq, stage="awaiting", track_id=None, p_WH=None, hit_time_ns=None,
                             goal_bounce_xy_W=None, goal_net_z_W=None, trajectory_seq=None, reason="")

    inbox.on_planner_status("k", status(3))
    assert inbox.answered_obs_seq == 3 and inbox.planner_idle_s == 0.0  # an answer is not an idle status
    inbox.on_planner_status("k", status(None))
    assert inbox.planner_idle_s > 0.0 and inbox.answered_obs_seq == 3


def test_a_restarted_planner_leaves_no_trajectory_required():
    barrier = FrameBarrier(0)
    barrier.captured(0, 0)
    barrier.answered(0, 7)
    assert barrier.settle(0) == 7
    barrier.answered(1, 8)  # answered, not settled yet, when the planner died
    barrier.forget_trajectories()
    assert barrier.required_trajectory_seq is None
    assert barrier.settle(1) is None  # the dead planner's answer is gone with it


def test_a_token_subscriber_event_is_taken_at_once():
    inbox = _Inbox(FrameBarrier(0))
    inbox.looked({"wam_driver", "planner", "vision"})
    inbox.on_token("planner", False)
    assert inbox.alive == {"wam_driver", "vision"}  # a deleted token: gone at once, no second look
    inbox.on_token("router", True)  # not a service sim_bridge watches
    inbox.on_token("planner", True)
    assert inbox.alive == {"wam_driver", "vision", "planner"}


def test_a_token_that_came_back_is_not_dropped_by_an_old_look():
    inbox = _Inbox(FrameBarrier(0))
    inbox.looked(set())  # a look before the planner started
    inbox.on_token("planner", True)
    inbox.looked(set())  # one stale look: not yet two in a row since the token came
    assert "planner" in inbox.alive
