"""The robot's safety limits: values that would switch a check off or widen it past what
docs/safety.md promises are refused in the robot's configuration (not ``--sim``).

Each :data:`LIMITS` entry is a dotted configuration key, a rule and why. A configuration that
breaks a rule is refused with the key, the value, the rule and how to override it named
(``cfu-onboard check-config`` and every start exit 2), unless the key is listed in the
configuration's ``unsafe_overrides:`` mapping with a reason::

    unsafe_overrides:
      lidar.min_valid_fraction: "bench test under a cover, 2026-12-24, J. Doe"

A mapping rather than a list: every override carries its reason, and the strict YAML loader
refuses a key listed twice. Every start and ``check-config`` print each override (stderr, the
journal) and the run log's config record lists them. An override of a key that is not in the
table, or whose value keeps to its limits, is refused too: no stale overrides that would let a
later edit through unnoticed.

Rules: ``> x``, ``>= x``, ``< x``, ``<= x``, ``== x``, ``!= x`` (numbers), ``true``, ``false``,
``non-empty``. Adding a limit is one line in :data:`LIMITS`; docs/safety.md lists the table
(``tests/test_unsafe_overrides.py`` keeps the two in step).
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from typing import Any

import yaml

from cfu.configuration import ConfigError

__all__ = ["LIMITS", "Breach", "Limit", "as_yaml", "breaches", "check_limits", "limits_table_markdown", "value_at"]


@dataclass(frozen=True)
class Limit:
    key: str  # dotted, as in the YAML
    rule: str  # see the module docstring
    why: str  # what breaking it costs

    def holds(self, value: Any) -> bool:
        rule = self.rule.strip()
        if rule in ("true", "false"):
            return value is (rule == "true")
        if rule == "non-empty":
            return len(value) > 0
        op, _, bound = rule.partition(" ")
        return _OPS[op](value, float(bound))


_OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le, "==": operator.eq, "!=": operator.ne}

# fmt: off
LIMITS: tuple[Limit, ...] = (
    Limit("lidar.min_valid_fraction", ">= 0.02", "0 switches the blind check off; below 2 % a cover that lets a few beams through reads as sight"),
    Limit("lidar.frozen_after_scans", "<= 3", "more identical scans before `lidar frozen` stretch its 0.45 s bound (100: 10 s blind on a stuck buffer)"),
    Limit("lidar.frozen_motion_m", "<= 0.1", "a larger motion before the frozen check applies lets a stuck scan drive that far"),
    Limit("lidar.motion_check", "true", "false: a stuck buffer with jitter, a scan that loses its walls or a sector gone dark drives the car (docs/safety.md)"),
    Limit("lidar.lost_fraction", "<= 0.5", "more of the predicted walls may vanish before `lidar walls lost` / `lidar dark sector`"),
    Limit("lidar.lost_min_deg", "<= 90", "a wider dark sector than this goes unnoticed"),
    Limit("lidar.stale_after_s", "<= 0.3", "a stalled LiDAR drives on the last scan this long"),
    Limit("lidar.min_range_m", "<= 0.3", "nearer returns are dropped: an obstacle that close is invisible"),
    Limit("pose.stale_after_s", "<= 0.3", "a lost pose drives on dead reckoning of the last one this long"),
    Limit("pose.jump_margin_m", "<= 0.3", "a pose may jump this far beyond the speed's reach in one frame unrefused"),
    Limit("pose.jump_speed_margin", "<= 1.0", "a pose may move this share faster than the robot can before it is a jump"),
    Limit("pose.vicon.allowed_sources", "non-empty", "empty accepts poses from any address on the network"),
    Limit("actuator.actuator.vesc.timeout_s", "<= 0.3", "the VESC drives on its last command this long after the computer stops (firmware default 1 s)"),
    Limit("actuator.actuator.vesc.timeout_brake_current_a", "> 0", "0 releases the motor on the VESC's own timeout: the car coasts (0.65-0.73 m from 1 m/s) when the computer dies"),
    Limit("actuator.actuator.vesc.brake_current_a", "> 0", "every brake of the safety layer is this current: 0 brakes nothing"),
    Limit("actuator.actuator.generic.timeout_s", "<= 0.3", "the motor controller drives on its last command this long after the computer stops"),
    Limit("safety.deadman_timeout_s", "<= 0.25", "a hung loop's last command drives this long before the deadman brakes"),
    Limit("safety.max_failed_cycles", "<= 10", "failing plans in a row (each braked) before `cycle errors` latches for a person"),
    Limit("safety.max_steer_rate_radps", "<= 5.0", "a faster steering rate than the plans are checked for (control.plan_steer_rate)"),
    Limit("safety.max_speed_step_mps", "<= 0.5", "a larger speed change a period than the separation and approach limits assume"),
    Limit("safety.brake_on_arrival", "true", "false leaves the motor driving at the goal"),
    Limit("safety.separation.enabled", "true", "false switches the speed and separation monitor near people off"),
    Limit("safety.separation.reaction_s", ">= 0.2", "a shorter reaction than a revolution, a cycle and the actuator lets the robot closer to people than it can stop"),
    Limit("safety.separation.brake_decel_mps2", "<= 3.0", "a harder braking than the robot surely brakes at lets it closer to people than it can stop"),
    Limit("control.tracker.enabled", "true", "false: no people tracks, so no separation monitor and no dynamic_obstacle critic"),
    Limit("control.collision_approach_decel_mps2", "> 0", "0 switches off the cap that stops short of a collision the best plan cannot avoid"),
    Limit("control.overload.max_latency_periods", "<= 3.0", "plans this many periods old are still executed"),
    Limit("control.overload.latch_after_s", "<= 10.0", "a compute overload brakes (and plans at the floor) this long before it latches for a person"),
    Limit("actuator.actuator.vesc.status_max_age_s", "> 0", "0 expects no STATUS: a VESC that stops reporting is no fault, and the pose has no wheels to be checked against"),
    Limit("pose.jump_window_s", ">= 0.1", "0 compares each pose with the last one only: steps under the per-frame limit walk the pose anywhere"),
    Limit("pose.wheels_check", "true", "false: a pose that drifts or walks within the per-frame jump limit drives the car (nothing compares it with the wheels)"),
    Limit("pose.wheels_abs_m", "<= 0.2", "a pose may disagree with the wheels this far (plus the proportional term) unrefused"),
    Limit("pose.wheels_fraction", "<= 0.25", "a pose may disagree with the wheels by this share of their path unrefused"),
    Limit("safety.rearm_hold_s", ">= 0.5", "a re-arm may clear a fault whose cause was seen this recently (a flood of re-arms defeats latching)"),
)
# fmt: on


def as_yaml(value: Any) -> str:
    """A value as the YAML file writes it (``false``, ``[]``, ``0.25``)."""
    if isinstance(value, tuple):
        value = list(value)
    text = yaml.safe_dump(value, default_flow_style=True).strip()
    return text.removesuffix("...").strip()


def value_at(config: Any, key: str) -> Any:
    """The value at a dotted key (``actuator.actuator.vesc.timeout_s``) of a configuration."""
    value = config
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _applies(config: Any, key: str) -> bool:
    """A protocol's keys apply only when the actuator speaks it."""
    for protocol in ("vesc", "generic"):
        if key.startswith(f"actuator.actuator.{protocol}."):
            return config.actuator.actuator.protocol == protocol
    return True


@dataclass(frozen=True)
class Breach:
    limit: Limit
    value: Any
    reason: str | None  # the unsafe_overrides reason, None: not overridden

    def describe(self) -> str:
        return f"{self.limit.key}: {as_yaml(self.value)} breaks the limit {self.limit.rule} ({self.limit.why})"


def breaches(config: Any) -> list[Breach]:
    """Every limit the configuration breaks, with its override reason where it has one."""
    overrides = getattr(config, "unsafe_overrides", {}) or {}
    out = []
    for limit in LIMITS:
        if not _applies(config, limit.key):
            continue
        value = value_at(config, limit.key)
        if not limit.holds(value):
            out.append(Breach(limit, value, overrides.get(limit.key)))
    return out


def check_limits(config: Any) -> list[Breach]:
    """Refuse a robot configuration that breaks a limit without an override, or that lists a
    stale override; returns the overridden breaches (to be printed by the caller)."""
    overrides = getattr(config, "unsafe_overrides", {}) or {}
    keys = {limit.key for limit in LIMITS}
    for key, reason in overrides.items():
        if key not in keys:
            raise ConfigError(f"unsafe_overrides.{key}", f"not a key with a safety limit (one of {sorted(keys)})")
        if not isinstance(reason, str) or not reason.strip():
            raise ConfigError(f"unsafe_overrides.{key}", "needs a reason (who, why, until when)")
    found = breaches(config)
    refused = [b for b in found if b.reason is None]
    if refused:
        b = refused[0]
        more = f" (also: {', '.join(r.limit.key for r in refused[1:])})" if refused[1:] else ""
        raise ConfigError(b.limit.key, f"{as_yaml(b.value)} breaks the safety limit {b.limit.rule}: {b.limit.why}. Keep to the limit, or list "
                          f"`{b.limit.key}: \"<reason>\"` under unsafe_overrides: (printed at every start){more}")
    broken = {b.limit.key for b in found}
    for key in overrides:
        if key not in broken:
            value = value_at(config, key) if _applies(config, key) else "(not used by this actuator protocol)"
            raise ConfigError(f"unsafe_overrides.{key}", f"the value {as_yaml(value)} keeps to its limits: remove the stale override")
    return found


def limits_table_markdown() -> str:
    """The table as docs/safety.md shows it."""
    rows = ["| key | limit | why |", "|---|---|---|"]
    rows += [f"| `{limit.key}` | {limit.rule} | {limit.why} |" for limit in LIMITS]
    return "\n".join(rows)
