"""pyproject.toml declares what the code imports, and nothing it does not.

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

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("prefeval", "service", "workers", "cli")
FIRST_PARTY = {*PACKAGES, "tests"}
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


def test_every_runtime_dependency_is_imported():
    imports: dict[str, set[str]] = {}
    for package in PACKAGES:
        imports.update(third_party_imports(package))
    unused = declared() - imported_distributions(imports)
    assert not unused, f"[project] dependencies that no module of {PACKAGES} imports: {sorted(unused)}"


def test_every_test_dependency_is_imported():
    unused = declared("test") - declared() - imported_distributions(third_party_imports("tests"))
    assert not unused, f"'test' extra entries that no test imports: {sorted(unused)}"

