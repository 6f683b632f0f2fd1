"""Property-based fuzzing of the RPLIDAR parsers (hypothesis, derandomized: the same cases every run).

Properties: random and corrupted streams never raise; every emitted point comes from a capsule that
passed its checksum (standard nodes: that passed the check bits); a clean stream after junk is decoded
again within one capsule; every revolution the driver's checks let through is complete. And one
measurement: paired bit flips that the XOR checksum cannot see, and what still reaches a scan.
"""

from __future__ import annotations

import math
import struct
from functools import reduce

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.rplidar import RPLidarConfig, ScanMode
from drivers.rplidar.driver import make_decoder
from drivers.rplidar.protocol import (
    AnswerType,
    DenseCapsuleDecoder,
    DeviceHealth,
    DeviceInfo,
    PointBatch,
    ProtocolError,
    Request,
    RequestParser,
    ResponseDescriptor,
    SampleRate,
    StandardNodeDecoder,
    encode_dense_capsules,
    encode_request,
)
from drivers.rplidar.scan import RevolutionAssembler, angular_coverage_deg, scan_from_revolution

FUZZ = dict(derandomize=True, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DENSEBOOST = ScanMode(1, "DenseBoost", 31.25, 30.0, AnswerType.MEASUREMENT_DENSE_CAPSULED)  # 3200 points at 10 Hz


def xor(bs) -> int:
    return reduce(lambda a, b: a ^ b, bs, 0)


def capsule(start_q6: int, dists) -> bytes:
    body = struct.pack("<H", start_q6 & 0x7FFF) + struct.pack("<40H", *dists)
    cs = xor(body)
    return bytes((0xA0 | (cs & 0xF), 0x50 | (cs >> 4))) + body


def clean_stream(n: int, first_start_q6: int = 0) -> tuple[bytes, list[tuple[int, ...]]]:
    """n consecutive capsules 4.5 deg apart; capsule k's distances are 40k+1 .. 40k+40 (unique)."""
    blocks = [tuple(40 * k + i + 1 for i in range(40)) for k in range(n)]
    data = b"".join(capsule((first_start_q6 + 288 * k) % (360 * 64), blocks[k]) for k in range(n))
    return data, blocks


def valid_windows(data: bytes) -> set[tuple[int, ...]]:
    """Distance tuples of every 84-byte window of ``data`` that passes sync nibbles and checksum."""
    out = set()
    for p in range(len(data) - 83):
        w = data[p : p + 84]
        if w[0] & 0xF0 == 0xA0 and w[1] & 0xF0 == 0x50 and xor(w[2:]) == ((w[0] & 0xF) | ((w[1] & 0xF) << 4)):
            out.add(struct.unpack("<40H", w[4:]))
    return out


def feed_chunked(dec, data: bytes, cuts: list[int]) -> PointBatch:
    bounds = sorted({min(max(c, 0), len(data)) for c in cuts} | {0, len(data)})
    out = []
    t = 0.0
    for a, b in zip(bounds[:-1], bounds[1:]):
        t += 0.001
        out.append(dec.feed(data[a:b], t))
    out.append(dec.feed(b"", t + 0.001))
    return PointBatch.concat(out)


def blocks_of(batch: PointBatch) -> list[tuple[int, ...]]:
    d = batch.distance_mm.astype(np.int64)
    assert len(d) % 40 == 0, "points come in whole capsules"
    return [tuple(d[i : i + 40].tolist()) for i in range(0, len(d), 40)]


def check_batch_invariants(batch: PointBatch) -> None:
    assert batch.angle_deg.shape == batch.distance_mm.shape == batch.stamp_s.shape == batch.new_revolution.shape
    if len(batch):
        assert np.all((batch.angle_deg >= 0) & (batch.angle_deg < 360))
        assert np.all(np.isfinite(batch.stamp_s))


# ------------------------------------------------------------------ dense capsules

MUTATION = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(1, 255)),
    st.tuples(st.just("drop"), st.integers(0, 10_000), st.integers(1, 90)),
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.binary(min_size=1, max_size=90)),
)


def mutate(data: bytes, mutations) -> bytes:
    buf = bytearray(data)
    for kind, pos, arg in mutations:
        if not buf:
            break
        p = pos % len(buf)
        if kind == "flip":
            buf[p] ^= arg
        elif kind == "drop":
            del buf[p : p + arg]
        else:
            buf[p:p] = arg
    return bytes(buf)


@settings(max_examples=400, **FUZZ)
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=20))
def test_dense_random_bytes_never_raise_and_yield_only_checksummed_capsules(data, cuts):
    dec = DenseCapsuleDecoder()
    batch = feed_chunked(dec, data, cuts)
    check_batch_invariants(batch)
    allowed = valid_windows(data)
    assert all(b in allowed for b in blocks_of(batch))


@settings(max_examples=400, **FUZZ)
@given(
    n=st.integers(2, 40),
    start=st.integers(0, 360 * 64 - 1),
    mutations=st.lists(MUTATION, max_size=6),
    cuts=st.lists(st.integers(0, 4000), max_size=20),
)
def test_dense_corrupted_streams_yield_only_checksummed_capsules(n, start, mutations, cuts):
    clean, blocks = clean_stream(n, start)
    data = mutate(clean, mutations)
    dec = DenseCapsuleDecoder()
    batch = feed_chunked(dec, data, cuts)
    check_batch_invariants(batch)
    allowed = valid_windows(data)
    emitted = blocks_of(batch)
    assert all(b in allowed for b in emitted)
    if not mutations:
        assert emitted == blocks[:-1]  # the last capsule waits for a successor
        assert dec.checksum_errors == dec.sync_errors == 0


@settings(max_examples=400, **FUZZ)
@given(junk=st.binary(max_size=400), n=st.integers(3, 12), cuts=st.lists(st.integers(0, 1500), max_size=10))
def test_dense_resynchronises_within_one_capsule(junk, n, cuts):
    clean, blocks = clean_stream(n, 1000)
    data = junk + clean
    dec = DenseCapsuleDecoder()
    emitted = blocks_of(feed_chunked(dec, data, cuts))
    # a checksum-valid window starting inside the junk could mask capsule 0; capsules 1.. always come back
    for k in range(1, n - 1):
        assert blocks[k] in emitted, f"capsule {k} of the clean tail was lost"
    junk_lock = any(
        (data[p] & 0xF0 == 0xA0 and data[p + 1] & 0xF0 == 0x50
         and xor(data[p + 2 : p + 84]) == ((data[p] & 0xF) | ((data[p + 1] & 0xF) << 4)))
        for p in range(len(junk))
        if p + 84 <= len(data)
    )
    if not junk_lock:
        assert emitted[-(n - 1):] == blocks[:-1]


# ------------------------------------------------------------------ standard nodes


def node_ok(w: bytes) -> bool:
    return ((w[0] ^ (w[0] >> 1)) & 1) == 1 and (w[1] & 1) == 1 and ((w[1] | (w[2] << 8)) >> 1) < 360 * 64


def valid_nodes(data: bytes) -> set[tuple[float, float]]:
    out = set()
    for p in range(len(data) - 4):
        w = data[p : p + 5]
        if node_ok(w):
            out.add((((w[1] | (w[2] << 8)) >> 1) / 64.0, (w[3] | (w[4] << 8)) / 4.0))
    return out


def clean_nodes(n: int, dists) -> bytes:
    out = bytearray()
    for k in range(n):
        a = ((int(k * 7.2 * 64) % (360 * 64)) << 1) | 1
        d = dists[k % len(dists)]
        s = 1 if k == 0 else 0
        out += bytes(((47 << 2) | ((1 - s) << 1) | s, a & 0xFF, a >> 8, d & 0xFF, d >> 8))
    return bytes(out)


@settings(max_examples=300, **FUZZ)
@given(data=st.binary(max_size=2000), cuts=st.lists(st.integers(0, 2000), max_size=20))
def test_standard_random_bytes_never_raise_and_yield_only_valid_nodes(data, cuts):
    dec = StandardNodeDecoder()
    batch = feed_chunked(dec, data, cuts)
    check_batch_invariants(batch)
    allowed = valid_nodes(data)
    assert all((a, d) in allowed for a, d in zip(batch.angle_deg.tolist(), batch.distance_mm.tolist()))


@settings(max_examples=300, **FUZZ)
@given(
    junk=st.binary(max_size=200),
    dists=st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=50),
    mutations=st.lists(MUTATION, max_size=3),
    cuts=st.lists(st.integers(0, 800), max_size=10),
)
def test_standard_corrupted_streams_recover(junk, dists, mutations, cuts):
    n = 50
    clean = clean_nodes(n, dists)
    corrupted = mutate(clean, mutations)
    data = junk + corrupted + clean  # a clean tail after the damage
    dec = StandardNodeDecoder()
    batch = feed_chunked(dec, data, cuts)
    check_batch_invariants(batch)
    allowed = valid_nodes(data)
    pts = list(zip(batch.angle_deg.tolist(), batch.distance_mm.tolist()))
    assert all(p in allowed for p in pts)
    # no checksum: re-locking needs lock_nodes valid nodes; the tail is back within 10 nodes
    tail = list(zip(StandardNodeDecoder().feed(clean, 0.0).angle_deg.tolist(),
                    StandardNodeDecoder().feed(clean, 0.0).distance_mm.tolist()))
    assert pts[-(n - 10):] == tail[-(n - 10):]


# ------------------------------------------------------------------ the driver's whole decode path


@settings(max_examples=200, **FUZZ)
@given(
    revs=st.integers(1, 3),
    mutations=st.lists(MUTATION, max_size=8),
    cuts=st.lists(st.integers(0, 60_000), max_size=30),
)
def test_decode_assemble_convert_never_raises_and_scans_are_well_formed(revs, mutations, cuts):
    # 80 capsules per revolution, like DenseBoost at 10 Hz
    # start mid-revolution (capsule 17), then `revs` full revolutions, then 2 capsules to close the last
    first, last = 17, 80 * (revs + 1) + 2
    dists = {c: tuple(((40 * c + i) % 5000) + 100 for i in range(40)) for c in range(first, last)}
    clean = b"".join(capsule((288 * c) % (360 * 64), dists[c]) for c in range(first, last))
    data = mutate(clean, mutations)
    cfg = RPLidarConfig()
    dec = make_decoder(cfg, DENSEBOOST)  # what the driver runs, plausibility checks included
    limits = cfg.revolution_limits(DENSEBOOST)
    asm = RevolutionAssembler(max_gap_s=1.0, limits=limits)
    bounds = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    seq = 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        for rev in asm.push(dec.feed(data[a:b], 0.001 * b / 84)):
            assert limits.min_points <= len(rev.angle_deg) <= limits.max_points
            assert angular_coverage_deg(rev.angle_deg, limits.coverage_gap_deg) >= cfg.min_coverage_deg
            assert np.all(np.diff(rev.angle_deg) > 0)  # one sweep: no backward step inside a revolution
            scan = scan_from_revolution(rev, seq, max_range_m=30.0)
            seq += 1
            assert scan.angles_rad.dtype == np.float32 and scan.ranges_m.dtype == np.float32
            assert np.all(np.diff(scan.angles_rad) >= 0)
            assert np.all((scan.angles_rad >= 0) & (scan.angles_rad < 2 * math.pi))
            r = scan.ranges_m
            assert np.all(np.isinf(r) | ((r > 0) & (r <= 30.0)))
    if not mutations:
        assert seq == revs and asm.rejected == {}  # every full revolution, none of the partial first one


# ------------------------------------------------------------------ paired XOR bit flips (measured)

PAIRED_FLIP_CAPSULES = 100_000
_SLOT_DEG = 360.0 / 3200


def _even_parity_byte(v: np.ndarray) -> np.ndarray:
    """7 data bits + a parity bit making the byte's popcount even."""
    v = np.asarray(v, np.int64)
    bits = np.unpackbits(v.astype(np.uint8)[..., None], axis=-1).sum(axis=-1).astype(np.int64)
    return v | ((bits & 1) << 7)


def slot_distance_mm(slot: np.ndarray) -> np.ndarray:
    """The clean distance of angular slot k (angle k * 0.1125 deg): k + 1 coded with even parity in each
    byte, so that any bit flip landing in a distance is visible (a paired flip hits two bytes)."""
    v = np.asarray(slot, np.int64) + 1
    return _even_parity_byte(v & 0x7F) | (_even_parity_byte(v >> 7) << 8)


def slot_of_distance(d: np.ndarray) -> np.ndarray:
    """The slot a distance was sent for, or -1 where a byte's parity shows it was hit by a flip."""
    d = np.asarray(d).astype(np.int64)
    lo, hi = d & 0xFF, d >> 8
    ok = (np.unpackbits(lo.astype(np.uint8)[:, None], axis=1).sum(axis=1) % 2 == 0) & (
        np.unpackbits(hi.astype(np.uint8)[:, None], axis=1).sum(axis=1) % 2 == 0)
    return np.where(ok, ((hi & 0x7F) << 7 | (lo & 0x7F)) - 1, -1)


def paired_flip_stream(n: int, seed: int = 20240601) -> bytes:
    """``n + 1`` DenseBoost capsules (80 per revolution, 4.5 deg apart), each with one *paired* bit flip:
    the same bit flipped in two different payload bytes (b2..b83), so the XOR checksum still passes."""
    idx = np.arange(n + 1)
    slot = (idx[:, None] % 80) * 40 + np.arange(40)[None, :]
    caps = np.frombuffer(encode_dense_capsules((idx * 288) % (360 * 64), slot_distance_mm(slot),
                                               np.zeros(n + 1, bool)), np.uint8).reshape(n + 1, 84).copy()
    rng = np.random.default_rng(seed)
    p1 = rng.integers(2, 84, n + 1)
    p2 = rng.integers(2, 83, n + 1)
    p2 = np.where(p2 >= p1, p2 + 1, p2)
    mask = (1 << rng.integers(0, 8, n + 1)).astype(np.uint8)
    caps[idx, p1] ^= mask
    caps[idx, p2] ^= mask
    assert all(xor(c[2:]) == ((c[0] & 0xF) | ((c[1] & 0xF) << 4)) for c in caps[:100].tolist())
    return caps.tobytes()


def wrong_published_points(data: bytes, dec, asm: RevolutionAssembler) -> tuple[int, int, int, float]:
    """Feed ``data`` in 8-capsule reads (10 ms at DenseBoost). Returns (points published, points with an
    intact distance at a wrong angle, points with a flipped distance, the largest displacement in deg of
    a point with an intact distance)."""
    published = misplaced = wrong_distance = 0
    worst_deg = 0.0
    period_s = 40 * DENSEBOOST.sample_period_s
    for c0 in range(0, len(data) // 84, 8):
        chunk = data[84 * c0 : 84 * (c0 + 8)]
        for rev in asm.push(dec.feed(chunk, (c0 + len(chunk) // 84 - 1) * period_s)):
            slot = slot_of_distance(rev.distance_mm)
            intact = slot >= 0
            off = np.abs((rev.angle_deg - slot * _SLOT_DEG + 180.0) % 360.0 - 180.0)[intact]
            published += slot.shape[0]
            wrong_distance += int(np.count_nonzero(~intact))
            misplaced += int(np.count_nonzero(off > 1e-9))
            worst_deg = max(worst_deg, float(off.max(initial=0.0)))
    return published, misplaced, wrong_distance, worst_deg


def test_paired_xor_flips_that_reach_a_published_scan_are_bounded():
    """Paired bit flips defeat the XOR checksum; how many wrong points still reach a published scan?

    100,000 DenseBoost capsules, every one with a paired flip (same bit in two payload bytes), fed in
    10 ms reads through what the driver runs (:func:`make_decoder` + the revolution limits). A point is
    wrong when its angle or its distance differs from the clean stream's; each clean distance carries
    a parity bit per byte, so a flipped distance is recognisable and an intact one tells exactly where
    its point belongs. Measured (this seed; per 1e6 capsules):

    ======================================  ===========  ==========  ==========  ==========  =========
    path                                    revolutions  wrong       misplaced   flipped     worst
                                            published    points      (angle)     distance    displ.
    ======================================  ===========  ==========  ==========  ==========  =========
    driver checks (defaults)                991 / 1250   2,924,950   1,423,630   1,501,320   2.00 deg
    without the step tolerance              927          2,945,680   1,536,440   1,409,240   15.8 deg
    without the revolution limits           1249         3,622,960   1,755,740   1,867,220   128 deg
    with max_step_deviation = 0.1           763          1,854,540     700,820   1,153,720   0.25 deg
    neither (sweep tracker only)            1250         3,971,940   2,113,470   1,858,470   128 deg
    before these checks (reconstructed)     2128 (split) 4,223,060   2,333,050   1,890,010   128 deg
    ======================================  ===========  ==========  ==========  ==========  =========

    What is left with the checks cannot be caught by plausibility: flips into distances (no
    redundancy on the wire; ~1.5 wrong points per capsule here) and start-angle flips below the step
    tolerance (2.25 deg; a flip of byte 2 moves a capsule by at most 2 deg and spoils its 80
    interpolated points; two misread capsules in a row can compound to one capsule step, 4.5 deg).
    At 1 % of 200,000 capsules flipped: 34,890 wrong points per 1e6 capsules with the checks (3.6 per
    flipped capsule, worst displacement 2 deg), 39,235 before them (worst 32 deg, 2510 "revolutions"
    for 2500). Bounds: the measured values + 3 %, and the
    displacement at most one capsule step; removing the step tolerance, the limits or both fails them.
    """
    cfg = RPLidarConfig()
    data = paired_flip_stream(PAIRED_FLIP_CAPSULES)
    asm = RevolutionAssembler(cfg.max_gap_s, limits=cfg.revolution_limits(DENSEBOOST))
    published, misplaced, wrong_distance, worst_deg = wrong_published_points(data, make_decoder(cfg, DENSEBOOST), asm)
    per_million = 1e6 / PAIRED_FLIP_CAPSULES
    tolerance_deg = cfg.max_step_deviation * cfg.expected_capsule_step_deg(DENSEBOOST)  # 2.25 deg
    assert published > 0.7 * PAIRED_FLIP_CAPSULES * 40  # the checks keep most of the stream
    assert (misplaced + wrong_distance) * per_million <= 3.02e6
    assert misplaced * per_million <= 1.47e6
    assert worst_deg <= 2 * tolerance_deg + 1e-6  # one misread capsule moves points by < the tolerance
    assert set(asm.rejected) <= {"angle_steps", "coverage", "too_few_points"}


# ------------------------------------------------------------------ small parsers


@settings(max_examples=300, **FUZZ)
@given(data=st.binary(max_size=30))
def test_response_parsers_raise_only_protocol_errors(data):
    for parse in (ResponseDescriptor.decode, DeviceInfo.decode, DeviceHealth.decode, SampleRate.decode):
        try:
            parse(data)
        except ProtocolError:
            pass


@settings(max_examples=300, **FUZZ)
@given(
    reqs=st.lists(st.one_of(st.sampled_from([0x25, 0x40, 0x50, 0x52, 0x59, 0x20]).map(lambda c: Request(c)),
                            st.tuples(st.sampled_from([0x82, 0x84, 0xA8]), st.binary(max_size=12))
                            .map(lambda t: Request(*t))), max_size=12),
    junk=st.binary(max_size=64),
    cuts=st.lists(st.integers(0, 400), max_size=12),
)
def test_request_parser_never_raises_and_recovers(reqs, junk, cuts):
    parser = RequestParser()
    wire = b"".join(r.encode() for r in reqs)
    # junk first, then a STOP's worth of padding no request can swallow whole, then the requests
    pad = bytes(260)
    data = junk + pad + wire
    bounds = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    got = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        got += parser.feed(data[a:b])
    assert got[len(got) - len(reqs):] == reqs if reqs else True
    assert encode_request(0x25) == b"\xa5\x25"
