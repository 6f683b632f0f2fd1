#!/usr/bin/env bash
# Run a command on a slower computer: a CPU quota for it (cgroup v1 or v2 cpu controller), or
# one core shared with a busy process. For the real-time issue's proof that the main job still
# reaches its goal when the machine is 2x or 3x slower. Needs root for the cgroup.
#
#   scripts/slowdown.sh quota 3 make sim        # 1/3 of one core for the whole process tree
#   scripts/slowdown.sh share 2 make sim        # pinned to one core beside a busy loop (~1/2 of it)
#   scripts/slowdown.sh robot-quota 3 make sim  # 1/3 of one core for the robot's computer only
#
# `quota` throttles the simulated world too: in `make sim` the fake LiDAR, the fake Vicon, the fake
# ECU and the plant run in a process of their own (onboard.sim_world), but in the same cgroup, and
# under 1/3 of a core they fall behind (partial LiDAR revolutions, Vicon below its rate), which a
# slower computer on the robot would not do. `robot-quota` (cgroup v1, where threads can be placed
# one by one) moves the threads named fake-* and sim-* (the world's main thread is sim-world; see
# drivers._util.name_os_thread) back out of the quota as they appear; what stays throttled is what
# runs on the robot: the event loop with the drivers, the plan and the deadman.
set -euo pipefail
mode=$1; factor=$2; shift 2
period=100000
quota=$((period / factor))
v1=/sys/fs/cgroup/cpu

v1_group() {  # a cgroup v1 cpu group at the quota: its path
  local cg=$v1/cfu-slowdown-$$
  mkdir -p "$cg"
  echo "$period" > "$cg/cpu.cfs_period_us"
  echo "$quota" > "$cg/cpu.cfs_quota_us"
  echo "$cg"
}

run_in() {  # run_in CGROUP COMMAND...: the command (and all it starts) in the group
  local cg=$1; shift
  bash -c "echo \$\$ > $cg/cgroup.procs; exec \"\$@\"" _ "$@"
}

case "$mode" in
  quota)
    if [ -d "$v1" ] && [ -w "$v1" ]; then   # cgroup v1
      cg=$(v1_group)
      trap 'rmdir "$cg" 2>/dev/null || true' EXIT
      echo "cpu quota $quota/$period us (1/$factor of one core): $cg" >&2
    else                                     # cgroup v2
      cg=/sys/fs/cgroup/cfu-slowdown-$$
      mkdir -p "$cg"
      echo "$quota $period" > "$cg/cpu.max"
      trap 'rmdir "$cg" 2>/dev/null || true' EXIT
      echo "cpu.max $quota $period (1/$factor of one core): $cg" >&2
    fi
    run_in "$cg" "$@"
    ;;
  robot-quota)
    if [ ! -w "$v1/tasks" ]; then
      echo "robot-quota needs a writable cgroup v1 cpu controller at $v1 (threads are moved one by one)" >&2
      exit 2
    fi
    cg=$(v1_group)
    (
      while [ -d "$cg" ]; do   # bash builtins only: no process per thread and round
        mapfile -t tids < "$cg/tasks" 2>/dev/null || tids=()
        for tid in "${tids[@]}"; do
          comm=
          read -r comm < "/proc/$tid/comm" 2>/dev/null || continue
          case "$comm" in
            fake-*|sim-*) echo "$tid" > "$v1/tasks" 2>/dev/null || true ;;
          esac
        done
        sleep 0.1
      done
    ) &
    watcher=$!
    trap 'kill "$watcher" 2>/dev/null || true; sleep 0.2; rmdir "$cg" 2>/dev/null || true' EXIT
    echo "cpu quota $quota/$period us (1/$factor of one core) for all but the fake-*/sim-* threads: $cg" >&2
    run_in "$cg" "$@"
    ;;
  share)
    busy=()
    for _ in $(seq 2 "$factor"); do taskset -c 0 bash -c 'while :; do :; done' & busy+=($!); done
    trap 'kill "${busy[@]}" 2>/dev/null || true' EXIT
    echo "pinned to core 0 beside $((factor - 1)) busy loop(s)" >&2
    taskset -c 0 "$@"
    ;;
  *) echo "usage: $0 quota|robot-quota|share FACTOR COMMAND..." >&2; exit 2 ;;
esac
