"""Config: the three robots' files validate; broken files give one line per error and 78."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from robotd.config import EX_CONFIG, ConfigError, RobotConfig, load_config, parse_config
from robotd.limits import config_problems
from robotd.record.recorder import config_yaml
from tests.support import ROOT

ROBOTS = ["lyon", "nevers", "auckland"]


@pytest.mark.parametrize("name", ROBOTS)
def test_fleet_configs_validate_and_are_peers(name: str) -> None:
    robot = load_config(ROOT / "configs" / f"{name}.yaml", environ={})
    assert robot.name == name
    assert sorted(p.name for p in robot.net.peers) == sorted(set(ROBOTS) - {name})
    ports = {p.name: p.port for p in robot.net.peers}
    for other in robot.net.peers:
        theirs = load_config(ROOT / "configs" / f"{other.name}.yaml", environ={})
        assert theirs.net.listen_port == ports[other.name]


def test_every_error_is_reported_with_its_path(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: lyon\n"
        "nav:\n  controller:\n    speed: -1\n    bogus: 2\n"
        "net:\n  peers: [{name: nevers, host: h, port: 99999}]\n"
        "slam: {particles: 0}\n"
    )
    with pytest.raises(ConfigError) as info:
        load_config(bad, environ={})
    lines = info.value.lines
    assert f"{bad}: nav.controller.speed: Input should be greater than 0" in lines
    assert f"{bad}: nav.controller.bogus: unknown key" in lines
    assert any(line.startswith(f"{bad}: net.peers[0].port:") for line in lines)
    assert any(line.startswith(f"{bad}: slam.particles:") for line in lines)
    assert len(lines) == 4


def test_yaml_syntax_error_has_line_and_column(tmp_path: Path) -> None:
    bad = tmp_path / "syntax.yaml"
    bad.write_text("name: lyon\n  oops: [\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad, environ={})
    (line,) = info.value.lines
    assert line.startswith(f"{bad}: line 2, column 7: YAML syntax error")


def test_missing_file_says_so(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "nope.yaml", environ={})
    assert info.value.lines == [f"{tmp_path / 'nope.yaml'}: file not found"]


def test_not_a_mapping() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config([1, 2], "x.yaml", environ={})
    assert info.value.lines == ["x.yaml: (top level): expected a mapping, got list"]


def test_environment_overrides() -> None:
    robot = parse_config(
        {"name": "lyon", "slam": {"particles": 30}},
        environ={
            "ROBOTD_SLAM__PARTICLES": "12",
            "ROBOTD_NET__LISTEN_PORT": "5000",
            "ROBOTD_STATE_DIR": "/tmp/x",
            "ROBOTD_NAV__CENTER": "[1.0, 2.0]",
            "OTHER": "ignored",
            "ROBOTD_CONFIG": "/etc/robotd/robotd.yaml",  # files, not fields: an operator's
            "ROBOTD_STATION_CONFIG": "station.yaml",  # shell may hold both
        },
    )
    assert robot.slam.particles == 12
    assert robot.net.listen_port == 5000
    assert robot.state_dir == Path("/tmp/x")
    assert robot.nav.center == (1.0, 2.0)


def test_bad_environment_override_is_a_config_error() -> None:
    with pytest.raises(ConfigError) as info:
        parse_config({"name": "lyon"}, "f.yaml", environ={"ROBOTD_SLAM__PARTICLES": "many"})
    assert info.value.lines[0].startswith("f.yaml: slam.particles:")


def test_robot_cannot_be_its_own_peer() -> None:
    with pytest.raises(ConfigError, match="lists the robot itself"):
        parse_config(
            {"name": "lyon", "net": {"peers": [{"name": "lyon", "host": "h", "port": 1}]}},
            environ={},
        )


def test_duplicate_pipeline_entries() -> None:
    with pytest.raises(ConfigError, match="listed twice: slam"):
        parse_config({"name": "lyon", "pipeline": ["slam", "slam"]}, environ={})


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=False,
        env=env,
    )


def test_cli_config_check_broken_file_exits_78(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: lyon\nnav: {controller: {speed: -1, bogus: 1}}\n")
    result = run_cli("config", "check", str(bad))
    assert result.returncode == EX_CONFIG
    assert result.stderr.splitlines() == [
        f"{bad}: nav.controller.speed: Input should be greater than 0",
        f"{bad}: nav.controller.bogus: unknown key",
    ]


def test_cli_daemon_with_broken_config_exits_78(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: lyon\npipeline: [no_such_plugin]\n")
    result = run_cli("--config", str(bad))
    assert result.returncode == EX_CONFIG
    assert result.stderr.startswith(f"{bad}: pipeline[0]: no plugin named 'no_such_plugin'")


# --- what is physically possible (issue 14) ----------------------------------------------------


@pytest.mark.parametrize(
    ("environ", "line"),
    [
        ({"ROBOTD_NAV__CENTER": "[.nan, 1]"}, "nav.center[0]: Input should be a finite number"),
        (
            {"ROBOTD_NAV__CONTROLLER__SPEED": ".inf"},
            "nav.controller.speed: Input should be a finite number",
        ),
        ({"ROBOTD_SLAM__DELTA": ".nan"}, "slam.delta: Input should be a finite number"),
        (
            {"ROBOTD_NAV__CENTER": "[9999, 0]"},
            "nav.center: the centre (9999, 0) is more than 100 m from the origin",
        ),
        (
            {"ROBOTD_NAV__CENTER": "[12.5, 0]"},
            "nav.center: the centre (12.500, 0.000) is more "
            "than 2 m outside the map (x -10.00..10.00 m, y -10.00..10.00 m)",
        ),
        (
            {"ROBOTD_NAV__CONTROLLER__SPEED": "0.9"},
            "nav.controller.speed: above the base's max_v (0.7 m/s)",
        ),
        ({"ROBOTD_NAV__GOALS": "[[40, 0]]"}, "nav.goals[0]: 'd' must be in (0.18, 25.00] m"),
        ({"ROBOTD_SLAM__DELTA": "0.001"}, "slam.delta: 0.001 m outside limits [0.02, 0.5] m"),
        (
            {"ROBOTD_LIMITS__CENTER_MARGIN_M": "30"},
            "limits.center_margin_m: must be less than limits.merge_reach_m",
        ),
        ({"ROBOTD_SLAM__XMIN": "20"}, "slam: the initial map needs xmin < xmax and ymin < ymax"),
        ({"ROBOTD_NET__PERIOD_S": "1" * 400}, "net.period_s: Input should be a valid number"),
    ],
)
def test_what_no_robot_can_do_is_a_config_error(environ: dict[str, str], line: str) -> None:
    """Issue 14: a NaN centre and an infinite controller speed passed ``config check``."""
    with pytest.raises(ConfigError) as info:
        parse_config({"name": "lyon"}, "f.yaml", environ=environ)
    assert info.value.lines == [f"f.yaml: {line}"]


def test_cli_config_check_refuses_a_nan_centre_from_the_environment(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.yaml"
    cfg.write_text("name: lyon\n")
    env = {**os.environ, "ROBOTD_NAV__CENTER": "[.nan, 1]"}
    result = run_cli("config", "check", str(cfg), env=env)
    assert result.returncode == EX_CONFIG
    assert result.stderr == f"{cfg}: nav.center[0]: Input should be a finite number\n"


def fleet_config(tmp_path: Path, key: Path) -> Path:
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(
        f"name: lyon\nstate_dir: {tmp_path / 'state'}\n"
        f"net: {{key_file: {key}, peers: [{{name: nevers, host: 127.0.0.1, port: 47102}}]}}\n"
    )
    return cfg


def test_cli_config_check_refuses_a_fleet_key_others_may_read(tmp_path: Path) -> None:
    key = tmp_path / "fleet.key"
    key.write_bytes(b"k" * 32)
    key.chmod(0o644)
    cfg = fleet_config(tmp_path, key)
    result = run_cli("config", "check", str(cfg), env=without_credentials())
    assert result.returncode == EX_CONFIG
    assert result.stderr.startswith(f"{cfg}: net.key_file: fleet key {key} has mode 0644: ")
    key.chmod(0o600)
    assert run_cli("config", "check", str(cfg), env=without_credentials()).returncode == 0


def test_a_systemd_credential_is_taken_whatever_its_mode_shows(tmp_path: Path) -> None:
    key = tmp_path / "fleet.key"
    key.write_bytes(b"k" * 32)
    key.chmod(0o644)  # unusable: but the credential replaces it
    creds = tmp_path / "credentials"
    creds.mkdir()
    (creds / "fleet.key").write_bytes(b"c" * 32)
    (creds / "fleet.key").chmod(0o440)  # an ACL's mask shows as group bits
    env = {**without_credentials(), "CREDENTIALS_DIRECTORY": str(creds)}
    result = run_cli("config", "check", str(fleet_config(tmp_path, key)), env=env)
    assert result.returncode == 0, result.stderr


def without_credentials() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "CREDENTIALS_DIRECTORY"}


def test_cli_daemon_with_a_state_dir_that_is_a_file_exits_78(tmp_path: Path) -> None:
    """Issue 14: plugins crash-looped instead."""
    state = tmp_path / "state"
    state.write_text("not a directory")
    cfg = tmp_path / "robot.yaml"
    cfg.write_text(f"name: lyon\nstate_dir: {state}\npipeline: [ctl]\n")
    result = run_cli("--config", str(cfg))
    assert result.returncode == EX_CONFIG
    assert result.stderr == f"{cfg}: state_dir: {state} exists and is not a directory\n"


# --- properties ------------------------------------------------------------------------------


def field_paths(model: type[BaseModel], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every leaf field of the config, as a path of keys."""
    out: list[tuple[str, ...]] = []
    for name, info in model.model_fields.items():
        sub = info.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            out += field_paths(sub, (*prefix, name))
        else:
            out.append((*prefix, name))
    return out


PATHS = field_paths(RobotConfig)
values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(10**300, 10**400)
    | st.floats()
    | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner,
                                                                   max_size=4),
    max_leaves=12,
)  # fmt: skip
yaml_text = st.sampled_from([".nan", ".inf", "-.inf", "1e400", "[.nan, 1]", "{a: [", "~", "[[1]]"])


def finite_everywhere(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(finite_everywhere(v) for v in value.values())
    if isinstance(value, list | tuple):
        return all(finite_everywhere(v) for v in value)
    return True


@settings(max_examples=200, deadline=None)
@given(
    fields=st.lists(st.tuples(st.sampled_from(PATHS), values), max_size=6),
    env=st.lists(st.tuples(st.sampled_from(PATHS), yaml_text | st.text(max_size=12)), max_size=3),
)
def test_any_config_is_a_robot_or_config_error_lines(
    fields: list[tuple[tuple[str, ...], Any]], env: list[tuple[tuple[str, ...], str]]
) -> None:
    """Fuzzing the file and the environment: a valid robot with every float finite and
    every cross-section bound kept, or ``FILE: path: message`` lines; nothing else."""
    data: dict[str, Any] = {"name": "lyon"}
    for path, value in fields:
        node = data
        for key in path[:-1]:
            node = node.setdefault(key, {}) if isinstance(node.get(key, {}), dict) else {}
        node[path[-1]] = value
    environ = {"ROBOTD_" + "__".join(p.upper() for p in path): raw for path, raw in env}
    try:
        robot = parse_config(data, "f.yaml", environ=environ)
    except ConfigError as err:
        lines = err.lines
    else:
        assert finite_everywhere(robot.model_dump(exclude={"plugins"}))
        assert config_problems(robot) == []
        return
    assert lines
    assert all(line.startswith("f.yaml: ") for line in lines)


def test_slam_str_keeps_its_yaml_key() -> None:
    # gmapping's ``str`` is the field ``rot_trans`` (not the builtin's name); the YAML key,
    # the environment override and the config a recording carries still say ``str``
    robot = parse_config({"name": "r", "slam": {"str": 0.3}}, environ={})
    assert robot.slam.rot_trans == 0.3
    env = parse_config({"name": "r"}, environ={"ROBOTD_SLAM__STR": "0.4"})
    assert env.slam.rot_trans == 0.4
    dumped = yaml.safe_load(config_yaml(robot))
    assert dumped["slam"]["str"] == 0.3
    assert parse_config(dumped, environ={}).slam.rot_trans == 0.3
