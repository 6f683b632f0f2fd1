"""The run log: a JSON-lines record of each run (scans, poses, commands) that ``cfu-onboard replay``
reads back, kept so that a crash loop cannot erase the crash that started it.

Files, in the run folder (``log.run_dir``)::

    run-<start>-<stamp>-<part>.jsonl   e.g. run-00007-20261224T034229Z-000.jsonl
    run.jsonl                          a link to the file being written now

``<start>`` counts the starts in this folder (the next is one more than the highest there),
``<stamp>`` is the start's UTC time and ``<part>`` counts the files of one run: at ``max_bytes``
the run goes on in the next part, which begins with the same config record (and the scans the
next cycles need), so every file replays on its own.

Retention by total size (``max_total_bytes``, with the current part counted at ``max_bytes``):
at each start and each new part the oldest files go first in this order, so the disk never fills
and the runs that explain a fault stay longest:

1. ordinary runs (a summary, no fault) and the repeats of a crash loop;
2. the earlier parts of runs that latched a fault or crashed, and of the current run;
3. the last part of runs that latched a fault;
4. the last part of the first run of each crash loop (a run without a summary, or whose summary
   says ``error``, after one that was not a crash).

The current part is never deleted. Write errors are logged once and the run goes on without a
log (the robot's safety never depends on the disk).
"""

from __future__ import annotations

import base64
import json
import logging
import os
import re
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["LINK_NAME", "RunLog", "classify_run", "run_files", "scan_arrays"]

log = logging.getLogger(__name__)

LINK_NAME = "run.jsonl"
_NAME = re.compile(r"^run-(\d+)-(\d{8}T\d{6}Z|legacy)-(\d+)\.jsonl$")
_TAIL_BYTES = 1 << 18  # the summary is the last record; a torn or busy tail is read this far back
# The scans re-written at the head of a new part: a cycle plans from the latest scan or the one before.
_CARRIED_SCANS = 3
_UNFLUSHED = ("scan", "pose")  # written at the sensors' rates; every other record goes to the disk at once


@dataclass(frozen=True)
class RunFile:
    run: int
    stamp: str
    part: int
    path: Path

    @property
    def size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0


def run_files(folder: str | Path) -> list[RunFile]:
    """The run log files in ``folder``, oldest first (by start, then part)."""
    out = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return []
    for p in entries:
        m = _NAME.match(p.name)
        if m and not p.is_symlink():
            out.append(RunFile(int(m.group(1)), m.group(2), int(m.group(3)), p))
    return sorted(out, key=lambda f: (f.run, f.part))


def _records_from_tail(path: Path) -> list[dict]:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - _TAIL_BYTES))
            data = f.read()
    except OSError:
        return []
    rows = []
    for line in data.split(b"\n"):
        try:
            rows.append(json.loads(line))
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass  # the first (cut) line, a torn last one
    return [r for r in rows if isinstance(r, dict)]


def _config_record(path: Path, lines: int = 3) -> dict | None:
    """A part's config record: its first line, or one of the first few (the simulator writes its
    own record before it)."""
    try:
        with open(path, "rb") as f:
            for _ in range(lines):
                row = json.loads(f.readline(1 << 24))
                if isinstance(row, dict) and row.get("type") == "config":
                    return row
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        pass
    return None


def classify_run(last_part: Path) -> str:
    """How a run ended, from its last part: ``"crash"`` (no summary, or its outcome is ``error``),
    ``"fault"`` (a fault still latched in the last cycle, or a latched fault counted in the summary
    other than ``stale``, which every start latches while the sensors come up) or ``"ok"``."""
    rows = _records_from_tail(last_part)
    summary = next((r for r in reversed(rows) if r.get("type") == "summary"), None)
    if summary is None or summary.get("outcome") == "error":
        return "crash"
    last_cycle: dict = next((r for r in reversed(rows) if r.get("type") == "cycle"), {})
    faults = summary.get("faults") or {}
    if str(last_cycle.get("reason", "")).startswith("not armed: ") or any(str(k).startswith("fault:") and k != "fault:stale" for k in faults):
        return "fault"
    return "ok"


class RunLog:
    """JSON-lines record of a run that ``cfu-onboard replay`` reads back (module docstring).

    ``path``: ``<run folder>/run.jsonl``, the link to the current part (the name callers and
    tests have always opened).
    """

    def __init__(self, path: str | Path, log_scans: bool = True, scan_decimation: int = 1, max_bytes: int = 64 << 20, *,
                 max_total_bytes: int = 384 << 20, clock=time.time):
        if max_total_bytes < 3 * max_bytes:  # as LogSection checks: the current part, a first crash, one more
            raise ValueError(f"max_total_bytes {max_total_bytes} must hold 3 parts of max_bytes {max_bytes}")
        self.path = Path(path)
        self.folder = self.path.parent
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_bytes = max_bytes
        self.max_total_bytes = max_total_bytes
        self.log_scans = log_scans
        self.scan_decimation = scan_decimation
        self._scan_count = 0
        self._logged_scans: deque[int] = deque(maxlen=64)
        self._last_scan_lines: deque[str] = deque(maxlen=_CARRIED_SCANS)
        self._header_line: str | None = None
        self.failed = False
        self._adopt_legacy()
        existing = run_files(self.folder)
        self.previous_outcome = classify_run(existing[-1].path) if existing else None
        self.run = 1 + max((f.run for f in existing), default=0)
        self.stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock()))
        self.part = 0
        self._open_part()

    @classmethod
    def for_config(cls, run_dir: str | Path, section) -> RunLog:
        """The run log of a ``log:`` section (:class:`onboard.config.LogSection`) in ``run_dir``."""
        return cls(Path(run_dir) / LINK_NAME, section.log_scans, section.scan_decimation, section.max_bytes, max_total_bytes=section.max_total_bytes)

    @property
    def current(self) -> Path:
        """The part being written."""
        return self.folder / f"run-{self.run:05d}-{self.stamp}-{self.part:03d}.jsonl"

    def _open_part(self) -> None:
        self._f = open(self.current, "w", buffering=1 << 16)
        self._bytes = 0
        self._head_bytes = 0
        self._link()
        self._retain()

    def _link(self) -> None:
        """``run.jsonl`` -> the current part (a relative link, so the folder can be copied)."""
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        try:
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.current.name)
            os.replace(tmp, self.path)
        except OSError as exc:
            log.warning("run log: cannot link %s to %s (%s)", self.path, self.current.name, exc)

    def _adopt_legacy(self) -> None:
        """Logs of the former naming (run.jsonl, run.jsonl.1 .. .N, oldest last) become runs."""
        legacy = [self.folder / f"{self.path.name}.{i}" for i in range(100, 0, -1)]
        legacy.append(self.path)
        legacy = [p for p in legacy if p.exists() and not p.is_symlink()]
        if not legacy:
            return
        run = max((f.run for f in run_files(self.folder)), default=0)
        for p in legacy:
            run += 1
            os.replace(p, self.folder / f"run-{run:05d}-legacy-000.jsonl")

    def _retain(self) -> None:
        """Delete the oldest files past ``max_total_bytes`` in the order of the module docstring."""
        files = [f for f in run_files(self.folder) if f.path != self.current]
        by_run: dict[int, list[RunFile]] = {}
        for f in files:
            by_run.setdefault(f.run, []).append(f)
        tiers: list[tuple[int, int, int, RunFile]] = []
        previous = None
        for run in sorted(by_run):
            parts = by_run[run]
            if run == self.run:  # the current run's earlier parts: it may yet end in a crash
                outcome, first_crash = "running", False
            else:
                outcome = classify_run(parts[-1].path)
                header = _config_record(parts[-1].path)
                before = header.get("previous_outcome", previous) if header is not None else previous
                first_crash = outcome == "crash" and before != "crash"
                previous = outcome
            for f in parts:
                last = f is parts[-1] and run != self.run
                if outcome == "ok" or (outcome == "crash" and not first_crash):
                    tier = 0
                elif not last:
                    tier = 1
                else:
                    tier = 3 if first_crash else 2
                tiers.append((tier, f.run, f.part, f))
        total = self.max_bytes + sum(f.size for *_, f in tiers)
        for tier, _, _, f in sorted(tiers, key=lambda t: t[:3]):
            size = f.size
            if total <= self.max_total_bytes and not (tier == 0 and size == 0):  # empty repeats go anyway
                continue
            try:
                f.path.unlink()
                total -= size
                if tier > 0:
                    log.warning("run log: %s deleted to keep %d bytes (log.max_total_bytes)", f.path.name, self.max_total_bytes)
            except OSError as exc:
                log.error("run log: cannot delete %s (%s)", f.path, exc)

    def header(self, config, mission) -> None:
        """The record ``cfu-onboard replay`` starts from: the configuration and the mission; every
        part begins with it."""
        from cfu.configuration import to_mapping

        from .limits import breaches

        overrides = [{"key": b.limit.key, "value": b.value, "limit": b.limit.rule, "reason": b.reason}
                     for b in breaches(config) if b.reason is not None]
        self._header_fields = dict(config=to_mapping(config), goal_xy_m=list(map(float, mission.goal)) if mission else None,
                                   route_xy_m=mission.route.tolist() if mission is not None and mission.route is not None else None,
                                   unsafe_overrides=overrides, run=self.run, started=self.stamp, previous_outcome=self.previous_outcome)
        self.write("config", part=self.part, continues=None, **self._header_fields)

    def _line(self, kind: str, fields: dict) -> str:
        return json.dumps({"type": kind, **fields}, separators=(",", ":")) + "\n"

    def write(self, kind: str, **fields) -> None:
        if self.failed:
            return
        line = self._line(kind, fields)
        try:
            if self._bytes + len(line) > self.max_bytes and self._bytes > self._head_bytes:  # a part holds more than its head
                self._roll()
            self._f.write(line)
            self._bytes += len(line)
            if kind not in _UNFLUSHED:  # a killed process loses at most the scans and poses since the last cycle
                self._f.flush()
        except OSError as exc:
            self.failed = True
            log.error("run log %s: write failed (%s); the run continues without a log", self.current, exc)
        if kind == "scan":
            self._last_scan_lines.append(line)

    def _roll(self) -> None:
        """The next part: the config record again (naming the part it continues) and the latest
        scans, so that it replays on its own."""
        previous = self.current.name
        self._f.close()
        self.part += 1
        self._open_part()
        head = []
        if getattr(self, "_header_fields", None) is not None:
            head.append(self._line("config", dict(part=self.part, continues=previous, **self._header_fields)))
        head.extend(self._last_scan_lines)
        for line in head:
            self._f.write(line)
            self._bytes += len(line)
        self._head_bytes = self._bytes

    def scan(self, scan, force: bool = False) -> bool:
        """Log a scan (decimated unless ``force``, never twice); returns whether it was written."""
        if scan.sequence in self._logged_scans:
            return False
        if not force:
            self._scan_count += 1
            if not self.log_scans or (self._scan_count - 1) % self.scan_decimation:
                return False
        # The ranges and angles as base64 of little-endian float32: exact (the replay sees the
        # scan the controller saw), 3.3x smaller than JSON numbers and ~28x cheaper to write (a
        # 1600-beam scan: 0.12 ms against 3.3 ms of the control loop's interpreter per revolution).
        self.write(
            "scan",
            stamp_s=scan.stamp_s,
            duration_s=scan.duration_s,
            sequence=scan.sequence,
            ranges_f32le=_b64_f32(scan.ranges_m),
            angles_f32le=_b64_f32(scan.angles_rad),
        )
        self._logged_scans.append(scan.sequence)
        return True

    def close(self) -> None:
        try:
            self._f.close()
        except OSError:
            pass


def _b64_f32(values) -> str:
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f4").tobytes()).decode("ascii")


def scan_arrays(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(ranges_m, angles_rad)`` (float32) of a run log's scan record (base64 float32, or the
    JSON lists of older logs, ``None`` for no return)."""
    if "ranges_f32le" in record:
        return (np.frombuffer(base64.b64decode(record["ranges_f32le"]), "<f4").astype(np.float32),
                np.frombuffer(base64.b64decode(record["angles_f32le"]), "<f4").astype(np.float32))
    ranges = np.array([np.inf if v is None else v for v in record["ranges_m"]], np.float32)
    return ranges, np.array(record["angles_rad"], np.float32)
