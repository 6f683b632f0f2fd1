"""Trajectory costs of the paper (Sec. Experiments), each term a small configurable part.

``C(tau) = sum_t (l_dist(x_t) + l_obs(x_t)) + l_term(x_T)`` with an early exit: accumulation
stops at the first state whose footprint occupancy exceeds the collision threshold (its
penalty stays) or that enters the goal tolerance. The terms are the parts
:class:`GoalDistanceCost`, :class:`FootprintObstacleCost` and :class:`TerminalCost`, each with
its own YAML section under ``control.mpc.cost``. Everything works on whole batches of rollouts
``(K, T + 1, >= 3)`` in the local (robot) frame.

The footprint occupancy ``O(x)`` (the fraction of the robot's rectangle covered by the local
costmap) is modelled by ``n`` equal discs along the body axis, each as wide as the robot (the
multi-circle footprint of TEB and other planners): the costmap is box-averaged once per cycle
(an ``O(HW)`` filter whose box has the disc's area) and a state's occupancy is the mean of ``n``
gathers. That is one filter plus ``3 K T`` gathers per cycle instead of ``K T P`` point lookups
(``maps.footprint_occupancy``, the exact point-sampled value, which the tests compare it with).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .maps import GridGeometry, footprint_points

__all__ = [
    "FootprintSpec",
    "GoalDistanceCost",
    "TerminalCost",
    "FootprintObstacleCost",
    "CostConfig",
    "FootprintTable",
    "TrajectoryCost",
    "CostTerms",
]

F32 = np.float32


@dataclass(frozen=True)
class FootprintSpec:
    """A rectangle in the body frame (origin at the rear axle, x forward)."""

    length_m: float = field(default=0.50, metadata={"range": (0.01, 10.0)})
    width_m: float = field(default=0.30, metadata={"range": (0.01, 10.0)})
    rear_offset_m: float = field(default=0.10, metadata={"range": (0.0, 10.0)})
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
class GoalDistanceCost:
    """``l_dist(x_t) = weight * |p_t - goal|^2`` for every counted state."""

    weight: float = field(default=1.0, metadata={"range": (0.0, None)})

    def step(self, d2: np.ndarray) -> np.ndarray:
        return F32(self.weight) * d2


@dataclass(frozen=True)
class TerminalCost:
    """``l_term(x_T) = weight * |p_T - goal|^2``."""

    weight: float = field(default=5.0, metadata={"range": (0.0, None)})

    def final(self, d2_last: np.ndarray) -> np.ndarray:
        return F32(self.weight) * d2_last


@dataclass(frozen=True)
class FootprintObstacleCost:
    """``l_obs(x_t)``: the penalty when the footprint occupancy exceeds the threshold (a collision,
    which ends the rollout), else ``weight * O(x_t)`` to keep clear of obstacles."""

    threshold: float = field(default=0.35, metadata={"range": (0.0, 1.0)})
    penalty: float = field(default=2000.0, metadata={"range": (0.0, None)})
    weight: float = field(default=100.0, metadata={"range": (0.0, None)})

    def step(self, occupancy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(cost, collides)`` per state."""
        collide = occupancy > self.threshold
        return np.where(collide, F32(self.penalty), F32(self.weight) * occupancy), collide


@dataclass(frozen=True)
class CostConfig:
    """The paper's cost as small parts (reference values); each is a YAML section of its own."""

    distance: GoalDistanceCost = GoalDistanceCost()
    terminal: TerminalCost = TerminalCost()
    obstacle: FootprintObstacleCost = FootprintObstacleCost()
    goal_tolerance_m: float = field(default=0.15, metadata={"range": (0.0, None)})
    early_exit: bool = True
    footprint: FootprintSpec = FootprintSpec()


class FootprintTable:
    """Footprint occupancy for one local costmap (see the module docstring)."""

    def __init__(self, costmap: np.ndarray, geometry: GridGeometry, spec: FootprintSpec):
        self.geometry = geometry
        res = geometry.resolution_m
        diameter = min(spec.width_m, spec.length_m)
        box = max(1, int(round(diameter * math.sqrt(math.pi) / 2.0 / res)))  # box of the disc's area
        # Outside the local map counts as free (the local map is all the robot knows): a zero
        # border lets clipped indices of off-map points read 0 without a mask.
        filtered = ndimage.uniform_filter(costmap.astype(F32), size=box, mode="constant", cval=0.0)
        self.table = np.pad(filtered, 1)
        self._flat = self.table.reshape(-1)
        self.centres = spec.disc_centres()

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
    """Per-rollout total cost and what happened to each rollout."""

    total: np.ndarray  # (K,)
    collided: np.ndarray  # (K,) bool: some state's occupancy exceeded the threshold
    reached: np.ndarray  # (K,) bool: entered the goal tolerance before colliding
    first_collision: np.ndarray  # (K,) step index or T + 1


class TrajectoryCost:
    """The paper's cost for a goal in the local frame and one cycle's footprint table."""

    def __init__(self, config: CostConfig, footprint: FootprintTable, goal_xy: np.ndarray):
        self.config = config
        self.footprint = footprint
        self.goal = np.asarray(goal_xy, dtype=F32)

    def __call__(self, states: np.ndarray) -> CostTerms:
        """Cost of rollouts ``(K, T + 1, >= 3)`` (the start state included, as in the paper's sum).

        Two choices beyond the paper's text: the start state is no collision (it is not a decision,
        and counting it would make every rollout cost the same when the robot already touches the
        inflated costmap), and a rollout that collides pays, besides the penalty, the distance
        cost of its collision state for every remaining step and as terminal cost (it stays
        there). Zeroing the rest, as the paper's early exit does, makes crashing cheaper than
        driving on whenever the goal is far enough away.
        """
        cfg = self.config
        d2 = (states[..., 0] - self.goal[0]) ** 2 + (states[..., 1] - self.goal[1]) ** 2
        obstacle_cost, collide = cfg.obstacle.step(self.footprint.occupancy(states))
        collide[:, 0] = False
        at_goal = d2 <= cfg.goal_tolerance_m**2
        step_cost = cfg.distance.step(d2) + obstacle_cost
        k, t1 = d2.shape
        stop = collide | at_goal
        has_stop = stop.any(axis=1)
        # The first state that collides or reaches the goal is counted; nothing after it is.
        first_stop = np.where(has_stop, stop.argmax(axis=1), t1) if cfg.early_exit else np.full(k, t1)
        active = np.arange(t1)[None, :] <= first_stop[:, None]
        total = np.where(active, step_cost, F32(0.0)).sum(axis=1, dtype=F32)
        hit = collide & active
        collided = hit.any(axis=1)
        first = np.where(collided, first_stop, t1)
        if cfg.early_exit and collided.any():
            # A collided rollout stays where it hit: its remaining steps and terminal cost are
            # those of the collision state.
            rows = np.flatnonzero(collided)
            d_hit = d2[rows, first[rows]]
            remaining = (t1 - 1 - first[rows]).astype(F32)
            total[rows] += cfg.distance.step(d_hit) * remaining + cfg.terminal.final(d_hit)
        survived = ~has_stop if cfg.early_exit else np.ones(k, bool)
        total = total + np.where(survived, cfg.terminal.final(d2[:, -1]), F32(0.0))
        reached = (at_goal & active).any(axis=1) & ~collided
        return CostTerms(total.astype(F32), collided, reached, first)
