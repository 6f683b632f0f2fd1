#!/usr/bin/env python3
"""The exact open-space level sets of the CFU training settings: every one of the 31^t steering
sequences propagated (31^6 = 887 M states at the last level, in chunks), no representative
thinning. Writes tests/fixtures/open_space_exact.npz (the cells of each level) and prints how
many of them the default, thinned construction (cfu.supervision.levelsets) keeps per level.
Minutes of CPU; run from the repository root."""

import sys
import time

import numpy as np

from cfu.dynamics import wrap_angle
from cfu.supervision.config import Discretisation, SupervisionConfig
from cfu.supervision.levelsets import compute_level_sets

F32 = np.float32


def exact(config: SupervisionConfig, chunk: int = 1 << 18) -> list[np.ndarray]:
    disc = Discretisation.for_config(config)
    dth = config.heading_increments_rad.astype(F32)
    vdt = F32(config.step_m)
    level_of = np.full(disc.volume_size, -1, np.int8)
    start = np.zeros((1, 3), F32)
    level_of[disc.flat(disc.index(start))[0]] = 0
    levels = [disc.index(start)]
    states = start
    for t in range(1, config.steps + 1):
        t0 = time.time()
        reached = np.zeros(disc.volume_size, bool)
        nxt_all = []
        for s in range(0, len(states), chunk):
            r = states[s : s + chunk]
            th = wrap_angle(r[:, 2:3] + dth[None, :])
            nxt = np.empty((len(r), len(dth), 3), F32)
            nxt[..., 0] = r[:, 0:1] + vdt * np.cos(th)
            nxt[..., 1] = r[:, 1:2] + vdt * np.sin(th)
            nxt[..., 2] = th
            nxt = nxt.reshape(-1, 3)
            flat, inside = disc.flat(disc.index(nxt))
            reached[flat[inside]] = True
            if t < config.steps:
                nxt_all.append(nxt[inside])
        new = reached & (level_of == -1)
        level_of[new] = t
        levels.append(disc.unflat(np.flatnonzero(new)))
        if t < config.steps:
            states = np.concatenate(nxt_all)
        print(f"level {t}: {len(levels[-1])} cells from {len(states) if t < config.steps else 'all'} states ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    return levels


def main() -> None:
    config = SupervisionConfig()
    levels = exact(config)
    np.savez_compressed("tests/fixtures/open_space_exact.npz", **{f"L{t}": c.astype(np.int16) for t, c in enumerate(levels)})
    thinned = compute_level_sets(config)
    disc = Discretisation.for_config(config)
    for t, (e, th) in enumerate(zip(levels, thinned.cells)):
        fe, _ = disc.flat(e)
        ft, _ = disc.flat(th)
        keep = np.isin(fe, ft).mean() if len(fe) else 1.0
        extra = (~np.isin(ft, fe)).sum()
        print(f"L{t}: exact {len(e)} cells, thinned {len(th)}; kept {100 * keep:.2f} %, extra {extra}")


if __name__ == "__main__":
    main()
