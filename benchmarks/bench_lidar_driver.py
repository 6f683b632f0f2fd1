"""Benchmark: CPU use of the RPLIDAR S2 driver at the full DenseBoost stream (32 kHz, 10 Hz, 3200 pts/rev).

The fake S2 runs in a separate process (``python -m drivers.rplidar.fake``) on a pseudo-terminal; this
process runs only the asyncio driver, so ``resource.getrusage(RUSAGE_SELF)`` measures the driver's own
CPU time (user + system, all threads of this process). Prints numbers; asserts nothing.

    python benchmarks/bench_lidar_driver.py [--seconds 20] [--read-interval-s 0.01]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

from drivers.rplidar import RPLidarConfig, RPLidarS2


def cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def cpu_split_s() -> tuple[float, float]:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime, ru.ru_stime


async def run(port: str, seconds: float, read_interval_s: float, warmup_s: float) -> None:
    cfg = RPLidarConfig(port=port, read_interval_s=read_interval_s)
    async with RPLidarS2(cfg) as lidar:
        scans = lidar.scans()
        # warm-up: first scans (start-up, partial revolution) are not measured
        t_end_warm = time.monotonic() + warmup_s
        async for _ in scans:
            if time.monotonic() >= t_end_warm:
                break
        st0 = lidar.stats
        t0, c0, (u0, s0) = time.monotonic(), cpu_s(), cpu_split_s()
        n_scans = 0
        n_points = 0
        async for scan in scans:
            n_scans += 1
            n_points += len(scan)
            if time.monotonic() - t0 >= seconds:
                break
        t1, c1, (u1, s1) = time.monotonic(), cpu_s(), cpu_split_s()
        st1 = lidar.stats
        await scans.aclose()
    wall = t1 - t0
    cpu = c1 - c0
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs")
    print(f"mode: {lidar.mode.name if lidar.mode else None} ({lidar.mode.sample_rate_hz:.0f} samples/s), "
          f"read_interval_s={read_interval_s}")
    print(f"measured for {wall:.2f} s wall")
    print(f"scans/s:        {n_scans / wall:.2f}")
    print(f"points/s:       {n_points / wall:.0f}  (points in delivered scans)")
    print(f"capsules/s:     {(st1.capsules - st0.capsules) / wall:.1f}")
    print(f"bytes/s:        {(st1.bytes_read - st0.bytes_read) / wall:.0f}")
    print(f"driver CPU:     {cpu:.3f} s = {100.0 * cpu / wall:.2f} % of one core "
          f"(user {100.0 * (u1 - u0) / wall:.2f} %, system {100.0 * (s1 - s0) / wall:.2f} %)")
    print(f"errors:         checksum {st1.checksum_errors}, sync {st1.sync_errors}, "
          f"timeouts {st1.timeouts}, reconnects {st1.reconnects}, scans dropped {st1.scans_dropped}, "
          f"revolutions discarded {st1.revolutions_discarded}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup-s", type=float, default=1.0)
    ap.add_argument("--read-interval-s", type=float, default=RPLidarConfig().read_interval_s)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        link = os.path.join(tmp, "rplidar")
        fake = subprocess.Popen(
            [sys.executable, "-m", "drivers.rplidar", "--link", link, "--points-per-rev", "3200", "--rate-hz", "10"],
            stdout=subprocess.PIPE, text=True,
        )
        try:
            port = fake.stdout.readline().strip()  # the fake prints its port once it is up
            if not port:
                print("fake S2 did not start", file=sys.stderr)
                return 1
            asyncio.run(run(port, args.seconds, args.read_interval_s, args.warmup_s))
        finally:
            fake.terminate()
            try:
                out, _ = fake.communicate(timeout=10)
                print(f"fake: {out.strip()}")
            except subprocess.TimeoutExpired:
                fake.kill()
                fake.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
