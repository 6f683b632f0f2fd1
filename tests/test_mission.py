"""The mission: progress along a route, the lookahead goal and the route ahead in the robot frame."""

import numpy as np
import pytest

from cfu.mission import Mission, MissionConfig

ROUTE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]])


def test_progress_follows_the_robot_and_never_goes_back():
    m = Mission(ROUTE[-1], ROUTE, MissionConfig())
    first = m.local_targets((1.0, 0.1, 0.0))
    assert first.remaining_m == pytest.approx(7.0, abs=1e-6)
    # The lookahead goal lies on the route ahead, in the robot frame (x forward).
    assert first.goal_xy[0] > 0.0 and first.path_xy[0] == pytest.approx([0.0, -0.1], abs=1e-6)
    back = m.local_targets((0.5, 0.0, 0.0))  # the robot backs off: progress stays
    assert back.remaining_m == pytest.approx(7.0, abs=1e-6)
    turned = m.local_targets((4.0, 2.0, np.pi / 2))
    assert turned.remaining_m == pytest.approx(2.0, abs=1e-6)


def test_targets_at_and_past_the_end_of_the_route():
    """Progress equal to the route's length once crashed the projection (an empty search window)."""
    m = Mission(ROUTE[-1], ROUTE, MissionConfig())
    for pose in [(4.0, 3.9, np.pi / 2), (4.0, 4.0, np.pi / 2), (4.0, 4.3, np.pi / 2), (4.0, 4.0, 0.0)]:
        t = m.local_targets(pose)
        assert np.all(np.isfinite(t.goal_xy)) and np.all(np.isfinite(t.path_xy))
    assert t.remaining_m == pytest.approx(0.0, abs=1e-6)
    assert t.distance_to_goal_m == pytest.approx(0.0, abs=1e-6)


def test_a_replan_restarts_progress_on_the_new_route():
    m = Mission(ROUTE[-1], ROUTE, MissionConfig())
    m.local_targets((4.0, 1.0, np.pi / 2))
    m.replace_route(np.array([[4.0, 1.0], [4.0, 4.0]]))
    assert m.local_targets((4.0, 1.0, np.pi / 2)).remaining_m == pytest.approx(3.0, abs=1e-6)


def test_bad_goals_and_routes_are_refused():
    with pytest.raises(ValueError, match="goal"):
        Mission((np.nan, 0.0))
    with pytest.raises(ValueError, match="route"):
        Mission((1.0, 0.0), np.array([[0.0, np.inf]]))
