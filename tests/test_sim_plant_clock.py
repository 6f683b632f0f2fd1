"""The real-time simulator's world follows the clock, not its thread's schedule (onboard.sim_world._PlantThread):
a stall of the plant thread must neither freeze the car in the world while the clock goes on, nor
let a late sensor see the world of a later time. Virtual time: the clock is a variable."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from onboard.sim_world import _PlantThread


class _Car:
    """A plant stand-in driving 1 m/s along x (the world the sensors read)."""

    def __init__(self):
        self.x, self.v = 0.0, 1.0

    def step(self, dt, cmd):
        self.x += self.v * dt

    def pose(self):
        return self.x, 0.0, 0.0


def _world(clock):
    idle = SimpleNamespace(steer_rad=0.0, speed_mps=1.0, accel_mps2=0.0, braking=False, throttle_released=False)
    status = []
    ecu = SimpleNamespace(poll=lambda now: idle, send_status=status.append)
    car = _Car()
    world = _PlantThread(car, ecu, 100.0, clock=lambda: clock[0])
    with world._lock:  # started by hand: no thread, the test steps the world (advance_to / pose_at)
        world._t = clock[0]
        world._history.append((clock[0], *car.pose()))
    return world, car, status


def test_a_sensor_that_reads_after_a_stall_sees_the_world_of_now_and_of_its_own_time():
    clock = [100.0]
    world, car, status = _world(clock)
    clock[0] = 100.3  # the plant thread slept 0.3 s (two busy loops beside it)
    assert world.pose_at(100.3)[0] == pytest.approx(0.3, abs=0.011)  # the car drove on meanwhile
    assert car.x == pytest.approx(0.3, abs=0.011)
    assert world.pose_at(100.15)[0] == pytest.approx(0.15, abs=0.011)  # a late revolution: the pose of its time
    assert world.pose_at(50.0)[0] == pytest.approx(0.0)  # before the history: its oldest pose
    assert len(status) in (14, 15)  # the VESC's STATUS every 20 ms went on too (read late, as on the robot)


def test_a_stall_longer_than_the_catch_up_bound_loses_only_the_excess():
    clock = [0.0]
    world, car, _ = _world(clock)
    world.advance_to(3.0)
    assert car.x == pytest.approx(world.MAX_CATCH_UP_S, abs=0.011)  # a bounded burst of steps
    assert world.lost_s == pytest.approx(3.0 - world.MAX_CATCH_UP_S)


def test_the_history_is_bounded_and_interpolates_the_heading_across_pi():
    clock = [0.0]
    world, car, _ = _world(clock)
    for k in range(1, 500):
        world.advance_to(0.01 * k)
    assert world._history[0][0] >= 4.99 - world.HISTORY_S - 0.02
    with world._lock:
        world._history.clear()
        world._history.extend([(0.0, 0.0, 0.0, math.pi - 0.1), (1.0, 0.0, 0.0, -math.pi + 0.1)])
    assert abs(world.pose_at(0.5)[2]) == pytest.approx(math.pi, abs=1e-9)  # through pi, not through 0
