#!/usr/bin/env python3
"""Write the simulated worlds in config/worlds as ROS map_server YAML + PGM (run from the repo root).

s_turn: a 10 m x 6 m walled hall at 0.05 m: two staggered walls force an S through the middle
(over the first, under the second), and boxes clutter the way, like the paper's real-robot
course (start bottom left, goal bottom right).
"""

from pathlib import Path

import numpy as np

RES = 0.05


def rect(occ, x0, y0, x1, y1):
    h = occ.shape[0]
    c0, c1 = int(round(x0 / RES)), int(round(x1 / RES))
    r0, r1 = h - int(round(y1 / RES)), h - int(round(y0 / RES))
    occ[max(r0, 0) : r1, max(c0, 0) : c1] = True


def s_turn() -> np.ndarray:
    w, h = 10.0, 6.0
    occ = np.zeros((int(h / RES), int(w / RES)), bool)
    for r in ((0, 0, w, 0.1), (0, h - 0.1, w, h), (0, 0, 0.1, h), (w - 0.1, 0, w, h)):
        rect(occ, *r)
    rect(occ, 3.4, 0.0, 3.6, 2.8)  # first wall from the floor: pass it above
    rect(occ, 6.6, 3.2, 6.8, 6.0)  # second wall from the ceiling: pass it below
    for x, y, s in ((2.0, 4.4, 0.3), (4.6, 1.0, 0.35), (5.0, 4.6, 0.3), (8.4, 4.0, 0.3), (5.4, 3.1, 0.25), (8.0, 2.6, 0.3)):
        rect(occ, x - s / 2, y - s / 2, x + s / 2, y + s / 2)
    return occ


def write(name: str, occ: np.ndarray, out: Path) -> None:
    img = np.where(occ, 0, 254).astype(np.uint8)
    h, w = img.shape
    (out / f"{name}.pgm").write_bytes(b"P5\n# cfu-onboard simulated world\n%d %d\n255\n" % (w, h) + img.tobytes())
    (out / f"{name}.yaml").write_text(
        f"image: {name}.pgm\nresolution: {RES}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )


if __name__ == "__main__":
    out = Path("config/worlds")
    out.mkdir(parents=True, exist_ok=True)
    write("s_turn", s_turn(), out)
    print("wrote", sorted(p.name for p in out.iterdir()))
