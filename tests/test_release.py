"""Release hygiene (issue 29): one version source that every package, the installed
distribution and the changelog agree on; the licence file pyproject names; RL Zoo's output
folder ignored."""

from __future__ import annotations

import importlib.metadata
import re

import pytest

import controllers
import experiments
import pkm_env
from experiments.cli import REPO_ROOT

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11; pyproject parsed only there

PYPROJECT = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())


def test_the_version_has_one_source():
    project = PYPROJECT["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {
        "attr": "pkm_env.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", pkm_env.__version__), pkm_env.__version__
    assert controllers.__version__ == experiments.__version__ == pkm_env.__version__


def test_the_installed_distribution_is_this_version():
    installed = importlib.metadata.version("pkm-track")
    assert installed == pkm_env.__version__, (
        f"the installed metadata says {installed}, the source {pkm_env.__version__}: "
        "reinstall with `pip install -e .`")


def test_the_changelog_has_this_release_and_an_unreleased_section():
    text = (REPO_ROOT / "CHANGELOG.md").read_text()
    releases = re.findall(r"^## \[([^\]]+)\]", text, re.M)
    assert releases[0] == "Unreleased", releases
    assert pkm_env.__version__ in releases, releases
    assert releases[1:] == sorted(releases[1:], key=lambda v: tuple(map(int, v.split("."))),
                                  reverse=True), "releases newest first"


def test_the_licence_is_the_one_pyproject_names():
    assert PYPROJECT["project"]["license"] == {"text": "MIT"}
    text = (REPO_ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "pkm-track contributors" in text


def test_rl_zoo_output_is_ignored():
    ignored = (REPO_ROOT / ".gitignore").read_text().splitlines()
    assert "logs/" in ignored
