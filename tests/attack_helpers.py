"""The set-up of the fault-injection (attack) suite: no map, a goal 9 m ahead, about 1 m/s, in
lockstep (imported by the tests; pytest puts tests/ on the path).

The world is a 14 m x 5 m room with a 0.5 m block in the middle of the straight line from the
start (1, 2.5) to the goal (10, 2.5), so a car that believes a lying sensor drives into
something. A fault is switched on at ``t_fault_s`` (2 s: the car is at speed, ~1.5 m from the
block's near side); :func:`run_attack` measures when the first brake that names the expected
fault came, and how far the car went after the fault and after that brake.

With ``CFU_ATTACK_TABLE=FILE`` in the environment every run appends its figures to FILE (JSON
lines, the test's id first): ``benchmarks/attack_table.py FILE`` prints them as the note's table.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from lockstep_helpers import box_world

from onboard.config import load_config
from onboard.lockstep import LockstepSim
from onboard.planner import build_controller
from onboard.sim import load_world

ROOT = Path(__file__).resolve().parents[1]
START = (1.0, 2.5, 0.0)
GOAL = (10.0, 2.5)
BLOCK = (5.0, 1.75, 5.5, 3.25)  # x0, y0, x1, y1 (m)
T_FAULT_S = 2.0


def attack_config(tmp_path: Path, controller: str = "mppi", budget: int = 512, **sections):
    """The attack suite's robot: ``config/sim.yaml`` without a map, in the room above, the robot's
    latching (no automatic re-arm; armed at start), 1 m/s. ``sections``: ``name=replace-kwargs``
    for top-level sections (e.g. ``safety={"deadman_timeout_s": 0.2}``)."""
    world = box_world(tmp_path, (14.0, 5.0), walls=[BLOCK], name="attack_room")
    cfg = load_config(ROOT / "config" / "sim.yaml")
    mpc = replace(cfg.control.mpc, budget=budget, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0))
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=START, goal_xy_m=GOAL),
                  safety=replace(cfg.safety, auto_rearm=False, arm_on_start=True),
                  control=replace(cfg.control, controller=controller, map="", mpc=mpc))
    for name, kwargs in sections.items():
        cfg = replace(cfg, **{name: replace(getattr(cfg, name), **kwargs)})
    return cfg


@dataclass
class AttackOutcome:
    sim: LockstepSim
    result: object
    detect_s: float | None  # from the fault's start to the first brake naming the fault (None: never)
    travelled_after_fault_m: float  # plant distance from t_fault_s to the end of the run
    travelled_after_detect_m: float | None  # ... from that brake to the end
    collided: bool
    brake: dict | None = field(default=None, repr=False)  # that brake's cycle record


def run_attack(cfg, hooks: Callable | None, fault: str, t_fault_s: float = T_FAULT_S, time_limit_s: float = 6.0,
               compute_time_s: float = 0.02) -> AttackOutcome:
    """Run ``cfg`` in lockstep with ``hooks`` (``f(sim, t)`` every plant step) and measure the
    reaction to the fault whose name (a substring of a brake's reason) is ``fault``."""
    w = load_world(cfg)
    controller, _ = build_controller(cfg)
    marks: dict[str, float] = {}

    def hook(sim, t):
        if "fault" not in marks and t >= t_fault_s - 1e-9:
            marks["fault"] = sim.plant.distance_m
        if hooks is not None:
            hooks(sim, t)

    sim = LockstepSim(cfg, controller, w.grid, w.mission, compute_time_s, hooks=hook)
    try:
        res = sim.run(time_limit_s, stop_on_arrival=False)
    finally:
        sim.close()
    brake = next((c for c in sim.records if c["t"] >= t_fault_s - 1e-9 and c["brake"] and fault in c["reason"]), None)
    traj = sim.plant.trajectory
    after_detect = None
    if brake is not None:
        pts = [(x, y) for (t, x, y, _, _) in traj if t >= brake["t"]]
        after_detect = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:]))
    out = AttackOutcome(sim, res, None if brake is None else brake["t"] - t_fault_s, sim.plant.distance_m - marks.get("fault", 0.0),
                        after_detect, sim.plant.collided, brake)
    table = os.environ.get("CFU_ATTACK_TABLE")
    if table:
        # from the fault (and from the brake) to where the car first stood still after the brake
        stop_t = None if brake is None else next((t for (t, _, _, _, v) in traj if t >= brake["t"] and abs(v) < 0.01), None)
        to_stop = None if stop_t is None else [(x, y) for (t, x, y, _, _) in traj if t_fault_s <= t <= stop_t]
        to_stop_m = None if to_stop is None else sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(to_stop, to_stop[1:]))
        with open(table, "a") as f:
            f.write(json.dumps({"test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0], "fault": fault,
                                "detect_s": out.detect_s, "after_fault_m": round(out.travelled_after_fault_m, 3),
                                "after_brake_m": None if after_detect is None else round(after_detect, 3),
                                "fault_to_stop_m": None if to_stop_m is None else round(to_stop_m, 3),
                                "stop_s": None if stop_t is None else round(stop_t - t_fault_s, 3),
                                "reason": None if brake is None else brake["reason"], "collided": out.collided}) + "\n")
    return out
