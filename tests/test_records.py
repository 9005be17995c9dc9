"""Records never say more than happened: summary.json is checked against the files it stands on
(deploy.launch.read_records), and every record is written atomically (supervisor.rundir)."""

import json

from deploy.launch import read_records
from supervisor.rundir import write_atomic


def test_a_summary_without_its_files_is_incomplete_never_completed(tmp_path):
    summary = {"outcome": "completed", "schemes": [{"scheme": "CT3", "ticks": 1876}]}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    got = read_records(tmp_path)
    assert got["outcome"] == "incomplete" and got["outcome_claimed"] == "completed"
    assert "timeseries.mcap" in got["incomplete"] and "telemetry of CT3" in got["incomplete"]
    (tmp_path / "timeseries.mcap").write_bytes(b"mcap")
    (tmp_path / "telemetry" / "00-CT3").mkdir(parents=True)
    assert read_records(tmp_path)["outcome"] == "completed"


def test_a_missing_or_half_written_summary_is_incomplete(tmp_path):
    assert read_records(tmp_path)["outcome"] == "incomplete"
    (tmp_path / "summary.json").write_text('{"outcome": "compl')
    assert read_records(tmp_path)["outcome"] == "incomplete"


def test_an_atomic_write_leaves_the_old_file_or_the_new_one_and_no_temporary(tmp_path):
    path = tmp_path / "pids.json"
    write_atomic(path, "old")
    write_atomic(path, "new")
    assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["pids.json"]


def test_a_lost_dynamics_servers_file_is_stood_in_for_in_its_own_layout():
    """The supervisor's stand-in for a dynamics server whose file never came has the layout the
    dynamics server writes (bus.wire.records.DYNAMICS_FIELDS): NaN values, -1 times."""
    import numpy as np

    from bus.wire.records import DYNAMICS_FIELDS
    from supervisor.telemetry import _fill_missing

    files = {"plant": {"q": np.zeros((7, 6))}}
    _fill_missing(files, ["dynamics"])
    stand_in = files["dynamics"]
    assert set(stand_in) == set(DYNAMICS_FIELDS)
    for field, shape in DYNAMICS_FIELDS.items():
        assert stand_in[field].shape == (7, *shape)
        if field.endswith("_ns"):
            assert (stand_in[field] == -1).all()
        else:
            assert np.isnan(stand_in[field]).all()
