"""The flow-driven single-compartment fit on the real RespiraWorks QuickLung recordings."""

import pytest

from ventctl.identify.fit import fit_single_compartment
from ventctl.io import read_replays

FLOW_FOLDERS = ["2020-07-31-UFlow-Performance", "2020-06-21-RunForRecord2-AIR"]


@pytest.mark.parametrize("folder", FLOW_FOLDERS)
def test_fitted_compliance_within_15_percent_of_label(respiraworks, folder):
    replays = read_replays(respiraworks / folder)
    assert len(replays) == 8
    for r in replays:
        fit = fit_single_compartment(r)
        assert fit.params["C"] == pytest.approx(r.meta.C, rel=0.15), r.path
        assert fit.params["R"] > 0
