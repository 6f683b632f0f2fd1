"""Trajectory costs: the critics (:mod:`cfu.critics`) composed over a batch of rollouts.

``C(tau) = sum_c [ sum_t w_c l_c(x_t)^p_c + w_c f_c(x_T)^p_c ]`` over the enabled critics, with
an early exit: accumulation stops at the first state that collides (a critic's stop mask; its
penalty stays) or that enters the goal tolerance. A rollout that collides stays where it hit:
the critics that only depend on where the robot is (goal distance, terminal, path follow) keep
paying their value at the collision state for the remaining steps, so crashing is never cheaper
than driving on. The default critic list is the paper's cost (Sec. Experiments). Everything works
on whole batches of rollouts ``(K, T + 1, >= 3)`` in the local (robot) frame.

The footprint occupancy ``O(x)`` (the fraction of the robot's rectangle covered by the local
costmap) is modelled by ``n`` equal discs along the body axis, each as wide as the robot (the
multi-circle footprint of TEB and other planners): the costmap is box-averaged once per cycle
(an ``O(HW)`` filter whose box has the disc's area) and a state's occupancy is the mean of ``n``
gathers. That is one filter plus ``3 K T`` gathers per cycle instead of ``K T P`` point lookups
(``maps.footprint_occupancy``, the exact point-sampled value, which the tests compare it with).

With :func:`cfu.jit.enabled` and only built-in critics, the composition runs as one compiled pass
(:mod:`cfu.kernels.cost`); :meth:`TrajectoryCost.reference` is its numpy reference, and the path
for a critic list with a plugin in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import ndimage

from . import jit
from .critics import (
    DEFAULT_CRITICS,
    Critic,
    CriticConfig,
    CriticContext,
    DynamicObstacleCritic,
    GoalAngleCritic,
    GoalDistanceCritic,
    ObstacleCritic,
    PathAlignCritic,
    PathAngleCritic,
    PathFollowCritic,
    TerminalCritic,
    _route_active,
    build_critic,
    path_segments,
)
from .grid import GridGeometry, footprint_points

__all__ = [
    "FootprintSpec",
    "CostConfig",
    "FootprintTable",
    "TrajectoryCost",
    "CostTerms",
]

F32 = np.float32


@dataclass(frozen=True)
class FootprintSpec:
    """A rectangle in the body frame (origin at the rear axle, x forward)."""

    length_m: float = field(default=0.50, metadata={"range": (0.01, 10.0)})  # the footprint's length
    width_m: float = field(default=0.30, metadata={"range": (0.01, 10.0)})  # the footprint's width
    rear_offset_m: float = field(default=0.10, metadata={"range": (0.0, 10.0)})  # from the rear axle back to the footprint's rear edge
    discs: int = field(default=0, metadata={"range": (0, 64)})  # 0: ceil(length / width) + 1

    def points(self, spacing_m: float = 0.05) -> np.ndarray:
        """Points covering the rectangle (for exact collision checks)."""
        return footprint_points(self.length_m, self.width_m, self.rear_offset_m, spacing_m)

    def disc_centres(self) -> np.ndarray:
        """``(n, 2)`` body-frame centres of the footprint discs, evenly from back to front."""
        n = self.discs or int(math.ceil(self.length_m / self.width_m)) + 1
        r = min(self.width_m, self.length_m) / 2.0
        xs = np.linspace(-self.rear_offset_m + r, self.length_m - self.rear_offset_m - r, n)
        return np.stack([xs, np.zeros(n)], axis=-1).astype(F32)


@dataclass(frozen=True)
class CostConfig:
    """The critics and how their sum is accumulated; each critic entry is configured in YAML."""

    critics: tuple[CriticConfig, ...] = DEFAULT_CRITICS  # the cost terms (cfu.critics; plugins too): name, weight, power, params
    goal_tolerance_m: float = field(default=0.15, metadata={"range": (0.0, None)})  # the goal critic's tolerance
    early_exit: bool = True  # a rollout's cost stops accumulating at its collision
    footprint: FootprintSpec = FootprintSpec()

    def __post_init__(self) -> None:
        for i, c in enumerate(self.critics):
            build_critic(c, f"critics[{i}]")  # unknown names and parameters fail at load


def _padded_box_mean(image: np.ndarray, size: int) -> np.ndarray:
    """The box filter of a footprint table (zeros beyond the map) in a border of one zero: the
    compiled one (:func:`cfu.kernels.perception.box_mean`, the same float32 values) when
    :func:`cfu.jit.enabled`."""
    if jit.enabled():
        from .kernels.perception import box_mean

        return box_mean(image, size, pad=1)
    return np.pad(ndimage.uniform_filter(image, size=size, mode="constant", cval=0.0), 1)


@lru_cache(maxsize=8)
def _disc_centres(spec: FootprintSpec) -> np.ndarray:
    return spec.disc_centres()


class FootprintTable:
    """Footprint occupancy for one local costmap (see the module docstring)."""

    def __init__(self, costmap: np.ndarray, geometry: GridGeometry, spec: FootprintSpec):
        self.geometry = geometry
        res = geometry.resolution_m
        diameter = min(spec.width_m, spec.length_m)
        box = max(1, int(round(diameter * math.sqrt(math.pi) / 2.0 / res)))  # box of the disc's area
        # Outside the local map counts as free (the local map is all the robot knows): a zero
        # border lets clipped indices of off-map points read 0 without a mask.
        self.table = _padded_box_mean(costmap.astype(F32), box)
        self._flat = self.table.reshape(-1)
        self.centres = _disc_centres(spec).copy()  # built once per footprint, not per cycle
        self.disc_radius_m = diameter / 2.0

    def occupancy(self, poses: np.ndarray) -> np.ndarray:
        """``O(x)`` for poses ``(..., >= 3)``, the mean over the footprint discs."""
        g = self.geometry
        h, w = g.shape
        wp = w + 2
        inv = F32(1.0 / g.resolution_m)
        x, y, th = poses[..., 0], poses[..., 1], poses[..., 2]
        # A rollout is a transposed view: compute on the contiguous transpose, hand back its view.
        flip = x.ndim == 2 and not x.flags.c_contiguous and x.T.flags.c_contiguous
        if flip:
            x, y, th = x.T, y.T, th.T
        c = np.cos(th)
        c *= inv
        s = np.sin(th)
        s *= inv
        # Continuous padded pixel coordinates of the reference point (+0.5: rounding by truncation).
        col0 = x * inv
        col0 += F32(1.5 - g.origin_xy_m[0] / g.resolution_m - 0.5)
        row0 = y * -inv
        row0 += F32((h - 1) + g.origin_xy_m[1] / g.resolution_m + 0.5 + 1.5)
        total = np.zeros_like(c)
        fc, fr = np.empty_like(c), np.empty_like(c)
        ic, ir = np.empty(c.shape, np.int32), np.empty(c.shape, np.int32)
        for cx, cy in self.centres:  # centres lie on the body axis (cy = 0) unless configured
            np.multiply(c, F32(cx), out=fc)
            np.multiply(s, F32(cx), out=fr)
            if cy:
                fc -= s * F32(cy)
                fr += c * F32(cy)
            fc += col0
            np.subtract(row0, fr, out=fr)
            np.clip(fc, 0, wp - 1, out=fc)
            np.clip(fr, 0, h + 1, out=fr)
            ic[...] = fc
            ir[...] = fr
            ir *= wp
            ir += ic
            total += self._flat.take(ir)
        total /= F32(len(self.centres))
        return total.T if flip else total


@dataclass
class CostTerms:
    """Per-rollout total cost, what happened to each rollout, and each critic's share."""

    total: np.ndarray  # (K,)
    collided: np.ndarray  # (K,) bool: some critic stopped the rollout (a collision)
    reached: np.ndarray  # (K,) bool: entered the goal tolerance before colliding
    first_collision: np.ndarray  # (K,) step index or T + 1
    parts: dict[str, np.ndarray] = field(default_factory=dict)  # critic name -> (K,) its cost


class TrajectoryCost:
    """The configured critics for one cycle: a goal (and optionally a route) in the local frame and
    one cycle's footprint table (see the module docstring)."""

    def __init__(self, config: CostConfig, footprint: FootprintTable, goal_xy: np.ndarray, path_xy: np.ndarray | None = None,
                 critics: list[Critic] | None = None, dt_s: float = 0.1, goal_yaw: float | None = None, moving=None):
        self.config = config
        self.footprint = footprint
        self.goal = np.asarray(goal_xy, dtype=F32)
        self.critics = critics if critics is not None else [build_critic(c) for c in config.critics]
        self.context = CriticContext(self.goal, config.goal_tolerance_m, footprint.occupancy,
                                     None if path_xy is None else np.asarray(path_xy, F32), dt_s, goal_yaw, moving,
                                     footprint.centres, footprint.disc_radius_m)
        self.threads = 1  # the compiled pass's threads (ControllerConfig.kernel_threads)
        self._plan: object | None = None
        self._plan_built = False

    def kernel_plan(self):
        """The compiled pass's inputs (:class:`cfu.kernels.cost.CostPlan`) for these critics, or
        None where a critic is not a built-in one (a plugin: the numpy path scores them all)."""
        if not self._plan_built:
            self._plan = _kernel_plan(self)
            self._plan_built = True
        return self._plan

    def __call__(self, states: np.ndarray) -> CostTerms:
        """Cost of rollouts ``(K, T + 1, >= 3)``: the compiled pass when :func:`cfu.jit.enabled`
        and every critic is a built-in one, else :meth:`reference` (the same numbers: the
        tolerance is in :mod:`cfu.kernels.cost`)."""
        if states.ndim != 3 or states.shape[2] < 3:
            raise ValueError(f"states must be (K, T + 1, >= 3), got {states.shape}")
        plan = self.kernel_plan() if jit.enabled() else None
        if plan is None:
            return self.reference(states)
        from .kernels.cost import evaluate

        # The component-major block behind a rollout's view (a copy only for another layout).
        block = np.ascontiguousarray(states.transpose(2, 1, 0)[:3], dtype=F32)
        total, parts, collided, reached, first = evaluate(plan, block, self.threads)
        critics = [c for c in self.critics if c.enabled]
        return CostTerms(total, collided, reached, first, {c.name: parts[i] for i, c in enumerate(critics)})

    def reference(self, states: np.ndarray) -> CostTerms:
        """Cost of rollouts ``(K, T + 1, >= 3)`` (the start state included, as in the paper's sum)
        in numpy: the compiled pass's reference.

        Two choices beyond the paper's text: the start state is no collision (the obstacle critic
        clears it: it is not a decision, and counting it would make every rollout cost the same
        when the robot already touches the inflated costmap), and a collided rollout holds its
        collision state (the module docstring).
        """
        cfg = self.config
        ctx = self.context
        k, t1 = states.shape[:2]
        critics = [c for c in self.critics if c.enabled]
        scores = [c.score(states, ctx) for c in critics]
        collide = np.zeros((k, t1), bool)
        for c, sc in zip(critics, scores):
            if sc.stop is not None and not c.hold_after_collision:
                collide |= sc.stop
        at_goal = ctx.goal_d2(states) <= F32(cfg.goal_tolerance_m) ** 2
        stop = collide | at_goal
        has_stop = stop.any(axis=1)
        # The first state that collides or reaches the goal is counted; nothing after it is.
        first_stop = np.where(has_stop, stop.argmax(axis=1), t1) if cfg.early_exit else np.full(k, t1)
        active = np.arange(t1)[None, :] <= first_stop[:, None]
        collided: np.ndarray = (collide & active).any(axis=1)  # type: ignore[assignment]  # (K,): numpy's stub allows a scalar
        survived = ~has_stop if cfg.early_exit else np.ones(k, bool)
        held = cfg.early_exit and bool(collided.any())
        if held:
            # A collided rollout stays where it hit: held critics pay their collision-state value
            # for the remaining steps, and their terminal cost there.
            rows = np.flatnonzero(collided)
            at = first_stop[rows]
            remaining = (t1 - 1 - at).astype(F32)
        parts: dict[str, np.ndarray] = {}
        total = np.zeros(k, F32)
        for c, sc in zip(critics, scores):
            part = np.zeros(k, F32)
            if sc.per_state is not None:
                cost = c.scaled(sc.per_state)
                part += np.where(active, cost, F32(0.0)).sum(axis=1, dtype=F32)
                if held and c.hold_after_collision:
                    part[rows] += cost[rows, at] * remaining
            if sc.final is not None:
                last = sc.final[:, -1]
                part += np.where(survived, c.scaled(last), F32(0.0))
                if held and c.hold_after_collision:
                    part[rows] += c.scaled(sc.final[rows, at])
            parts[c.name] = part
            total += part
        reached = (at_goal & active).any(axis=1) & ~collided
        return CostTerms(total, collided, reached, np.where(collided, first_stop, t1), parts)


def _kernel_plan(cost: TrajectoryCost):
    """See :meth:`TrajectoryCost.kernel_plan`."""
    from .kernels import cost as kc

    ctx = cost.context
    fp = cost.footprint
    if type(fp) is not FootprintTable:
        return None
    critics: list[Any] = [c for c in cost.critics if c.enabled]  # built-ins: their params are known below
    codes = np.full(len(critics), kc.INACTIVE, np.int64)
    params = np.zeros((len(critics), 4), F32)
    moving = ctx.moving if ctx.moving is not None and len(ctx.moving) else None
    margin = 0.0
    for i, c in enumerate(critics):
        kind = type(c)
        if kind is GoalDistanceCritic:
            codes[i] = kc.GOAL_DISTANCE
        elif kind is TerminalCritic:
            codes[i] = kc.TERMINAL
        elif kind is GoalAngleCritic:
            if ctx.goal_yaw is not None:
                codes[i] = kc.GOAL_ANGLE
                params[i, :2] = F32(c.params.threshold_m) ** 2, F32(ctx.goal_yaw)
        elif kind is ObstacleCritic:
            codes[i] = kc.OBSTACLE
            params[i, :3] = c.params.threshold, c.params.penalty, c.params.escape_margin
        elif kind is DynamicObstacleCritic:
            if moving is not None:
                codes[i] = kc.DYNAMIC_OBSTACLE
                late = int(math.floor(c.params.collision_horizon_s / ctx.dt_s + 1e-9)) + 1
                params[i, :3] = max(c.params.margin_m, 1e-6), c.params.penalty, late
                margin = max(margin, c.params.margin_m)
        elif kind is PathFollowCritic:
            if _route_active(ctx, c.params.goal_radius_m):
                codes[i] = kc.PATH_FOLLOW
                params[i, :2] = c.carrot(ctx)
        elif kind in (PathAlignCritic, PathAngleCritic):
            if _route_active(ctx, c.params.goal_radius_m):
                codes[i] = kc.PATH_ALIGN if kind is PathAlignCritic else kc.PATH_ANGLE
                params[i, 0] = c.params.point_step
                params[i, 2] = getattr(c.params, "tolerance_rad", 0.0)
        else:  # a plugin (or a subclass that may score differently)
            return None
    g = fp.geometry
    h, w = g.shape
    geo = np.array([h, w + 2, 1.0 / g.resolution_m, 1.5 - g.origin_xy_m[0] / g.resolution_m - 0.5,
                    (h - 1) + g.origin_xy_m[1] / g.resolution_m + 0.5 + 1.5], np.float64).astype(F32)
    if moving is not None:
        tracks = np.ascontiguousarray(moving.centres, F32)
        radii = np.ascontiguousarray(moving.radii, F32)
    else:
        tracks, radii = np.zeros((0, 1, 2), F32), np.zeros((0, 1), F32)
    discs = np.ascontiguousarray(fp.centres, F32)
    # A track nearer than this to the pose may be within a dynamic critic's margin of a disc.
    reach = float(np.hypot(discs[:, 0], discs[:, 1]).max()) + fp.disc_radius_m + margin + 0.01
    if ctx.path_xy is not None and len(ctx.path_xy) >= 2:
        a, ab, _, inv_len2, _, heading = path_segments(ctx.path_xy)
    else:
        a, ab, inv_len2, heading = np.zeros((0, 2), F32), np.zeros((0, 2), F32), np.zeros(0, F32), np.zeros(0, F32)
    return kc.CostPlan(codes, np.array([c.weight for c in critics], F32), np.array([c.power for c in critics], F32),
                       params, np.ascontiguousarray(cost.goal[:2], F32), F32(cost.config.goal_tolerance_m) ** 2,
                       fp._flat, geo, discs, tracks, radii, F32(fp.disc_radius_m), F32(reach),
                       np.ascontiguousarray(a), np.ascontiguousarray(ab), inv_len2, heading, cost.config.early_exit)
