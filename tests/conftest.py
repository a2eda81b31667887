"""Shared fixtures. The contest data is found at $UAVGBS_DATA or ../shared/data; when CI
is set and it is missing, the data tests fail instead of skipping."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from uavgbs_env.loaders import contest_instance

ROOT = Path(__file__).resolve().parents[1]


def _data_dir() -> Path:
    env = os.environ.get("UAVGBS_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    d = _data_dir()
    if not (d / "contest2019_dataset1.csv").exists():
        msg = f"contest data not found in {d} (set UAVGBS_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return d


@pytest.fixture(scope="session")
def ds1(data_dir):
    return contest_instance(1, data_dir)


@pytest.fixture(scope="session")
def ds2(data_dir):
    return contest_instance(2, data_dir)
