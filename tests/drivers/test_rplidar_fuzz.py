"""Property-based fuzzing of the RPLIDAR parsers (hypothesis, derandomized: the same cases every run).

Properties: random and corrupted streams never raise; every emitted point comes from a capsule that
passed its checksum (standard nodes: that passed the check bits); a clean stream after junk is decoded
again within one capsule.
"""

from __future__ import annotations

import math
import struct
from functools import reduce

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.rplidar.protocol import (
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
    encode_request,
)
from drivers.rplidar.scan import RevolutionAssembler, scan_from_revolution

FUZZ = dict(derandomize=True, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])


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
    dec = DenseCapsuleDecoder()
    asm = RevolutionAssembler(max_gap_s=1.0)
    bounds = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    seq = 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        for rev in asm.push(dec.feed(data[a:b], 0.001 * b / 84)):
            scan = scan_from_revolution(rev, seq, max_range_m=30.0)
            seq += 1
            assert scan.angles_rad.dtype == np.float32 and scan.ranges_m.dtype == np.float32
            assert np.all(np.diff(scan.angles_rad) >= 0)
            assert np.all((scan.angles_rad >= 0) & (scan.angles_rad < 2 * math.pi))
            r = scan.ranges_m
            assert np.all(np.isinf(r) | ((r > 0) & (r <= 30.0)))
    if not mutations:
        assert seq == revs  # every full revolution, none of the partial first one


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
