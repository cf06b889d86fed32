"""Shared fixtures: the solved plans of test case I (solved once per session) and the CLI."""

import os
import pathlib
import shutil

import pytest

import desens

ROOT = pathlib.Path(__file__).resolve().parents[2]


def cli_path():
    """The `desens` command-line tool: $DESENS_CLI, else target/release/desens of the checkout."""
    given = os.environ.get("DESENS_CLI")
    if given:
        return pathlib.Path(given)
    for profile in ("release", "quick"):
        candidate = ROOT / "target" / profile / "desens"
        if candidate.is_file():
            return candidate
    found = shutil.which("desens")
    return pathlib.Path(found) if found else None


@pytest.fixture(scope="session")
def cli():
    path = cli_path()
    if path is None or not path.is_file():
        if os.environ.get("DESENS_REQUIRE_CLI") == "1":
            pytest.fail("the desens CLI is required (DESENS_REQUIRE_CLI=1) but was not found")
        pytest.skip("the desens CLI is not built (cargo build --release)")
    return path


@pytest.fixture(scope="session")
def mass_spring():
    return desens.cases.mass_spring()


@pytest.fixture(scope="session")
def nominal(mass_spring):
    return mass_spring.solve()


@pytest.fixture(scope="session")
def robust(mass_spring):
    return mass_spring.solve(robust=True)


@pytest.fixture(scope="session")
def examples():
    return ROOT / "examples" / "problems"
