"""``cfu-onboard replay``: feed a run log's scans and poses back through the controller.

The log (``onboard.runlog``: an MCAP part, its ``run.mcap`` link or the run folder; or a JSON-lines
log of earlier versions) holds, on its ``/cfu/record`` channel, the configuration, every scan, every pose and, per control cycle, the inputs the
controller saw (pose now and at the scan's mid time, speed, scan sequence, the local goal and
route, the budget K, the steering last sent) and the command it planned. Replaying rebuilds the same controller with
the same seed and plans again from the logged inputs; with identical inputs and random draws the
commands agree exactly, so any difference points at nondeterminism or at a changed controller.
The per-critic breakdown of each logged cycle is reported next to the replayed one.

Every file of a run replays on its own (onboard.runlog): a later part begins with the config
record (``part`` > 0, ``continues``: the file before) and the scans its first cycles plan from.
The controller's random draws and warm start carry over from the part before, which this file
does not hold: a later part's commands are planned again and compared, but agreement is exact
only for a run's first part (``exact`` in the report).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from cfu.configuration import from_mapping
from cfu.memory import collector_frozen
from cfu.moving import predict_local

from .config import RobotConfig
from .core import ControlCore
from .estimation import StampedPose
from .planner import build_controller
from .runlog import read_records, resolve_log, scan_arrays

__all__ = ["read_log", "replay", "replay_ok"]


def read_log(path: str | Path) -> list[dict]:
    """The records of a run log in the order written (:func:`onboard.runlog.read_records`):
    ``path`` a part (``.mcap`` or ``.jsonl``), the ``run.mcap`` link, or a run folder (its current
    part). A file a crash tore is read up to the tear."""
    return read_records(resolve_log(path))


def replay(path: str | Path, atol: float = 1e-5) -> dict:
    """Plan every logged cycle of the run log at ``path`` (as :func:`read_log` takes it) again and
    compare the commands; the report (``agreement``: the share within ``atol``)."""
    path = resolve_log(path)
    rows = read_log(path)
    header = next((r for r in rows if r["type"] == "config"), None)
    if header is None:
        raise ValueError(f"{path}: no config record (not a cfu-onboard run log)")
    config = from_mapping(RobotConfig, header["config"])
    part = int(header.get("part") or 0)
    controller, _ = build_controller(config)
    core = ControlCore(config, controller)
    warm = next((r for r in rows if r["type"] == "warmup"), None)
    for _ in range(warm["plans"] if warm else 0):  # the run's warm-up plans drew random numbers too
        core.compute(core.warm_up_inputs(0.0))
    if warm:
        core.calibrate(0.0)
    with collector_frozen():  # as the runtime after its warm-up (gc.freeze): the same cost per plan
        return _replay_rows(rows, path, header, config, part, core, atol)


def _replay_rows(rows: list[dict], path: Path, header: dict, config: RobotConfig, part: int, core: ControlCore, atol: float) -> dict:
    """:func:`replay`'s loop over the logged cycles, with the controller built and warmed up."""
    planner = core.planner
    scans: dict[int, dict] = {}
    compared, agree, max_diff = 0, 0, 0.0
    gap = None
    decided: dict[str, int] = {}
    replayed_ms: list[float] = []  # the planner's time per cycle here, as the cycle record's parts_ms["planner"]
    logged_ms: dict[str, list[float]] = {"compute": [], "planner": []}
    for r in rows:
        if r["type"] == "scan":
            scans[r["sequence"]] = r
        elif r["type"] == "cycle" and r.get("reset"):
            planner.reset()  # the core started the controller afresh (after a backup)
        if r["type"] == "cycle" and "planned" in r and r.get("nav") != "backup":
            scan = scans.get(r["scan_sequence"])
            if scan is None:
                # The controller carries state (random draws, warm start) from cycle to cycle:
                # past a missing input no later cycle can be compared.
                gap = r["t"]
                break
            ranges, angles = scan_arrays(scan)
            t0 = time.perf_counter()
            now = StampedPose(r["pose_stamp_s"], *r["pose"])
            at_scan = StampedPose(scan["stamp_s"], *r["pose_at_scan"])
            lm = planner.local_map(ranges, angles, at_scan, now)
            path_local = None if r.get("path_local") is None else np.asarray(r["path_local"], np.float32)
            mpc = config.control.mpc
            tracks = np.asarray(r["tracks"], np.float32) if r.get("tracks") else None
            moving = predict_local(tracks, r["pose"], mpc.steps, mpc.dt_s, mpc.prediction)
            res = planner.plan(lm, r["speed"], np.asarray(r["goal_local"], np.float32), path_local, r.get("budget"), r.get("remaining_m"),
                               r.get("steer_last"), r.get("speed_cap"), r.get("goal_yaw_local"), moving)
            replayed_ms.append(1000.0 * (time.perf_counter() - t0))
            logged_ms["compute"].append(r["compute_ms"])
            if "parts_ms" in r:
                logged_ms["planner"].append(r["parts_ms"]["planner"])
            diff = max(abs(res.steer_rad - r["planned"][0]), abs(res.speed_mps - r["planned"][1]))
            max_diff = max(max_diff, diff)
            compared += 1
            agree += diff <= atol
            chosen: dict[str, float] = (r.get("critics") or {}).get("chosen") or {}
            if chosen:
                top = max(chosen, key=chosen.__getitem__)
                decided[top] = decided.get(top, 0) + 1
    return {"cycles_compared": compared, "agreement": agree / compared if compared else 0.0, "max_abs_diff": max_diff,
            "stopped_at_missing_scan_t": gap, "largest_critic_of_chosen": decided, "log": str(path),
            "part": part, "continues": header.get("continues"), "exact": part == 0,
            "unsafe_overrides": header.get("unsafe_overrides") or [], "timing": _timing(replayed_ms, logged_ms)}


def _timing(replayed_ms: list[float], logged_ms: dict[str, list[float]]) -> dict:
    """The same plans' cost here (one process, back to back: the benchmark of this run's own
    cycles) against the run's: its planner time (``parts_ms``) and its cycle's compute, which
    adds the wait for the CPU and the hand-over to the planner."""
    def pct(v: list[float]) -> dict:
        return {"p50": round(float(np.percentile(v, 50)), 3), "p99": round(float(np.percentile(v, 99)), 3)} if v else {}

    out = {"replayed_planner_ms": pct(replayed_ms), "logged_planner_ms": pct(logged_ms["planner"]), "logged_compute_ms": pct(logged_ms["compute"])}
    if replayed_ms:
        base = float(np.percentile(replayed_ms, 50))
        out["ratio_p50"] = {name: round(float(np.percentile(v, 50)) / base, 3) for name, v in logged_ms.items() if v}
    return out


def replay_ok(report: dict) -> bool:
    """A run's first part agrees (>= 99 % of the cycles); a later part replays every cycle it holds."""
    return report["agreement"] >= 0.99 if report["exact"] else report["stopped_at_missing_scan_t"] is None
