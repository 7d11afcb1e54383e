"""pyproject.toml declares what the code imports, the lock files agree with it, and the wheel
carries the migrations.

Every top-level import of a third-party module in the packages must come from a runtime
dependency, and every one in tests/ from a runtime or a 'test' dependency: one that arrives
only through another package's requirements can vanish when that package changes its own.
Import names are mapped to distributions by importlib.metadata (the installed environment).
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("prefeval", "service", "workers", "cli")
FIRST_PARTY = {*PACKAGES, "tests", "tools"}  # tools: the repository's own scripts (make docs), not installed
# Typing-only modules (under TYPE_CHECKING) that no distribution provides at run time.
TYPING_ONLY = {"_typeshed"}


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def declared(*extras: str) -> set[str]:
    requirements = list(project()["dependencies"])
    for extra in extras:
        requirements += project()["optional-dependencies"][extra]
    return {canonical(Requirement(r).name) for r in requirements}


def third_party_imports(folder: str) -> dict[str, set[str]]:
    """Top-level module name -> the files that import it, for absolute imports in ``folder``."""
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in FIRST_PARTY | TYPING_ONLY:
                    found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


def undeclared(imports: dict[str, set[str]], allowed: set[str]) -> list[str]:
    distributions = importlib.metadata.packages_distributions()
    problems = []
    for module, files in sorted(imports.items()):
        providers = {canonical(d) for d in distributions.get(module, [])}
        if not providers & allowed:
            where = ", ".join(sorted(files)[:3])
            problems.append(f"{module} (from {sorted(providers) or 'no installed distribution'}) in {where}")
    return problems


def imported_distributions(imports: dict[str, set[str]]) -> set[str]:
    distributions = importlib.metadata.packages_distributions()
    return {canonical(d) for module in imports for d in distributions.get(module, [])}


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_are_runtime_dependencies(package):
    problems = undeclared(third_party_imports(package), declared())
    assert not problems, f"imported by {package}/ but not in [project] dependencies: {problems}"


def test_test_imports_are_declared():
    problems = undeclared(third_party_imports("tests"), declared("test"))
    assert not problems, f"imported by tests/ but not in the dependencies or the 'test' extra: {problems}"


SERVED_BY_NAME = {"uvloop": "loop=SERVE_LOOP", "httptools": "http=SERVE_HTTP"}
"""Runtime dependencies that no module imports, since ``prefeval serve`` names them to uvicorn:
what must be in cli/pipeline.py's call for the entry to be in use."""


def test_every_runtime_dependency_is_imported():
    imports: dict[str, set[str]] = {}
    for package in PACKAGES:
        imports.update(third_party_imports(package))
    serving = (ROOT / "cli" / "pipeline.py").read_text()
    named = {name for name, argument in SERVED_BY_NAME.items() if argument in serving}
    unused = declared() - imported_distributions(imports) - named
    assert not unused, f"[project] dependencies that no module of {PACKAGES} imports: {sorted(unused)}"


def test_the_api_is_served_on_libuv_and_the_c_parser():
    """What ``prefeval serve`` names is installed and is what uvicorn then runs on."""
    import uvicorn.config
    import uvloop
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from cli.pipeline import SERVE_HTTP, SERVE_LOOP

    config = uvicorn.config.Config(app="cli.pipeline:api_app", factory=True, loop=SERVE_LOOP, http=SERVE_HTTP)
    assert uvicorn.config.import_from_string(uvicorn.config.HTTP_PROTOCOLS[config.http]) is HttpToolsProtocol
    make_loop = config.get_loop_factory()
    assert make_loop is not None
    loop = make_loop()
    try:
        assert isinstance(loop, uvloop.Loop), type(loop)
    finally:
        loop.close()


PLUGINS_BY_FLAG = {"pytest-xdist": "-n "}
"""pytest plugins that no test imports, since a flag of the test command turns them on: the
flag that must be in the Makefile's test target for the entry to be in use."""


def test_every_test_dependency_is_imported():
    unused = declared("test") - declared() - imported_distributions(third_party_imports("tests"))
    makefile = (ROOT / "Makefile").read_text()
    used_by_flag = {name for name, flag in PLUGINS_BY_FLAG.items() if flag in makefile}
    assert not unused - used_by_flag, f"'test' extra entries that no test imports: {sorted(unused - used_by_flag)}"


# --------------------------------------------------------------------------- the lock files

LOCKS = {"runtime": (), "dev": ("test", "lint"), "bench": ("bench",)}
"""requirements/<name>.txt and the extras it adds to the dependencies (make lock)."""


def pins(name: str) -> dict[str, str]:
    text = (ROOT / "requirements" / f"{name}.txt").read_text()
    return {canonical(m[1]): m[2] for m in re.finditer(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)", text, re.M)}


@pytest.mark.parametrize("name", LOCKS)
def test_lock_is_hashed_and_leaves_torch_out(name):
    text = (ROOT / "requirements" / f"{name}.txt").read_text()
    entries = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 1)[1])
    unhashed = [e.split()[0] for e in entries if re.match(r"[A-Za-z0-9]", e) and "--hash=sha256:" not in e]
    assert not unhashed, f"requirements/{name}.txt pins without a hash: {unhashed}"
    # torch is installed first, pinned, from its CPU build; a CUDA build would bring nvidia-*.
    locked = pins(name)
    assert "torch" not in locked
    assert not [p for p in locked if p.startswith(("nvidia-", "triton"))], f"a CUDA torch in requirements/{name}.txt"


@pytest.mark.parametrize("name", LOCKS)
def test_lock_agrees_with_pyproject(name):
    """A requirement edited in pyproject.toml without `make lock` fails here."""
    requirements = list(project()["dependencies"])
    for extra in LOCKS[name]:
        requirements += project()["optional-dependencies"][extra]
    locked = pins(name)
    problems = []
    for requirement in map(Requirement, requirements):
        key = canonical(requirement.name)
        if key == "torch":
            continue
        if key not in locked:
            problems.append(f"{requirement} is not locked")
        elif not requirement.specifier.contains(locked[key], prereleases=True):
            problems.append(f"{requirement} is locked at {locked[key]}")
    assert not problems, f"requirements/{name}.txt is out of date (make lock): {problems}"


@pytest.mark.parametrize("name", [n for n in LOCKS if n != "runtime"])
def test_locks_share_the_runtime_pins(name):
    runtime, other = pins("runtime"), pins(name)
    differ = {p: (v, other.get(p)) for p, v in runtime.items() if other.get(p) != v}
    assert not differ, f"requirements/{name}.txt moves runtime pins (runtime, {name}): {differ}"


# --------------------------------------------------------------------------- package data


def test_wheel_carries_every_migration_file():
    """service/store/migrations/ is not a package: only [tool.setuptools.package-data] puts it in."""
    from fnmatch import fnmatch

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = tool["package-data"]["service.store"]
    store = ROOT / "service" / "store"
    files = [p.relative_to(store).as_posix() for p in (store / "migrations").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    assert "migrations/env.py" in files and "migrations/script.py.mako" in files
    left_out = [f for f in files if not any(fnmatch(f, pattern) and f.count("/") == pattern.count("/")
                                            for pattern in patterns)]
    assert not left_out, f"package data leaves these out of the wheel: {left_out}"


def test_migrations_are_found_inside_the_package():
    from service.store import db

    assert db.MIGRATIONS == ROOT / "service" / "store" / "migrations"
    assert (db.MIGRATIONS / "env.py").is_file()
