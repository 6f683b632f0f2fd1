"""People tracking from the LiDAR (cfu.tracking) on scans ray-cast here, exactly, from discs and walls."""

import math
import time

import numpy as np
import pytest

from cfu.configuration import ConfigError, from_mapping
from cfu.maps import GridGeometry, OccupancyGrid
from cfu.tracking import TRACK_FIELDS, Tracker, TrackerConfig

N_BEAMS = 1600
MAX_RANGE_M = 12.0
PERIOD_S = 0.1
ROOM = ((-2.0, -4.0), (9.0, 4.0))  # lower-left and upper-right corners [m]


def room_walls(lo=ROOM[0], hi=ROOM[1]) -> np.ndarray:
    """The four walls of a rectangular room as segments ``(4, 2, 2)``."""
    (x0, y0), (x1, y1) = lo, hi
    c = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return np.stack([c, np.roll(c, -1, axis=0)], axis=1)


def cast(sensor_xy, discs=(), walls=None, n_beams=N_BEAMS, noise_std_m=0.0, rng=None) -> np.ndarray:
    """World-frame returns ``(N, 2)`` in beam order of a 360-degree LiDAR at ``sensor_xy``: the
    nearest exact intersection of each beam with the discs ``(x, y, r)`` and the wall segments;
    beams with nothing within range dropped."""
    s = np.asarray(sensor_xy, dtype=np.float64)
    phi = np.arange(n_beams) * (2 * math.pi / n_beams)
    u = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    best = np.full(n_beams, np.inf)
    discs = np.asarray(discs, dtype=np.float64).reshape(-1, 3)
    if len(discs):
        rel = s[None, :] - discs[:, :2]  # (K, 2)
        b = u @ rel.T  # (B, K): u . (s - c)
        disc = b * b - ((rel**2).sum(1) - discs[:, 2] ** 2)[None, :]
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        t = np.where((disc >= 0) & (t > 0), t, np.inf)
        best = np.minimum(best, t.min(axis=1))
    if walls is not None and len(walls):
        a = walls[:, 0]
        e = walls[:, 1] - walls[:, 0]  # (W, 2)
        d = a[None] - s[None, None]  # (1, W, 2)
        den = u[:, None, 0] * e[None, :, 1] - u[:, None, 1] * e[None, :, 0]  # u x e
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d[..., 0] * e[None, :, 1] - d[..., 1] * e[None, :, 0]) / den  # d x e / u x e
            w = (d[..., 0] * u[:, None, 1] - d[..., 1] * u[:, None, 0]) / den  # d x u / u x e
        t = np.where((np.abs(den) > 1e-12) & (t > 0) & (w >= 0) & (w <= 1), t, np.inf)
        best = np.minimum(best, t.min(axis=1))
    if noise_std_m:
        best = best + rng.normal(0.0, noise_std_m, n_beams)
    hit = best <= MAX_RANGE_M
    return s + best[hit, None] * u[hit]


def run(tracker, scene, t0_s, t1_s, period_s=PERIOD_S):
    """Feed the scans of ``scene(t) -> (sensor_xy, discs, walls)`` from t0 to t1; yields each stamp."""
    for k in range(round((t1_s - t0_s) / period_s)):
        t = t0_s + k * period_s
        sensor, discs, walls = scene(t)
        tracker.update(cast(sensor, discs, walls), t, sensor)
        yield t


def confirmed_moving(tracker):
    return [tr for tr in tracker.tracks if tr.confirmed and tr.moving]


# ----------------------------------------------------------------------------------------------
# Detections
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("distance_m", [0.8, 1.5, 3.0, 6.0, 10.0])
def test_a_disc_centre_comes_out_within_3_cm(distance_m):
    """The centroid of a disc's returns lies about pi r / 4 (0.2 m) in front of its centre."""
    errors, centroid_errors = [], []
    for bearing in np.linspace(0.1, 2 * math.pi, 7, endpoint=False):
        sensor = (0.3, -0.2)
        centre = np.array(sensor) + distance_m * np.array([math.cos(bearing), math.sin(bearing)])
        pts = cast(sensor, [(*centre, 0.25)])
        tr = Tracker(TrackerConfig(max_range_m=12.0))
        tr.update(pts, 0.0, sensor)
        assert tr.detections.shape == (1, 3)
        errors.append(np.hypot(*(tr.detections[0, :2] - centre)))
        centroid_errors.append(np.hypot(*(pts.mean(axis=0) - centre)))
        assert abs(tr.detections[0, 2] - 0.25) < 0.03  # radius from the extent
    assert max(errors) < 0.03
    assert min(centroid_errors) > 0.15  # without the correction it would be far off


def test_segments_larger_than_a_person_or_too_small_are_no_detections():
    sensor = (0.0, 0.0)
    wall = np.array([[[3.0, -0.8], [3.0, 0.8]]])  # 1.6 m: structure
    tr = Tracker()
    tr.update(cast(sensor, [(0.0, 3.0, 0.25)], wall), 0.0, sensor)
    assert tr.detections.shape == (1, 3) and np.hypot(*(tr.detections[0, :2] - (0.0, 3.0))) < 0.03
    # A straight piece of wall 0.5 m long does not bulge towards the sensor: no person.
    tr = Tracker()
    tr.update(cast(sensor, [(0.0, 3.0, 0.25)], np.array([[[3.0, -0.25], [3.0, 0.25]]])), 0.0, sensor)
    assert len(tr.detections) == 1 and tr.detections[0, 1] > 2.5
    # A thin pole at 11 m is two beams wide: fewer than min_points.
    tr = Tracker()
    tr.update(cast(sensor, [(0.0, 11.0, 0.01)]), 0.0, sensor)
    assert len(tr.detections) == 0


# ----------------------------------------------------------------------------------------------
# Tracks
# ----------------------------------------------------------------------------------------------


def test_a_walking_person_is_a_confirmed_moving_track_with_its_velocity():
    rng = np.random.default_rng(0)
    walls = room_walls()
    tr = Tracker()
    pos_std = []
    for k in range(11):  # 0 .. 1.0 s
        t = k * PERIOD_S
        person = (4.0, -2.0 + 1.2 * t, 0.25)
        tr.update(cast((0.0, 0.0), [person], walls, noise_std_m=0.01, rng=rng), t, (0.0, 0.0))
        person_tracks = [x for x in tr.tracks if np.hypot(x.state[0] - 4.0, x.state[1] - person[1]) < 0.5]
        assert len(person_tracks) == 1
        pos_std.append(math.sqrt(person_tracks[0].covariance[0, 0]))
    moving = tr.moving(1.0)
    assert moving.shape == (1, len(TRACK_FIELDS))
    x, y, vx, vy, p_std, v_std, radius = moving[0]
    assert math.hypot(vx - 0.0, vy - 1.2) < 0.15
    assert math.hypot(x - 4.0, y - (-2.0 + 1.2)) < 0.1
    assert 0.2 < radius < 0.3
    assert np.all(np.diff(pos_std[:5]) < 0) and pos_std[-1] < 0.8 * pos_std[0]  # it shrinks as it is observed
    assert v_std < 0.5
    # Predicted ahead at its velocity, with a growing uncertainty.
    ahead = tr.moving(1.5)[0]
    assert ahead[1] == pytest.approx(y + 0.5 * vy, abs=1e-5) and ahead[4] > p_std


def test_walls_and_a_pillar_never_move_while_the_sensor_drives_past():
    """The size rule takes the walls; the recent-scans memory takes the pillar after about 1.4 s."""
    walls = room_walls()
    pillar = (3.0, 1.0, 0.15)
    tr = Tracker()
    ever_tracked = False
    for t in run(tr, lambda t: ((-1.0 + 1.0 * t, -1.0), [pillar], walls), 0.0, 8.0):
        assert len(tr.moving(t)) == 0
        assert all(not x.moving for x in tr.tracks)
        ever_tracked |= any(np.hypot(x.state[0] - 3.0, x.state[1] - 1.0) < 0.1 for x in tr.tracks)
        if t >= 2.5:
            assert tr.tracks == []  # the pillar is structure now, though the sensor keeps moving
    assert ever_tracked  # at first it was a (standing) track, placed on the pillar
    assert tr._memory.shifts >= 1  # the memory followed the sensor


def test_with_a_prior_map_its_returns_are_never_detections():
    res = 0.05
    geometry = GridGeometry((180, 240), res, (-2.5, -4.5))  # covers the room
    centres = geometry.pixel_to_world(*np.mgrid[0:180, 0:240])
    x, y = centres[..., 0], centres[..., 1]
    (x0, y0), (x1, y1) = ROOM
    on_wall = (np.minimum(np.abs(x - x0), np.abs(x - x1)) < res) & (y > y0 - res) & (y < y1 + res)
    on_wall |= (np.minimum(np.abs(y - y0), np.abs(y - y1)) < res) & (x > x0 - res) & (x < x1 + res)
    pillar = (3.0, 1.0, 0.15)
    occupied = on_wall | (np.hypot(x - pillar[0], y - pillar[1]) <= pillar[2] + 0.5 * res)
    bin_ = (6.0, -1.8, 0.2)
    occupied |= np.hypot(x - bin_[0], y - bin_[1]) <= bin_[2] + 0.5 * res
    prior = OccupancyGrid(occupied, geometry)
    walls = room_walls()
    config = TrackerConfig(static_threshold=1.0, max_range_m=12.0)  # the memory never calls a return static: only the prior can
    tr = Tracker(config, prior)
    for t in run(tr, lambda t: ((-1.0 + t, -1.0), [pillar, bin_, (1.0 + 1.2 * t, -3.0, 0.25)], walls), 0.0, 3.0):  # noqa: B007 (the last t, after)
        d = tr.detections
        assert len(d) == 1 and abs(d[0, 1] + 3.0) < 0.05  # the person only
    assert len(tr.moving(t)) == 1
    # Without the prior, the pillar and the bin are detections.
    bare = Tracker(config)
    bare.update(cast((-1.0, -1.0), [pillar, bin_], walls), 0.0, (-1.0, -1.0))
    assert len(bare.detections) == 2


def test_two_people_passing_each_other_keep_their_ids():
    """Head-on on lanes 1 m apart, seen along the lanes: always two segments, never occluded."""
    walls = room_walls()

    def scene(t):
        a = (1.5 + 1.2 * t, -0.5, 0.25)  # walking away
        b = (7.5 - 1.2 * t, 0.5, 0.25)  # walking towards the sensor
        return (0.0, 0.0), [a, b], walls

    tr = Tracker(TrackerConfig(max_range_m=12.0))
    ids = None
    for t in run(tr, scene, 0.0, 5.0):
        if t >= 0.8:
            lanes = {int(x.state[1] > 0): x for x in confirmed_moving(tr)}
            assert len(lanes) == 2 and len(confirmed_moving(tr)) == 2
            ids = ids or (lanes[0].id, lanes[1].id)
            assert (lanes[0].id, lanes[1].id) == ids  # the same track on each lane, before, while and after passing
            assert abs(lanes[0].state[2] - 1.2) < 0.15 and abs(lanes[1].state[2] + 1.2) < 0.15
            assert abs(lanes[0].state[3]) < 0.15 and abs(lanes[1].state[3]) < 0.15
    assert 1.5 + 1.2 * t > 7.5 - 1.2 * t + 2.0  # they did pass each other


def test_occluded_for_0_4_s_keeps_its_track_gone_longer_is_deleted():
    walls = room_walls()

    def person(t):
        return (4.0, -2.0 + 1.0 * t, 0.25)

    tr = Tracker()
    list(run(tr, lambda t: ((0.0, 0.0), [person(t)], walls), 0.0, 1.0))
    (first,) = confirmed_moving(tr)
    # Gone from 1.0 to 1.4 s (four scans), back at 1.4 s.
    list(run(tr, lambda t: ((0.0, 0.0), [], walls), 1.0, 1.4))
    assert [x.id for x in tr.tracks] == [first.id]
    assert len(tr.moving(1.35)) == 1  # still predicted for the planner while unseen
    list(run(tr, lambda t: ((0.0, 0.0), [person(t)], walls), 1.4, 2.0))
    assert [x.id for x in confirmed_moving(tr)] == [first.id]
    (back,) = tr.tracks
    assert abs(back.state[1] - (-2.0 + 1.9)) < 0.1
    # Gone for 0.8 s: deleted (delete_after_s = 0.6) by the scan at 2.0 + 0.7.
    for t in run(tr, lambda t: ((0.0, 0.0), [], walls), 2.0, 2.8):
        if t - 1.9 > 0.6 + 1e-6:
            assert tr.tracks == [] and len(tr.moving(t)) == 0
        else:
            assert [x.id for x in tr.tracks] == [first.id]
    assert tr.counters["deletions"] == 1


@pytest.mark.parametrize("gate_sigma", [4.0, 100.0])
def test_a_track_unseen_for_a_scan_does_not_take_another_persons_return(gate_sigma):
    """A crowd walks through a standing robot: person A (walking -y at 1 m/s) is unseen for a
    scan, and person B, walking -y 0.8 m behind it, is within the metre gate of A's track. A's
    track must not take B's return (it would have A's position jump back against its velocity and
    its velocity swing towards +y, a person walking away where one walks at the robot): B starts
    its own, still unsettled, track and A's coasts. Without the innovation gate it does not."""
    walls = room_walls()
    tr = Tracker(TrackerConfig(gate_sigma=gate_sigma))

    def a(t):
        return (4.0, 2.0 - 1.0 * t, 0.25)

    def b(t):  # 0.8 m behind A
        return (4.0, 2.8 - 1.0 * t, 0.25)

    list(run(tr, lambda t: ((0.0, 0.0), [a(t)], walls), 0.0, 1.5))
    (first,) = confirmed_moving(tr)
    list(run(tr, lambda t: ((0.0, 0.0), [b(t)], walls), 1.5, 1.6))  # B seen, A not
    ids = {x.id: x for x in tr.tracks}
    if gate_sigma > 50.0:
        assert list(ids) == [first.id]  # the swap: A's track took B's return
        assert ids[first.id].state[3] > -0.6  # and its velocity swung from -1 m/s towards +y
        return
    assert first.id in ids and len(ids) == 2
    assert ids[first.id].state[3] == pytest.approx(-1.0, abs=0.15)  # A coasts at its velocity
    newer = next(x for i, x in ids.items() if i != first.id)
    assert np.sqrt(newer.covariance[2, 2]) > 0.6  # B: a velocity not known yet (the safety layer takes 1.6 m/s)


@pytest.mark.parametrize("start_s", [1.0, 3.0])
def test_a_standing_person_is_not_moving_and_is_as_soon_as_it_walks(start_s):
    """Standing 1 s, it is a standing track that starts moving; standing 3 s (past the memory's
    1.4 s) it became structure, and the fresh cells ahead of it make it a moving track as fast."""
    walls = room_walls()

    def person(t):
        return (3.0, -1.0 + 1.2 * max(0.0, t - start_s), 0.25)

    rng = np.random.default_rng(1)
    tr = Tracker()
    became_moving = None
    for k in range(round((start_s + 2.0) / PERIOD_S)):
        t = k * PERIOD_S
        tr.update(cast((0.0, 0.0), [person(t)], walls, noise_std_m=0.01, rng=rng), t, (0.0, 0.0))
        if t < start_s:
            assert len(tr.moving(t)) == 0
            if 0.3 <= t < 1.3:
                assert [x.confirmed for x in tr.tracks] == [True]  # tracked, standing
        elif became_moving is None and len(tr.moving(t)):
            became_moving = t
    assert became_moving is not None and became_moving - start_s <= 0.5 + 1e-6
    (track,) = tr.tracks
    assert track.moving and abs(track.state[3] - 1.2) < 0.15
    if start_s < 1.4:
        assert track.age_s > start_s + 1.5  # the same track, walking now


def test_a_person_who_stops_stays_tracked():
    """A track that has moved keeps its returns out of the memory: stopping for 3 s (past the
    memory's 1.4 s), it is still the same track when it walks on."""
    walls = room_walls()

    def person(t):
        y = -2.0 + 1.2 * min(t, 1.0) + 1.2 * max(0.0, t - 4.0)
        return (4.0, y, 0.25)

    tr = Tracker()
    list(run(tr, lambda t: ((0.0, 0.0), [person(t)], walls), 0.0, 1.0))
    (walking,) = confirmed_moving(tr)
    list(run(tr, lambda t: ((0.0, 0.0), [person(t)], walls), 1.0, 4.0))
    assert [x.id for x in tr.tracks] == [walking.id] and not tr.tracks[0].moving  # stopped, still there
    list(run(tr, lambda t: ((0.0, 0.0), [person(t)], walls), 4.0, 4.6))
    assert [x.id for x in confirmed_moving(tr)] == [walking.id]


# ----------------------------------------------------------------------------------------------
# Cost, bad input, configuration
# ----------------------------------------------------------------------------------------------


def _crowd(t, n=20):
    """``n`` people walking to and fro at 1 m/s on parallel lanes in a room of 16 x 12 m."""
    lanes = np.arange(n)
    phase = (t / 10.0 + 0.37 * lanes) % 2.0
    y = -5.0 + 10.0 * np.where(phase < 1.0, phase, 2.0 - phase)
    return np.column_stack([-7.0 + 0.7 * lanes, y, np.full(n, 0.25)])


def test_twenty_people_and_1600_beams_update_in_bounded_time():
    walls = room_walls((-8.0, -6.0), (8.0, 6.0))
    scans = [cast((0.5, 0.0), _crowd(k * PERIOD_S), walls) for k in range(30)]
    tr = Tracker()
    times = []
    for k, pts in enumerate(scans):
        t0 = time.perf_counter()
        tr.update(pts, k * PERIOD_S, (0.5, 0.0))
        times.append(time.perf_counter() - t0)
    assert len(pts) == N_BEAMS  # every beam hits
    assert len(tr.moving(2.9)) >= 15  # a few are hidden behind others at times
    assert float(np.median(times[5:])) < 0.020  # generous: the benchmark has the real number


def test_bad_input_is_skipped_and_counted():
    walls = room_walls()
    tr = Tracker()
    list(run(tr, lambda t: ((0.0, 0.0), [(4.0, -2.0 + 1.2 * t, 0.25)], walls), 0.0, 1.0))
    (track,) = confirmed_moving(tr)
    pts = cast((0.0, 0.0), [(4.0, -2.0 + 1.2 * 1.0, 0.25)], walls)
    pts[::7] = np.nan
    pts[3] = (np.inf, 1.0)
    tr.update(pts, 1.0, (0.0, 0.0))
    assert tr.counters["nonfinite_points"] == len(pts[::7]) + 1
    tr.update(np.zeros((0, 2)), 1.1, (0.0, 0.0))  # empty: the tracks coast
    tr.update([], 1.2, (0.0, 0.0))
    assert tr.counters["empty_scans"] == 2
    before = tr.counters["skipped_scans"]
    tr.update(pts, 1.15, (0.0, 0.0))  # back in time
    tr.update(pts, 1.2, (0.0, 0.0))  # the same stamp again
    tr.update(pts, float("nan"), (0.0, 0.0))
    tr.update(pts, 1.3, (float("nan"), 0.0))
    tr.update(np.zeros((5, 3)), 1.3, (0.0, 0.0))
    assert tr.counters["skipped_scans"] == before + 5
    assert tr.stamp_s == 1.2
    assert [x.id for x in tr.tracks] == [track.id]
    assert np.all(np.isfinite(tr.moving(1.3)))
    tr.update(np.full((10, 2), np.nan), 1.3, (0.0, 0.0))  # nothing finite at all
    assert tr.counters["empty_scans"] == 3
    tr.reset()
    assert tr.tracks == [] and tr.moving(0.0).shape == (0, 7) and tr.counters["scans"] == 0


def test_disabled_tracker_tracks_nothing():
    tr = Tracker(TrackerConfig(enabled=False))
    for _t in run(tr, lambda t: ((0.0, 0.0), [(4.0, -2.0 + 1.2 * t, 0.25)], None), 0.0, 1.0):
        pass
    assert tr.tracks == [] and tr.moving(1.0).shape == (0, 7)


def test_configuration_is_validated_with_the_key_named():
    cfg = from_mapping(TrackerConfig, {"gate_m": 0.8, "confirm_hits": 4}, "tracking")
    assert cfg.gate_m == 0.8 and cfg.confirm_hits == 4 and cfg.segment_gap_m == 0.3
    with pytest.raises(ConfigError, match="tracking.gate_m"):
        from_mapping(TrackerConfig, {"gate_m": -1.0}, "tracking")
    with pytest.raises(ConfigError, match="stop_speed_mps"):
        from_mapping(TrackerConfig, {"stop_speed_mps": 0.5}, "tracking")
    with pytest.raises(ConfigError, match="tracking.gate"):
        from_mapping(TrackerConfig, {"gate": 1.0}, "tracking")


def test_returns_beyond_the_tracking_range_are_never_detections():
    """Far returns carry the largest motion-compensation error: beyond ``max_range_m`` nobody is detected."""
    def person(d):
        return cast((0.0, 0.0), [(d, 0.0, 0.25)])
    near, far = Tracker(), Tracker()
    near.update(person(5.0), 0.0, (0.0, 0.0))
    far.update(person(7.0), 0.0, (0.0, 0.0))
    assert len(near.detections) == 1 and len(far.detections) == 0
    wide = Tracker(TrackerConfig(max_range_m=8.0))
    wide.update(person(7.0), 0.0, (0.0, 0.0))
    assert len(wide.detections) == 1


def test_every_track_includes_the_tentative_ones_the_safety_layer_needs():
    tr = Tracker()
    tr.update(cast((0.0, 0.0), [(2.0, 0.0, 0.25)]), 0.0, (0.0, 0.0))  # one sighting: a tentative track
    assert len(tr.moving(0.0)) == 0
    rows = tr.every(0.0)
    assert rows.shape == (1, 7) and abs(rows[0, 0] - 2.0) < 0.05
    assert rows[0, 5] > 0.6  # its velocity is not known yet
