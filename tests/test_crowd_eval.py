"""``cfu eval crowd``: episodes of the runtime among people, resumable, with paired tables."""

import importlib.util
import json

import pytest

from onboard.crowd_eval import CrowdEvalConfig, crowd_summary, crowd_table, run_crowd


def _row(seed, controller, variant, arrived, moving=0, reactive=False, density=0.1):
    return {"seed": seed, "reactive": reactive, "controller": controller, "variant": variant, "arrived": arrived,
            "contacts_moving": moving, "contacts_at_rest": 1, "closer_robot": moving, "closer_person": 1, "min_gap_m": 0.2,
            "stopped_s": 1.0, "time_to_goal_s": 20.0 if arrived else None, "time_s": 20.0 if arrived else 90.0,
            "outcome": "arrived" if arrived else "contact", "density_per_m2": density}


def test_the_summary_pairs_episodes_by_crossing():
    rows = [_row(s, "cfu-mppi", "people", s != 3) for s in range(6)] + [_row(s, "cfu-mppi", "static", s < 2, moving=int(s >= 2)) for s in range(6)]
    summary = crowd_summary(rows)
    groups = {(g["controller"], g["variant"]): g for g in summary["groups"]}
    assert groups[("cfu-mppi", "people")]["arrived"] == 5 and groups[("cfu-mppi", "static")]["episodes_with_moving_contact"] == 4
    (pair,) = summary["pairs"]
    a, b = ("people", "static") if pair["a"].endswith("people") else ("static", "people")
    only = {a: pair["arrived"]["only_a"], b: pair["arrived"]["only_b"]}
    assert only == {"people": 3, "static": 0}  # crossings 2, 4, 5 arrive only with people seen
    assert pair["arrived"]["n"] == 6
    table = crowd_table(summary)
    assert "| non-reactive | cfu-mppi | people | 6 | 5 (83 %)" in table


@pytest.mark.slow
def test_a_small_run_writes_rows_tables_and_plots_and_resumes(tmp_path):
    cfg = CrowdEvalConfig(crossings=1, reactive=(False,), controllers=("mppi",), variants=("people", "static"), time_limit_s=6.0,
                          budget=256, density_per_m2=0.3)
    keys, summary = run_crowd(cfg, tmp_path)
    folder = tmp_path / "crowd"
    rows = [json.loads(line) for line in (folder / "rows.jsonl").read_text().splitlines()]
    assert len(keys) == 3 and {r["controller"] for r in rows} == {"blind", "mppi"}
    blind = next(r for r in rows if r["controller"] == "blind")
    assert blind["outcome"] == "contact" and blind["contacts_moving"] == 1  # straight through a dense non-reactive stream
    for name in ("summary.json", "table.md", "rows.csv"):
        assert (folder / name).stat().st_size > 100
    plots = sorted((folder / "contacts").glob("*.png"))
    assert sum(len(r["contacts"]) for r in rows) > 0
    if importlib.util.find_spec("matplotlib"):  # the viz extra (the robot install has none: no plots)
        assert len(plots) == sum(len(r["contacts"]) for r in rows)
    # A rerun finds every episode done and runs none.
    keys2, summary2 = run_crowd(cfg, tmp_path)
    assert keys2 == keys and len((folder / "rows.jsonl").read_text().splitlines()) == len(rows)
    assert summary2["groups"] == summary["groups"]


def test_the_tables_count_arrivals_within_each_time():
    rows = [_row(s, "cfu-mppi", "people", True) | {"time_s": t, "time_limit_s": 180.0} for s, t in enumerate([25.0, 50.0, 100.0, 170.0])]
    rows += [_row(9, "cfu-mppi", "people", False) | {"time_s": 180.0, "time_limit_s": 180.0}]
    (g,) = crowd_summary(rows)["groups"]
    assert g["arrived_by_s"] == {"30": 1, "60": 2, "90": 2, "120": 3, "180": 4}  # 300 s is past the limit: not counted
    assert "| non-reactive | cfu-mppi | people | 1 | 2 | 2 | 3 | 4 |" in crowd_table(crowd_summary(rows))


def test_a_standing_robot_is_held_most_of_the_time_in_a_dense_crowd_that_does_not_react():
    """The feasibility bound the crowd tables print: the same crossing's crowd holds a robot
    standing at its midpoint (people known exactly) far longer when dense and non-reactive than when
    sparse, and hardly at all when people avoid it."""
    from cfu.costs import FootprintSpec
    from cfu.crowd import crossing_task, make_crowd
    from onboard.crowd_eval import standing_blocked
    from onboard.separation import SeparationConfig

    cfg = CrowdEvalConfig(time_limit_s=25.0)

    def held(density, reactive):
        task = crossing_task(1000, density_per_m2=density, reactive=reactive)
        return standing_blocked(cfg, task, make_crowd(task.crowd, task.grid), SeparationConfig(), FootprintSpec())

    dense, sparse, avoiding = held(0.3, False), held(0.05, False), held(0.3, True)
    assert dense > 0.6 and sparse < 0.35 and avoiding < 0.15
