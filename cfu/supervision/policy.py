"""Max-flow policies per level, and a fast table lookup for sampling them.

:class:`PolicyTable` stores the rows ``[x, y, theta, p_1 .. p_A]`` of every level with a dense
cell volume as a perfect hash, so a lookup is one rounding and one gather per state. Lookups can
be restricted to one level (the C-Uniform sampler at its own dynamics) or span all levels, which
are disjoint, so any state maps to at most one row (the same sampler used at another speed or
time step). The reference searched the nearest stored state over all levels in raw
``(x, y, theta)`` without heading wrap; this is both exact and heading-aware.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Discretisation, SupervisionConfig

__all__ = ["PolicyTable"]

F32 = np.float32


@dataclass
class PolicyTable:
    """Tabulated action distributions over the cells of levels ``0..T-1``.

    Attributes:
        config: the dynamics and discretisation the table was computed for.
        cells: ``(N, 3)`` int cell indices ``(ix, iy, ith)``.
        level: ``(N,)`` level of each row.
        probs: ``(N, A)`` float32 action probabilities (rows sum to 1).
    """

    config: SupervisionConfig
    cells: np.ndarray
    level: np.ndarray
    probs: np.ndarray
    _row_of: np.ndarray = field(init=False, repr=False)
    _cdf: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.cells = np.asarray(self.cells, dtype=np.int64).reshape(-1, 3)
        self.level = np.asarray(self.level, dtype=np.int16).reshape(-1)
        self.probs = np.asarray(self.probs, dtype=F32).reshape(len(self.cells), self.config.n_actions)
        self.disc = Discretisation.for_config(self.config)
        self._row_of = np.full(self.disc.volume_size, -1, dtype=np.int32)
        flat, inside = self.disc.flat(self.cells)
        if not inside.all():
            raise ValueError("policy cells outside the discretisation volume")
        self._row_of[flat] = np.arange(len(self.cells), dtype=np.int32)
        cdf = np.cumsum(self.probs, axis=1, dtype=np.float64)
        cdf /= np.maximum(cdf[:, -1:], 1e-12)
        # A sentinel row (uniform) serves states that fall outside every stored cell.
        uniform = np.linspace(1.0 / self.config.n_actions, 1.0, self.config.n_actions)
        self._cdf = np.vstack([cdf, uniform]).astype(F32)

    def __len__(self) -> int:
        return len(self.cells)

    @property
    def states(self) -> np.ndarray:
        """Cell centres ``(N, 3)`` of the rows."""
        return self.disc.centre(self.cells)

    def rows(self) -> np.ndarray:
        """``(N, 3 + A)`` rows ``[x, y, theta, p_1 .. p_A]``."""
        return np.concatenate([self.states, self.probs], axis=1)

    def lookup(self, states: np.ndarray, level: int | None = None) -> np.ndarray:
        """Row index of each state's cell (``-1`` where there is none, or it is not at ``level``)."""
        flat, inside = self.disc.flat(self.disc.index(states))
        rows = np.where(inside, self._row_of[flat], -1)
        if level is not None:
            rows = np.where((rows >= 0) & (self.level[np.maximum(rows, 0)] == level), rows, -1)
        return rows

    def sample(self, states: np.ndarray, uniforms: np.ndarray, level: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Inverse-CDF sample one action bin per state (uniform over bins where no row exists).

        Returns ``(action index (K,), found mask (K,))``.
        """
        rows = self.lookup(states, level)
        cdf = self._cdf[np.where(rows >= 0, rows, len(self.cells))]
        idx = (cdf < np.asarray(uniforms, dtype=F32)[:, None]).sum(axis=1)
        return np.minimum(idx, self.config.n_actions - 1), rows >= 0

    # -- storage ---------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        import json
        from dataclasses import asdict

        np.savez_compressed(
            path,
            cells=self.cells.astype(np.int16),
            level=self.level.astype(np.int8),
            probs=self.probs.astype(F32),
            config=np.array(json.dumps(asdict(self.config))),
        )

    @classmethod
    def load(cls, path: str | Path) -> PolicyTable:
        import json

        with np.load(path, allow_pickle=False) as z:
            config = SupervisionConfig(**json.loads(str(z["config"])))
            return cls(config, z["cells"], z["level"], z["probs"])
