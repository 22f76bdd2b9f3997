"""The fault-injection campaign: random device faults and SIGKILLs, then resume; nothing lost, doubled or corrupt."""

import pytest

from btfkit.rig.sim.campaign import format_campaign, run_campaign

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("wire", ["usb", "ptpip"])
def test_campaign_loses_nothing(tmp_path, wire, capsys):
    rows = run_campaign(tmp_path, runs=2, kills=2, rate=0.08, seed={"usb": 11, "ptpip": 12}[wire], wire=wire)
    table = format_campaign(rows)
    with capsys.disabled():
        print(f"\nfault campaign over {wire}:\n{table}")
    # every run was killed mid-session and resumed (a later kill point may fall after
    # the end of a short session: then that run simply finished)
    assert all(row.kills >= 1 for row in rows)
    assert sum(sum(row.faults.values()) for row in rows) > 0
    for row in rows:
        assert row.status == "complete", table
        assert (row.lost, row.duplicated, row.corrupt) == (0, 0, 0), table
        assert row.pairs == 3 * 4
