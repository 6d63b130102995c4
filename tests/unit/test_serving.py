"""The automatic serve schedule, and holding its first serve back while the stack starts (realtime)."""

from sim_bridge.serving import ServeSchedule

MS = 1_000_000


def served_at(schedule: ServeSchedule, until_ns: int, hold_until_ns: int = 0) -> list[int]:
    times = []
    for t in range(0, until_ns, 2 * MS):
        if t < hold_until_ns:
            schedule.delay_first(t)
        if schedule.due(t) is not None:
            times.append(t)
    return times


def test_serves_come_at_the_first_time_then_every_period_up_to_the_limit():
    assert served_at(ServeSchedule(1000 * MS, 500 * MS, balls=3), 5000 * MS) == [500 * MS, 1500 * MS, 2500 * MS]


def test_a_held_first_serve_comes_first_ns_after_the_hold_ends_and_the_period_follows_it():
    times = served_at(ServeSchedule(1000 * MS, 500 * MS, balls=2), 6000 * MS, hold_until_ns=2000 * MS)
    assert times == [2498 * MS, 3498 * MS]  # the last held tick is 1998 ms


def test_delaying_after_the_first_serve_changes_nothing():
    schedule = ServeSchedule(1000 * MS, 0, balls=0)
    assert schedule.due(0) is not None
    schedule.delay_first(10 * MS)
    assert schedule.due(1000 * MS) is not None
