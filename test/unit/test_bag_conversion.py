"""Bags that survive the ecosystem's tools: rosbags-convert (mcap -> sqlite3 -> mcap) keeps
every payload but drops our metadata and attachments; inspect then reads the run from the
latched /deltasync/scenario and /deltasync/design topics and the start/stop events, says so,
and gives the same summary."""

import json
import os
import shutil
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CONVERT = shutil.which("rosbags-convert", path=os.path.dirname(sys.executable))


def deltasync(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd or REPO)


def convert(src, dst, storage):
    proc = subprocess.run([CONVERT, "--src", str(src), "--dst", str(dst), "--dst-storage",
                           storage], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.skipif(CONVERT is None, reason="rosbags-convert is not installed")
@pytest.mark.parametrize("stem", ["noncollab_vicsek_n5", "collab_vicsek_n5"])
def test_round_trip_through_sqlite3_keeps_inspect_json(tmp_path, stem):
    original = tmp_path / "run.mcap"
    proc = deltasync("simulate", f"config/paper/{stem}.yaml", "--t-final", "1.5", "--out",
                     original, "--quiet")
    assert proc.returncode == 0, proc.stderr
    convert(original, tmp_path / "sqlite", "sqlite3")
    assert (tmp_path / "sqlite" / "sqlite.db3").exists()
    convert(tmp_path / "sqlite", tmp_path / "back", "mcap")
    converted = tmp_path / "back" / "back.mcap"

    from mcap.reader import make_reader

    with open(converted, "rb") as handle:
        reader = make_reader(handle)
        names = [m.name for m in reader.iter_metadata()]
        attachments = list(reader.iter_attachments())
    assert "deltasync" not in names and not attachments  # what the conversion drops

    first = deltasync("inspect", original, "--json")
    second = deltasync("inspect", converted, "--json")
    assert first.returncode == 0, first.stderr
    assert second.returncode == 0, second.stderr
    assert "metadata record and attachments are missing" in second.stderr
    assert "/deltasync/scenario" in second.stderr
    a, b = json.loads(first.stdout), json.loads(second.stdout)
    assert a == b

    # the stored scenario re-runs from the converted bag too
    rerun = deltasync("simulate", converted, "--json", "--quiet")
    assert rerun.returncode == 0, rerun.stderr
    assert json.loads(rerun.stdout)["rho_final"] == a["rho_final"]
