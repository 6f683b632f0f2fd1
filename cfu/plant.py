"""The simulated robot: one kinematic single-track plant with an actuator model and collisions.

One plant serves every closed loop of the project: the navigation evaluation (``cfu.navigation``,
stepped at the control period), the lockstep simulation of the runtime (``onboard.lockstep``,
stepped in simulated time) and the real-time simulator (``onboard.sim``, stepped by a thread on
the wall clock). Simulated time and real time are two drivers of the same :meth:`Plant.step`.

The plant integrates the same heading-first bicycle model as :mod:`cfu.dynamics` and adds what a
motor controller does between commands: the speed tracks the commanded speed with a first-order
lag (``speed_tau_s``) within acceleration limits, or follows a commanded acceleration; a released
throttle coasts; a brake decelerates; the steering servo is rate limited. Speeds are signed
(negative = reversing): braking and coasting decelerate toward 0 from either sign and never
through it, and the speed stays within ``[min(vehicle.min_speed_mps, 0), vehicle.max_speed_mps]``
(a positive ``min_speed_mps`` is the controller's planning floor, not the car's: the car still
stops; a negative one lets it back up that fast). :meth:`PlantConfig.ideal`
turns all of that off (speed and steering follow the command at once), which with a command
``v + a dt`` reproduces :func:`cfu.dynamics.step` exactly: the evaluation's setting.

The robot collides when a point of its footprint lies in an occupied cell of the map, or off the
map. It then stops where it is.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace

import numpy as np

from .dynamics import BicycleParams
from .grid import OccupancyGrid
from .perception import transform_points

__all__ = ["PlantConfig", "ActuatorInput", "Plant", "footprint_collides", "drivable_vehicle"]


@dataclass(frozen=True)
class PlantConfig:
    """The actuator model of the plant (SI units; 0 for a rate or lag means "instant")."""

    speed_tau_s: float = field(default=0.15, metadata={"range": (0.0, 10.0)})  # the speed loop's time constant (the VESC in rpm mode)
    max_accel_mps2: float = field(default=3.0, metadata={"range": (0.0, 100.0)})  # the drive's acceleration limit
    coast_decel_mps2: float = field(default=1.0, metadata={"range": (0.0, 100.0)})  # deceleration with the motor released (rolling friction)
    brake_decel_mps2: float = field(default=4.0, metadata={"range": (0.0, 100.0)})  # deceleration when the ECU brakes
    steer_rate_radps: float = field(default=6.0, metadata={"range": (0.0, 1000.0)})  # the servo's slew rate

    @classmethod
    def ideal(cls) -> PlantConfig:
        """Speed and steering follow the command within one step (the evaluation's plant)."""
        return cls(speed_tau_s=0.0, max_accel_mps2=0.0, steer_rate_radps=0.0)


@dataclass(frozen=True)
class ActuatorInput:
    """What the motor controller does now (:class:`drivers.can.EcuState` has these fields).

    ``speed_mps`` (speed control) or ``accel_mps2`` (current control); ``braking``; and
    ``throttle_released`` when no valid throttle command arrived within its timeout (coasting).
    """

    steer_rad: float = 0.0
    speed_mps: float | None = None
    accel_mps2: float | None = None
    braking: bool = False
    throttle_released: bool = True


def drivable_vehicle(vehicle: BicycleParams, max_reverse_speed_mps: float) -> BicycleParams:
    """The car's own speed range for a plant: down to ``-max_reverse_speed_mps`` (and at least to a
    stop). A controller's ``min_speed_mps`` is a planning floor, not what the car can drive."""
    return replace(vehicle, min_speed_mps=min(vehicle.min_speed_mps, -max_reverse_speed_mps, 0.0))


def footprint_collides(grid: OccupancyGrid, pose, points: np.ndarray) -> bool:
    """Whether the footprint ``points (P, 2)`` (body frame) at ``pose = (x, y, theta)`` touches an
    occupied cell of ``grid`` or leaves it."""
    return bool(grid.occupied_at(transform_points(points, np.asarray(pose, dtype=np.float64)), outside=True).any())


class Plant:
    """A robot in a map, stepped by whoever drives the simulation (thread-safe).

    Args:
        grid: the world.
        start: ``(x, y, theta)`` [m, rad].
        vehicle: wheelbase, steering limit and speed limits.
        footprint_points: ``(P, 2)`` body-frame points of the footprint (collision checks).
        config: the actuator model.
        speed_mps: initial speed.
        record: keep ``(t, x, y, theta, v)`` of every step in :attr:`trajectory`.
    """

    def __init__(self, grid: OccupancyGrid, start, vehicle: BicycleParams, footprint_points: np.ndarray,
                 config: PlantConfig = PlantConfig(), speed_mps: float = 0.0, record: bool = True):
        self.grid = grid
        self.vehicle = vehicle
        self.points = np.asarray(footprint_points, dtype=np.float32)
        self.config = config
        self.record = record
        self._lock = threading.Lock()
        self.x, self.y, self.theta = (float(v) for v in start)
        self.v = float(speed_mps)
        self.steer = 0.0
        self.time_s = 0.0
        self.collided = footprint_collides(grid, (self.x, self.y, self.theta), self.points)
        self.distance_m = 0.0
        self.trajectory: list[tuple[float, float, float, float, float]] = [(0.0, self.x, self.y, self.theta, self.v)] if record else []

    def pose(self) -> tuple[float, float, float]:
        with self._lock:
            return self.x, self.y, self.theta

    def state(self) -> tuple[float, float, float, float]:
        with self._lock:
            return self.x, self.y, self.theta, self.v

    def _next_speed(self, cmd: ActuatorInput, dt: float) -> float:
        """The speed after ``dt`` under ``cmd``, before the vehicle's limits."""
        c = self.config
        if cmd.braking or cmd.throttle_released:  # braking: also a released throttle with a timeout brake current
            decel = c.brake_decel_mps2 if cmd.braking else c.coast_decel_mps2
            # toward 0 from either sign, and exactly 0 there, never through it
            return math.copysign(max(abs(self.v) - decel * dt, 0.0), self.v) or 0.0
        return self.v + self._accel(cmd, dt) * dt

    def _accel(self, cmd: ActuatorInput, dt: float) -> float:
        """The acceleration the motor controller drives (not braking, not released)."""
        c = self.config
        if cmd.speed_mps is not None:
            want = (cmd.speed_mps - self.v) / (c.speed_tau_s if c.speed_tau_s > 0 else dt)
        else:
            want = float(cmd.accel_mps2 or 0.0)
        if c.max_accel_mps2 > 0:
            # speeding up (either direction) within max_accel; slowing down within the brakes too
            slowing = want * self.v < 0
            limit = max(c.brake_decel_mps2, c.max_accel_mps2) if slowing else c.max_accel_mps2
            want = min(max(want, -limit), limit)
        return want

    def step(self, dt_s: float, cmd: ActuatorInput) -> None:
        """Advance ``dt_s`` under ``cmd``: steering first (rate limited), then the heading-first
        bicycle step at the current speed, then the speed. A colliding step is not taken."""
        veh = self.vehicle
        with self._lock:
            self.time_s += dt_s
            if self.collided:
                self.v = 0.0
                return
            target = min(max(cmd.steer_rad, -veh.max_steer_rad), veh.max_steer_rad)
            rate = self.config.steer_rate_radps
            if rate > 0:
                target = min(max(target, self.steer - rate * dt_s), self.steer + rate * dt_s)
            self.steer = target
            v = self.v
            th = self.theta + v / veh.wheelbase_m * math.tan(self.steer) * dt_s
            th = (th + math.pi) % (2.0 * math.pi) - math.pi
            x = self.x + v * math.cos(th) * dt_s
            y = self.y + v * math.sin(th) * dt_s
            v_next = min(max(self._next_speed(cmd, dt_s), min(veh.min_speed_mps, 0.0)), veh.max_speed_mps)
            if footprint_collides(self.grid, (x, y, th), self.points):
                self.collided = True
                self.v = 0.0
                return
            self.distance_m += math.hypot(x - self.x, y - self.y)
            self.x, self.y, self.theta, self.v = x, y, th, v_next
            if self.record:
                self.trajectory.append((self.time_s, x, y, th, v_next))
