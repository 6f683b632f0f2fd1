"""Compact storage of supervised scenes: shards of many scenes, written atomically.

A shard ``shard_XXXXX.npz`` holds, for each of its scenes, the local occupancy (bit-packed),
the policy rows (cell indices int16, level int8, probabilities float16) and the safe level sets
of every level including the last (for the uniformity metric), with per-scene offsets into the
concatenated arrays, and a JSON list of per-scene metadata (key, pose, counts, flow ratios,
timings). A job is resumable: scenes whose key is already in a shard are not recomputed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["SceneRecord", "ShardWriter", "iter_shards", "completed_keys", "load_records"]


@dataclass
class SceneRecord:
    """One supervised scene, as stored."""

    key: str
    occupancy: np.ndarray  # (H, W) bool
    policy_cells: np.ndarray  # (N, 3) int16
    policy_level: np.ndarray  # (N,) int8
    policy_probs: np.ndarray  # (N, A) float16
    safe_cells: np.ndarray  # (M, 3) int16
    safe_level: np.ndarray  # (M,) int8
    meta: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.occupancy.shape)


def _offsets(lengths: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


class ShardWriter:
    """Accumulate records and write a shard every ``scenes_per_shard`` scenes (and on close)."""

    def __init__(self, out_dir: str | Path, scenes_per_shard: int = 50):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.scenes_per_shard = scenes_per_shard
        self._pending: list[SceneRecord] = []
        existing = sorted(self.out_dir.glob("shard_*.npz"))
        self._next = 1 + max((int(p.stem.split("_")[1]) for p in existing), default=-1)

    def add(self, record: SceneRecord) -> None:
        self._pending.append(record)
        if len(self._pending) >= self.scenes_per_shard:
            self.flush()

    def flush(self) -> Path | None:
        if not self._pending:
            return None
        recs, self._pending = self._pending, []
        path = self.out_dir / f"shard_{self._next:05d}.npz"
        self._next += 1
        shape = recs[0].shape
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(
            tmp,
            occupancy=np.stack([np.packbits(r.occupancy.reshape(-1)) for r in recs]),
            shape=np.array(shape),
            policy_offsets=_offsets([len(r.policy_cells) for r in recs]),
            policy_cells=np.concatenate([r.policy_cells for r in recs]).astype(np.int16),
            policy_level=np.concatenate([r.policy_level for r in recs]).astype(np.int8),
            policy_probs=np.concatenate([r.policy_probs for r in recs]).astype(np.float16),
            safe_offsets=_offsets([len(r.safe_cells) for r in recs]),
            safe_cells=np.concatenate([r.safe_cells for r in recs]).astype(np.int16),
            safe_level=np.concatenate([r.safe_level for r in recs]).astype(np.int8),
            meta=np.array(json.dumps([{"key": r.key, **r.meta} for r in recs])),
        )
        os.replace(tmp, path)
        return path

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def iter_shards(directory: str | Path) -> Iterator[Path]:
    yield from sorted(Path(directory).glob("shard_[0-9]*[0-9].npz"))


def _read(path: Path) -> Iterator[SceneRecord]:
    with np.load(path, allow_pickle=False) as z:
        shape = tuple(int(v) for v in z["shape"])
        meta = json.loads(str(z["meta"]))
        po, so = z["policy_offsets"], z["safe_offsets"]
        occ = z["occupancy"]
        arrays = {k: z[k] for k in ("policy_cells", "policy_level", "policy_probs", "safe_cells", "safe_level")}
    n_px = shape[0] * shape[1]
    for i, m in enumerate(meta):
        key = m.pop("key")
        yield SceneRecord(
            key,
            np.unpackbits(occ[i])[:n_px].reshape(shape).astype(bool),
            arrays["policy_cells"][po[i] : po[i + 1]],
            arrays["policy_level"][po[i] : po[i + 1]],
            arrays["policy_probs"][po[i] : po[i + 1]],
            arrays["safe_cells"][so[i] : so[i + 1]],
            arrays["safe_level"][so[i] : so[i + 1]],
            m,
        )


def load_records(directory: str | Path) -> list[SceneRecord]:
    """Every record of every shard in ``directory`` (sorted by key)."""
    records = [r for p in iter_shards(directory) for r in _read(p)]
    return sorted(records, key=lambda r: r.key)


def completed_keys(directory: str | Path) -> set[str]:
    keys: set[str] = set()
    for p in iter_shards(directory):
        with np.load(p, allow_pickle=False) as z:
            keys.update(m["key"] for m in json.loads(str(z["meta"])))
    return keys
