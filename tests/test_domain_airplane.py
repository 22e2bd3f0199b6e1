import numpy as np
import pytest

from domains.airplane import dynamics
from domains.airplane.domain import AirplaneDomain
from toil.errors import ConfigError


def test_zero_control_flies_a_straight_line():
    x0 = np.array([1.0, 2.0, 0.3, 0.0])
    fine, knots = dynamics.simulate_path(x0, np.zeros((3, 1)), np.array([0.7, 1.3, 0.01]), v=12.0,
                                         gain=1.0, max_substep=0.05)
    t = 2.01
    expected = x0[:2] + 12.0 * t * np.array([-np.sin(0.3), np.cos(0.3)])
    np.testing.assert_allclose(knots[-1, :2], expected, atol=1e-10)
    np.testing.assert_allclose(knots[:, 2], 0.3)
    # every fine point lies on the line
    d = fine[:, :2] - x0[:2]
    cross = d[:, 0] * np.cos(0.3) + d[:, 1] * np.sin(0.3)
    np.testing.assert_allclose(cross, 0.0, atol=1e-9)


def test_constant_control_heading_is_quadratic_in_time():
    x0 = np.array([0.0, 0.0, 0.1, 0.2])
    _, knots = dynamics.simulate_path(x0, np.array([[0.5]]), np.array([1.2]), v=5.0, gain=2.0, max_substep=0.05)
    t = 1.2
    assert knots[-1, 3] == pytest.approx(0.2 + 2.0 * 0.5 * t)
    assert knots[-1, 2] == pytest.approx(0.1 + 0.2 * t + 0.5 * 2.0 * 0.5 * t * t)


def test_substeps_never_exceed_the_bound():
    for dt in (0.01, 0.05, 0.0501, 1.0, 1.337):
        n = dynamics.n_substeps(dt, 0.05)
        assert dt / n <= 0.05 + 1e-12 and (n == 1 or dt / (n - 1) > 0.05)


def test_judge_points_first_event_wins():
    d = AirplaneDomain(obstacles=[[0.0, 10.0, 1.0]], goal=(0.0, 20.0), goal_radius=1.0)
    path = np.array([[0, 0, 0, 0], [0, 9.5, 0, 0], [0, 20, 0, 0]], float)
    assert d.judge_points(path)[0] == "collision"
    path = np.array([[3, 0, 0, 0], [3, 10, 0, 0], [0, 19.5, 0, 0], [0, 10, 0, 0]], float)
    assert d.judge_points(path) == ("goal", 2)


def test_step_rejects_controls_beyond_the_bound(airplane):
    res = airplane.step(airplane.x0, np.array([airplane.u_max * 1.01]), 0.5, np.array([10.0, 1.0]))
    assert res.status == "invalid"


def test_crossing_an_obstacle_between_knots_is_a_collision():
    d = AirplaneDomain(obstacles=[[0.0, 10.0, 0.5]], goal=(0.0, 40.0))
    # one long knot at 20 m/s: the knots (y=0, y=30) are clear, the fine path is not
    res = d.step(d.x0, np.array([0.0]), 1.5, np.array([20.0, 1.0]))
    assert res.status == "collision"


@pytest.mark.parametrize("kwargs, key", [
    ({"obstacles": [[0.0, 0.0, 3.0]]}, "domain.obstacles[0]"),
    ({"obstacles": [[0.0, 99.0, 3.0]]}, "domain.obstacles[0]"),
    ({"obstacles": [[5.0, 50.0, -1.0]]}, "domain.obstacles[0]"),
    ({"obstacles": [[5.0, 50.0]]}, "domain.obstacles"),
    ({"speed_range": [10, 10]}, "domain.speed_range"),
    ({"speed_range": []}, "domain.speed_range"),
    ({"speed_range": [-1, 5]}, "domain.speed_range"),
    ({"goal_radius": 0}, "domain.goal_radius"),
    ({"goal": [0.0, 1.0]}, "domain.start"),
    ({"u_max": "fast"}, "domain.u_max"),
    ({"max_substep": 0.1}, "domain.max_substep"),
])
def test_bad_geometry_is_a_config_error_naming_the_key(kwargs, key):
    with pytest.raises(ConfigError) as info:
        AirplaneDomain(**kwargs)
    assert info.value.key == key
    assert "\n" not in str(info.value)


def test_state_difference_wraps_heading(airplane):
    diff = airplane.state_difference(np.array([0, 0, np.pi - 0.1, 0]), np.array([0, 0, -np.pi + 0.1, 0]))
    assert diff[2] == pytest.approx(-0.2)


def test_a_graze_between_substep_points_is_a_collision():
    # at 30 m/s the 0.05 s substep points are 1.5 m apart; this obstacle lies between two of them
    d = AirplaneDomain(obstacles=[[0.1, 0.75, 0.2]], goal=(0.0, 50.0))
    assert d.step(d.x0, np.zeros(1), 0.1, np.array([30.0, 1.0])).status == "collision"
    assert d.judge_plan(d.x0, np.zeros((1, 1)), np.array([0.1]), np.array([30.0, 1.0]))[0] == "collision"
    clear = AirplaneDomain(obstacles=[[0.3, 0.75, 0.2]], goal=(0.0, 50.0))
    assert clear.step(clear.x0, np.zeros(1), 0.1, np.array([30.0, 1.0])).status is None
