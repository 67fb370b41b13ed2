"""Config: the three robots' files validate; broken files give one line per error and 78."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from robotd.config import EX_CONFIG, ConfigError, load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]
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


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "robotd", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=False,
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
