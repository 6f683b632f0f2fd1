"""RPLIDAR S2 measurement stream: dense capsules and standard nodes, packed and unpacked (a pure
codec over bytes, no I/O).

After a scan request has been answered with its descriptor (:mod:`drivers.rplidar.protocol`), the
device streams measurement records until it is stopped: 84-byte dense capsules (answer type 0x85,
EXPRESS_SCAN in the S2's DenseBoost mode) or 5-byte standard nodes (answer type 0x81, plain SCAN).
This module turns that stream into points, and (for the fake device) points back into the stream. It
is apart from the protocol because it is another kind of code: the protocol is a request/response
conversation, this is the streaming hot path, vectorised over whole chunks, that resynchronises on bad
bytes and follows the sweep angle; the vendor SDK draws the same line (commands in
``sl_lidar_cmd.h``, unpackers in ``dataunpacker/``). Nothing here imports the protocol module.

The wire format is in ``docs/wire-formats.md`` (RPLIDAR section).

Conventions
-----------
* All multi-byte fields are little-endian.
* Angles here are the **device's clockwise** degrees in ``[0, 360)``; the conversion to the
  counter-clockwise REP-103 sensor frame happens once, in :mod:`drivers.rplidar.scan`.
* Distances are millimetres as the device sends them; 0 means "no return".

Stream decoders
---------------
:class:`DenseCapsuleDecoder` (answer type 0x85, 84-byte capsules) and :class:`StandardNodeDecoder`
(answer type 0x81, 5-byte nodes) take arbitrary byte chunks and return a :class:`PointBatch`. They
never raise on malformed input: bad bytes are counted and dropped, and the decoder resynchronises.
Apart from their own counters they are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = [
    "DENSE_CAPSULE_LEN",
    "DENSE_POINTS_PER_CAPSULE",
    "STANDARD_NODE_LEN",
    "encode_dense_capsules",
    "encode_standard_nodes",
    "PointBatch",
    "SweepTracker",
    "DenseCapsuleDecoder",
    "StandardNodeDecoder",
    "max_capsule_pair_diff_deg",
]

DENSE_CAPSULE_LEN = 84
DENSE_POINTS_PER_CAPSULE = 40
STANDARD_NODE_LEN = 5
_Q6_FULL_TURN = 360 * 64  # angles in 1/64 degree


def max_capsule_pair_diff_deg(sample_period_s: float) -> float:
    """Largest start-angle step between consecutive dense capsules that is still trusted.

    ``360 * 40 * us_per_sample / 1e6 * 100`` degrees: 45 deg at 31.25 us per sample.
    """
    return 360.0 * DENSE_POINTS_PER_CAPSULE * sample_period_s * 100.0


# --------------------------------------------------------------------------------------------------
# Encoders used by the fake device (vectorised: a whole revolution at a time)


def encode_dense_capsules(start_angle_q6: np.ndarray, distances_mm: np.ndarray, start_flags: np.ndarray) -> bytes:
    """Dense capsules (answer type 0x85) as bytes.

    Args:
        start_angle_q6: (K,) int, start angle of each capsule in 1/64 degree (device clockwise), < 23040.
        distances_mm: (K, 40) int, distances in mm (0 = no return), clipped to u16.
        start_flags: (K,) bool, the S bit (first capsule after a scan start).
    Returns:
        ``K * 84`` bytes.
    """
    starts = np.asarray(start_angle_q6, dtype=np.int64).reshape(-1)
    k = starts.shape[0]
    dist = np.clip(np.asarray(distances_mm, dtype=np.int64).reshape(k, DENSE_POINTS_PER_CAPSULE), 0, 0xFFFF)
    flags = np.asarray(start_flags, dtype=bool).reshape(k)
    out = np.empty((k, DENSE_CAPSULE_LEN), dtype=np.uint8)
    word = (starts & 0x7FFF) | (flags.astype(np.int64) << 15)
    out[:, 2] = word & 0xFF
    out[:, 3] = word >> 8
    out[:, 4:] = dist.astype("<u2").view(np.uint8).reshape(k, 2 * DENSE_POINTS_PER_CAPSULE)
    cs = np.bitwise_xor.reduce(out[:, 2:], axis=1)
    out[:, 0] = 0xA0 | (cs & 0x0F)
    out[:, 1] = 0x50 | (cs >> 4)
    return out.tobytes()


def encode_standard_nodes(
    angle_q6: np.ndarray, distance_q2: np.ndarray, quality: np.ndarray, start_flags: np.ndarray
) -> bytes:
    """Standard 5-byte nodes (answer type 0x81) as bytes.

    Args:
        angle_q6: (M,) int, clockwise angle in 1/64 degree.
        distance_q2: (M,) int, distance in 1/4 mm (0 = invalid).
        quality: (M,) int, 0..63.
        start_flags: (M,) bool, S = first point of a new revolution.
    """
    ang = np.asarray(angle_q6, dtype=np.int64).reshape(-1)
    m = ang.shape[0]
    dist = np.clip(np.asarray(distance_q2, dtype=np.int64).reshape(m), 0, 0xFFFF)
    qual = np.clip(np.asarray(quality, dtype=np.int64).reshape(m), 0, 63)
    s = np.asarray(start_flags, dtype=bool).reshape(m).astype(np.int64)
    out = np.empty((m, STANDARD_NODE_LEN), dtype=np.uint8)
    out[:, 0] = (qual << 2) | ((1 - s) << 1) | s
    a = ((ang & 0x7FFF) << 1) | 1
    out[:, 1] = a & 0xFF
    out[:, 2] = a >> 8
    out[:, 3] = dist & 0xFF
    out[:, 4] = dist >> 8
    return out.tobytes()


# --------------------------------------------------------------------------------------------------
# Stream decoders


@dataclass(frozen=True)
class PointBatch:
    """Points decoded from one chunk of the stream, in arrival order.

    Attributes:
        angle_deg: (M,) float64, device clockwise angle in [0, 360).
        distance_mm: (M,) float32, 0 = no return.
        stamp_s: (M,) float64, estimated monotonic time each sample was measured.
        new_revolution: (M,) bool, True where a point starts a new revolution.
        implausible_before: (M,) int32, units (dense capsule pairs) dropped for an implausible angle step
            between the previous emitted point and this one; ``None`` = zeros.
    """

    angle_deg: np.ndarray
    distance_mm: np.ndarray
    stamp_s: np.ndarray
    new_revolution: np.ndarray
    implausible_before: np.ndarray = None  # type: ignore[assignment]  # filled in __post_init__

    def __post_init__(self) -> None:
        if self.implausible_before is None:
            object.__setattr__(self, "implausible_before", np.zeros(self.angle_deg.shape[0], np.int32))

    def __len__(self) -> int:
        return int(self.angle_deg.shape[0])

    def slice(self, i0: int, i1: int) -> PointBatch:
        """Points ``i0:i1`` (views, not copies)."""
        return PointBatch(self.angle_deg[i0:i1], self.distance_mm[i0:i1], self.stamp_s[i0:i1],
                          self.new_revolution[i0:i1], self.implausible_before[i0:i1])

    @staticmethod
    def empty() -> PointBatch:
        return PointBatch(
            np.empty(0, np.float64), np.empty(0, np.float32), np.empty(0, np.float64), np.empty(0, bool)
        )

    @staticmethod
    def concat(batches: list[PointBatch]) -> PointBatch:
        batches = [b for b in batches if len(b)]
        if not batches:
            return PointBatch.empty()
        if len(batches) == 1:
            return batches[0]
        return PointBatch(
            np.concatenate([b.angle_deg for b in batches]),
            np.concatenate([b.distance_mm for b in batches]),
            np.concatenate([b.stamp_s for b in batches]),
            np.concatenate([b.new_revolution for b in batches]),
            np.concatenate([b.implausible_before for b in batches]),
        )


_EMPTY_U8 = np.empty(0, np.uint8)
_FRAC40 = np.arange(DENSE_POINTS_PER_CAPSULE, dtype=np.float64) / DENSE_POINTS_PER_CAPSULE
_LAG40 = np.arange(DENSE_POINTS_PER_CAPSULE - 1, -1, -1, dtype=np.float64)  # samples before the last one
_LAST_FRAC = (DENSE_POINTS_PER_CAPSULE - 1) / DENSE_POINTS_PER_CAPSULE  # where a capsule's last sample lies


def _header_candidates(buf: np.ndarray, start: int) -> np.ndarray:
    """Positions p >= start where buf[p] and buf[p+1] carry the dense-capsule sync nibbles 0xA_, 0x5_."""
    if buf.shape[0] - start < 2:
        return np.empty(0, np.int64)
    a = (buf[start:-1] & 0xF0) == 0xA0
    b = (buf[start + 1 :] & 0xF0) == 0x50
    return np.flatnonzero(a & b) + start


class _StreamDecoder:
    """The byte buffer and arrival clock that both scan decoders share."""

    def __init__(self, sample_period_s: float):
        self.sample_period_s = float(sample_period_s)
        self._buf = _EMPTY_U8
        self._locked = True  # a stream starts at a record boundary (after the descriptor)
        self._last_arrival = -np.inf
        self.bytes_in = 0
        self.resyncs = 0
        self.bytes_skipped = 0
        self.points = 0

    def reset(self) -> None:
        """Forget buffered bytes and chain state (a new scan starts)."""
        self._buf = _EMPTY_U8
        self._locked = True

    @property
    def buffered_bytes(self) -> int:
        return int(self._buf.shape[0])

    def _append(self, data: bytes) -> np.ndarray:
        """The buffered bytes followed by ``data``."""
        self.bytes_in += len(data)
        if not data:
            return self._buf
        new = np.frombuffer(data, np.uint8)
        return np.concatenate((self._buf, new)) if self._buf.shape[0] else new

    def _keep(self, buf: np.ndarray, pos: int) -> None:
        """Buffer what is left from ``pos`` on (copied: ``buf`` may alias the caller's bytes)."""
        self._buf = buf[pos:].copy() if pos < buf.shape[0] else _EMPTY_U8

    def _arrivals(self, count: int, period_s: float, stamp_s: float) -> np.ndarray:
        """Arrival times of ``count`` records ``period_s`` apart, the newest at ``stamp_s``, never going back."""
        arrivals = stamp_s - period_s * np.arange(count - 1, -1, -1, dtype=np.float64)
        arrivals = np.maximum(arrivals, self._last_arrival)
        if count:
            self._last_arrival = float(arrivals[-1])
        return arrivals


def _capsule_checks(block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per dense capsule (rows of ``block``): sync nibbles right, and sync nibbles and checksum right."""
    b0 = block[:, 0]
    b1 = block[:, 1]
    hdr_ok = ((b0 & 0xF0) == 0xA0) & ((b1 & 0xF0) == 0x50)
    cs = np.bitwise_xor.reduce(block[:, 2:], axis=1)
    return hdr_ok, hdr_ok & (cs == ((b0 & 0x0F) | ((b1 & 0x0F) << 4)))


def _start_q6(rows: np.ndarray) -> np.ndarray:
    """Start angle (1/64 deg, 15 bits) of each dense capsule row; may be >= 360 deg in a misread capsule."""
    return (rows[:, 2].astype(np.int64) | (rows[:, 3].astype(np.int64) << 8)) & 0x7FFF


class SweepTracker:
    """Follows the sweep angle over consecutive units (dense capsule pairs), in arrival order.

    A unit *continues* the sweep when it starts at or after the furthest angle reached since the last
    revolution start; it *starts a new revolution* only when the angle wraps near 0 deg: from at least
    ``360 - wrap_window_deg`` to at most ``wrap_window_deg`` (the vendor SDK starts a scan where the angle
    wraps past 0). Any other backward step is an implausible unit (a misread capsule): it is rejected,
    never taken as a revolution boundary, and the sweep position is left where it was.
    """

    def __init__(self, wrap_window_deg: float = 90.0):
        if not 0.0 < wrap_window_deg < 180.0:
            raise ValueError(f"wrap_window_deg must be in (0, 180), got {wrap_window_deg}")
        self.wrap_window_deg = float(wrap_window_deg)
        self._end_deg: Optional[float] = None  # furthest angle of the sweep so far; None = no history

    def reset(self) -> None:
        self._end_deg = None

    def _wraps(self, start_deg: float) -> bool:
        assert self._end_deg is not None
        return self._end_deg >= 360.0 - self.wrap_window_deg and start_deg <= self.wrap_window_deg

    def track(self, start_deg: np.ndarray, end_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Classify units given their first and last angles (deg in [0, 360); ``end < start`` when the
        unit wraps past 0 inside).

        Returns:
            keep: (n,) bool, the unit is plausible.
            wrap_at_start: (n,) bool, a kept unit whose first point starts a new revolution.
        """
        n = start_deg.shape[0]
        keep = np.zeros(n, bool)
        wrap_at_start = np.zeros(n, bool)
        i = 0
        while i < n:
            if self._end_deg is None:  # no history: the first unit is taken as it is
                keep[i] = True
                self._end_deg = float(end_deg[i])
                i += 1
                continue
            # fast path: a run of units that simply continue the sweep (the usual case)
            s, e = start_deg[i:], end_deg[i:]
            prev_end = np.empty_like(s)
            prev_end[0] = self._end_deg
            prev_end[1:] = e[:-1]
            plain = (s >= prev_end) & (e >= s)
            run = s.shape[0] if bool(plain.all()) else int(np.argmin(plain))
            if run:
                keep[i : i + run] = True
                self._end_deg = float(e[run - 1])
                i += run
                if i == n:
                    break
            # unit i: wraps inside, wraps at its start, or steps backward
            if start_deg[i] >= self._end_deg:
                keep[i] = True
            elif self._wraps(float(start_deg[i])):
                keep[i] = wrap_at_start[i] = True
            else:
                i += 1
                continue
            self._end_deg = float(end_deg[i])
            i += 1
        return keep, wrap_at_start


class DenseCapsuleDecoder(_StreamDecoder):
    """Incremental decoder of dense capsules (answer type 0x85).

    ``feed(chunk, stamp_s)`` returns the points that became available. Per ``docs/wire-formats.md``:

    * A capsule is accepted only if its sync nibbles (0xA_, 0x5_) match and its checksum (XOR of
      b2..b83, split over the two low nibbles) is right. Otherwise the bytes are dropped one at a time
      until a capsule that passes both is found (resync), and the previous-capsule state is reset.
    * A capsule that passes both checks but whose start angle is >= 360 deg (15 bits allow 512) is
      dropped as a misread capsule (the framing is right, so no resync), and breaks the chain.
    * Points are emitted one capsule late: capsule k-1's 40 distances are spread linearly from its own
      start angle to capsule k's start angle (+360 deg if it wrapped). A pair more than
      :func:`max_capsule_pair_diff_deg` apart is discarded. The first capsule, the first after S = 1
      and the first after a checksum error or resync yield no points.
    * Plausibility (beyond the vendor SDK): with ``expected_step_deg`` (the start-angle step of
      consecutive capsules at the nominal rotation rate), a pair whose step differs from it by more
      than ``max_step_deviation`` (a fraction) is discarded; and a :class:`SweepTracker` drops a pair
      that steps backward anywhere but at the wrap near 0 deg.
    * ``new_revolution`` marks the point where the angle wraps past 0 (inside a pair, or at the start of
      a pair that follows the sweep's end near 360 deg). A backward step elsewhere is never a boundary.

    Timing: ``stamp_s`` is the arrival time of the chunk's last byte. The capsules of one chunk are
    assumed to have arrived one capsule period (40 samples) apart, the last at ``stamp_s``; arrival
    times never go backwards. The sample i of a capsule is stamped ``arrival - (39 - i) * period``.

    Counters: ``bytes_in``, ``capsules`` (accepted), ``checksum_errors`` (sync nibbles right,
    checksum wrong, at the expected position), ``sync_errors`` (sync nibbles wrong at the expected
    position), ``resyncs`` (times the decoder re-locked), ``bytes_skipped``, ``start_angle_errors``
    (capsules with a start angle >= 360 deg), ``pairs_discarded`` (angle step beyond the vendor limit),
    ``pairs_off_step`` (step too far from ``expected_step_deg``), ``pairs_backward`` (backward step
    not at the wrap), ``points``.
    """

    def __init__(self, sample_period_s: float = 31.25e-6, expected_step_deg: Optional[float] = None,
                 max_step_deviation: float = 0.5, wrap_window_deg: float = 90.0):
        super().__init__(sample_period_s)
        self._max_diff_q6 = max_capsule_pair_diff_deg(self.sample_period_s) * 64.0
        self._expected_q6 = None if expected_step_deg is None else float(expected_step_deg) * 64.0
        self._max_dev_q6 = 0.0 if self._expected_q6 is None else float(max_step_deviation) * self._expected_q6
        self._sweep = SweepTracker(wrap_window_deg)
        self._prev_row: Optional[np.ndarray] = None  # (84,) uint8, the capsule waiting for its successor
        self._prev_time = 0.0
        self._implausible_pending = 0  # implausible pairs since the last emitted point
        self.capsules = 0
        self.checksum_errors = 0
        self.sync_errors = 0
        self.start_angle_errors = 0
        self.pairs_discarded = 0
        self.pairs_off_step = 0
        self.pairs_backward = 0

    def reset(self) -> None:
        super().reset()
        self._prev_row = None
        self._sweep.reset()
        self._implausible_pending = 0

    def feed(self, data: bytes, stamp_s: float) -> PointBatch:
        buf = self._append(data)
        segments: list[tuple[np.ndarray, bool]] = []  # (rows (g, 84), chain broken before them)
        broken = False
        pos = 0
        n = buf.shape[0]
        while n - pos >= DENSE_CAPSULE_LEN:
            if not self._locked:
                cands = _header_candidates(buf, pos)
                cands = cands[cands <= n - DENSE_CAPSULE_LEN]
                found = -1
                for p in cands:  # usually the first candidate is right
                    if _capsule_checks(buf[None, p : p + DENSE_CAPSULE_LEN])[1][0]:
                        found = int(p)
                        break
                if found < 0:
                    # keep the last bytes: a capsule may start there
                    keep_from = max(pos, n - DENSE_CAPSULE_LEN + 1)
                    self.bytes_skipped += keep_from - pos
                    pos = keep_from
                    break
                self.bytes_skipped += found - pos
                pos = found
                self._locked = True
                self.resyncs += 1
                broken = True
            k = (n - pos) // DENSE_CAPSULE_LEN
            block = buf[pos : pos + k * DENSE_CAPSULE_LEN].reshape(k, DENSE_CAPSULE_LEN)
            hdr_ok, ok = _capsule_checks(block)
            usable = ok & (_start_q6(block) < _Q6_FULL_TURN)
            good = k if bool(usable.all()) else int(np.argmin(usable))
            if good:
                segments.append((block[:good], broken))
                broken = False
                pos += good * DENSE_CAPSULE_LEN
            if good < k:
                broken = True
                if ok[good]:  # well framed, but the start angle is impossible: drop it, stay locked
                    self.start_angle_errors += 1
                    pos += DENSE_CAPSULE_LEN
                    continue
                if hdr_ok[good]:
                    self.checksum_errors += 1
                else:
                    self.sync_errors += 1
                self._locked = False
                pos += 1
                self.bytes_skipped += 1
        self._keep(buf, pos)
        if broken:
            segments.append((np.empty((0, DENSE_CAPSULE_LEN), np.uint8), True))
        if not segments:
            return PointBatch.empty()
        return self._emit(segments, stamp_s)

    def _emit(self, segments: list[tuple[np.ndarray, bool]], stamp_s: float) -> PointBatch:
        total = sum(rows.shape[0] for rows, _ in segments)
        self.capsules += total
        arrivals = self._arrivals(total, DENSE_POINTS_PER_CAPSULE * self.sample_period_s, stamp_s)
        out: list[PointBatch] = []
        i0 = 0
        for rows, broken in segments:
            if broken:
                self._prev_row = None
            g = rows.shape[0]
            if g == 0:
                continue
            times = arrivals[i0 : i0 + g]
            i0 += g
            start_q6 = _start_q6(rows)
            sflag = (rows[:, 3] >> 7).astype(bool)
            if self._prev_row is not None:
                cur_rows = np.concatenate((self._prev_row[None, :], rows[:-1]))
                cur_time = np.concatenate(([self._prev_time], times[:-1]))
                nxt_start, nxt_s = start_q6, sflag
            else:
                cur_rows, cur_time = rows[:-1], times[:-1]
                nxt_start, nxt_s = start_q6[1:], sflag[1:]
            self._prev_row = rows[-1].copy()
            self._prev_time = float(times[-1])
            if cur_rows.shape[0]:
                out.append(self._pairs(cur_rows, cur_time, nxt_start, nxt_s))
        batch = PointBatch.concat(out)
        self.points += len(batch)
        return batch

    def _pairs(self, cur_rows: np.ndarray, cur_time: np.ndarray, nxt_start: np.ndarray,
               nxt_s: np.ndarray) -> PointBatch:
        """The points of capsules ``cur_rows`` (p, 84), each interpolated towards its successor's start
        angle ``nxt_start`` (p,), keeping only plausible pairs; ``nxt_s`` (p,) = the successor's S bit."""
        cur_start = _start_q6(cur_rows)
        diff = np.mod(nxt_start - cur_start, _Q6_FULL_TURN)
        chained = ~nxt_s  # S = 1 breaks the chain: neither kept nor implausible
        too_far = chained & (diff > self._max_diff_q6)
        off_step = np.zeros_like(too_far)
        if self._expected_q6 is not None:
            off_step = chained & ~too_far & (np.abs(diff - self._expected_q6) > self._max_dev_q6)
        cand = np.flatnonzero(chained & ~too_far & ~off_step)
        start_deg = cur_start[cand] / 64.0
        end_deg = np.mod((cur_start[cand] + diff[cand] * _LAST_FRAC) / 64.0, 360.0)
        swept, wrap_at_start = self._sweep.track(start_deg, end_deg)
        self.pairs_discarded += int(np.count_nonzero(too_far))
        self.pairs_off_step += int(np.count_nonzero(off_step))
        self.pairs_backward += int(np.count_nonzero(~swept))
        implausible = too_far | off_step
        implausible[cand[~swept]] = True
        kept = cand[swept]
        wrap_at_start = wrap_at_start[swept]
        # implausible pairs between consecutive kept pairs, the first one also counting the carry
        seen = np.cumsum(implausible)
        p = kept.shape[0]
        if p == 0:
            self._implausible_pending += int(seen[-1])
            return PointBatch.empty()
        before = np.diff(seen[kept], prepend=0)
        before[0] += self._implausible_pending
        self._implausible_pending = int(seen[-1] - seen[kept[-1]])
        dist = np.ascontiguousarray(cur_rows[kept, 4:]).view("<u2").astype(np.float32)  # (p, 40)
        unwrapped = (cur_start[kept, None] + diff[kept, None] * _FRAC40[None, :]) / 64.0  # (p, 40)
        crossed = unwrapped >= 360.0
        new_rev = crossed.copy()
        new_rev[:, 1:] &= ~crossed[:, :-1]  # the first sample past 360 deg
        new_rev[:, 0] |= wrap_at_start
        implausible_before = np.zeros((p, DENSE_POINTS_PER_CAPSULE), np.int32)
        implausible_before[:, 0] = before
        stamps = cur_time[kept, None] - _LAG40[None, :] * self.sample_period_s
        return PointBatch(np.mod(unwrapped, 360.0).reshape(-1), dist.reshape(-1), stamps.reshape(-1),
                          new_rev.reshape(-1), implausible_before.reshape(-1))


class StandardNodeDecoder(_StreamDecoder):
    """Incremental decoder of standard 5-byte nodes (answer type 0x81, plain SCAN).

    A node is valid iff ``S != !S`` (b0 bits 0, 1), the check bit C (b1 bit 0) is 1 and the angle is
    below 360 deg. Nodes carry no checksum, so after an invalid node the decoder drops one byte and
    re-locks only on ``lock_nodes`` consecutive valid nodes (which it then emits). Nodes with
    distance 0 are returned with distance 0 (no return). S = 1 starts a new revolution.

    ``stamp_s`` handling mirrors :class:`DenseCapsuleDecoder` with one sample period per node.
    Counters: ``bytes_in``, ``nodes``, ``invalid_nodes``, ``resyncs``, ``bytes_skipped``, ``points``.
    """

    def __init__(self, sample_period_s: float = 62.5e-6, lock_nodes: int = 3):
        super().__init__(sample_period_s)
        self.lock_nodes = int(lock_nodes)
        self.nodes = 0
        self.invalid_nodes = 0

    @staticmethod
    def _valid(block: np.ndarray) -> np.ndarray:
        b0 = block[:, 0]
        b1 = block[:, 1]
        s_ok = ((b0 ^ (b0 >> 1)) & 1) == 1
        c_ok = (b1 & 1) == 1
        angle_q6 = (b1.astype(np.int64) | (block[:, 2].astype(np.int64) << 8)) >> 1
        return s_ok & c_ok & (angle_q6 < _Q6_FULL_TURN)

    def feed(self, data: bytes, stamp_s: float) -> PointBatch:
        buf = self._append(data)
        n = buf.shape[0]
        pos = 0
        rows_out: list[np.ndarray] = []
        L = STANDARD_NODE_LEN
        while n - pos >= L:
            k = (n - pos) // L
            if not self._locked:
                if k < self.lock_nodes:
                    break  # wait for enough bytes to judge this alignment
                probe = buf[pos : pos + self.lock_nodes * L].reshape(self.lock_nodes, L)
                if not bool(self._valid(probe).all()):
                    pos += 1
                    self.bytes_skipped += 1
                    continue
                self._locked = True
                self.resyncs += 1
            block = buf[pos : pos + k * L].reshape(k, L)
            ok = self._valid(block)
            good = k if bool(ok.all()) else int(np.argmin(ok))
            if good:
                rows_out.append(block[:good])
                pos += good * L
            if good < k:
                self.invalid_nodes += 1
                self._locked = False
                pos += 1
                self.bytes_skipped += 1
        self._keep(buf, pos)
        if not rows_out:
            return PointBatch.empty()
        rows = np.concatenate(rows_out) if len(rows_out) > 1 else rows_out[0]
        m = rows.shape[0]
        self.nodes += m
        self.points += m
        arrivals = self._arrivals(m, self.sample_period_s, stamp_s)
        angle_q6 = (rows[:, 1].astype(np.int64) | (rows[:, 2].astype(np.int64) << 8)) >> 1
        dist_q2 = rows[:, 3].astype(np.int64) | (rows[:, 4].astype(np.int64) << 8)
        return PointBatch(
            angle_q6 / 64.0,
            (dist_q2 / 4.0).astype(np.float32),
            arrivals,
            (rows[:, 0] & 1).astype(bool),
        )
