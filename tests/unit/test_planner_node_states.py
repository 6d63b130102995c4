"""The planner node's arm-state buffer (services.planner.node.ArmStates): the lockstep choice of
runtime.lockstep.state_at_or_before on payloads that are decoded only when used, with bad payloads
dropped and counted."""

import numpy as np

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import CONTROL_PERIOD_NS, WamState
from runtime.lockstep import state_at_or_before
from runtime.service import counter_name
from services.planner.node import ArmStates


class _Counts:
    """Just the two Service methods ArmStates uses."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.warnings: list[dict] = []

    def count(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def warning_limited(self, kind: str, message: str, **fields) -> None:
        self.warnings.append({"kind": kind, "message": message, **fields})


def _state(stamp_ns: int, tag: float = 0.0) -> WamState:
    z = np.zeros(7)
    return WamState(stamp_ns=stamp_ns, q=z, qd=z, tau=z, q_desired=np.full(7, tag), tracking_error=z)


def _buffer(counts: _Counts, payloads: list[bytes]) -> ArmStates:
    """An ArmStates whose source gives `payloads` once, as Service.subscribe_ring's take() would."""
    pending = list(payloads)

    def take() -> list[bytes]:
        out = pending[:]
        pending.clear()
        return out

    return ArmStates(counts, take)  # type: ignore[arg-type]  # only count and warning_limited are used


def _filled(states: list[WamState]) -> tuple[ArmStates, _Counts]:
    counts = _Counts()
    buf = _buffer(counts, [encode(s) for s in states])
    buf.take_in()
    return buf, counts


def test_the_choice_is_state_at_or_before():
    rng = np.random.default_rng(0)
    for _ in range(50):
        stamps = np.cumsum(rng.choice([0, CONTROL_PERIOD_NS, 2 * CONTROL_PERIOD_NS, 3_000_000], size=40))
        states = [_state(int(t), tag=i) for i, t in enumerate(stamps)]  # equal stamps: distinct tags
        buf, _ = _filled(states)
        for t_f in rng.integers(-CONTROL_PERIOD_NS, int(stamps[-1]) + 3 * CONTROL_PERIOD_NS, size=30):
            want = state_at_or_before(states, int(t_f))
            got = buf.at_or_before(int(t_f))
            assert (got is None) == (want is None)
            if want is not None:
                assert got.stamp_ns == want.stamp_ns and np.array_equal(got.q_desired, want.q_desired)
        assert buf.newest_ns == stamps[-1] and buf.newest().q_desired[0] == len(states) - 1


def test_stamps_that_go_back_start_a_new_epoch():
    buf, _ = _filled([_state(10 * CONTROL_PERIOD_NS), _state(11 * CONTROL_PERIOD_NS), _state(CONTROL_PERIOD_NS, 7.0)])
    assert buf.oldest_ns == buf.newest_ns == CONTROL_PERIOD_NS
    assert buf.at_or_before(CONTROL_PERIOD_NS).q_desired[0] == 7.0
    assert buf.at_or_before(11 * CONTROL_PERIOD_NS) is None  # that tick of the new epoch has not come yet


def test_bad_payloads_are_dropped_and_counted():
    good = [_state(k * CONTROL_PERIOD_NS, tag=k) for k in range(5)]
    bad_values = encode(_state(5 * CONTROL_PERIOD_NS)).replace(b"q_desired", b"q_desirex")  # stamp ok, fields not
    counts = _Counts()
    buf = _buffer(counts, [encode(good[0]), b"\xc1 not msgpack", encode(good[1]), b"\x93\x01\x02\x03",  # a list
                           encode(good[2]), encode(good[3]), encode(good[4]), bad_values])
    buf.take_in()
    errors = counter_name(keys.WAM_STATE, "decode_errors")
    assert counts.counts[errors] == 2  # caught by the stamp read
    # the newest payload has a good stamp but does not decode: dropped when it would be used
    assert buf.at_or_before(5 * CONTROL_PERIOD_NS) is None  # its tick's state was bad: none has come in
    assert buf.newest().stamp_ns == 4 * CONTROL_PERIOD_NS and buf.newest_ns == 4 * CONTROL_PERIOD_NS
    assert counts.counts[errors] == 3 and all(w["key"] == keys.WAM_STATE for w in counts.warnings)
    assert buf.at_or_before(2 * CONTROL_PERIOD_NS + 1).q_desired[0] == 2.0
