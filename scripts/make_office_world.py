#!/usr/bin/env python3
"""Write config/worlds/office.{yaml,pgm}: a procedural indoor floor (rooms, a corridor, doors) for
the routed simulation (config/sim_route.yaml), and print a start/goal pair >= 15 m apart along a
route. Deterministic for the seed; run from the repository root."""

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from cfu.envs import IndoorSettings, generate_indoor_env
from cfu.maps import save_ros_map

SEED = int(sys.argv[1]) if len(sys.argv) > 1 else 7

settings = replace(IndoorSettings(), min_size_m=16.0, max_size_m=18.0, corridor_probability=1.0, tasks=1,
                   task_distance_m=(15.0, 24.0), task_max_detour=3.0, furniture_per_m2=0.03)
env = generate_indoor_env(np.random.default_rng([SEED, 42]), settings, "office")
out = save_ros_map(Path("config/worlds/office.yaml"), env.grid)
print(json.dumps({"world": str(out), "tasks": [[*t.start, *t.goal] for t in env.tasks], "size_m": env.meta["size_m"]}))
