"""Shared fixtures. Tests that need the real RespiraWorks data skip with a reason when it is absent."""

from pathlib import Path

import pytest

from ventctl.datapaths import find_data_dir, respiraworks_dir


@pytest.fixture(scope="session")
def data_dir() -> Path:
    d = find_data_dir()
    if d is None:
        pytest.skip("real data not found: set VENTCTL_DATA or place ../shared/data beside the project")
    return d


@pytest.fixture(scope="session")
def respiraworks(data_dir) -> Path:
    rw = respiraworks_dir(data_dir)
    if rw is None:
        pytest.skip(f"no RespiraWorks .dat files under {data_dir}")
    return rw
