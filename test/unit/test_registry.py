"""The live-run registry: a run id is claimed while the run lives, watch finds it by it."""

import pytest

from deltasync_ros.errors import InputError
from deltasync_ros.ros.registry import RunClaim, find_run, live_runs


def test_claim_publish_find_release(tmp_path):
    folder = str(tmp_path)
    claim = RunClaim("demo", folder)
    claim.publish({"domain_id": 17, "namespace": "/deltasync/demo", "started": 1.0})
    assert [r["run_id"] for r in live_runs(folder)] == ["demo"]
    assert find_run("demo", folder=folder)["domain_id"] == 17
    assert find_run(domain_id=17, folder=folder)["namespace"] == "/deltasync/demo"
    assert find_run("other", folder=folder) is None
    with pytest.raises(InputError, match="--run-id demo: a run of that name is live"):
        RunClaim("demo", folder)
    other = RunClaim("second", folder)
    other.publish({"domain_id": 18, "started": 2.0})
    with pytest.raises(InputError, match="2 live runs: demo .domain 17., second"):
        find_run(folder=folder)
    claim.release()
    other.release()
    assert live_runs(folder) == []
    again = RunClaim("demo", folder)  # free again once released
    again.release()


def test_a_stale_file_is_not_live(tmp_path):
    (tmp_path / "old.json").write_text('{"run_id": "old", "domain_id": 3}')
    assert live_runs(str(tmp_path)) == []
    claim = RunClaim("old", str(tmp_path))  # a crashed run's file is reclaimed
    claim.release()
