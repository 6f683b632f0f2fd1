"""People in the real-time simulator (onboard.sim): the plant thread steps them and checks contacts,
the fake S2 sees them. No durations are asserted: what happens is counted in plant steps (simulated
time), and the real-time run is only asked for what any machine speed gives (people present, seen,
reported)."""

import asyncio
import importlib.util
import json
import math
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cfu.costs import FootprintSpec
from cfu.crowd import CrowdConfig, ReplayCrowd, Tracks
from cfu.dynamics import BicycleParams
from cfu.maps import GridGeometry, OccupancyGrid, save_ros_map
from cfu.plant import Plant
from onboard.config import load_config
from onboard.replay import read_log
from onboard.sim import run_sim
from onboard.sim_world import _People, _PlantThread

ROOT = Path(__file__).resolve().parents[1]
RES = 0.05


def _hall(size_m=(10.0, 6.0)) -> OccupancyGrid:
    w, h = size_m
    geom = GridGeometry((round(h / RES), round(w / RES)), RES, (0.0, 0.0))
    occ = np.zeros(geom.shape, bool)
    occ[:3, :] = occ[-3:, :] = True
    occ[:, :3] = occ[:, -3:] = True
    return OccupancyGrid(occ, geom)


def _one_person(samples, radius_m=0.25) -> Tracks:
    t, x, y = np.array(samples, float).T
    return Tracks(t, np.zeros(len(t), np.int64), np.stack([x, y], axis=1), np.full(len(t), radius_m))


class _Cruise:
    """An ECU stand-in that always asks for 1 m/s straight ahead."""

    def poll(self, now_s):
        return SimpleNamespace(steer_rad=0.0, speed_mps=1.0, accel_mps2=None, braking=False, throttle_released=False)

    def send_status(self, speed_mps):
        pass


def test_the_plant_thread_stops_the_world_at_a_contact_with_the_robot_moving():
    # A robot cruising at 1 m/s towards a person standing 1.5 m ahead of its nose: the contact comes
    # after ~1.5 s of plant steps, whatever the wall clock does, and freezes plant and people there.
    fp = FootprintSpec()
    plant = Plant(_hall(), (1.0, 3.0, 0.0), BicycleParams(min_speed_mps=0.0, max_speed_mps=1.0), fp.points(), speed_mps=1.0)
    nose = 1.0 + fp.length_m - fp.rear_offset_m
    crowd = ReplayCrowd(_one_person([(0.0, nose + 1.75, 3.0), (60.0, nose + 1.75, 3.0)]))
    people = _People(crowd, fp)
    seen_before = people.seen()
    assert seen_before[0].shape == (1, 2) and not np.shares_memory(seen_before[0], crowd.positions)
    people.started.set()
    thread = _PlantThread(plant, _Cruise(), 100.0, people).start()
    try:
        deadline = time.monotonic() + 60.0
        while people.ended is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert people.ended is not None, "no contact"
        frozen = plant.state()
        time.sleep(0.1)
        assert plant.state() == frozen
    finally:
        thread.stop()
    c = people.ended
    assert c.robot_moving and c.robot_speed_mps == pytest.approx(1.0, abs=0.01) and c.closer == "robot"
    assert c.t_s == pytest.approx(1.5, abs=0.05)
    d = people.to_dict()
    assert d["contact_count"] == 1 and d["contacts_robot_moving"] == 1 and d["min_gap_m"] <= 0.0
    assert d["stopped_s"] == 0.0
    assert people.frames and people.frames[-1][2][0] == pytest.approx([nose + 1.75, 3.0])
    assert people.seen()[0] is not seen_before[0]  # a new snapshot per step, the old one untouched
    assert seen_before[0][0] == pytest.approx([nose + 1.75, 3.0])


def test_people_wait_for_the_first_cycle_and_the_lidar_reads_whole_snapshots():
    # Before started the people stand at their t = 0 samples; a reader thread never sees a
    # snapshot whose positions and radii disagree in length while people come and go.
    fp = FootprintSpec()
    plant = Plant(_hall(), (1.0, 1.0, 0.0), BicycleParams(min_speed_mps=0.0, max_speed_mps=1.0), fp.points())
    samples = [(0.0, 8.0, 5.0), (0.05, 8.0, 4.0)]
    tracks = [_one_person([(t + 0.1 * k, x, y) for t, x, y in samples]) for k in range(20)]
    tracks = Tracks(*(np.concatenate(a) for a in zip(*tracks)))
    tracks = tracks._replace(ids=np.repeat(np.arange(20), 2))
    people = _People(ReplayCrowd(tracks), fp)
    people.step(0.01, plant)
    assert people.t_s == 0.0 and len(people.seen()[1]) == 1
    people.started.set()
    bad = []
    stop = threading.Event()

    def read():
        while not stop.is_set():
            centres, radii = people.seen()
            if len(centres) != len(radii):
                bad.append((len(centres), len(radii)))

    reader = threading.Thread(target=read)
    reader.start()
    try:
        counts = []
        for _ in range(250):
            people.step(0.01, plant)
            people.check(0.01, plant)
            counts.append(len(people.seen()[1]))
    finally:
        stop.set()
        reader.join()
    assert not bad
    assert max(counts) >= 1 and counts[-1] == 0  # they came and went
    assert people.t_s == pytest.approx(2.5)
    assert people.stopped_s == pytest.approx(2.5)  # the robot never moved
    assert people.to_dict()["contact_count"] == 0


@pytest.mark.slow
def test_the_real_time_sim_shows_people_to_the_lidar_and_reports_them(tmp_path):
    # A 10 x 6 m hall, the robot from (1, 2) to (7, 2); a person walks along y = 4.2, 2.2 m beside
    # its lane, there and back: never in its way, always in the LiDAR's view.
    world = save_ros_map(tmp_path / "hall.yaml", _hall())
    walk = [(0.0, 0.8, 4.2), (7.5, 8.3, 4.2), (15.0, 0.8, 4.2), (22.5, 8.3, 4.2), (30.0, 0.8, 4.2)]
    csv = tmp_path / "walker.csv"
    csv.write_text("t_s,id,x_m,y_m,radius_m\n" + "".join(f"{t},7,{x},{y},0.25\n" for t, x, y in walk))
    cfg = load_config(ROOT / "config" / "sim.yaml")
    mpc = replace(cfg.control.mpc, budget=512, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0))
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=(1.0, 2.0, 0.0), goal_xy_m=(7.0, 2.0),
                                   crowd=CrowdConfig(tracks=str(csv))),
                  control=replace(cfg.control, controller="mppi", map="", mpc=mpc))
    result = asyncio.run(run_sim(cfg, tmp_path, time_limit_s=40.0))
    people = result.people
    assert people is not None and people["contact_count"] == 0, people
    assert 1.0 < people["min_gap_m"] < 3.0  # measured against the robot, not left at None
    assert set(people["min_gap_by_person"]) == {"7"}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["people"]["contact_count"] == 0 and summary["runtime_outcome"] != "contact"
    if importlib.util.find_spec("matplotlib"):  # the viz extra (the robot install has none: no plot)
        assert (tmp_path / "report.png").stat().st_size > 0
    # The tracker only knows what the fake S2's scans show: a moving track on the walker's line.
    tracks = [t for r in read_log(tmp_path / "run.mcap") for t in r.get("tracks", [])]
    assert any(abs(t[1] - 4.2) < 0.4 and math.hypot(t[2], t[3]) > 0.5 for t in tracks), len(tracks)
