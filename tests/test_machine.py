"""What a benchmark number was measured on, and measurements in a fresh process."""

import os

from cfu.machine import describe, in_fresh_process


def test_a_measurement_runs_in_its_own_process_and_errors_come_back_as_rows():
    assert in_fresh_process(os.getpid) != os.getpid()
    row = in_fresh_process(int, "not a number")
    assert row["error"].startswith("ValueError")


def test_the_machine_header_names_the_cpu_cores_and_load():
    d = describe()
    assert d["cpu"] and d["cores"] >= 1 and len(d["load_avg"]) == 3
