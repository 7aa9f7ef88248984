"""Shared fixtures: a per-session FMU cache, helpers to run short scenarios."""
from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


@pytest.fixture(scope="session", autouse=True)
def fmu_cache(tmp_path_factory):
    """Keep the tests' FMU builds out of the user's cache."""
    cache = tmp_path_factory.mktemp("fmu-cache")
    old = os.environ.get("COOPCL_CACHE")
    os.environ["COOPCL_CACHE"] = str(cache)
    yield cache
    if old is None:
        os.environ.pop("COOPCL_CACHE", None)
    else:
        os.environ["COOPCL_CACHE"] = old


@pytest.fixture(scope="session")
def fmu2(fmu_cache):
    from controller_fmu.build import cached_fmu

    return cached_fmu(2)


@pytest.fixture
def example1():
    from orchestrator.scenario import load_scenario

    return copy.deepcopy(load_scenario("paper-example-1"))


def scenario_file(name: str) -> Path:
    return HERE / "scenarios" / f"{name}.toml"
