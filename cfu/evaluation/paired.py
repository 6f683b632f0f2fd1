"""Paired comparison of controllers: every controller drove the same tasks with the same seeds.

For two controllers A and B at one budget, the pairs are the episodes (task, trial) that both
ran. Each pair is concordant (both succeed, neither does) or discordant (only A, only B); the
paired difference of success rates is ``(only A - only B) / n``, and under the null hypothesis
"A and B are equally good" each discordant pair goes either way with probability 1/2, so the
exact two-sided sign test (a binomial test over the discordant pairs, McNemar's exact test) gives
its p-value. Concordant pairs carry no information about the difference.
"""

from __future__ import annotations

import math
from collections import defaultdict
from itertools import combinations

import numpy as np

from .labels import CONTROLLER_ORDER

__all__ = ["sign_test_p", "paired_counts", "navigation_summary", "NAVIGATION_BAR", "navigation_bar"]

#: The margins CFU-MPPI must hold over each baseline at every budget to settle the question
#: (the acceptance the learned sampler is held to): (baseline, at least this many points ahead, with p below this or None).
NAVIGATION_BAR = (("cu-mppi", 5.0, 0.05), ("mppi", 15.0, None))


def sign_test_p(only_a: int, only_b: int) -> float:
    """Exact two-sided sign-test p-value of ``only_a`` vs ``only_b`` discordant pairs (1 for none)."""
    from scipy.stats import binomtest

    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(only_a, n, 0.5, alternative="two-sided").pvalue)


def paired_counts(success_a: dict, success_b: dict) -> dict:
    """Counts over the pairs present in both ``{pair id: success}`` maps."""
    common = sorted(set(success_a) & set(success_b))
    a = np.array([success_a[k] for k in common], bool)
    b = np.array([success_b[k] for k in common], bool)
    both, only_a, only_b, neither = int((a & b).sum()), int((a & ~b).sum()), int((~a & b).sum()), int((~a & ~b).sum())
    n = len(common)
    return {
        "n": n,
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "neither": neither,
        "success_a_pct": 100.0 * a.mean() if n else math.nan,
        "success_b_pct": 100.0 * b.mean() if n else math.nan,
        "diff_pts": 100.0 * (only_a - only_b) / n if n else math.nan,
        "p_value": sign_test_p(only_a, only_b),
    }


def _order(controllers) -> list[str]:
    known = [c for c in CONTROLLER_ORDER if c in controllers]
    return known + sorted(c for c in controllers if c not in known)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.nan


def navigation_summary(rows: list[dict]) -> dict:
    """Per group ``"<suite>|<route>|<perception>"`` (and ``"all|..."`` pooling the suites when there
    are several): per controller and budget the success, collision and timeout rates and the
    median cycle time; per budget every controller pair's paired counts and sign test.

    ``rows``: episode rows with ``suite, route, perception, map, task, trial, controller, budget,
    outcome, cycle_ms_median, path_length_m``.
    """
    grouped: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        grouped[f"{r['suite']}|{r['route']}|{r['perception']}"].append(r)
    suites_per_mode: dict[str, set] = defaultdict(set)
    for g in grouped:
        suite, mode = g.split("|", 1)
        suites_per_mode[mode].add(suite)
    for mode, suites in suites_per_mode.items():
        if len(suites) > 1:
            grouped[f"all|{mode}"] = [r for s in sorted(suites) for r in grouped[f"{s}|{mode}"]]
    return {g: _group_summary(rs) for g, rs in grouped.items()}


def _group_summary(rows: list[dict]) -> dict:
    per: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for r in rows:
        per[(r["controller"], int(r["budget"]))].append(r)
    controllers = _order({c for c, _ in per})
    budgets = sorted({b for _, b in per})
    cells: dict = {}
    for (c, b), rs in per.items():
        outcomes = [r["outcome"] for r in rs]
        lengths = [r["path_length_m"] for r in rs if r["outcome"] == "success"]
        cells.setdefault(c, {})[str(b)] = {
            "episodes": len(rs),
            "success_pct": 100.0 * outcomes.count("success") / len(rs),
            "collision_pct": 100.0 * outcomes.count("collision") / len(rs),
            "timeout_pct": 100.0 * outcomes.count("timeout") / len(rs),
            "cycle_ms_median": _median([r["cycle_ms_median"] for r in rs]),
            "path_length_m": float(np.mean(lengths)) if lengths else math.nan,
        }
    pairs = []
    for b in budgets:
        success = {c: {(r["suite"], r["map"], r["task"], r["trial"]): r["outcome"] == "success" for r in per.get((c, b), [])} for c in controllers}
        cycle = {c: {(r["suite"], r["map"], r["task"], r["trial"]): r["cycle_ms_median"] for r in per.get((c, b), [])} for c in controllers}
        for a, o in combinations(controllers, 2):
            if not success[a] or not success[o]:
                continue
            counts = paired_counts(success[a], success[o])
            common = set(success[a]) & set(success[o])
            pairs.append({
                "a": a,
                "b": o,
                "budget": b,
                **counts,
                "cycle_a_ms": _median([cycle[a][k] for k in common]),
                "cycle_b_ms": _median([cycle[o][k] for k in common]),
            })
    return {"controllers": controllers, "budgets": budgets, "cells": cells, "pairs": pairs, "bar": navigation_bar(pairs)}


def navigation_bar(pairs: list[dict], subject: str = "cfu-mppi") -> dict | None:
    """:data:`NAVIGATION_BAR` checked on a group's pairs: per budget and baseline the paired
    difference, its p-value and whether both margins hold; ``met`` when they hold at every budget
    for every baseline (None when the group lacks ``subject`` or a baseline)."""
    by = {(p["a"], p["b"], p["budget"]): p for p in pairs}
    budgets = sorted({p["budget"] for p in pairs})
    checks = []
    for b in budgets:
        for base, min_pts, max_p in NAVIGATION_BAR:
            p = by.get((subject, base, b))
            if p is None:
                return None
            ok = p["diff_pts"] >= min_pts and (max_p is None or p["p_value"] < max_p)
            checks.append({"budget": b, "baseline": base, "min_pts": min_pts, "max_p": max_p,
                           "diff_pts": p["diff_pts"], "p_value": p["p_value"], "met": bool(ok)})
    if not checks:
        return None
    return {"subject": subject, "checks": checks, "met": all(c["met"] for c in checks)}
