"""The configuration loader (cfu.configuration) and the service unit that runs the robot on it."""

import math
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

import cfu.configuration as configuration
from cfu.configuration import MAX_CONFIG_BYTES, ConfigError, from_mapping, load_yaml, read_yaml

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "cfu-onboard.service"


@dataclass(frozen=True)
class Safety:
    deadman_timeout_s: float = field(default=0.35, metadata={"range": (0.01, 10.0)})
    max_speed_step_mps: float = 0.35
    auto_rearm: bool = False
    retries: int = 3


@dataclass(frozen=True)
class Control:
    rate_hz: float = field(default=10.0, metadata={"range": (1.0, 200.0)})
    goal_xy_m: tuple[float, float] | None = None
    protocol: Literal[1, 2] = 1
    mode: int = field(default=1, metadata={"choices": (1, 2)})
    # A float that may be .inf (e.g. "no limit"); NaN stays refused by the range.
    max_range_m: float = field(default=math.inf, metadata={"allow_nonfinite": True, "range": (0.0, None)})
    any_limit_m: float = field(default=math.inf, metadata={"allow_nonfinite": True})


@dataclass(frozen=True)
class Robot:
    safety: Safety = Safety()
    control: Control = Control()
    items: list[dict[str, int]] = field(default_factory=list)


def _write(tmp_path: Path, text: str, name: str = "robot.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_yaml(path, Robot)
    assert str(info.value).startswith(f"{path}: "), "every file error names the file first"
    assert info.value.path == path
    return info.value


# ----------------------------------------------------------------------------------------------
# Files: empty, duplicated keys, size, aliases, nesting, tags
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n# and another\n", "---\n", "~\n", "null\n"])
def test_empty_or_comment_only_file_is_refused(tmp_path, text):
    err = _load_error(_write(tmp_path, text))
    assert "empty configuration" in str(err)


def test_a_file_with_keys_loads_and_keeps_the_other_defaults(tmp_path):
    cfg = load_yaml(_write(tmp_path, "safety:\n  deadman_timeout_s: 0.2\n"), Robot)
    assert cfg.safety.deadman_timeout_s == 0.2
    assert cfg.safety.max_speed_step_mps == 0.35 and cfg.control == Control()


def test_duplicate_key_is_refused_with_dotted_key_and_both_lines(tmp_path):
    text = "safety:\n  deadman_timeout_s: 0.1\n  auto_rearm: false\n  deadman_timeout_s: 0.35\n"
    err = _load_error(_write(tmp_path, text))
    assert err.key == "safety.deadman_timeout_s"
    assert "duplicate key (lines 2 and 4)" in str(err)


def test_duplicate_section_is_refused(tmp_path):
    text = "safety:\n  deadman_timeout_s: 0.1\ncontrol:\n  rate_hz: 10.0\nsafety:\n  auto_rearm: true\n"
    err = _load_error(_write(tmp_path, text))
    assert err.key == "safety" and "lines 1 and 5" in str(err)


def test_duplicate_key_inside_a_list_and_a_flow_mapping_is_refused(tmp_path):
    path = _write(tmp_path, "items:\n  - {a: 1, b: 2}\n  - {a: 1, a: 2}\n")
    with pytest.raises(ConfigError, match=r"items\[1\]\.a: duplicate key \(lines 3 and 3\)"):
        read_yaml(path)
    # YAML spells the same key in several ways; they collide once constructed.
    with pytest.raises(ConfigError, match="duplicate key"):
        read_yaml(_write(tmp_path, "1: a\n0x1: b\n", "int_keys.yaml"))


def test_size_cap_is_checked_before_parsing(tmp_path, monkeypatch):
    text = "safety:\n  deadman_timeout_s: 0.2\n"
    path = _write(tmp_path, text + "#" * (MAX_CONFIG_BYTES - len(text)) + "\n")  # one byte over
    assert path.stat().st_size == MAX_CONFIG_BYTES + 1

    def no_parsing(*args, **kwargs):
        raise AssertionError("an oversized file was handed to the YAML parser")

    monkeypatch.setattr(configuration, "_StrictLoader", no_parsing)
    err = _load_error(path)
    assert f"larger than {MAX_CONFIG_BYTES} bytes" in str(err)


def test_size_cap_boundary(tmp_path):
    text = "safety:\n  deadman_timeout_s: 0.2\n"
    path = _write(tmp_path, text)
    assert read_yaml(path, max_bytes=len(text)) == {"safety": {"deadman_timeout_s": 0.2}}
    with pytest.raises(ConfigError, match="larger than"):
        read_yaml(path, max_bytes=len(text) - 1)


def test_billion_laughs_aliases_are_refused(tmp_path):
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    err = _load_error(_write(tmp_path, "\n".join(lines) + "\n"))
    assert err.key == "a1[0]" and "aliases are not allowed" in str(err) and "line 1" in str(err)


def test_scalar_alias_and_merge_key_are_refused(tmp_path):
    err = _load_error(_write(tmp_path, "safety:\n  deadman_timeout_s: &t 0.2\ncontrol:\n  rate_hz: *t\n"))
    assert err.key == "control.rate_hz" and "aliases" in str(err)
    err = _load_error(_write(tmp_path, "control:\n  <<: {rate_hz: 5.0}\n", "merge.yaml"))
    assert err.key == "control.<<" and "merge keys" in str(err)


def test_deep_nesting_is_refused_not_a_recursion_error(tmp_path):
    err = _load_error(_write(tmp_path, "a: " + "[" * 2000 + "]" * 2000 + "\n"))
    assert "nested deeper than" in str(err)


def test_unsafe_tags_are_refused(tmp_path):
    err = _load_error(_write(tmp_path, 'safety: !!python/object/apply:os.system ["echo pwned"]\n'))
    assert "not valid YAML" in str(err) and "python/object/apply" in str(err)


@pytest.mark.parametrize("text, kind", [("- safety\n- control\n", "list"), ("just words\n", "str"), ("42\n", "int")])
def test_top_level_must_be_a_mapping(tmp_path, text, kind):
    err = _load_error(_write(tmp_path, text))
    assert f"top level must be a mapping of keys, got {kind}" in str(err)


def test_syntax_error_and_unreadable_value_name_the_file(tmp_path):
    err = _load_error(_write(tmp_path, "control: [unclosed\n"))
    assert "not valid YAML" in str(err) and str(tmp_path / "robot.yaml") in str(err)
    # 5000 digits: Python's int() raises ValueError; it must not escape as a bare ValueError.
    err = _load_error(_write(tmp_path, "control:\n  rate_hz: " + "1" * 5000 + "\n", "digits.yaml"))
    assert type(err) is ConfigError and err.key == "control.rate_hz"
    err = _load_error(tmp_path / "missing.yaml")
    assert "cannot read" in str(err)
    for name, data in (("latin1_start.yaml", b"\xe9t\xe9: 1\n"), ("latin1_value.yaml", b"a: 1\nb: caf\xe9\n")):
        (tmp_path / name).write_bytes(data)
        assert "not valid YAML" in str(_load_error(tmp_path / name))


def test_schema_errors_name_the_file_and_the_dotted_key(tmp_path):
    err = _load_error(_write(tmp_path, "control:\n  rate_hz: 0.5\n"))
    assert err.key == "control.rate_hz" and str(err) == f"{tmp_path / 'robot.yaml'}: control.rate_hz: must be >= 1.0, got 0.5"
    err = _load_error(_write(tmp_path, "control:\n  ratehz: 5.0\n", "typo.yaml"))
    assert err.key == "control.ratehz" and "unknown key" in str(err)


def test_shipped_yaml_files_pass_the_strict_reader():
    for path in [*(ROOT / "config").glob("*.yaml"), *(ROOT / "config" / "worlds").glob("*.yaml")]:
        assert isinstance(read_yaml(path), dict), path


# ----------------------------------------------------------------------------------------------
# from_mapping: numbers and booleans
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("key", ["deadman_timeout_s", "max_speed_step_mps"])  # with and without a range
def test_non_finite_floats_are_refused(key, bad):
    with pytest.raises(ConfigError, match=rf"^safety\.{key}: must be finite"):
        from_mapping(Robot, {"safety": {key: bad}})


def test_non_finite_inside_a_tuple_names_the_element():
    with pytest.raises(ConfigError, match=r"^control\.goal_xy_m\[1\]: must be finite"):
        from_mapping(Robot, {"control": {"goal_xy_m": [1.0, math.inf]}})
    assert from_mapping(Robot, {"control": {"goal_xy_m": [1, 2.5]}}).control.goal_xy_m == (1.0, 2.5)


def test_a_field_may_allow_infinity_but_a_range_still_refuses_nan():
    cfg = from_mapping(Robot, {"control": {"max_range_m": math.inf, "any_limit_m": -math.inf}})
    assert cfg.control.max_range_m == math.inf and cfg.control.any_limit_m == -math.inf
    assert math.isnan(from_mapping(Robot, {"control": {"any_limit_m": math.nan}}).control.any_limit_m)
    with pytest.raises(ConfigError, match=r"^control\.max_range_m: must be a number in \[0\.0, None\], got nan"):
        from_mapping(Robot, {"control": {"max_range_m": math.nan}})
    with pytest.raises(ConfigError, match=r"^control\.max_range_m: must be >= 0\.0"):
        from_mapping(Robot, {"control": {"max_range_m": -math.inf}})


def test_integer_too_large_for_a_float_is_a_config_error():
    with pytest.raises(ConfigError, match=r"^control\.rate_hz: must be finite"):
        from_mapping(Robot, {"control": {"rate_hz": 10**400}})


@pytest.mark.parametrize("key", ["deadman_timeout_s", "max_speed_step_mps", "retries"])
@pytest.mark.parametrize("value", [True, False])
def test_booleans_are_not_numbers(key, value):
    with pytest.raises(ConfigError, match=rf"^safety\.{key}: expected an? (number|integer)"):
        from_mapping(Robot, {"safety": {key: value}})


@pytest.mark.parametrize("value", [0, 1, 1.0, "true", "yes"])
def test_numbers_and_strings_are_not_booleans(value):
    with pytest.raises(ConfigError, match=r"^safety\.auto_rearm: expected true/false"):
        from_mapping(Robot, {"safety": {"auto_rearm": value}})
    assert from_mapping(Robot, {"safety": {"auto_rearm": True}}).safety.auto_rearm is True


def test_floats_are_not_integers():
    with pytest.raises(ConfigError, match=r"^safety\.retries: expected an integer, got 3\.0"):
        from_mapping(Robot, {"safety": {"retries": 3.0}})


def test_true_is_not_one_in_literals_and_choices():
    assert from_mapping(Robot, {"control": {"protocol": 2, "mode": 2}}).control.protocol == 2
    with pytest.raises(ConfigError, match=r"^control\.protocol: must be one of \[1, 2\], got True"):
        from_mapping(Robot, {"control": {"protocol": True}})
    with pytest.raises(ConfigError, match=r"^control\.mode"):
        from_mapping(Robot, {"control": {"mode": True}})


def test_dotless_exponent_gets_a_hint(tmp_path):
    err = _load_error(_write(tmp_path, "safety:\n  deadman_timeout_s: 2e-1\n"))
    assert "write 2.0e-1" in str(err)
    assert load_yaml(_write(tmp_path, "safety:\n  deadman_timeout_s: 2.0e-1\n", "ok.yaml"), Robot).safety.deadman_timeout_s == 0.2


# ----------------------------------------------------------------------------------------------
# The systemd unit
# ----------------------------------------------------------------------------------------------


def _unit_settings(path: Path) -> dict[str, dict[str, list[str]]]:
    """``{section: {key: [values in order]}}``; systemd allows a key more than once."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        assert not line.endswith("\\"), f"{path}:{number}: continuation lines are not parsed by this test"
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, f"{path}:{number}: {raw!r}"
        key, _, value = line.partition("=")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def _words(values: list[str]) -> list[str]:
    return [word for value in values for word in shlex.split(value)]


def _under(path: str, parents: list[str]) -> bool:
    return any(Path(path) == Path(p) or Path(p) in Path(path).parents for p in parents)


@pytest.fixture(scope="module")
def service() -> dict[str, list[str]]:
    return _unit_settings(UNIT)["Service"]


@pytest.mark.parametrize(
    "key, value",
    [
        ("Type", "notify"),
        ("Restart", "on-failure"),
        ("KillSignal", "SIGINT"),
        ("NoNewPrivileges", "yes"),
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("PrivateTmp", "yes"),
        ("ProtectKernelTunables", "yes"),
        ("ProtectKernelModules", "yes"),
        ("ProtectKernelLogs", "yes"),
        ("ProtectControlGroups", "yes"),
        ("ProtectClock", "yes"),
        ("RestrictSUIDSGID", "yes"),
        ("RestrictNamespaces", "yes"),
        ("LockPersonality", "yes"),
        ("SystemCallArchitectures", "native"),
        ("UMask", "0027"),
    ],
)
def test_unit_keeps_its_hardening(service, key, value):
    assert service.get(key, [None])[-1] == value, f"{UNIT.name}: expected {key}={value}"


def test_unit_watchdog_is_set(service):
    assert float(service["WatchdogSec"][-1]) > 0


def test_unit_does_not_restart_on_a_bad_configuration(service):
    assert "2" in _words(service["RestartPreventExitStatus"])


def test_protect_clock_does_not_lock_out_the_lidar_and_gpu(service):
    # systemd < 253 turns ProtectClock's implied "DeviceAllow=char-rtc r" into an allow-list of
    # just that device: the unit must allow the serial (ttyUSB) and GPU character devices itself.
    rules = [value.split() for value in service.get("DeviceAllow", [])]
    assert any(rule[0] == "char-*" and "rw" in rule[1:] for rule in rules), rules
    assert service.get("DevicePolicy", ["auto"])[-1] == "auto"


def test_unit_makes_the_runtime_paths_writable(service, monkeypatch):
    writable = [f"/var/cache/{d}" for d in _words(service.get("CacheDirectory", []))]
    writable += [f"/var/lib/{d}" for d in _words(service.get("StateDirectory", []))]
    writable += _words(service.get("ReadWritePaths", []))
    hidden = _words(service.get("ReadOnlyPaths", [])) + _words(service.get("InaccessiblePaths", []))
    env = dict(word.split("=", 1) for word in _words(service.get("Environment", [])))

    # The C-Uniform table cache of the cu-* controllers: the code reads CFU_CACHE_DIR.
    from cfu.supervision.pipeline import default_cache_dir

    assert "CFU_CACHE_DIR" in env, "without it the cache falls back to ~/.cache, read-only under ProtectSystem=strict"
    monkeypatch.setenv("CFU_CACHE_DIR", env["CFU_CACHE_DIR"])
    robot = read_yaml(ROOT / "config" / "robot.yaml")
    needed = {
        "CFU_CACHE_DIR": str(default_cache_dir()),
        "model.session.trt_engine_cache_dir": robot["model"]["session"]["trt_engine_cache_dir"],
        "log.run_dir": robot["log"]["run_dir"],
    }
    for what, path in needed.items():
        assert _under(path, writable), f"{what} = {path} is not under a writable path {writable}"
        assert not _under(path, hidden), f"{what} = {path} is read-only or hidden"
