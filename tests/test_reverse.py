"""Reverse on the robot side: the safety layer's limits and direction changes, the configuration's
reverse keys, and the real actuator driving the plant backwards through the fake ECU on python-can's
virtual bus, in simulated time (braking, the deadman and the VESC's timeout from reverse)."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import can
import numpy as np
import pytest

from cfu.dynamics import BicycleParams
from cfu.maps import GridGeometry, OccupancyGrid
from cfu.plant import ActuatorInput, Plant, PlantConfig
from drivers.can import ActuatorConfig, FakeEcu, VescConfig, make_actuator
from onboard.config import ConfigError, config_from_dict
from onboard.safety import Deadman, SafetySupervisor

_channels = itertools.count()
FOOTPRINT = np.array([[0.2, 0.1], [0.2, -0.1], [-0.1, 0.1], [-0.1, -0.1]], np.float32)


def _armed(**kw) -> SafetySupervisor:
    args = dict(max_steer_rad=0.5, max_speed_mps=2.0, max_steer_rate_radps=2.0, max_speed_step_mps=0.3, period_s=0.1,
                stale_after_s={"pose": 0.3}, arm_on_start=True)
    args.update(kw)
    s = SafetySupervisor(**args)
    s.update_sources(0.0, {"pose": 0.0})
    assert s.armed
    return s


# ---------------------------------------------------------------- the safety layer


def test_the_guard_limits_reverse_to_max_reverse_speed():
    s = _armed(max_reverse_speed_mps=0.5)
    speeds = [s.guard(0.0, -3.0).speed_mps for _ in range(4)]
    assert speeds == pytest.approx([-0.3, -0.5, -0.5, -0.5])  # the step limit, then the reverse limit
    forward = [s.guard(0.0, 5.0).speed_mps for _ in range(3)]
    assert forward == pytest.approx([-0.2, 0.0, 0.3])  # -0.5 + 0.3 would be +0.1: zero first


def test_a_direction_change_never_jumps_sign_in_one_period():
    s = _armed(max_reverse_speed_mps=0.5)
    assert s.guard(0.0, 0.2).speed_mps == pytest.approx(0.2)
    # -0.5 asked: the step limit alone would allow -0.1, the other side of zero in one period
    assert s.guard(0.0, -0.5).speed_mps == 0.0 and s.counters["direction change"] == 1
    assert s.guard(0.0, -0.5).speed_mps == pytest.approx(-0.3)
    assert s.guard(0.0, 0.05).speed_mps == 0.0  # and back: through zero again
    rng = np.random.default_rng(0)
    last = 0.0
    for want in rng.uniform(-1.0, 1.0, 2000):
        got = s.guard(0.0, float(want)).speed_mps
        assert got * last >= 0.0 and abs(got - last) <= 0.3 + 1e-12 and -0.5 <= got <= 2.0
        last = got


def test_a_reversal_waits_at_zero_until_the_robot_has_nearly_stopped():
    s = _armed(max_reverse_speed_mps=0.5, direction_change_below_mps=0.1)
    assert s.guard(0.0, -0.5, measured_speed_mps=0.4).speed_mps == 0.0  # still rolling forwards
    assert s.guard(0.0, -0.5, measured_speed_mps=0.15).speed_mps == 0.0
    assert s.guard(0.0, -0.5, measured_speed_mps=0.05).speed_mps == pytest.approx(-0.3)
    assert s.guard(0.0, -0.5, measured_speed_mps=-0.3).speed_mps == pytest.approx(-0.5)
    assert s.guard(0.0, 0.0, measured_speed_mps=-0.5).speed_mps == pytest.approx(-0.2)  # slowing is not a reversal
    assert s.guard(0.0, 0.0, measured_speed_mps=-0.3).speed_mps == 0.0
    assert s.guard(0.0, 1.0, measured_speed_mps=-0.3).speed_mps == 0.0  # forwards only once stopped, too
    assert s.guard(0.0, 1.0, measured_speed_mps=-0.02).speed_mps == pytest.approx(0.3)


def test_without_reverse_a_negative_command_is_zero_as_before():
    s = _armed()  # max_reverse_speed_mps defaults to 0
    assert s.max_reverse_speed_mps == 0.0
    assert s.guard(0.0, -1.0).speed_mps == 0.0
    assert s.guard(0.0, -1.0, measured_speed_mps=0.0).speed_mps == 0.0
    # the measured speed is not consulted without reverse: a forward command while rolling back drives
    assert s.guard(0.0, 1.0, measured_speed_mps=-0.5).speed_mps == pytest.approx(0.3)


def test_a_brake_from_reverse_is_a_stop_and_the_next_command_starts_from_zero():
    s = _armed(max_reverse_speed_mps=0.5)
    for _ in range(3):
        s.guard(0.1, -0.5)
    cmd = s.brake_command("deadman")
    assert cmd.brake and cmd.speed_mps == 0.0 and cmd.steer_rad == pytest.approx(0.1)
    assert s.guard(0.1, -0.5).speed_mps == pytest.approx(-0.3)  # from 0, not from -0.5
    s.latch("stale:pose")
    assert s.guard(0.1, -0.5).brake


# ---------------------------------------------------------------- the configuration


def test_reverse_keys_default_to_no_reverse_and_load_from_the_robot_files():
    from onboard.config import load_config

    cfg = config_from_dict({})
    assert cfg.safety.max_reverse_speed_mps == 0.0 and cfg.actuator.actuator.max_reverse_speed_mps == 0.0
    for name in ("robot", "sim", "sim_route"):
        cfg = load_config(f"config/{name}.yaml")
        assert cfg.safety.max_reverse_speed_mps == 0.5 and cfg.actuator.actuator.max_reverse_speed_mps == 0.5


REVERSE = {"actuator": {"actuator": {"max_reverse_speed_mps": 0.5}}, "safety": {"max_reverse_speed_mps": 0.5}}


@pytest.mark.parametrize("data, message", [
    ({"safety": {"max_reverse_speed_mps": 0.5}}, "safety.max_reverse_speed_mps: 0.5 m/s exceeds actuator.actuator.max_reverse_speed_mps 0.0"),
    ({"safety": {"max_reverse_speed_mps": -0.5}}, "safety.max_reverse_speed_mps: must be >= 0"),
    ({"actuator": {"actuator": {"max_reverse_speed_mps": 0.5}}, "safety": {"max_reverse_speed_mps": 0.1}},
     "safety.max_reverse_speed_mps: 0.1 m/s is below the VESC's minimum speed 0.225"),
    ({"control": {"mpc": {"vehicle": {"min_speed_mps": -0.3}}}}, "control.mpc.vehicle.min_speed_mps: -0.3 m/s plans reverse faster than safety.max_reverse_speed_mps 0.0"),
    ({**REVERSE, "control": {"mpc": {"vehicle": {"min_speed_mps": -0.6}}}}, "control.mpc.vehicle.min_speed_mps: -0.6 m/s plans reverse"),
    ({"control": {"mpc": {"vehicle": {"min_speed_mps": 0.1}}}}, "control.mpc.vehicle.min_speed_mps: 0.1 m/s is below the VESC's minimum speed"),
    ({"safety": {"direction_change_below_mps": 2.0}}, "safety.direction_change_below_mps: must be <= 1.0"),
])
def test_bad_reverse_settings_are_refused_with_the_key_named(data, message):
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert str(err.value).startswith(message)


def test_a_controller_that_plans_stops_and_reverse_within_the_limit_is_accepted():
    cfg = config_from_dict({**REVERSE, "control": {"mpc": {"vehicle": {"min_speed_mps": -0.5}}}})
    assert cfg.control.mpc.vehicle.min_speed_mps == -0.5
    assert config_from_dict({"control": {"mpc": {"vehicle": {"min_speed_mps": 0.0}}}}).control.mpc.vehicle.min_speed_mps == 0.0


# ---------------------------------------------------------------- the plant


def _grid() -> OccupancyGrid:
    return OccupancyGrid(np.zeros((100, 100), bool), GridGeometry((100, 100), 0.1))  # 10 m x 10 m, empty


def _plant(min_speed_mps: float = -0.5, config: PlantConfig = PlantConfig()) -> Plant:
    return Plant(_grid(), (5.0, 5.0, 0.0), BicycleParams(min_speed_mps=min_speed_mps, max_speed_mps=2.5), FOOTPRINT, config)


@pytest.mark.parametrize("released", [False, True])
def test_the_plant_brakes_and_coasts_toward_zero_from_reverse_and_never_through_it(released):
    plant = _plant(min_speed_mps=-1.0, config=PlantConfig(brake_decel_mps2=4.0, coast_decel_mps2=1.0))
    plant.v = -0.8
    speeds = []
    for _ in range(100):
        plant.step(0.01, ActuatorInput(braking=not released, throttle_released=released))
        speeds.append(plant.v)
    decel = 1.0 if released else 4.0
    assert speeds[9] == pytest.approx(-0.8 + 10 * 0.01 * decel)
    assert all(v <= 0.0 for v in speeds) and speeds[-1] == 0.0


def test_the_plant_drives_backwards_within_its_limits():
    plant = _plant(min_speed_mps=-0.5, config=PlantConfig(speed_tau_s=0.1, max_accel_mps2=2.0, brake_decel_mps2=4.0))
    for _ in range(10):
        plant.step(0.01, ActuatorInput(speed_mps=-2.0, throttle_released=False))
    assert plant.v == pytest.approx(-0.2)  # speeding up backwards: max_accel (2 m/s^2), not the brakes' 4
    for _ in range(90):
        plant.step(0.01, ActuatorInput(speed_mps=-2.0, throttle_released=False))
    assert plant.v == pytest.approx(-0.5) and plant.x < 5.0 - 0.2  # clamped to min_speed_mps, moved backwards
    fwd_only = _plant(min_speed_mps=0.5)  # a positive min_speed is a planning floor: the car stops, never reverses
    fwd_only.v = 0.3
    for _ in range(100):
        fwd_only.step(0.01, ActuatorInput(speed_mps=-1.0, throttle_released=False))
    assert fwd_only.v == 0.0


# ---------------------------------------------------------------- actuator -> fake ECU -> plant


class _Car:
    """The actuator on python-can's virtual bus, the fake VESC, the plant; stepped in simulated time."""

    def __init__(self, act_cfg: ActuatorConfig, plant: Plant, ecu_timeout_s: float = 0.25):
        ch = f"reverse-test-{next(_channels)}"
        self.act_bus, self.ecu_bus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
        self.t = 0.0
        self.actuator = make_actuator(act_cfg, self.act_bus, clock=lambda: self.t)
        self.ecu = FakeEcu(self.ecu_bus, act_cfg, timeout_s=ecu_timeout_s, clock=lambda: self.t)
        self.plant = plant
        self.speeds: list[float] = []

    def run(self, seconds: float, every_step=None, dt: float = 0.01) -> None:
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            if every_step is not None:
                every_step(self.t)
            st = self.ecu.poll(self.t)
            self.plant.step(dt, ActuatorInput(st.steer_rad, st.speed_mps, st.accel_mps2, st.braking, st.throttle_released))
            self.ecu.send_status(self.plant.v)
            self.speeds.append(self.plant.v)

    def close(self) -> None:
        self.act_bus.shutdown()
        self.ecu_bus.shutdown()


def _vesc(**vesc) -> ActuatorConfig:
    return ActuatorConfig(max_steer_rad=0.5, max_speed_mps=2.5, max_reverse_speed_mps=0.5,
                          vesc=VescConfig(erpm_per_mps=4000.0, timeout_s=0.25, servo_gain_per_rad=0.9, **vesc))


def _every(period_s: float, action):
    def step(t: float) -> None:
        if abs(t / period_s - round(t / period_s)) < 1e-6:
            action(t)
    return step


def test_the_fake_vesc_drives_the_plant_backwards_and_a_brake_stops_it():
    car = _Car(_vesc(), _plant())
    try:
        car.run(2.0, _every(0.1, lambda t: car.actuator.command(0.0, speed_mps=-0.4)))
        assert car.plant.v == pytest.approx(-0.4, abs=0.01) and car.plant.x < 5.0 - 0.4
        assert car.actuator.telemetry.speed_mps == pytest.approx(car.plant.v, abs=1e-3)  # signed STATUS
        x_braked = car.plant.x
        car.speeds.clear()
        car.actuator.brake()
        car.run(1.0, _every(0.1, lambda t: car.actuator.brake()))
        assert car.ecu.state.braking and car.plant.v == 0.0 and all(v <= 0.0 for v in car.speeds)
        assert car.speeds.index(0.0) <= 11  # 0.4 m/s at 4 m/s^2: 0.1 s
        assert car.plant.x == pytest.approx(x_braked - 0.4 * 0.1 / 2, abs=0.01)  # and stayed there
    finally:
        car.close()


def test_without_reverse_the_same_commands_keep_the_car_standing():
    car = _Car(replace(_vesc(), max_reverse_speed_mps=0.0), _plant())
    try:
        car.run(1.0, _every(0.1, lambda t: car.actuator.command(0.0, speed_mps=-0.4)))
        assert car.ecu.state.braking and car.plant.v == 0.0 and car.plant.x == 5.0
    finally:
        car.close()


@pytest.mark.parametrize("brake_a", [0.0, 6.0])
def test_the_deadman_and_the_vesc_timeout_stop_a_reversing_car(brake_a):
    """A control loop that stops sending while reversing: the deadman's brake (repeated), or with
    the deadman gone, the VESC's own timeout (coasting at 0 A, braking with a timeout current)."""
    for deadman_on in (True, False):
        car = _Car(_vesc(timeout_brake_current_a=brake_a), _plant())
        deadman = Deadman(0.2, car.actuator.brake, clock=lambda car=car: car.t)  # this run's car (B023)
        try:
            car.run(1.0, _every(0.1, lambda t, car=car, deadman=deadman: (car.actuator.command(0.0, speed_mps=-0.5), deadman.feed_at(t))))
            assert car.plant.v == pytest.approx(-0.5, abs=0.01)
            car.speeds.clear()
            car.run(3.0, (lambda t, deadman=deadman: deadman.poll(t)) if deadman_on else None)  # silence
            assert all(v <= 0.0 for v in car.speeds) and car.plant.v == 0.0
            if deadman_on:  # trips 0.2 s after the last command, braked at 4 m/s^2
                assert deadman.trips == 1 and car.ecu.state.braking and not car.ecu.state.throttle_released
                assert car.speeds.index(0.0) <= 33
            else:  # the VESC releases (or brakes) 0.25 s after the last command
                assert car.ecu.state.throttle_released and car.ecu.state.braking == (brake_a > 0)
                assert car.speeds.index(0.0) <= (38 if brake_a > 0 else 77)
        finally:
            car.close()


def test_the_fake_vesc_in_current_mode_reverses_and_brakes_back_to_zero():
    cfg = replace(_vesc(throttle_mode="current", current_per_mps2=5.0), max_accel_mps2=2.0, max_decel_mps2=4.0)
    car = _Car(cfg, _plant(config=PlantConfig(max_accel_mps2=2.0, brake_decel_mps2=4.0)))
    target = {"v": -0.5}

    def control(t: float) -> None:
        accel = (target["v"] - car.plant.v) / 0.1
        car.actuator.command(0.0, speed_mps=target["v"], accel_mps2=accel)

    try:
        car.run(1.5, _every(0.1, control))
        assert -0.6 <= car.plant.v <= -0.3 and car.plant.x < 5.0
        car.speeds.clear()
        target["v"] = 0.0  # a stop target: brake current, never a forward drive current past zero
        car.run(1.0, _every(0.1, control))
        assert all(v <= 0.0 for v in car.speeds) and car.plant.v == 0.0 and not math.isnan(car.plant.x)
    finally:
        car.close()
