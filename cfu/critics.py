"""Trajectory critics: each cost term a small part with ``enabled``, ``weight`` and ``power``.

The Nav2 MPPI controller's idea (``nav2_mppi_controller/critics``), on this project's batches:
a critic scores rollouts ``states (K, T + 1, >= 3)`` in the local (robot) frame and returns a
:class:`CriticScore`: a per-state cost ``(K, T + 1)`` (the composer sums it over the counted
states, see :class:`cfu.costs.TrajectoryCost`), a terminal cost ``(K, T + 1)`` (what it would be
if the rollout ended at that state: the composer takes the last counted one), and optionally a
*stop* mask ``(K, T + 1)`` (a collision) that ends the accumulation. A critic's configured cost
is ``weight * raw ** power``.

Critics are built from YAML by name (:data:`CRITICS`)::

    control:
      mpc:
        cost:
          critics:
            - {name: goal_distance, weight: 1.0}
            - {name: obstacle, weight: 100.0, params: {threshold: 0.35, penalty: 2000.0}}
            - {name: terminal, weight: 5.0}
            - {name: path_follow, weight: 2.0, params: {lookahead_m: 1.5}}

The first three are the paper's cost (Sec. Experiments), the default list. The path critics
(``path_follow``, ``path_align``, ``path_angle``) score against a route in
:attr:`CriticContext.path_xy` and do nothing without one. A new critic is a class with a
``Params`` dataclass and a ``score`` method deriving from :class:`CriticBase`: registered with
:func:`register_critic` in this process, or declared by an installed package as a ``cfu.critics``
entry point (:mod:`cfu.plugins`); :func:`critic_classes` lists both.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Protocol, cast

import numpy as np

from .configuration import ConfigError, from_mapping

if TYPE_CHECKING:
    from .moving import MovingObstacles

__all__ = [
    "CriticConfig",
    "CriticContext",
    "CriticScore",
    "Critic",
    "CRITICS",
    "CriticBase",
    "critic_classes",
    "register_critic",
    "build_critic",
    "DEFAULT_CRITICS",
    "GoalDistanceCritic",
    "ObstacleCritic",
    "TerminalCritic",
    "GoalAngleCritic",
    "PathFollowCritic",
    "PathAlignCritic",
    "PathAngleCritic",
    "DynamicObstacleCritic",
    "path_segments",
]

F32 = np.float32


@dataclass(frozen=True)
class CriticConfig:
    """One entry of the ``critics`` list: which critic, whether it counts, and how much.

    ``params`` are the critic's own settings (its ``Params`` dataclass, validated by name)."""

    name: str
    enabled: bool = True
    weight: float = field(default=1.0, metadata={"range": (0.0, None)})
    power: float = field(default=1.0, metadata={"range": (0.0, 16.0)})
    params: dict[str, int | float] = field(default_factory=dict)  # ints stay ints (a step, a count)


@dataclass
class CriticContext:
    """What critics may look at in one control cycle (local frame: robot at the origin, +x ahead).

    Attributes:
        goal_xy: ``(2,)`` the goal [m] (the route's end, or the goal point).
        goal_tolerance_m: distance at which the goal counts as reached.
        occupancy: callable ``poses (..., 3) -> (...)`` footprint occupancy in [0, 1].
        path_xy: ``(N, 2)`` route waypoints ahead of the robot [m], or None.
        dt_s: the rollouts' time step.
        goal_yaw: the heading [rad, robot frame] the goal asks for, or None (any heading).
        moving: predicted discs of the moving obstacles (:class:`cfu.moving.MovingObstacles`), or None.
        footprint_discs: ``(n, 2)`` body-frame centres of the footprint's discs and ``footprint_radius_m``
            their radius (the multi-disc footprint of :class:`cfu.costs.FootprintSpec`).
    """

    goal_xy: np.ndarray
    goal_tolerance_m: float
    occupancy: Callable[[np.ndarray], np.ndarray]
    path_xy: np.ndarray | None = None
    dt_s: float = 0.1
    goal_yaw: float | None = None
    moving: MovingObstacles | None = None
    footprint_discs: np.ndarray | None = None
    footprint_radius_m: float = 0.15
    _d2_of: np.ndarray | None = field(default=None, repr=False)
    _d2: np.ndarray | None = field(default=None, repr=False)
    _near_of: tuple | None = field(default=None, repr=False)
    _near: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def goal_d2(self, states: np.ndarray) -> np.ndarray:
        """Squared distance ``(K, T + 1)`` of every state to the goal (computed once per batch)."""
        if self._d2_of is not states:  # the batch itself is held, so its id cannot be reused
            g = self.goal_xy
            self._d2 = (states[..., 0] - g[0]) ** 2 + (states[..., 1] - g[1]) ** 2
            self._d2_of = states
        assert self._d2 is not None  # computed for this batch
        return self._d2

    def path_nearest(self, states: np.ndarray, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the route and the route's direction at the nearest point, ``(K, T')``
        each, for every ``step``-th state after the start (states 1, 1 + step, ...; computed once
        per batch and step: two critics read it)."""
        if self._near_of is None or self._near_of[0] is not states or self._near_of[1] != step:
            assert self.path_xy is not None, "path critics run with a route only"
            dist, _, heading = _nearest_on_path(states[:, 1::step, 0], states[:, 1::step, 1], self.path_xy)
            self._near = dist, heading
            self._near_of = (states, step)
        assert self._near is not None  # computed for this batch and step
        return self._near


@dataclass
class CriticScore:
    """A critic's raw scores (before ``weight`` and ``power``).

    Attributes:
        per_state: ``(K, T + 1)`` cost of each state, or None.
        final: ``(K, T + 1)`` the terminal cost if the rollout ended at each state, or None.
        stop: ``(K, T + 1)`` the rollout ends at this state (it is counted, nothing after it), or None.
            Stops are collisions: the rollout stays where it hit, and critics that
            ``hold_after_collision`` keep paying their value there for its remaining steps.
    """

    per_state: np.ndarray | None = None
    final: np.ndarray | None = None
    stop: np.ndarray | None = None


class Critic(Protocol):
    """A configured critic: ``name``, ``enabled``, ``weight``, ``power``, ``score`` and ``scaled``."""

    name: str
    enabled: bool
    weight: float
    power: float
    #: a critic whose value depends only on where the robot is (goal distance, terminal): a
    #: rollout that collides stays at its collision state and keeps paying this critic's value
    #: there for its remaining steps (crashing must not be cheaper than driving on)
    hold_after_collision: bool

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore: ...

    def scaled(self, raw: np.ndarray) -> np.ndarray: ...


class CriticBase:
    """The base of every critic (the public extension point; docs/api.md).

    A subclass sets ``name`` (its name in the YAML), a frozen ``Params`` dataclass (its ``params``,
    validated by name and range like the rest of the configuration), optionally
    ``hold_after_collision``, and implements ``score(states, context) -> CriticScore``. The base
    holds the configuration fields (``enabled``, ``weight``, ``power``, ``params``) and the
    ``weight * raw ** power`` rule (:meth:`scaled`)."""

    name: ClassVar[str] = ""
    hold_after_collision: ClassVar[bool] = False

    @dataclass(frozen=True)
    class Params:
        pass

    def __init__(self, config: CriticConfig, params):
        self.config = config
        self.enabled = config.enabled
        self.weight = float(config.weight)
        self.power = float(config.power)
        self.params = params

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        """``weight * raw ** power`` (float32; ``power`` 1 skips the power)."""
        if self.power != 1.0:
            raw = np.power(np.maximum(raw, F32(0.0)), F32(self.power))
        return F32(self.weight) * raw

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight}, power={self.power}, enabled={self.enabled}, {self.params})"


CRITICS: dict[str, type[CriticBase]] = {}


def register_critic(cls: type[CriticBase]) -> type[CriticBase]:
    """Class decorator: make a critic available by its ``name`` in the ``critics`` list."""
    if not cls.name or cls.name in CRITICS:
        raise ValueError(f"critic name {cls.name!r} is empty or taken")
    CRITICS[cls.name] = cls
    return cls


def critic_classes() -> dict[str, object]:
    """Every critic by name: the built-ins (:data:`CRITICS`) and the ``cfu.critics`` entry points of
    installed packages (a plugin that cannot be used maps to its :class:`cfu.plugins.PluginError`)."""
    from .plugins import PluginError, merged

    out = merged("cfu.critics", CRITICS)
    for name, cls in out.items():
        if not isinstance(cls, PluginError) and not (isinstance(cls, type) and issubclass(cls, CriticBase)):
            out[name] = PluginError(f"cfu.critics plugin {name!r} is {cls!r}, not a CriticBase subclass")
    return out


def build_critic(config: CriticConfig, where: str = "critics") -> Critic:
    """The critic an entry names, its ``params`` validated (unknown keys refused, key named)."""
    from .plugins import PluginError

    classes = critic_classes()
    cls = classes.get(config.name)
    if cls is None:
        raise ConfigError(f"{where}.name", f"unknown critic {config.name!r}; choose from {sorted(classes)}")
    if isinstance(cls, PluginError):
        raise ConfigError(f"{where}.name", str(cls))
    assert isinstance(cls, type) and issubclass(cls, CriticBase)  # critic_classes maps anything else to a PluginError
    params = from_mapping(cls.Params, dict(config.params), f"{where}.params")
    return cast(Critic, cls(config, params))  # a subclass: it implements score


# ----------------------------------------------------------------------------------------------
# The paper's cost
# ----------------------------------------------------------------------------------------------


@register_critic
class GoalDistanceCritic(CriticBase):
    """``|p_t - goal|^2`` for every counted state."""

    name = "goal_distance"
    hold_after_collision = True

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        return CriticScore(per_state=context.goal_d2(states))


@register_critic
class TerminalCritic(CriticBase):
    """``|p_T - goal|^2`` of the last state (of the collision state for a rollout that collided;
    none for one that reached the goal)."""

    name = "terminal"
    hold_after_collision = True

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        return CriticScore(final=context.goal_d2(states))


@register_critic
class GoalAngleCritic(CriticBase):
    """Nav2's goal angle critic: ``|wrap(theta_t - goal_yaw)|`` [rad] for the states within
    ``threshold_m`` of a goal that has a heading (nothing for one without), so the car arrives
    facing the goal's heading; a car cannot turn on the spot, so it pays for it on the approach."""

    name = "goal_angle"
    hold_after_collision = True

    @dataclass(frozen=True)
    class Params:
        threshold_m: float = field(default=1.0, metadata={"range": (0.0, 100.0)})

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        if context.goal_yaw is None:
            return CriticScore()
        near = context.goal_d2(states) <= F32(self.params.threshold_m) ** 2
        err = np.abs((states[..., 2] - F32(context.goal_yaw) + F32(math.pi)) % F32(2 * math.pi) - F32(math.pi))
        return CriticScore(per_state=np.where(near, err, F32(0.0)).astype(F32))


def _flat_penalty(critic: CriticBase, raw: np.ndarray) -> np.ndarray:
    """A collision critic's cost: a collision state (raw ``inf``) pays the flat ``params.penalty``;
    weight and power shape only the other states' raw scores."""
    collide = np.isinf(raw)
    return np.where(collide, F32(critic.params.penalty), CriticBase.scaled(critic, np.where(collide, F32(0.0), raw)))


@register_critic
class ObstacleCritic(CriticBase):
    """Footprint occupancy ``O(x_t)`` of the local costmap: above ``threshold`` a collision (flat
    ``penalty``, the rollout stops there), below it ``O`` itself (keep clear of obstacles).

    A robot that already stands in the inflated costmap (``O(x_0) > threshold``: started or
    pushed close to a wall, or a new obstacle seen beside it) would see every rollout collide at
    its first step, all at the same penalty, and the goal alone would choose the command (often a
    turn into the wall). There a state collides only where the occupancy rises above the start's
    by more than ``escape_margin``; the states in between pay ``O`` itself, so the rollouts that
    leave the inflated zone soonest are the cheapest.
    """

    name = "obstacle"

    @dataclass(frozen=True)
    class Params:
        threshold: float = field(default=0.35, metadata={"range": (0.0, 1.0)})
        penalty: float = field(default=2000.0, metadata={"range": (0.0, None)})
        escape_margin: float = field(default=0.05, metadata={"range": (0.0, 1.0)})

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        occupancy = context.occupancy(states)
        limit = np.maximum(F32(self.params.threshold), occupancy[:, :1] + F32(self.params.escape_margin))
        collide = occupancy > limit
        collide[:, 0] = False  # the start state is no decision
        # A collision state's raw score is inf: ``scaled`` turns it into the flat penalty.
        return CriticScore(per_state=np.where(collide, F32(np.inf), occupancy), stop=collide)

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        return _flat_penalty(self, raw)


@register_critic
class DynamicObstacleCritic(CriticBase):
    """Moving obstacles (tracked people): rollout state ``t`` against each track's predicted disc at
    ``t`` (:mod:`cfu.moving`: the person's radius inflated by the prediction's uncertainty), with
    the footprint's discs. Overlap is a collision (flat ``penalty``, the rollout stops there, so
    the plan's collision-ahead check sees predicted positions too); within ``margin_m`` (personal
    space) a state pays ``1 - gap / margin_m``. Nothing without predictions.

    A rollout that starts inside a prediction (a person close beside the robot) would collide at
    its first step whatever it does: states whose gap is no smaller than the start's (moving away,
    or keeping the distance) are no collision there; they pay the margin cost."""

    name = "dynamic_obstacle"

    @dataclass(frozen=True)
    class Params:
        margin_m: float = field(default=0.5, metadata={"range": (0.0, 10.0)})
        penalty: float = field(default=2000.0, metadata={"range": (0.0, None)})
        # Overlaps later than this [s] are no collision (they pay the full margin cost): a
        # constant-velocity guess of where a person walks 2 s from now is not a wall.
        collision_horizon_s: float = field(default=10.0, metadata={"range": (0.0, 100.0)})

    def gaps(self, states: np.ndarray, context: CriticContext) -> np.ndarray | None:
        """``(K, T + 1)`` the smallest gap [m] between the footprint and any predicted disc at each
        state, down to ``-inf``; ``inf`` where every disc is farther than ``margin_m`` (those are
        not computed: a step whose disc lies beyond the margin from the batch's bounding box is skipped)."""
        moving = context.moving
        if moving is None or len(moving) == 0:
            return None
        x, y, th = states[..., 0], states[..., 1], states[..., 2]
        flip = x.ndim == 2 and not x.flags.c_contiguous and x.T.flags.c_contiguous
        if not flip:  # work on (T + 1, K) rows: a step is one contiguous row
            x, y, th = np.ascontiguousarray(x.T), np.ascontiguousarray(y.T), np.ascontiguousarray(th.T)
        else:
            x, y, th = x.T, y.T, th.T
        t1 = x.shape[0]
        discs = context.footprint_discs if context.footprint_discs is not None else np.zeros((1, 2), F32)
        c, s = np.cos(th), np.sin(th)
        points = [(x + F32(bx) * c - F32(by) * s, y + F32(bx) * s + F32(by) * c) for bx, by in discs]
        lo_x = np.min([p[0].min(axis=1) for p in points], axis=0)
        hi_x = np.max([p[0].max(axis=1) for p in points], axis=0)
        lo_y = np.min([p[1].min(axis=1) for p in points], axis=0)
        hi_y = np.max([p[1].max(axis=1) for p in points], axis=0)
        reach = F32(context.footprint_radius_m + self.params.margin_m)
        best = np.full(x.shape, np.inf, F32)
        for m in range(len(moving)):
            cx, cy = moving.centres[m, :t1, 0], moving.centres[m, :t1, 1]
            r = moving.radii[m, :t1]
            # Distance from each step's disc to the batch's bounding box at that step.
            bx = np.maximum(np.maximum(lo_x - cx, cx - hi_x), F32(0.0))
            by = np.maximum(np.maximum(lo_y - cy, cy - hi_y), F32(0.0))
            rows = np.flatnonzero(np.hypot(bx, by) - r <= reach)
            if rows.size == 0:
                continue
            for px, py in points:
                d = np.hypot(px[rows] - cx[rows, None], py[rows] - cy[rows, None])
                d -= r[rows, None]
                best[rows] = np.minimum(best[rows], d)
        best -= F32(context.footprint_radius_m)
        return best.T

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        gap = self.gaps(states, context)
        if gap is None:
            return CriticScore()
        collide = gap < F32(0.0)
        collide &= gap < gap[:, :1] - F32(1e-3)  # already inside at the start: only closing in is a collision
        collide[:, 0] = False
        late = int(math.floor(self.params.collision_horizon_s / context.dt_s + 1e-9)) + 1
        if late < collide.shape[1]:
            collide[:, late:] = False
        margin = F32(max(self.params.margin_m, 1e-6))
        near = np.clip(F32(1.0) - gap / margin, F32(0.0), F32(1.0))
        return CriticScore(per_state=np.where(collide, F32(np.inf), near).astype(F32), stop=collide)

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        return _flat_penalty(self, raw)


DEFAULT_CRITICS: tuple[CriticConfig, ...] = (
    CriticConfig("goal_distance", weight=1.0),
    CriticConfig("obstacle", weight=100.0, params={"threshold": 0.35, "penalty": 2000.0}),
    CriticConfig("terminal", weight=5.0),
)


# ----------------------------------------------------------------------------------------------
# Following a route (Nav2's path critics, in this project's terms)
# ----------------------------------------------------------------------------------------------


def path_segments(path: np.ndarray) -> tuple[np.ndarray, ...]:
    """The polyline ``path (N, 2)`` as segments, float32: starts ``(S, 2)``, vectors ``(S, 2)``,
    lengths, inverse squared lengths, arc length at each start and direction [rad] ``(S,)``
    (what the nearest-point search reads; the compiled cost, :mod:`cfu.kernels.cost`, too)."""
    path = np.asarray(path, F32)
    a, ab = path[:-1], np.diff(path, axis=0)
    seg_len = np.sqrt(np.maximum((ab**2).sum(-1), F32(1e-12))).astype(F32)
    inv_len2 = (1.0 / seg_len**2).astype(F32)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]]).astype(F32)
    heading = np.arctan2(ab[:, 1], ab[:, 0]).astype(F32)
    return a, ab, seg_len, inv_len2, cum, heading


def _nearest_on_path(x: np.ndarray, y: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points ``x, y`` (same shapes): distance to the polyline ``path (N, 2)``, the arc length
    of the nearest point and the path's direction there (radians).

    One segment at a time, in place, so memory stays at a few arrays of the points' size (the
    broadcast form builds (points x segments x 2) temporaries: 26 ms for 2048 x 20 states in the
    rollout layout and 19 segments, against 6 ms here). Ties go to the first segment."""
    if x.ndim == 2 and not x.flags.c_contiguous and x.T.flags.c_contiguous:  # a rollout's transposed view
        return tuple(v.T for v in _nearest_on_path(x.T, y.T, path))
    a, ab, seg_len, inv_len2, cum, heading = path_segments(path)
    best = np.full(x.shape, np.inf, F32)
    seg = np.zeros(x.shape, np.int32)
    t_best = np.zeros(x.shape, F32)
    rx, ry, t, d2 = (np.empty(x.shape, F32) for _ in range(4))
    closer = np.empty(x.shape, bool)
    for j in range(len(a)):
        bx, by = F32(ab[j, 0]), F32(ab[j, 1])
        np.subtract(x, F32(a[j, 0]), out=rx)
        np.subtract(y, F32(a[j, 1]), out=ry)
        np.multiply(rx, bx, out=t)
        np.multiply(ry, by, out=d2)
        t += d2
        t *= inv_len2[j]
        np.clip(t, 0.0, 1.0, out=t)
        np.multiply(t, bx, out=d2)
        rx -= d2
        np.multiply(t, by, out=d2)
        ry -= d2
        np.multiply(rx, rx, out=d2)
        ry *= ry
        d2 += ry
        np.less(d2, best, out=closer)
        np.copyto(best, d2, where=closer)
        np.copyto(seg, j, where=closer)
        np.copyto(t_best, t, where=closer)
    s = cum[seg] + t_best * seg_len[seg]
    return np.sqrt(best, out=best), s.astype(F32), heading[seg]


def _route_active(context: CriticContext, goal_radius_m: float) -> bool:
    """Whether the path critics score this cycle: a route of at least one segment, and the goal
    farther than ``goal_radius_m`` (nearer, the goal critics take over)."""
    path = context.path_xy
    return path is not None and len(path) >= 2 and float(np.hypot(*context.goal_xy)) > goal_radius_m


def _point_at(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points ``(..., 2)`` at arc lengths ``s`` along the polyline (clamped to its ends)."""
    seg_len = np.hypot(*np.diff(path, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    return np.stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])], axis=-1).astype(F32)


@register_critic
class PathFollowCritic(CriticBase):
    """Progress along the route: the distance from the last counted state to the route point
    ``lookahead_m`` ahead of the robot's own projection (Nav2's PathFollowCritic: pull towards a
    point further down the path). Off within ``goal_radius_m`` of the goal, where the goal critics
    take over."""

    name = "path_follow"
    hold_after_collision = True

    @dataclass(frozen=True)
    class Params:
        lookahead_m: float = field(default=1.5, metadata={"range": (0.0, 100.0)})
        goal_radius_m: float = field(default=1.0, metadata={"range": (0.0, 100.0)})

    def carrot(self, context: CriticContext) -> np.ndarray:
        """``(2,)`` the route point ``lookahead_m`` ahead of the robot's projection onto the route."""
        assert context.path_xy is not None  # the critic is active
        _, s0, _ = _nearest_on_path(np.zeros(1, F32), np.zeros(1, F32), context.path_xy)
        return _point_at(context.path_xy, s0 + self.params.lookahead_m)[0]

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        if not _route_active(context, self.params.goal_radius_m):
            return CriticScore()
        carrot = self.carrot(context)
        d = np.sqrt((states[..., 0] - carrot[0]) ** 2 + (states[..., 1] - carrot[1]) ** 2)
        return CriticScore(final=d.astype(F32))


@register_critic
class PathAlignCritic(CriticBase):
    """Staying on the route: mean over the rollout of each state's distance to it (Nav2's
    PathAlignCritic). Off within ``goal_radius_m`` of the goal (a blocked route is the mission's
    to replan: :func:`cfu.mission.route_blocked`). ``point_step``: every how many states are
    measured (Nav2's ``trajectory_point_step``, default 4 there; 1 here: all of them); the
    nearest route point is about half of a routed cycle's cost (11 of 24 ms at K = 2048, T = 20)."""

    name = "path_align"

    @dataclass(frozen=True)
    class Params:
        goal_radius_m: float = field(default=1.0, metadata={"range": (0.0, 100.0)})
        point_step: int = field(default=1, metadata={"range": (1, 20)})

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        if not _route_active(context, self.params.goal_radius_m):
            return CriticScore()
        step = int(self.params.point_step)
        dist, _ = context.path_nearest(states, step)
        per = np.zeros(states.shape[:2], F32)
        per[:, 1::step] = dist / F32(dist.shape[1])
        return CriticScore(per_state=per)


@register_critic
class PathAngleCritic(CriticBase):
    """Facing along the route: the heading error of each state against the route's direction at
    its nearest point, beyond ``tolerance_rad`` (Nav2's PathAngleCritic, per state; every
    ``point_step``-th state, as :class:`PathAlignCritic`: give both the same step and they share
    one nearest-point search)."""

    name = "path_angle"

    @dataclass(frozen=True)
    class Params:
        tolerance_rad: float = field(default=0.4, metadata={"range": (0.0, math.pi)})
        goal_radius_m: float = field(default=1.0, metadata={"range": (0.0, 100.0)})
        point_step: int = field(default=1, metadata={"range": (1, 20)})

    def score(self, states: np.ndarray, context: CriticContext) -> CriticScore:
        if not _route_active(context, self.params.goal_radius_m):
            return CriticScore()
        step = int(self.params.point_step)
        _, heading = context.path_nearest(states, step)
        err = np.abs((states[:, 1::step, 2] - heading + np.pi) % (2 * np.pi) - np.pi)
        per = np.zeros(states.shape[:2], F32)
        per[:, 1::step] = np.maximum(err - F32(self.params.tolerance_rad), 0.0) / F32(err.shape[1])
        return CriticScore(per_state=per)
