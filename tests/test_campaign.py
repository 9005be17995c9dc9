"""ddarm faults (deploy/campaign.py): a small sweep, lockstep, so its outcome is the controller's."""

import json

import pytest
from processes import ddarm_processes_with

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from deploy.campaign import run_campaign


@pytest.mark.timeout(600)
def test_a_latency_sweep_keeps_ijc_and_stops_ct_past_its_wait(tmp_path):
    # one-way fieldbus latency 0 and 1 ms: a CT tick crosses the fieldbus twice, so at 1 ms every
    # τ(k) arrives 2 ms after its sample, past the default 0.75 T = 1.5 ms wait: the joints fall
    # back 20 times in a row → safe stop.
    # IJC3 never uses the fieldbus: the same at every latency.
    out, points = run_campaign(
        "T1",
        [Scheme.parse("CT3"), Scheme.parse("IJC3")],
        SimConfig(),
        RuntimeConfig(clock="lockstep"),
        latencies=[0.0, 0.001],
        losses=[0.0],
        noises=[0.0],
        out_base=tmp_path,
        quiet=True,
    )
    assert [p["latency_s"] for p in points] == [0.0, 0.001]
    fast, slow = points[0]["schemes"], points[1]["schemes"]
    assert fast["CT3"]["outcome"] == "completed" and fast["CT3"]["deadline_misses"] == 0
    assert fast["CT3"]["max_pos_error_j123"] < fast["IJC3"]["max_pos_error_j123"]  # CT3's advantage
    assert slow["CT3"]["outcome"] == "safe_stop" and "deadline_misses" in slow["CT3"]["reason"]
    assert slow["IJC3"] == {**fast["IJC3"], "run_dir": slow["IJC3"]["run_dir"]}  # untouched by it
    saved = json.loads((out / "campaign.json").read_text())
    assert len(saved["points"]) == 2
    table = (out / "campaign.md").read_text()
    assert "| 1 | 0 | 0 |" in table and "safe stop" in table.lower()
    assert (out / "campaign.png").stat().st_size > 0
    assert not list(tmp_path.glob("**/points/*/figures"))  # the campaign draws its own figure
    for point in points:
        for entry in point["schemes"].values():
            assert not ddarm_processes_with(entry["run_dir"])
