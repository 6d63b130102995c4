"""The launcher protocol and the serve file format."""

import json
import math

import numpy as np
import pytest

from sim_bridge.launcher import (
    BallState,
    Launcher,
    LauncherConfig,
    LaunchSolveError,
    load_serve_file,
    write_serve_file,
)
from sim_bridge.world import DEFAULT_SCENE


def test_same_seed_same_serves_and_aims_are_met():
    a = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(3))
    b = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(3))
    for _ in range(5):
        (sa, aim), (sb, _) = a.draw(), b.draw()
        assert sa == sb
        assert math.dist(aim.bounce_W, aim.bounce_target_W) < 1e-3
        assert abs(aim.net_crossing_z - aim.net_height) < 1e-3
        assert 0.0 <= aim.bounce_target_W[0] <= 0.7 and -1.31 <= aim.bounce_target_W[1] <= -0.07
        speed = float(np.linalg.norm(sa.v_WB))
        assert 3.0 < speed < 12.0  # the RL ball gun's speeds are about 6 m/s


def _write(tmp_path, serves):
    path = tmp_path / "serves.json"
    path.write_text(json.dumps({"format": "tt-serves", "version": 1, "serves": serves}))
    return path


GOOD = {"p_WB": [0.0, 1.62, 0.1], "v_WB": [0.5, -5.0, 2.5], "w_WB": [0, 0, 0]}


def test_round_trip(tmp_path):
    states = [BallState((0.0, 1.62, 0.1), (0.5, -5.0, 2.5), (1.0, 0.0, 0.0)), BallState((0.1, 1.7, 0.2), (0, -4, 3))]
    write_serve_file(tmp_path / "s.json", states)
    assert load_serve_file(tmp_path / "s.json") == states


def test_spin_is_optional(tmp_path):
    (state,) = load_serve_file(_write(tmp_path, [{"p_WB": [0, 1.6, 0.1], "v_WB": [0, -5, 2]}]))
    assert state.w_WB == (0.0, 0.0, 0.0)


def test_missing_field_names_the_record(tmp_path):
    path = _write(tmp_path, [GOOD, {"p_WB": [0, 1.6, 0.1]}])
    with pytest.raises(ValueError, match=r"serves\[1\]: missing field 'v_WB'"):
        load_serve_file(path)


def test_nan_is_refused(tmp_path):
    path = tmp_path / "serves.json"
    path.write_text('{"format": "tt-serves", "version": 1, "serves": [{"p_WB": [0, 1.6, 0.1], "v_WB": [NaN, -5, 2]}]}')
    with pytest.raises(ValueError, match=r"serves\[0\]: field 'v_WB' has a non-finite value nan"):
        load_serve_file(path)


def test_infinite_value_names_the_record(tmp_path):
    path = _write(tmp_path, [GOOD, GOOD, {"p_WB": [0, 1.6, 0.1], "v_WB": [1e400, -5, 2]}])
    with pytest.raises(ValueError, match=r"serves\[2\]: field 'v_WB' has a non-finite value"):
        load_serve_file(path)


def test_start_inside_the_table_names_the_record(tmp_path):
    path = _write(tmp_path, [GOOD, {"p_WB": [0.2, -0.5, 0.01], "v_WB": [0, -5, 2]}])
    with pytest.raises(ValueError, match=r"serves\[1\]: start position .* is inside the table"):
        load_serve_file(path)


@pytest.mark.parametrize("record,message", [
    ({"p_WB": [0, 1.6], "v_WB": [0, -5, 2]}, "list of 3 numbers"),
    ({"p_WB": [0, 1.6, "a"], "v_WB": [0, -5, 2]}, "must hold numbers"),
    ({"p_WB": [0, 0.0, 0.1], "v_WB": [0, -5, 2]}, "inside the net"),
    ({"p_WB": [0, 3.0, -0.9], "v_WB": [0, -5, 2]}, "below the floor"),
    ([1, 2, 3], "must be a map"),
])
def test_other_bad_records(tmp_path, record, message):
    with pytest.raises(ValueError, match=message):
        load_serve_file(_write(tmp_path, [record]))


def test_wrong_format_and_bad_json(tmp_path):
    path = tmp_path / "x.json"
    path.write_text('{"format": "other", "version": 1, "serves": []}')
    with pytest.raises(ValueError, match="format 'tt-serves'"):
        load_serve_file(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_serve_file(path)


def test_whole_court_keeps_every_draw_and_playable_rejects_short_ones():
    whole = Launcher(DEFAULT_SCENE, LauncherConfig(protocol="whole_court"), np.random.default_rng(4))
    playable = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(4))
    whole_y = [whole.draw()[1].bounce_target_W[1] for _ in range(12)]
    aims = [playable.draw()[1] for _ in range(4)]
    assert whole.rejected == 0
    assert max(whole_y) > -0.6  # short balls are served ...
    assert playable.rejected == sum(a.rejected_before for a in aims) > 0  # ... and rejected by "playable"
    for aim in aims:
        x, z = aim.pass_xz
        assert 0.0 <= x <= 0.7 and z >= 0.0


def test_a_protocol_nothing_passes_stops_with_a_clear_error():
    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(bounce_y=(-0.3, -0.07), max_draws=3), np.random.default_rng(0))
    with pytest.raises(LaunchSolveError, match="3 draws in a row do not pass the plane"):
        launcher.draw()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"protocol": "short"}, "protocol 'short' is not one of"),
    ({"pass_plane_y": -1.0}, "must lie behind the robot's end line"),
    ({"max_draws": 0}, "max_draws must be at least 1"),
])
def test_bad_launcher_config_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LauncherConfig(**kwargs)


def test_the_short_first_flight_of_plane_pass_gives_the_full_flights_answer(monkeypatch):
    """plane_pass flies 0.6 s past the bounce first and the full 1.5 s only when the ball is not past the
    plane by then; the answer must be the one the full flight gives, for kept and rejected draws alike."""
    import sim_bridge.launcher as launcher_module

    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(protocol="whole_court"), np.random.default_rng(5))
    draws = [launcher.draw() for _ in range(12)]
    short = [launcher.plane_pass(state, aim.flight_time) for state, aim in draws]
    monkeypatch.setattr(launcher_module, "PLANE_PASS_FIRST_S", 1.5)
    full = [launcher.plane_pass(state, aim.flight_time) for state, aim in draws]
    assert short == full
    assert any(p is None for p in full) and any(p is not None for p in full)  # both kinds were checked


def test_the_free_flight_model_holds_only_the_ball():
    """The solve's rollouts run in a model without the arm, the table or any contact: the ball's flight
    before its bounce does not depend on them, and each of some 75 rollouts per serve is cheaper."""
    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(0))
    free = launcher._model
    assert free.nbody == 2 and free.ngeom == 1 and free.npair == 0  # the world and the ball
    assert launcher._table_model.npair == 1  # the ball and the table top, for where it goes after the bounce


def test_plane_pass_from_the_solves_flight_is_the_one_from_the_launch():
    """draw() flies plane_pass on from the solve's free flight just before the bounce instead of from the
    launch: the same answer, bit for bit, as flying the whole way with the table."""
    from sim_bridge.launcher import BALL_RADIUS, _before_bounce

    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(protocol="whole_court"), np.random.default_rng(5))
    rng = np.random.default_rng(2)
    answers = []
    for _ in range(8):
        target, h = (rng.uniform(0.0, 0.7), rng.uniform(-1.31, -0.07)), rng.uniform(0.25, 0.40)
        state, aim, flight = launcher._solve_nested(target, h)
        before = _before_bounce(flight, aim.flight_time)
        assert before[0] < aim.flight_time and before[3] > BALL_RADIUS  # in flight, not yet on the table
        answers.append(launcher.plane_pass(state, aim.flight_time, before))
        assert answers[-1] == launcher.plane_pass(state, aim.flight_time)
    assert any(a is None for a in answers) and any(a is not None for a in answers)


def test_seed_0_draws_are_those_of_the_launcher_before_its_look_ahead():
    """The first playable serves of seed 0 as the launcher drew them before the look-ahead and the
    shortened plane pass (values computed by that code, 2026-12-18): the same, bit for bit."""
    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(0))
    expected = [  # (v_WB [m/s], pass_xz [m], rejected_before)
        ((1.296084479424725, -7.544614399930547, 1.9701751736811404), (0.5961090792983659, 0.1981170369745992), 0),
        ((0.5809972326220355, -6.662601196809523, 2.0402798181354465), (0.30259358734601766, 0.10893933972901851), 5),
        ((0.935574587937533, -5.330284535543252, 2.758133549366028), (0.6090563831058915, 0.09191448404283153), 1)]
    for v, pass_xz, rejected in expected:
        state, aim = launcher.draw()
        assert state.v_WB == v and aim.pass_xz == pass_xz and aim.rejected_before == rejected


def test_the_look_ahead_skips_only_draws_that_the_solve_rejects(monkeypatch):
    """With and without the look-ahead the launcher draws the same serves, bit for bit, and rejects as many
    draws; the look-ahead has skipped the real solve of most rejected ones."""
    def draws(look_ahead: bool) -> tuple[list, int, int]:
        launcher = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(7))
        skipped = []
        original = launcher._surely_rejected

        def surely(target, h):
            sure = original(target, h) if look_ahead else False
            skipped.append(sure)
            return sure

        monkeypatch.setattr(launcher, "_surely_rejected", surely)
        out = [launcher.draw() for _ in range(4)]
        return out, launcher.rejected, sum(skipped)

    with_look, rejected_with, skipped = draws(True)
    without, rejected_without, _ = draws(False)
    assert with_look == without and rejected_with == rejected_without
    assert skipped >= rejected_with // 2 > 0
