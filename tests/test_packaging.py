"""The package declares ranges and the lock pins them: a user's install resolves to the locked environment."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEST_TOOLS = {"pytest", "pytest-benchmark", "pytest-xdist", "hypothesis"}


def _name(requirement: str) -> str:
    return re.split(r"[\[<>=!~ ;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def test_pyproject_declares_ranges_and_keeps_test_tools_out_of_the_runtime():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = project["dependencies"] + [r for extra in project["optional-dependencies"].values() for r in extra]
    assert not [r for r in declared if "==" in r], "exact pins belong in requirements.lock"
    assert not {_name(r) for r in project["dependencies"]} & TEST_TOOLS
    assert {_name(r) for r in project["optional-dependencies"]["test"]} == TEST_TOOLS


def test_every_declared_dependency_is_pinned_by_the_lock():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    locked = {_name(line.split("==")[0]) for line in (ROOT / "requirements.lock").read_text().splitlines()
              if "==" in line and not line.startswith("#")}
    declared = project["dependencies"] + [r for extra in project["optional-dependencies"].values() for r in extra]
    assert {_name(r) for r in declared} - locked == set()
    assert "torch==2.13.0" in (ROOT / "requirements.lock").read_text().splitlines()
