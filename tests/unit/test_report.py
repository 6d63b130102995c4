"""The benchmark report's derived figures and plots, from synthetic records with known answers."""

import numpy as np

from tt.inprocess import BallRecord
from tt.report import summarize, timing_plots, vision_errors, wilson_interval

MS = 1_000_000


def flying_ball(ball_id: int = 1, outcome: str = "returned") -> BallRecord:
    """A ball moving at (0, -6, 0) m/s from y = 1.5 m, sampled every 2 ms for 0.4 s."""
    rec = BallRecord(ball_id, {}, None, outcome=outcome)
    rec.truth = [(k * 2 * MS, [0.3, 1.5 - 6.0 * k * 0.002, 0.2]) for k in range(201)]
    return rec


def test_vision_error_is_measured_against_the_truth_between_its_samples():
    rec = flying_ball()
    # at 5 ms (between the 4 and 6 ms samples) the ball is at y = 1.47; the observation is 3 mm off in x
    rec.observations = [(5 * MS, [0.303, 1.47, 0.2]), (7 * MS, None), (900 * MS, [0.0, 0.0, 0.0])]
    rows = vision_errors([rec])
    assert len(rows) == 1  # not seen: no error; after the truth ends: nothing to compare with
    y, error = rows[0]
    assert abs(y - 1.47) < 1e-9 and abs(error - 0.003) < 1e-9
    summary = summarize([rec], {})
    assert summary["vision_error_m"]["n"] == 1
    assert summary["vision_error_m"]["observations_in_play"] == 3 and summary["vision_error_m"]["with_a_ball"] == 2


def test_bad_serves_are_not_counted_and_the_wilson_interval_brackets_the_rate():
    records = [flying_ball(1), flying_ball(2, "missed"), flying_ball(3, "bad_serve")]
    summary = summarize(records, {})
    assert summary["balls"] == 2 and summary["returned"] == 1
    lo, hi = summary["return_rate_wilson95"]
    assert lo < 0.5 < hi and (lo, hi) == wilson_interval(1, 2)


def test_timing_plots_are_written_for_what_was_measured(tmp_path):
    rng = np.random.default_rng(0)
    samples = {"driver: arm state -> torque": list(rng.lognormal(0.0, 0.5, 500))}
    progress = [(0.5 * k, 0.45 * k) for k in range(40)]
    plots = timing_plots(tmp_path, samples, progress)
    assert set(plots.values()) == {"latency.png", "rtf.png"}
    assert (tmp_path / "latency.png").stat().st_size > 0 and (tmp_path / "rtf.png").stat().st_size > 0
    assert timing_plots(tmp_path / "none", None, None) == {}
