"""docker-compose.yml, the Dockerfile and .dockerignore agree with what the code reads.

Nothing is built or started here (no Docker engine is needed): the files are parsed and every
name, URL, flag and command in them is checked against the code that will read it, namely
``Settings`` (the environment), the ``prefeval`` click group (the commands), MLflow's own
``mlflow server`` command and host check (the tracking server), and pyproject.toml/the
Makefile (the image's install).
"""

from __future__ import annotations

import itertools
import json
import re
import shlex
import tomllib
from fnmatch import fnmatch
from pathlib import Path
from urllib.parse import urlsplit

import click
import pytest
import yaml
from click.testing import CliRunner
from packaging.requirements import Requirement
from sqlalchemy.engine import make_url

from cli.main import cli
from prefeval.errors import ConfigError
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"

EXPECTED_SERVICES = {"postgres", "redis", "mlflow", "migrate", "worker"}
APP_PREFIXES = ("PREFEVAL_", "MLFLOW_")
REDIS_DEFAULT_PORT = 6379
POSTGRES_DEFAULT_PORT = 5432


# --------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE_FILE.read_text())


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


def argv(command) -> list[str]:
    """A compose ``command`` (a string or a list) as the argv the container runs."""
    if command is None:
        return []
    if isinstance(command, str):
        return shlex.split(command)
    return [str(part) for part in command]


def environment(service: dict) -> dict[str, str]:
    """A service's environment as the container sees it (compose passes strings)."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    out = {}
    for key, value in env.items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        out[key] = "" if value is None else str(value)
    return out


def healthcheck_text(service: dict) -> str:
    test = (service.get("healthcheck") or {}).get("test")
    if test is None:
        return ""
    return test if isinstance(test, str) else " ".join(str(part) for part in test)


def mounts(service: dict) -> list[tuple[str, str]]:
    """(source, target) of each volume entry, short or long syntax."""
    out = []
    for entry in service.get("volumes") or []:
        if isinstance(entry, str):
            source, _, rest = entry.partition(":")
            target = rest.split(":")[0]
        else:
            source, target = entry.get("source", ""), entry["target"]
        out.append((source, target))
    return out


def is_named_volume(source: str) -> bool:
    return bool(source) and not source.startswith(("/", ".", "~", "$"))


def depends(service: dict) -> dict[str, str]:
    """depends_on as {service: condition} (the short list form means service_started)."""
    deps = service.get("depends_on") or {}
    if isinstance(deps, list):
        return {name: "service_started" for name in deps}
    return {name: (spec or {}).get("condition", "service_started") for name, spec in deps.items()}


def app_services(services: dict) -> dict[str, dict]:
    """The services that run the ``prefeval`` command, and so read Settings."""
    return {name: s for name, s in services.items() if argv(s.get("command"))[:1] == ["prefeval"]}


def mlflow_server_params(services: dict) -> dict:
    """The mlflow service's command, parsed by MLflow's own ``mlflow server`` click command."""
    from mlflow.cli import cli as mlflow_cli

    args = argv(services["mlflow"].get("command"))
    assert args[:2] == ["mlflow", "server"], f"mlflow service command is {args}"
    server = mlflow_cli.commands["server"]
    # make_context parses and converts every option (an unknown flag raises) without serving.
    return server.make_context("server", args[2:]).params


def resolve_prefeval(args: list[str]) -> tuple[click.Command, click.Context]:
    """Parse a ``prefeval ...`` argv with the real click group, down to the leaf command."""
    assert args[:1] == ["prefeval"], args
    ctx = click.Context(cli, info_name="prefeval", obj={})
    command: click.Command = cli
    rest = args[1:]
    while isinstance(command, click.Group):
        assert rest and not rest[0].startswith("-"), f"no subcommand in {args}"
        name, rest = rest[0], rest[1:]
        sub = command.get_command(ctx, name)
        assert sub is not None, f"`prefeval` has no command {name!r} (from {args})"
        command = sub
        ctx = click.Context(command, info_name=name, parent=ctx, obj={})
    # Parses and converts every option and argument without running the command.
    return command, command.make_context(ctx.info_name, list(rest), parent=ctx.parent)


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) for each instruction, continuation lines joined."""
    joined, current = [], ""
    for line in DOCKERFILE.read_text().splitlines():
        stripped = line.strip()
        if not current and (not stripped or stripped.startswith("#")):
            continue
        if current and stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            current += stripped[:-1] + " "
            continue
        joined.append(current + stripped)
        current = ""
    if current:
        joined.append(current)
    out = []
    for text in joined:
        instruction, _, rest = text.partition(" ")
        out.append((instruction.upper(), rest.strip()))
    return out


def runs() -> list[tuple[int, str]]:
    return [(i, args) for i, (ins, args) in enumerate(dockerfile_instructions()) if ins == "RUN"]


TORCH_SPEC = re.compile(r"^['\"]?torch(\[[^\]]*\])?([=<>!~].*)?['\"]?$")


def torch_tokens(command: str) -> list[str]:
    return [t for t in shlex.split(command) if TORCH_SPEC.match(t)]


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def makefile_torch_pin() -> str:
    match = re.search(r"^TORCH\s*:?=\s*(\S+)", (ROOT / "Makefile").read_text(), re.M)
    assert match, "Makefile has no TORCH := torch==... line"
    return match.group(1)


def init_sql(services: dict) -> str:
    """The text of the SQL init scripts mounted into the postgres image's initdb folder."""
    texts = []
    for source, target in mounts(services["postgres"]):
        if target.startswith("/docker-entrypoint-initdb.d"):
            path = (ROOT / source).resolve()
            assert path.is_file(), f"init script {source} mounted at {target} is not a file here"
            assert path.suffix in (".sql", ".sh"), f"{source}: the image runs only .sql/.sh init scripts"
            texts.append(path.read_text())
    return "\n".join(texts)


# --------------------------------------------------------------------------- services


def test_expected_services_exist(services):
    missing = EXPECTED_SERVICES - set(services)
    assert not missing, f"docker-compose.yml lacks services {sorted(missing)}"


def test_images(services):
    assert str(services["postgres"]["image"]).startswith("postgres:16")
    assert str(services["redis"]["image"]).startswith("redis:7")
    # mlflow runs from the prefeval image (it has mlflow and psycopg 3), built from the Dockerfile.
    builds = {name: services[name].get("build") for name in ("mlflow", "migrate", "worker")}
    for name, build in builds.items():
        context = build if isinstance(build, str) else (build or {}).get("context")
        assert context in (".", "./"), f"{name} is not built from the repository's Dockerfile: {build!r}"
    images = {services[name].get("image") for name in builds}
    assert len(images) == 1, f"mlflow, migrate and worker should share one image name, got {images}"


def test_named_volumes_are_declared(compose, services):
    declared = set(compose.get("volumes") or {})
    for name, service in services.items():
        for source, _target in mounts(service):
            if is_named_volume(source):
                assert source in declared, f"{name} mounts volume {source!r} that is not under top-level volumes"
    assert any(is_named_volume(s) and t == "/var/lib/postgresql/data" for s, t in mounts(services["postgres"]))
    assert any(is_named_volume(s) and t == "/data" for s, t in mounts(services["redis"]))


def test_redis_keeps_its_messages(services):
    args = argv(services["redis"].get("command"))
    pairs = set(itertools.pairwise(args))
    assert ("--appendonly", "yes") in pairs, f"redis command {args} lacks --appendonly yes"
    assert ("--maxmemory-policy", "noeviction") in pairs, f"redis command {args} lacks --maxmemory-policy noeviction"
    assert "redis-cli" in healthcheck_text(services["redis"]) and "ping" in healthcheck_text(services["redis"])


def test_postgres_healthcheck_and_init_script(services):
    assert "pg_isready" in healthcheck_text(services["postgres"])
    env = environment(services["postgres"])
    for key in ("POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB"):
        assert env.get(key), f"postgres service does not set {key}"
    assert init_sql(services).strip(), "no init script mounted into /docker-entrypoint-initdb.d"


def test_depends_on_conditions(services):
    assert depends(services["mlflow"]).get("postgres") == "service_healthy"
    assert depends(services["migrate"]).get("postgres") == "service_healthy"
    worker = depends(services["worker"])
    assert worker.get("migrate") == "service_completed_successfully"
    assert worker.get("redis") == "service_healthy"
    assert worker.get("mlflow") in ("service_started", "service_healthy")


def test_waited_on_services_have_healthchecks(services):
    for name, service in services.items():
        for dependency, condition in depends(service).items():
            assert dependency in services, f"{name} depends on unknown service {dependency!r}"
            if condition == "service_healthy":
                assert healthcheck_text(services[dependency]), (
                    f"{name} waits for {dependency} to be healthy, but {dependency} has no healthcheck"
                )


def test_migrate_is_one_shot(services):
    migrate = services["migrate"]
    assert argv(migrate.get("command")) == ["prefeval", "db", "upgrade"]
    # Quoted in YAML: a bare `no` loads as False, which compose rejects.
    assert migrate.get("restart") == "no"


def test_worker_can_be_scaled(services):
    worker = services["worker"]
    assert argv(worker.get("command"))[:2] == ["prefeval", "worker"]
    for key in ("container_name", "ports", "hostname"):
        assert key not in worker, f"worker sets {key}, so `--scale worker=N` breaks"
    assert worker.get("restart") == "unless-stopped"


# --------------------------------------------------------------------------- the commands are real


@pytest.mark.parametrize("args", [["db", "upgrade", "--help"], ["worker", "--help"], ["serve", "--help"]])
def test_prefeval_subcommands_exist(args):
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, f"prefeval {' '.join(args)} exited {result.exit_code}:\n{result.output}"


@pytest.mark.parametrize("service", ["migrate", "worker", "api"])
def test_compose_commands_parse(services, service):
    args = argv(services[service].get("command"))
    try:
        command, ctx = resolve_prefeval(args)
    except click.UsageError as exc:
        pytest.fail(f"{service}: `{' '.join(args)}` does not parse: {exc.format_message()}")
    assert not isinstance(command, click.Group)
    if service == "worker" and "concurrency" in ctx.params:
        assert ctx.params["concurrency"] == 1


def test_console_script_is_the_tested_group():
    assert pyproject()["project"]["scripts"]["prefeval"] == "cli.main:main"


# --------------------------------------------------------------------------- settings


def test_app_services_are_migrate_and_worker(services):
    assert {"migrate", "worker"} <= set(app_services(services))


def test_app_variables_are_settings(services):
    known = set(Settings.ENVIRONMENT.values())
    for name, service in app_services(services).items():
        env = environment(service)
        assert env, f"{name} has no environment"
        unknown = {k for k in env if k.startswith(APP_PREFIXES)} - known
        assert not unknown, f"{name} sets {sorted(unknown)}, which Settings does not read"


def test_app_services_share_one_environment(services):
    """The same settings everywhere; only the API adds its admin token (from the shell, required)."""
    shared = environment(services["worker"])
    for name, service in app_services(services).items():
        env = environment(service)
        extra = {k: v for k, v in env.items() if k not in shared}
        assert {k: env[k] for k in shared if k in env} == shared, f"{name}'s shared settings differ from the worker's"
        assert set(shared) <= set(env), f"{name} lacks {sorted(set(shared) - set(env))}"
        allowed = {"PREFEVAL_ADMIN_TOKEN"} if name == "api" else set()
        assert set(extra) <= allowed, f"{name} adds {sorted(set(extra) - allowed)}"
    assert environment(services["api"])["PREFEVAL_ADMIN_TOKEN"].startswith("${PREFEVAL_ADMIN_TOKEN:?"), (
        "the admin token must come from the shell, never be written in the compose file"
    )


def test_api_serves_on_its_published_port(services):
    command, ctx = resolve_prefeval(argv(services["api"].get("command")))
    assert command.name == "serve" and ctx.params["host"] == "0.0.0.0"
    assert f"{ctx.params['port']}:{ctx.params['port']}" in [str(p) for p in services["api"].get("ports", [])]
    assert "container_name" not in services["api"]


def test_settings_accept_each_app_environment(services):
    for name, service in app_services(services).items():
        try:
            Settings.from_env(environment(service), cwd="/app")
        except ConfigError as exc:
            pytest.fail(f"Settings.from_env rejects {name}'s environment: {exc}")


@pytest.fixture(scope="module")
def settings(services) -> Settings:
    env = environment(services["worker"])
    try:
        return Settings.from_env(env, cwd="/app")
    except ConfigError as exc:
        pytest.fail(f"Settings.from_env rejects the worker's environment: {exc}")


def test_database_url(services, settings):
    assert settings.sqlalchemy_url.startswith("postgresql+psycopg://")
    url = make_url(settings.sqlalchemy_url)
    postgres = environment(services["postgres"])
    assert url.host == "postgres" and url.host in services
    assert url.port in (None, POSTGRES_DEFAULT_PORT)
    assert url.database == postgres["POSTGRES_DB"]
    assert url.username == postgres["POSTGRES_USER"]
    assert url.password == postgres["POSTGRES_PASSWORD"]


def test_broker_url(services, settings):
    assert not settings.embedded, "the workers would run in the embedded mode (no broker)"
    url = urlsplit(settings.broker_url)
    assert url.scheme == "redis"
    assert url.hostname in services and str(services[url.hostname]["image"]).startswith("redis")
    args = argv(services[url.hostname].get("command"))
    port = int(args[args.index("--port") + 1]) if "--port" in args else REDIS_DEFAULT_PORT
    assert (url.port or REDIS_DEFAULT_PORT) == port


def test_tracking_uri(services, settings):
    params = mlflow_server_params(services)
    url = urlsplit(settings.tracking_uri)
    assert url.scheme == "http"
    assert url.hostname == "mlflow" and url.hostname in services
    assert url.port == params["port"]


# --------------------------------------------------------------------------- mlflow server


def test_mlflow_backend_store_is_its_own_postgres_database(services):
    params = mlflow_server_params(services)
    store = make_url(params["backend_store_uri"])
    # Plain postgresql:// would mean psycopg2, which the image does not have.
    assert store.drivername == "postgresql+psycopg"
    assert store.host == "postgres" and store.host in services
    postgres = environment(services["postgres"])
    # Both MLflow and prefeval keep an Alembic `alembic_version` table: never one database.
    assert store.database != postgres["POSTGRES_DB"]

    sql = init_sql(services)
    databases = {m.group(1).strip('"'): m.group(2) for m in re.finditer(
        r"CREATE\s+DATABASE\s+(\"?\w+\"?)(?:\s+(?:WITH\s+)?OWNER\s*=?\s*(\w+))?", sql, re.I)}
    roles = {m.group(1).strip('"'): m.group(2) for m in re.finditer(
        r"CREATE\s+(?:ROLE|USER)\s+(\"?\w+\"?)[^;]*?PASSWORD\s+'([^']*)'", sql, re.I)}
    assert store.database in databases, f"no init script creates database {store.database!r}"
    if store.username == postgres["POSTGRES_USER"]:
        assert store.password == postgres["POSTGRES_PASSWORD"]
    else:
        assert roles.get(store.username) == store.password, (
            f"no init script creates role {store.username!r} with the password in the mlflow command"
        )
        owner = databases[store.database]
        assert owner in (None, store.username), f"database {store.database} is owned by {owner}"


def test_mlflow_serves_artifacts_from_a_named_volume(compose, services):
    params = mlflow_server_params(services)
    assert params["serve_artifacts"]
    destination = params["artifacts_destination"]
    assert destination and destination.startswith("/")
    volumes = dict((t, s) for s, t in mounts(services["mlflow"]))
    assert destination in volumes, f"nothing is mounted at the artifact destination {destination}"
    assert is_named_volume(volumes[destination])
    assert volumes[destination] in (compose.get("volumes") or {})


def test_mlflow_listens_publishes_and_checks_health(services):
    params = mlflow_server_params(services)
    assert params["host"] == "0.0.0.0", "bound to loopback, the workers could not reach it"
    port = params["port"]
    published = [str(p) for p in services["mlflow"].get("ports") or []]
    assert any(p.rsplit(":", 1)[-1] == str(port) for p in published), f"port {port} not published: {published}"
    check = healthcheck_text(services["mlflow"])
    assert re.search(rf"(localhost|127\.0\.0\.1):{port}/health", check), f"healthcheck {check!r}"


def test_mlflow_accepts_the_workers_host_header(services, settings):
    from mlflow.server.security_utils import get_default_allowed_hosts, is_allowed_host_header

    params = mlflow_server_params(services)
    allowed = (
        [h.strip() for h in params["allowed_hosts"].split(",")]
        if params["allowed_hosts"] else get_default_allowed_hosts()
    )
    if params["disable_security_middleware"]:
        return
    # What the workers' requests carry (requests sends host:port), and a browser on the host.
    worker_host = urlsplit(settings.tracking_uri).netloc
    assert is_allowed_host_header(allowed, worker_host), (
        f"mlflow server would refuse Host {worker_host!r} (allowed: {allowed})"
    )
    assert is_allowed_host_header(allowed, f"localhost:{params['port']}")


# --------------------------------------------------------------------------- Dockerfile


def test_dockerfile_base_workdir_user_cmd():
    instructions = dockerfile_instructions()
    froms = [args for ins, args in instructions if ins == "FROM"]
    assert froms and froms[0].split()[0] == "python:3.11-slim"
    workdirs = [args for ins, args in instructions if ins == "WORKDIR"]
    assert workdirs and workdirs[-1] == "/app"
    users = [(i, args) for i, (ins, args) in enumerate(instructions) if ins == "USER"]
    assert users, "the image runs as root"
    user = users[-1][1].split(":")[0]
    assert user not in ("root", "0")
    assert any(re.search(rf"\b(useradd|adduser)\b.*\b{re.escape(user)}\b", args) for _, args in runs()), (
        f"user {user!r} is never created"
    )
    cmds = [args for ins, args in instructions if ins == "CMD"]
    assert cmds and json.loads(cmds[-1]) == ["prefeval", "--help"]
    assert users[-1][0] < [i for i, (ins, _) in enumerate(instructions) if ins == "CMD"][-1]


def pip_installs() -> list[tuple[int, str]]:
    """(instruction index, command) of each ``pip install`` in RUN lines, in the order they run."""
    out = []
    for i, args in runs():
        for part in re.split(r"&&|;|\|\|", args):
            if re.search(r"\bpip3?\s+install\b", part):
                out.append((i, part.strip()))
    return out


def test_dockerfile_installs_pinned_cpu_torch_first():
    pin = makefile_torch_pin()
    installs = pip_installs()
    torch_installs = [(n, i, cmd) for n, (i, cmd) in enumerate(installs) if torch_tokens(cmd)]
    assert torch_installs, "the Dockerfile never installs torch"
    for _, _, cmd in torch_installs:
        for token in torch_tokens(cmd):
            assert token.strip("'\"") == pin, f"loose or different torch {token!r} (the Makefile pins {pin})"
    first, _, cmd = torch_installs[0]
    assert first == 0, f"{installs[0][1]!r} is pip-installed before torch"
    assert "--index-url https://download.pytorch.org/whl/cpu" in " ".join(shlex.split(cmd))

    # Without torch's dependencies: the lock, installed next, holds them, hashed.
    assert "--no-deps" in shlex.split(cmd)
    instructions = dockerfile_instructions()
    copies = [(i, args.split()) for i, (ins, args) in enumerate(instructions) if ins == "COPY"]
    code = [i for i, args in copies if args[0] == "." and args[-1] in ("/app", "/app/", ".", "./")]
    assert code, "the repository is not copied to /app"

    # The runtime lock is copied alone and installed, hash-checked, before the code: a code
    # edit then leaves the dependency layer cached.
    locks = [(n, i) for n, (i, c) in enumerate(installs) if "requirements/runtime.txt" in shlex.split(c)]
    assert locks, "the Dockerfile does not install requirements/runtime.txt"
    lock_n, lock_i = locks[0]
    assert first < lock_n and "--require-hashes" in shlex.split(installs[lock_n][1])
    assert any(i < lock_i and args[0] == "requirements/runtime.txt" for i, args in copies), (
        "requirements/runtime.txt is not copied on its own before it is installed"
    )
    assert lock_i < code[0], "the code is copied before the dependencies are installed"

    # The project: after the code, not editable (its migrations are package data), and with
    # nothing left to fetch.
    project = [(n, i, c) for n, (i, c) in enumerate(installs)
               if re.search(r"\s['\"]?\.(\[[^\]]*\])?['\"]?(\s|$)", c + " ")]
    assert project, "the project is not pip-installed from /app"
    for _, i, c in project:
        assert i > code[0] and " -e " not in f" {c} " and "--editable" not in c, f"{c!r}: editable or before the code"
        assert "--no-deps" in shlex.split(c), f"{c!r} may resolve dependencies outside the lock"
    # The pin satisfies pyproject's torch range, so that pip check passes.
    requirement = next(Requirement(r) for r in pyproject()["project"]["dependencies"]
                       if Requirement(r).name == "torch")
    assert requirement.specifier.contains(pin.split("==", 1)[1], prereleases=True)


def test_dockerfile_gives_the_artifact_volume_to_its_user(services):
    destination = mlflow_server_params(services)["artifacts_destination"]
    users = [args for ins, args in dockerfile_instructions() if ins == "USER"]
    user = users[-1].split(":")[0]
    assert any("chown" in args and destination in args and user in args for _, args in runs()), (
        f"{destination} is not created owned by {user}: the named volume would be root's"
    )


# --------------------------------------------------------------------------- .dockerignore


def ignore_patterns() -> list[str]:
    lines = [line.strip() for line in DOCKERIGNORE.read_text().splitlines()]
    return [line.rstrip("/") for line in lines if line and not line.startswith("#")]


def ignored(path: str, patterns: list[str]) -> bool:
    """Docker's rule, closely enough: the last matching pattern wins; a match on a parent counts."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    result = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        pattern = pattern.lstrip("!").lstrip("/")
        if any(fnmatch(p, pattern) or fnmatch(p, pattern.removeprefix("**/")) for p in prefixes):
            result = not negate
    return result


@pytest.mark.parametrize("path", [
    ".venv/bin/python", ".venv-bench/bin/python", ".venv-lock/bin/python", ".git/HEAD", "mlruns/0/meta.yaml",
    "prefeval.db", "mlflow.db", "bench/results/run.json", "prefeval/__pycache__/mdp.cpython-311.pyc",
    "prefeval.egg-info/PKG-INFO",
])
def test_dockerignore_keeps_local_state_out(path):
    assert ignored(path, ignore_patterns()), f"{path} would be sent into the image"


def test_dockerignore_keeps_what_the_install_needs():
    project = pyproject()
    needed = [
        "pyproject.toml", project["project"]["readme"], "service/store/migrations/env.py", "requirements/runtime.txt",
    ]
    for package in project["tool"]["setuptools"]["packages"]["find"]["include"]:
        needed.append(package.rstrip("*") + "/__init__.py")
    patterns = ignore_patterns()
    for path in needed:
        assert not ignored(path, patterns), f".dockerignore leaves {path} out of the image"
