"""docker-compose.yml without a Docker engine: it validates against the Compose specification
(the schema's copy in docker/compose-spec.schema.json, docker/README.md gives its source), and
every entry point it names exists: Dockerfiles and what they copy (and what that imports), the
modules run with `python -m`, the bundles, and the flags (parsed by the real parsers).
"""

from __future__ import annotations

import ast
import json
import re
import shlex
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml
import zenoh

from clients import drive
from service import __main__ as service_cli
from service.fronts.settings import ServiceSettings
from tests.conftest import ROOT

COMPOSE = ROOT / "docker-compose.yml"
SPEC = ROOT / "docker" / "compose-spec.schema.json"
ROUTER = "tcp/zenoh:7447"


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return compose["services"]


def argv(svc: dict[str, Any]) -> list[str]:
    cmd = svc.get("command", [])
    return shlex.split(cmd) if isinstance(cmd, str) else [str(x) for x in cmd]


def python_module(args: list[str]) -> tuple[str, list[str]] | None:
    """`python -m X args...` -> (X, args)."""
    if len(args) >= 3 and args[0] in ("python", "python3") and args[1] == "-m":
        return args[2], args[3:]
    return None


def dockerfile(svc: dict[str, Any]) -> Path:
    b = svc["build"]
    return (ROOT / b.get("context", ".") / b.get("dockerfile", "Dockerfile")).resolve()


def in_profile(svc: dict[str, Any]) -> bool:
    return bool(svc.get("profiles"))


def copies(df: Path) -> list[str]:
    """The sources of a Dockerfile's COPY lines (from the build context)."""
    copied = []
    for line in df.read_text().splitlines():
        if line.startswith("COPY ") and "--from" not in line:
            copied += line.split()[1:-1]
    return copied


def test_validates_against_the_compose_spec(compose: dict[str, Any]) -> None:
    schema = json.loads(SPEC.read_text())
    v = jsonschema.Draft7Validator(schema)
    errors = sorted(v.iter_errors(compose), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{list(e.path)}: {e.message}" for e in errors)


def test_the_demo_services_and_the_franka_profile(compose: dict[str, Any]) -> None:
    s = services(compose)
    assert {"zenoh", "skeptic", "sim-dubins"} <= set(s)
    assert not any(in_profile(s[n]) for n in ("zenoh", "skeptic", "sim-dubins"))
    assert [n for n, v in s.items() if "franka" in v.get("profiles", [])] == [
        "skeptic-franka", "sim-franka"]
    image = re.sub(r"\$\{\w+:-([^}]+)\}", r"\1", s["zenoh"]["image"])
    assert image.startswith("eclipse/zenoh")
    for name in ("zenoh", "skeptic", "skeptic-franka"):
        assert s[name]["healthcheck"]["test"], name
    for name, needs in [("skeptic", "zenoh"), ("sim-dubins", "skeptic"),
                        ("skeptic-franka", "zenoh"), ("sim-franka", "skeptic-franka")]:
        assert s[name]["depends_on"][needs]["condition"] == "service_healthy"
    # no one-shot container (Compose v1's --abort-on-container-exit would stop the stack when it
    # exits): each service writes the deployment's token on first start, the robots read it
    assert "token" not in s and "name" not in compose  # v1 refuses a top-level name
    for name, svc in s.items():
        if svc.get("build", {}).get("dockerfile") == "docker/Dockerfile.service":
            assert svc["environment"]["SKEPTIC_TOKEN_FILE"] == "/run/skeptic/token", name
            assert "token:/run/skeptic" in [v.split("#")[0].strip() for v in svc["volumes"]]
        elif "clients.drive" in argv(svc):
            assert "token:/run/skeptic:ro" in svc["volumes"], name
    entry = (ROOT / "docker" / "service-entrypoint.sh").read_text()
    assert "service.fronts.auth --generate \"$SKEPTIC_TOKEN_FILE\"" in entry
    assert 'exec "$@"' in entry
    assert 'ENTRYPOINT ["skeptic-entrypoint"]' in (ROOT / "docker" / "Dockerfile.service"
                                                  ).read_text()


def test_dockerfiles_need_no_frontend_image() -> None:
    """A `# syntax=` line makes BuildKit pull a frontend image; the base images are enough."""
    for df in (ROOT / "docker").glob("Dockerfile.*"):
        if df.suffix != ".dockerignore":
            assert not df.read_text().startswith("# syntax="), df.name


def test_the_operator_profiles(compose: dict[str, Any]) -> None:
    s = services(compose)
    assert s["rerun"]["profiles"] == ["rerun"]
    assert {n for n, v in s.items() if "dashboard" in v.get("profiles", [])} == {
        "prometheus", "grafana"}
    prom = yaml.safe_load((ROOT / "docker" / "prometheus" / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    workers = {n for n, v in s.items()
               if v.get("build", {}).get("dockerfile") == "docker/Dockerfile.service"}
    robots = {n for n, v in s.items() if "clients.drive" in argv(v)}
    assert {t.split(":")[0] for t in jobs["skeptic"]["static_configs"][0]["targets"]} == workers
    assert {t.split(":")[0] for t in jobs["robots"]["static_configs"][0]["targets"]} == robots
    assert jobs["skeptic"]["authorization"]["credentials_file"] == "/run/skeptic/token"
    for name in robots:
        args = argv(s[name])
        assert args[args.index("--metrics-port") + 1] == "9100", name
        assert args[args.index("--rerun") + 1] == "${SKEPTIC_RERUN:-off}", name
    mounts = " ".join(s["grafana"]["volumes"])
    assert "./docker/grafana/provisioning:" in mounts and "./docker/grafana/dashboards:" in mounts


def test_dockerfiles_and_what_they_copy_exist(compose: dict[str, Any]) -> None:
    for name, svc in services(compose).items():
        if "build" not in svc:
            continue
        df = dockerfile(svc)
        assert df.is_file(), f"{name}: {df} missing"
        copied = copies(df)
        assert copied, f"{name}: {df.name} copies nothing"
        for src in copied:
            assert (ROOT / src).exists(), f"{df.name} copies {src}, which does not exist"
        ignore = df.with_name(df.name + ".dockerignore")
        if ignore.exists():  # an allowlist: everything copied must be let through
            allowed = [x[1:].rstrip("/") for x in ignore.read_text().split() if x.startswith("!")]
            for src in copied:
                assert any(src.rstrip("/") == a or src.startswith(a + "/") for a in allowed), (
                    f"{ignore.name} hides {src}")


def test_an_image_carries_what_its_python_files_import(compose: dict[str, Any]) -> None:
    """An image that copies single files of a package (the sim images take the client's side of
    service/wire/, not the runtime) must copy every module of ours that those files import."""
    ours = ("service", "clients", "envs", "training", "benchmarks")
    for name, svc in services(compose).items():
        if "build" not in svc:
            continue
        copied = copies(dockerfile(svc))
        folders = [c.rstrip("/") + "/" for c in copied if (ROOT / c).is_dir()]

        def present(rel: str, copied: list[str] = copied, folders: list[str] = folders) -> bool:
            return rel in copied or any(rel.startswith(f) for f in folders)

        for src in [c for c in copied if c.endswith(".py")]:
            for node in ast.walk(ast.parse((ROOT / src).read_text())):
                if not isinstance(node, ast.ImportFrom | ast.Import):
                    continue
                mods = [node.module] if isinstance(node, ast.ImportFrom) else [
                    a.name for a in node.names]
                for mod in [m for m in mods if m and m.split(".")[0] in ours]:
                    rel = mod.replace(".", "/")
                    rel = f"{rel}/__init__.py" if (ROOT / rel).is_dir() else f"{rel}.py"
                    assert present(rel), f"{name}: {src} imports {mod}, the image lacks {rel}"


def test_images_carry_no_torch() -> None:
    for name in ("Dockerfile.service", "Dockerfile.sim"):
        text = (ROOT / "docker" / name).read_text()
        installs = " ".join(line for line in text.splitlines() if "pip install" in line)
        assert "torch" not in installs and "[train]" not in installs and "[all]" not in installs
    assert '".[service]"' in (ROOT / "docker" / "Dockerfile.service").read_text()


def test_modules_exist_and_flags_parse(compose: dict[str, Any], monkeypatch: pytest.MonkeyPatch,
                                       tmp_path: Path) -> None:
    monkeypatch.setattr("logging.basicConfig", lambda **kw: None)
    token_file = tmp_path / "token"
    token_file.write_text("stack-token\n")
    seen = set()
    for name, svc in services(compose).items():
        run = python_module(argv(svc))
        if run is None:
            continue
        module, args = run
        seen.add(module)
        if module == "rerun":  # the viewer the rerun-sdk wheel ships
            assert "--serve-web" in args and "[rerun]" in dockerfile(svc).read_text()
            continue
        path = ROOT / module.replace(".", "/")
        assert (path / "__main__.py").is_file() or path.with_suffix(".py").is_file(), module
        top = module.split(".")[0]
        assert f"COPY {top}/" in dockerfile(svc).read_text(), f"{name}: {top}/ not in the image"
        if module == "service.fronts.auth":
            from service.fronts import auth

            assert "token:/run/skeptic" in svc["volumes"]
            with pytest.raises(SystemExit):  # the real parser: --generate is required
                auth.main([])
            continue
        if module == "service":
            c = service_settings(svc, token_file)
            assert c.http.host == "0.0.0.0" and c.http.enabled
            z = c.zenoh
            assert z.connect == (ROUTER,) and not z.multicast and not z.listen
            assert z.mode == "client"
            assert c.bundle.trusted_key == Path("keys/skeptic-bundles.pub")
            assert (ROOT / c.bundle.trusted_key).is_file()
            if not in_profile(svc):
                assert c.bundle.path is not None
                assert (ROOT / c.bundle.path / "manifest.json").is_file(), c.bundle.path
            test = " ".join(svc["healthcheck"]["test"])
            assert f"127.0.0.1:{c.http.port}/health/ready" in test
        elif module == "clients.drive":
            if in_profile(svc):
                # an env not registered yet (franka): check every other flag today
                i = args.index("--env")
                if args[i + 1] not in drive.ADAPTERS:
                    args = [*args[:i + 1], "dubins", *args[i + 2:]]
            p = drive.build_parser()
            a = p.parse_args(args)
            assert a.token_file == Path("/run/skeptic/token"), f"{name} sends no token"
            a.token_file = None  # the volume exists only in the stack
            drive.check_service_args(p, a)
            assert a.rate is not None
            needs = set(svc["depends_on"]) - {"token"}
            if a.url is not None:  # HTTP through the fleet's proxy
                assert a.url == f"http://proxy:{PROXY_PORT}" and needs == {"proxy"}, name
                continue
            assert a.zenoh == ROUTER and a.zenoh_mode == "client"
            if a.fleet is not None:  # any worker of the fleet may serve the robot's shard
                assert needs and all(_fleet_of(compose, n) == a.fleet for n in needs), name
                continue
            (one,) = needs
            assert _robot_of(compose, one) == a.robot, (
                f"{name} talks to skeptic/{a.robot}/, {one} serves another robot")
        else:
            pytest.fail(f"{name}: no parser check for python -m {module}")
    assert {"service", "clients.drive"} <= seen


def service_settings(svc: dict[str, Any], token_file: Path) -> ServiceSettings:
    """A service container's settings as the process resolves them: its command line, its
    environment and the config file it mounts (the host's copy), with the stack's token volume
    replaced by `token_file` (it exists only in the stack)."""
    run = python_module(argv(svc))
    assert run is not None and run[0] == "service"
    args = list(run[1])
    env = {k: str(v) for k, v in svc.get("environment", {}).items()}
    assert env.get("SKEPTIC_TOKEN_FILE") == "/run/skeptic/token", "serves without the token"
    env["SKEPTIC_TOKEN_FILE"] = str(token_file)
    mounts = {m.split(":")[1]: m.split(":")[0] for m in svc.get("volumes", [])
              if m.startswith("./")}
    i = args.index("--config")
    assert args[i + 1] in mounts, f"--config {args[i + 1]} is not mounted"
    args[i + 1] = str(ROOT / mounts[args[i + 1]])
    c = service_cli.parse_args(args, env)
    assert c.access.token_file == token_file
    return c


def _fleet_of(compose: dict[str, Any], name: str) -> str | None:
    run = python_module(argv(services(compose)[name]))
    assert run is not None
    args = run[1]
    return args[args.index("--fleet") + 1] if "--fleet" in args else None


PROXY_PORT = 8080


def test_the_fleet_profile_and_its_proxy_configuration(compose: dict[str, Any],
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path) -> None:
    """Two workers of one fleet (distinct names and audit folders), HAProxy in front of exactly
    them, a simulator over each transport; the proxy's configuration is the template filled
    for these workers (no drift between what the tests run and what the stack ships)."""
    from clients.proxy import compose_haproxy

    monkeypatch.setattr("logging.basicConfig", lambda **kw: None)
    (tmp_path / "token").write_text("t\n")
    s = services(compose)
    fleet = [n for n, v in s.items() if "fleet" in v.get("profiles", [])]
    assert fleet == ["worker-1", "worker-2", "proxy", "sim-fleet-1", "sim-fleet-2"]
    workers = {}
    for n in ("worker-1", "worker-2"):
        c = service_settings(s[n], tmp_path / "token")
        assert c.zenoh.fleet == "dubins" and c.zenoh.connect == (ROUTER,)
        workers[n] = c
    assert len({c.zenoh.fleet_worker for c in workers.values()}) == 2
    assert len({c.audit.log_dir for c in workers.values()}) == 2  # one audit folder a process
    assert set(s["proxy"]["depends_on"]) == set(workers)
    assert any(p.endswith(f":{PROXY_PORT}") for p in s["proxy"]["ports"])
    df = dockerfile(s["proxy"])
    assert "apt-get install" in df.read_text() and "haproxy" in df.read_text()
    conf, errors = copies(df)
    want = compose_haproxy([f"{n}:{c.http.port}" for n, c in workers.items()],
                          port=PROXY_PORT)
    assert (ROOT / conf).read_text() == want
    assert f"/etc/haproxy/skeptic/{Path(errors).name}" in want  # the errorfile it names
    assert "/etc/haproxy/skeptic/skeptic.cfg" in df.read_text()


def _robot_of(compose: dict[str, Any], name: str) -> str:
    run = python_module(argv(services(compose)[name]))
    assert run is not None
    args = run[1]
    return args[args.index("--robot") + 1] if "--robot" in args else "robot"


def test_zenoh_endpoints_are_explicit_and_meet_the_router(compose: dict[str, Any]) -> None:
    router = services(compose)["zenoh"]
    mounts = [v.split(":") for v in router["volumes"]]
    (host, target, *_), = [m for m in mounts if m[1] == "/etc/zenoh/router.json5"]
    assert router["command"] == ["-c", target]
    cfg = zenoh.Config.from_file(str(ROOT / host))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("plugins"))["rest"]["http_port"] == 8000
    assert any(p.endswith(":7447:7447") for p in router["ports"])
    for name, svc in services(compose).items():
        args = argv(svc)
        assert "--zenoh-multicast" not in args, name
        for flag in ("--zenoh-connect", "--zenoh"):
            for i, x in enumerate(args):
                if x == flag:
                    assert args[i + 1] == ROUTER, f"{name}: {flag} {args[i + 1]}"


def test_the_root_dockerignore_lets_through_what_every_dockerfile_copies() -> None:
    """Compose v1's classic builder reads only the root .dockerignore (BuildKit the
    per-Dockerfile ones): an allowlist that keeps .venv/, runs/ and .git/ out of the context."""
    ignore = [x.strip() for x in (ROOT / ".dockerignore").read_text().splitlines()
              if x.strip() and not x.startswith("#")]
    assert ignore[0] == "*"
    allowed = [x[1:].rstrip("/") for x in ignore if x.startswith("!")]
    assert not {".venv", "runs", ".git", "docs", "training"} & set(allowed)
    for df in (ROOT / "docker").glob("Dockerfile.*"):
        if df.suffix == ".dockerignore":
            continue
        for src in copies(df):
            assert any(src.rstrip("/") == a or src.startswith(a + "/") for a in allowed), (
                f".dockerignore hides {src}, which {df.name} copies")


def test_dockerfiles_install_from_the_package_index_alone() -> None:
    """No pip --index-url: a build that needs an index other than PyPI fails where only the
    package registries are reached."""
    for df in (ROOT / "docker").glob("Dockerfile.*"):
        if df.suffix != ".dockerignore":
            assert "index-url" not in df.read_text(), df.name
