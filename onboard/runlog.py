"""The run log: an MCAP record of each run that ``cfu-onboard replay`` reads back and Foxglove,
PlotJuggler, ``ros2 bag`` and ``rosbags`` open, kept so that a crash loop cannot erase the crash
that started it.

Each file holds two kinds of channels (:mod:`onboard.channels`):

- ``/cfu/record`` (JSON): every record exactly as the runtime wrote it (config, scans, poses,
  cycles, summary, ...). ``cfu-onboard replay`` reads only these (:func:`read_records`), so the
  replay stays exact whatever the other channels show;
- the ROS 2 channels (CDR): the scan, the pose and ``/tf``, the route, the local map, the sampled
  rollouts, the executed plan, the command, the critics, the budget and timings, the faults.

Files, in the run folder (``log.run_dir``)::

    run-<start>-<stamp>-<part>.mcap    e.g. run-00007-20261224T034229Z-000.mcap
    run.mcap                           a link to the file being written now

``<start>`` counts the starts in this folder (the next is one more than the highest there),
``<stamp>`` is the start's UTC time and ``<part>`` counts the files of one run: at ``max_bytes``
the run goes on in the next part, which begins with the same config record (and the scans the
next cycles need), so every file replays on its own. ``.jsonl`` files of earlier versions in the
folder count as runs too (retention, classification, replay); ``cfu-onboard log-to-jsonl``
writes a log in that form.

What a crash loses: chunks are zstd-compressed and a chunk reaches the disk (file flush, no
fsync) at every record other than a scan or a pose, as the JSON-lines log did: a killed process
loses the scans and poses since the last cycle. A torn file (no summary section: the process
died) is read record by record up to the tear (:func:`read_records`); it classifies as a crash
and replays up to there.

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

import io
import json
import logging
import os
import re
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from . import channels as ch
from .channels import b64_f32 as _b64_f32
from .channels import scan_arrays

__all__ = ["LINK_NAME", "RunLog", "classify_run", "read_records", "resolve_log", "run_files", "scan_arrays"]

log = logging.getLogger(__name__)

LINK_NAME = "run.mcap"
_NAME = re.compile(r"^run-(\d+)-(\d{8}T\d{6}Z|legacy)-(\d+)\.(mcap|jsonl)$")
_TAIL_BYTES = 1 << 18  # a JSON-lines log's summary is its last record; a torn or busy tail is read this far back
# The scans re-written at the head of a new part: a cycle plans from the latest scan or the one before.
_CARRIED_SCANS = 3
_UNFLUSHED = ("scan", "pose")  # written at the sensors' rates; every other record goes to the disk at once
_CHUNK_BYTES = 1 << 20  # a chunk ends at this size (uncompressed) at the latest, and at every record not in _UNFLUSHED
# Bytes a part's summary section takes at most beyond its schemas and channels: per chunk (its
# index: offsets, times, one entry per channel) and once (statistics, offsets, footer).
_SUMMARY_PER_CHUNK = 80 + 10 * (len(ch.CHANNELS) + 1)
_SUMMARY_FIXED = 2048
_MAGIC = b"\x89MCAP0\r\n"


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
    """The run log files in ``folder`` (MCAP and earlier JSON lines), oldest first (by start, then part)."""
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


def resolve_log(path: str | Path) -> Path:
    """The log file ``path`` names: a part itself, the ``run.mcap`` link, or a run folder (its
    link, else its newest part). FileNotFoundError saying what was looked for."""
    p = Path(path)
    if p.is_dir():
        for name in (LINK_NAME, "run.jsonl"):
            if (p / name).exists():
                return (p / name).resolve()
        files = run_files(p)
        if not files:
            raise FileNotFoundError(f"{p}: no run log in this folder (no {LINK_NAME}, no run-*.mcap or run-*.jsonl)")
        return files[-1].path
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such run log")
    return p.resolve()


# -- reading ----------------------------------------------------------------------------------------

def _is_mcap(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def _finished(f) -> bool:
    """Whether an MCAP file ends with its footer and magic (it was closed, not torn)."""
    try:
        f.seek(-len(_MAGIC), io.SEEK_END)
        return f.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def _stream_messages(f, topics: set[str] | None) -> Iterator[tuple[str, int, bytes]]:
    """``(topic, log time, data)`` of every message in file order, read record by record from
    the start: what a torn file holds before its tear (a cut or corrupt chunk ends it)."""
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    names: dict[int, str] = {}
    f.seek(0)
    records = StreamReader(f, emit_chunks=True).records
    while True:
        try:
            record = next(records)
            inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - the tear: a cut record or chunk (mcap's EndOfFile, struct.error, a decompressor's error)
            log.debug("run log %s: read up to a tear (%s: %s)", getattr(f, "name", f), type(exc).__name__, exc)
            return
        for r in inner:
            if isinstance(r, Channel):
                names[r.id] = r.topic
            elif isinstance(r, Message):
                topic = names.get(r.channel_id, "")
                if topics is None or topic in topics:
                    yield topic, r.log_time, r.data


def iter_messages(path: str | Path, topics: set[str] | None = None, reverse: bool = False) -> Iterator[tuple[str, int, bytes]]:
    """``(topic, log time [ns], data)`` of a run-log MCAP's messages (only ``topics``, if given),
    in the order written (a closed file through its index, a torn one forwards up to the tear).
    ``reverse``: last first, by log time (one channel's never go back: :class:`_Part`)."""
    with open(path, "rb") as f:
        if _finished(f):
            from mcap.reader import make_reader

            try:
                reader = make_reader(f)
                summary = reader.get_summary()
            except Exception:  # noqa: BLE001 - a damaged summary: read it as a torn file
                summary = None
            if summary is not None and summary.chunk_indexes:
                yield from ((c.topic, m.log_time, m.data) for _, c, m in
                            reader.iter_messages(topics=None if topics is None else sorted(topics), log_time_order=reverse, reverse=reverse))
                return
        rows = _stream_messages(f, topics)
        yield from (reversed(list(rows)) if reverse else rows)


def _json_rows(data: bytes) -> list[dict]:
    rows = []
    for line in data.split(b"\n"):
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue  # a cut first line, a torn last one
        if isinstance(row, dict):
            rows.append(row)
    return rows


def read_records(path: str | Path) -> list[dict]:
    """The records of a run log, in the order written: an MCAP part's ``/cfu/record`` channel (up
    to the tear of a file a crash left) or a JSON-lines file of earlier versions (up to a torn line)."""
    path = Path(path)
    if _is_mcap(path):
        return [json.loads(data) for _, _, data in iter_messages(path, {ch.RECORD_CHANNEL.topic})]
    rows = []
    for line in path.read_bytes().splitlines():
        if line.strip():
            try:
                rows.append(json.loads(line))
            except (json.JSONDecodeError, UnicodeDecodeError):
                break  # a torn last line
    return rows


def _tail_records(path: Path) -> list[dict]:
    """The last records of a log, enough to find its summary and last cycle."""
    if _is_mcap(path):
        rows = []
        for _, _, data in iter_messages(path, {ch.RECORD_CHANNEL.topic}, reverse=True):
            rows.append(json.loads(data))
            if rows[-1].get("type") == "cycle" or len(rows) >= 256:  # the last cycle comes before the summary
                break
        return rows[::-1]
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - _TAIL_BYTES))
            return _json_rows(f.read())
    except OSError:
        return []


def _config_record(path: Path, lines: int = 3) -> dict | None:
    """A part's config record: its first record, or one of the first few (the simulator writes
    its own record before it)."""
    try:
        if _is_mcap(path):
            with open(path, "rb") as f:
                for i, (_, _, data) in enumerate(_stream_messages(f, {ch.RECORD_CHANNEL.topic})):
                    row = json.loads(data)
                    if row.get("type") == "config":
                        return row
                    if i + 1 >= lines:
                        break
            return None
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
    try:
        rows = _tail_records(Path(last_part))
    except (OSError, ValueError):
        rows = []
    summary = next((r for r in reversed(rows) if r.get("type") == "summary"), None)
    if summary is None or summary.get("outcome") == "error":
        return "crash"
    last_cycle: dict = next((r for r in reversed(rows) if r.get("type") == "cycle"), {})
    faults = summary.get("faults") or {}
    if str(last_cycle.get("reason", "")).startswith("not armed: ") or any(str(k).startswith("fault:") and k != "fault:stale" for k in faults):
        return "fault"
    return "ok"


# -- writing ----------------------------------------------------------------------------------------

def _record_time_ns(kind: str, fields: dict) -> int | None:
    t = fields.get("t", fields.get("stamp_s"))
    try:
        return None if t is None else max(0, int(round(float(t) * 1e9)))
    except (TypeError, ValueError):
        return None


class _Part:
    """One MCAP file being written: its writer, channel ids and the size it will have when closed.

    The size is bounded from what is on the disk, the summary section still to come, and the open
    chunk at the worst compression ratio a chunk of this part has had, with a margin of 25 %
    (uncompressed before the first chunk): a part outgrows ``max_bytes`` only if a chunk
    compresses a quarter worse than every one before it."""

    def __init__(self, path: Path):
        from mcap.writer import CompressionType, Writer

        self.path = path
        self.stream = open(path, "wb")
        # Chunks end here (flush), never inside the writer, so the open chunk's size is known.
        self.writer = Writer(self.stream, chunk_size=1 << 62, compression=CompressionType.ZSTD)
        self.writer.start(profile="ros2", library="cfu-onboard")
        self.ids: dict[str, int] = {}
        self.last_ns: dict[int, int] = {}
        self.sequence = 0
        self.chunks = 0
        self.ratio = 1.0  # the worst compressed / uncompressed of a chunk so far, with the margin (1: none yet)
        schema_bytes = 0
        for c in ch.CHANNELS:
            sid = self.writer.register_schema(c.schema_name, "ros2msg", c.schema_text.encode())
            self.ids[c.topic] = self.writer.register_channel(c.topic, "cdr", sid)
            schema_bytes += len(c.schema_text) + len(c.schema_name) + 2 * len(c.topic) + 64
        rec = ch.RECORD_CHANNEL.topic
        self.ids[rec] = self.writer.register_channel(rec, "json", 0)
        self.pending = schema_bytes  # uncompressed bytes in the open chunk: the schemas and channels go out with the first
        self.summary_bytes = schema_bytes + _SUMMARY_FIXED  # and again in the summary section
        self._worst = 0.0
        self.head_bytes = self.bytes  # what it holds before its first record (its head: set again by RunLog._roll)

    def add(self, topic: str, ns: int, data: bytes) -> None:
        cid = self.ids[topic]
        ns = max(ns, self.last_ns.get(cid, 0))  # each channel's log times never go back (a late scan keeps its header stamp)
        self.last_ns[cid] = ns
        self.sequence += 1
        self.writer.add_message(cid, log_time=ns, data=data, publish_time=ns, sequence=self.sequence)
        self.pending += len(data) + 64  # (a message record's header and index entry: < 64 bytes)
        if self.pending > _CHUNK_BYTES:
            self.flush()

    def flush(self) -> None:
        """End the open chunk (compressed, with its message indexes) and flush the file."""
        before = self.stream.tell()
        self.writer.flush()
        if self.pending:
            self._worst = max(self._worst, (self.stream.tell() - before) / self.pending)
            self.ratio = min(1.0, 1.25 * self._worst)
            self.chunks += 1
        self.pending = 0

    def compressed(self, raw_bytes: int) -> int:
        """What ``raw_bytes`` more in the open chunk add to the file, at most (see the class docstring)."""
        return int(raw_bytes * self.ratio) + 1

    @property
    def bytes(self) -> int:
        """The size this file reaches if closed now (see the class docstring)."""
        return self.stream.tell() + self.compressed(self.pending) + self.summary_bytes + _SUMMARY_PER_CHUNK * (self.chunks + 1)

    def close(self) -> None:
        try:
            self.writer.finish()
        finally:
            self.stream.close()


class RunLog:
    """The MCAP record of a run that ``cfu-onboard replay`` reads back (module docstring).

    ``path``: ``<run folder>/run.mcap``, the link to the current part. ``subscribe(fn)``: ``fn(kind,
    record)`` after each record is written (the live view; ``record`` includes the cycle's
    :data:`onboard.channels.VIEW_KEY` arrays). A subscriber runs on the writer's thread (the
    control loop's): it must hand the record off and return, never block. One that raises is
    logged and dropped (a viewer's error never stops the log or the loop).
    """

    def __init__(self, path: str | Path, log_scans: bool = True, scan_decimation: int = 1, max_bytes: int = 64 << 20, *,
                 max_total_bytes: int = 384 << 20, clock=time.time, rollouts: bool = True, files: bool = True):
        if max_total_bytes < 3 * max_bytes:  # as LogSection checks: the current part, a first crash, one more
            raise ValueError(f"max_total_bytes {max_total_bytes} must hold 3 parts of max_bytes {max_bytes}")
        self.path = Path(path)
        self.folder = self.path.parent
        self.max_bytes = max_bytes
        self.max_total_bytes = max_total_bytes
        self.log_scans = log_scans
        self.scan_decimation = scan_decimation
        self.rollouts = rollouts  # False: no /cfu/rollouts in the file (subscribers still get them)
        # The run's clock [s], for the log time of a record without a time of its own (config, warm-up,
        # command, summary): set by the loop's owner (Runtime: monotonic; LockstepSim: simulated);
        # None: the latest time written.
        self.clock_s: Callable[[], float] | None = None
        self._scan_count = 0
        self._logged_scans: deque[int] = deque(maxlen=64)
        self._last_scans: deque[dict] = deque(maxlen=_CARRIED_SCANS)
        self._header_fields: dict | None = None
        self._subscribers: list[Callable[[str, dict], None]] = []
        self._last_ns = 0
        self.failed = False
        self._outcomes: dict[Path, tuple[str, dict | None]] = {}
        self._part: _Part | None = None
        if not files:  # records_only: nothing on the disk, the records reach the subscribers
            self.previous_outcome, self.run, self.part = None, 0, 0
            self.stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock()))
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        self._adopt_legacy()
        existing = run_files(self.folder)
        self.previous_outcome = self._judged(existing[-1].path)[0] if existing else None
        self.run = 1 + max((f.run for f in existing), default=0)
        self.stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock()))
        self.part = 0
        self._open_part()

    @classmethod
    def for_config(cls, run_dir: str | Path, section) -> RunLog:
        """The run log of a ``log:`` section (:class:`onboard.config.LogSection`) in ``run_dir``."""
        return cls(Path(run_dir) / LINK_NAME, section.log_scans, section.scan_decimation, section.max_bytes, max_total_bytes=section.max_total_bytes,
                   rollouts=section.rollouts)

    @classmethod
    def records_only(cls, section) -> RunLog:
        """A run log that writes no file (``log.run_dir`` empty): the same records reach its
        subscribers (the live view, ``--live``) and nothing else."""
        return cls(LINK_NAME, section.log_scans, section.scan_decimation, section.max_bytes, max_total_bytes=section.max_total_bytes,
                   files=False)

    @property
    def current(self) -> Path:
        """The part being written."""
        return self.folder / f"run-{self.run:05d}-{self.stamp}-{self.part:03d}.mcap"

    def subscribe(self, fn: Callable[[str, dict], None]) -> None:
        """Call ``fn(kind, record)`` after each record is written (see the class docstring)."""
        self._subscribers.append(fn)

    def _open_part(self) -> None:
        try:
            self._part = _Part(self.current)
        except OSError as exc:
            self._part = None
            self.failed = True
            log.error("run log %s: cannot open (%s); the run continues without a log", self.current, exc)
            return
        self._link()
        self._retain()

    def _link(self) -> None:
        """``run.mcap`` -> the current part (a relative link, so the folder can be copied)."""
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        try:
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.current.name)
            os.replace(tmp, self.path)
        except OSError as exc:
            log.warning("run log: cannot link %s to %s (%s)", self.path, self.current.name, exc)

    def _adopt_legacy(self) -> None:
        """Logs of the former namings become runs: ``run.jsonl``, ``run.jsonl.1`` .. ``.N`` (oldest
        last); the former link ``run.jsonl`` to a JSON-lines part goes (it would name an old run)."""
        old_link = self.folder / "run.jsonl"
        if old_link.is_symlink():
            old_link.unlink(missing_ok=True)
        legacy = [self.folder / f"run.jsonl.{i}" for i in range(100, 0, -1)]
        legacy.append(old_link)
        legacy = [p for p in legacy if p.exists() and not p.is_symlink()]
        if not legacy:
            return
        run = max((f.run for f in run_files(self.folder)), default=0)
        for p in legacy:
            run += 1
            os.replace(p, self.folder / f"run-{run:05d}-legacy-000.jsonl")

    def _judged(self, last_part: Path) -> tuple[str, dict | None]:
        """A finished run's outcome and config record, read once: a torn part is read whole, and
        a new part's retention runs on the control loop's thread."""
        got = self._outcomes.get(last_part)
        if got is None:
            got = self._outcomes[last_part] = (classify_run(last_part), _config_record(last_part))
        return got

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
                outcome, header = self._judged(parts[-1].path)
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

    def _encoded(self, kind: str, fields: dict, view) -> list[tuple[str, int, bytes]]:
        """One record as the messages it becomes: its JSON on the record channel and its ROS 2 messages."""
        line = json.dumps({"type": kind, **fields}, separators=(",", ":")).encode()
        t_ns = _record_time_ns(kind, fields)
        if t_ns is None and self.clock_s is not None:
            t_ns = max(0, int(round(self.clock_s() * 1e9)))
        ns = self._last_ns if t_ns is None else t_ns
        self._last_ns = max(self._last_ns, ns)
        if view is not None and not self.rollouts:
            view = {k: v for k, v in view.items() if k not in ("rollouts_xy", "rollout_costs")}
        record = fields if view is None else {**fields, ch.VIEW_KEY: view}
        return [(ch.RECORD_CHANNEL.topic, ns, line)] + [(topic, stamp, ch.encode(topic, msg))
                                                         for topic, stamp, msg in ch.messages(kind, record, default_stamp_ns=ns)]

    def write(self, kind: str, **fields) -> None:
        """Log a record of ``kind`` (its fields JSON-ready; a cycle's :data:`onboard.channels.VIEW_KEY`
        arrays, if any, go to the ROS 2 channels only)."""
        view = fields.pop(ch.VIEW_KEY, None)
        if not self.failed and self._part is not None:
            try:
                msgs = self._encoded(kind, fields, view)
                size = self._part.compressed(sum(len(data) + 64 for *_, data in msgs)) + _SUMMARY_PER_CHUNK
                if self._part.bytes + size > self.max_bytes and self._part.bytes > self._part.head_bytes:  # a part holds more than its head
                    self._roll()
                for topic, ns, data in msgs:
                    self._part.add(topic, ns, data)
                if kind not in _UNFLUSHED:  # a killed process loses at most the scans and poses since the last cycle
                    self._part.flush()
            except OSError as exc:
                self.failed = True
                log.error("run log %s: write failed (%s); the run continues without a log", self.current, exc)
        if kind == "scan":
            self._last_scans.append(fields)
        if self._subscribers:
            record = fields if view is None else {**fields, ch.VIEW_KEY: view}
            for fn in list(self._subscribers):
                try:
                    fn(kind, record)
                except Exception:  # noqa: BLE001 - a viewer's error never stops the log or the loop
                    log.exception("run log subscriber %r failed on a %s record: it gets no more records", fn, kind)
                    self._subscribers.remove(fn)

    def _roll(self) -> None:
        """The next part: the config record again (naming the part it continues) and the latest
        scans, so that it replays on its own."""
        previous = self.current.name
        assert self._part is not None
        self._part.close()
        self.part += 1
        self._open_part()
        if self._part is None:
            raise OSError(f"cannot open {self.current}")
        head = []
        if self._header_fields is not None:
            head.extend(self._encoded("config", dict(part=self.part, continues=previous, **self._header_fields), None))
        for scan in self._last_scans:
            head.extend(self._encoded("scan", scan, None))
        for topic, ns, data in head:
            self._part.add(topic, ns, data)
        self._part.flush()
        self._part.head_bytes = self._part.bytes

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
        """End the part: its summary section (indexes, statistics) and footer."""
        part, self._part = self._part, None  # nothing more is written
        if part is not None:
            try:
                part.close()
            except OSError as exc:
                log.error("run log %s: close failed (%s)", part.path, exc)


def to_jsonl(path: str | Path, out: str | Path) -> int:
    """Write a run log's records as JSON lines (the form of earlier versions); the number written."""
    rows = read_records(path)
    with open(out, "w") as f:
        for r in rows:
            f.write(json.dumps(r, separators=(",", ":")) + "\n")
    return len(rows)
