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


#: a design with a given lung (no fit): quick to evaluate
QUICK_SPEC = """\
name: quick
lung: {model: single_compartment, params: {R: 20, C: 20, P0: 5}}
target: {peep: 5, pip: [25], breaths: 1}
controller: {type: pid, tuning: {method: simc, operating_point: 40}, feedforward: true}
data: [bundled/synthetic/synth_R20_C20.csv]
requirements: {max_rise_time_s: 0.5}
"""


@pytest.fixture()
def quick_spec_text() -> str:
    """YAML text of a small design spec that evaluates in a second or two."""
    return QUICK_SPEC
