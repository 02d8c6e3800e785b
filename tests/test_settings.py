"""The settings tree (service/fronts/settings.py) and what is generated from it: the flags, the
SKEPTIC_* variables and the TOML file, with the command line over the environment over the file
over the defaults, and every refusal naming the setting."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

from service import __main__ as service_cli
from service.core.settings import FilterOverrides
from service.engine.config import EngineConfig
from service.fronts.settings import ServiceSettings
from service.fronts.settings_sources import (
    SettingsError,
    build_parser,
    dumps,
    knobs,
    read_file,
    resolve,
    sections,
    settings_of,
    write_config,
)
from service.fronts.zenoh_session import ZenohSettings
from service.ops.watchdog import WatchdogSettings
from tests.conftest import ROOT, TOY


def settings(argv: list[str], env: dict[str, str] | None = None) -> ServiceSettings:
    return resolve(build_parser(), ["--bundle", str(TOY), *argv], env or {})[0]


def refusal(argv: list[str], env: dict[str, str] | None = None) -> str:
    with pytest.raises(SettingsError) as e:
        settings(argv, env)
    return str(e.value)


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "skeptic.toml"
    path.write_text(text)
    return path


def test_the_command_line_wins_over_the_environment_over_the_file(tmp_path: Path) -> None:
    cfg = write(tmp_path, "[http]\nport = 8001\n[engine]\nmax_batch = 8\n"
                          "[zenoh]\nlisten = ['tcp/127.0.0.1:7447']\n")
    assert settings([]).http.port == 8000
    assert settings(["--config", str(cfg)]).http.port == 8001
    env = {"SKEPTIC_PORT": "8002", "SKEPTIC_ZENOH_LISTEN": "tcp/127.0.0.1:7448, tcp/[::1]:7449"}
    both = settings(["--config", str(cfg)], env)
    assert both.http.port == 8002 and both.engine.max_batch == 8  # the file's, not overridden
    assert both.zenoh.listen == ("tcp/127.0.0.1:7448", "tcp/[::1]:7449")  # a list is replaced
    cli = settings(["--config", str(cfg), "--port", "8003", "--zenoh-listen", "tcp/h:1"], env)
    assert cli.http.port == 8003 and cli.engine.max_batch == 8
    assert cli.zenoh.listen == ("tcp/h:1",)
    # the file from the environment, when --config is not given
    assert settings([], {"SKEPTIC_CONFIG": str(cfg)}).engine.max_batch == 8


def test_an_unknown_key_or_section_in_the_file_is_refused_by_name(tmp_path: Path) -> None:
    bad = write(tmp_path, "[engine]\nmax_bach = 8\n")
    assert "engine.max_bach" in refusal(["--config", str(bad)])
    bad = write(tmp_path, "[engin]\nmax_batch = 8\n")
    assert "[engin]" in refusal(["--config", str(bad)])
    bad = write(tmp_path, "max_batch = 8\n")  # a key outside any section
    assert "max_batch" in refusal(["--config", str(bad)])


def test_a_bad_value_is_refused_with_the_fields_name(tmp_path: Path) -> None:
    message = refusal(["--max-batch", "0"])
    assert "engine.max_batch" in message and "--max-batch" in message and ">= 1" in message
    message = refusal([], {"SKEPTIC_MAX_BATCH": "many"})
    assert "SKEPTIC_MAX_BATCH" in message and "engine.max_batch" in message
    message = refusal(["--config", str(write(tmp_path, "[http]\nport = '8000'\n"))])
    assert "http.port" in message and "is not int" in message
    message = refusal(["--config", str(write(tmp_path, "[http]\nport = 70000\n"))])
    assert "http.port" in message and "not a TCP port" in message
    assert "zenoh.fleet" in refusal(["--fleet", "f"])  # needs an endpoint, across fields
    with pytest.raises(SettingsError, match=r"watchdog\.stall"):
        settings_of(bundle=TOY, stall_timeout=0.0)


def test_the_cli_refuses_with_status_2_naming_the_flag(capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    with pytest.raises(SystemExit) as e:
        service_cli.parse_args(["--bundle", str(TOY), "--cost-quantile", "1"], {})
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "engine.cost_quantile (--cost-quantile, SKEPTIC_COST_QUANTILE)" in err
    with pytest.raises(SystemExit):
        service_cli.parse_args([], {})
    assert "--bundle" in capsys.readouterr().err


def test_types_booleans_optionals_lists_and_paths() -> None:
    d = settings([])
    assert d.http.fast_path and d.filter.delta is None and d.bundle.path == TOY
    assert not settings(["--no-fast-path"]).http.fast_path
    assert not settings([], {"SKEPTIC_FAST_PATH": "off"}).http.fast_path
    assert settings([], {"SKEPTIC_WARM_START": "yes"}).filter.warm_start is True
    assert settings([], {"SKEPTIC_DELTA": "0.25"}).filter.delta == 0.25
    assert settings([], {"SKEPTIC_DELTA": ""}).filter.delta is None
    c = settings(["--log-dir", "logs/x", "--zenoh-connect", "tcp/a:1", "--zenoh-connect",
                  "tcp/b:2", "--zenoh-mode", "client"])
    assert c.audit.log_dir == Path("logs/x") and c.zenoh.connect == ("tcp/a:1", "tcp/b:2")
    assert "is not a boolean" in refusal([], {"SKEPTIC_FSYNC": "maybe"})


def test_help_lists_every_section() -> None:
    text = build_parser().format_help()
    for name in sections():
        assert f"[{name}]" in text, name
    assert "--stall-timeout" in text and "SKEPTIC_" in text


def test_the_generated_cli_covers_every_field_and_main_writes_no_flag() -> None:
    p = build_parser()
    flags = {o for a in p._actions for o in a.option_strings}
    every = knobs()
    assert len(every) == sum(len(dataclasses.fields(c)) for c in sections().values())
    for k in every:
        assert k.flag in flags, k.key
    assert len({k.flag for k in every}) == len(every)  # one flag per field
    assert len({k.env for k in every}) == len(every)
    for old in ("--bundle", "--zenoh-connect", "--fleet", "--stall-timeout", "--no-http",
                "--token-file", "--log-dir", "--threads", "--ttl", "--no-warm-start"):
        assert old in flags, old  # the flat names docs, compose and benchmarks use
    tree = ast.parse((ROOT / "service" / "__main__.py").read_text())
    calls = {n.func.attr for n in ast.walk(tree)
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    assert not calls & {"add_argument", "add_argument_group", "add_mutually_exclusive_group"}
    assert "argparse" not in {a.name for n in ast.walk(tree) if isinstance(n, ast.Import)
                              for a in n.names}


def test_the_rooms_own_sections_are_the_tree_s() -> None:
    """The engine, watchdog, zenoh and filter settings are those rooms' own classes: a default or
    a check is never restated in the tree."""
    s = sections()
    assert s["engine"] is EngineConfig and s["watchdog"] is WatchdogSettings
    assert s["zenoh"] is ZenohSettings and s["filter"] is FilterOverrides
    assert ServiceSettings().engine == EngineConfig()
    for cls in s.values():
        for f in dataclasses.fields(cls):
            assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help"


def test_print_config_round_trips_through_config(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SKEPTIC_LINGER_MS", "7.5")
    argv = ["--bundle", str(TOY), "--print-config", "--zenoh-connect", "tcp/r:7447",
            "--zenoh-mode", "client", "--fleet", "f1", "--no-gc-freeze", "--delta", "0.1",
            "--log-dir", str(tmp_path / "audit"), "--deadline-ms", "50"]
    assert service_cli.main(argv) == 0
    text = capsys.readouterr().out
    printed = write(tmp_path, text)
    monkeypatch.delenv("SKEPTIC_LINGER_MS")
    back = service_cli.parse_args(["--config", str(printed)], {})
    assert back == service_cli.parse_args([a for a in argv if a != "--print-config"],
                                          {"SKEPTIC_LINGER_MS": "7.5"})
    assert back.engine.linger_ms == 7.5 and back.zenoh.fleet == "f1"
    assert set(read_file(printed)) <= {k.key for k in knobs()}
    assert dumps(back) == text


def test_a_launchers_config_file_is_checked_and_read_back(tmp_path: Path) -> None:
    path = write_config(tmp_path / "workers.toml", {
        "watchdog": {"stall": 0.5}, "zenoh": {"connect": ["tcp/r:1"], "mode": "client",
                                              "fleet": "f", "fleet_worker": None}})
    c = settings(["--config", str(path), "--fleet-worker", "w1"])
    assert c.watchdog.stall == 0.5 and c.zenoh.connect == ("tcp/r:1",)
    assert c.zenoh.fleet == "f" and c.zenoh.fleet_worker == "w1"
    with pytest.raises(SettingsError, match=r"zenoh\.lease_ms"):
        write_config(tmp_path / "bad.toml", {"zenoh": {"lease_ms": 1}})
