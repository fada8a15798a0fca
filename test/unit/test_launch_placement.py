"""Where ``launch --out RUN.mcap`` leaves its bag and its real-time log RUN.realtime.csv:
the supervisor records both under the partial name, and the CLI places them as simulate does."""

from deltasync_ros.cli.common import StagedOutput
from deltasync_ros.cli.launch import _place


def _run(tmp_path, status, *, bag=b"new bag", log=b"new log", earlier=None, earlier_log=None):
    target = tmp_path / "run.mcap"
    if earlier is not None:
        target.write_bytes(earlier)
    if earlier_log is not None:
        (tmp_path / "run.realtime.csv").write_bytes(earlier_log)
    staged = StagedOutput(str(target))
    with open(staged.tmp, "wb") as handle:  # what the supervisor recorded
        handle.write(bag)
    if log is not None:
        with open(staged.tmp[:-len(".mcap")] + ".realtime.csv", "wb") as handle:
            handle.write(log)
    return staged, _place(staged, status)


def _files(tmp_path) -> dict:
    return {p.name if ".partial-" not in p.name else p.name.split(".partial-")[0] + ".partial"
            + p.suffix: p.read_bytes() for p in tmp_path.iterdir()}


def test_a_run_that_succeeds_moves_bag_and_log_into_place(tmp_path):
    staged, where = _run(tmp_path, "ok", earlier=b"old", earlier_log=b"old log")
    assert where == staged.path
    assert _files(tmp_path) == {"run.mcap": b"new bag", "run.realtime.csv": b"new log"}


def test_a_lockstep_run_removes_the_log_of_the_bag_it_replaced(tmp_path):
    _staged, _where = _run(tmp_path, "ok", log=None, earlier=b"old", earlier_log=b"old log")
    assert _files(tmp_path) == {"run.mcap": b"new bag"}


def test_a_failed_run_keeps_the_earlier_bag_and_leaves_its_own_partial(tmp_path, capsys):
    staged, where = _run(tmp_path, "failed", earlier=b"old", earlier_log=b"old log")
    assert where == staged.tmp
    assert _files(tmp_path) == {"run.mcap": b"old", "run.realtime.csv": b"old log",
                                "run.partial.mcap": b"new bag", "run.partial.csv": b"new log"}
    err = capsys.readouterr().err
    assert f"the bag of this run is {staged.tmp}" in err and "its real-time log is" in err


def test_a_failed_first_run_leaves_its_bag_in_place(tmp_path):
    staged, where = _run(tmp_path, "failed")
    assert where == staged.path
    assert _files(tmp_path) == {"run.mcap": b"new bag", "run.realtime.csv": b"new log"}


def test_bad_input_or_no_bag_leaves_nothing_and_keeps_the_earlier_bag(tmp_path):
    _staged, where = _run(tmp_path, "bad input", earlier=b"old")
    assert where is None and _files(tmp_path) == {"run.mcap": b"old"}
    _staged, where = _run(tmp_path, "failed", bag=b"")  # ended before its bag was begun
    assert where is None and _files(tmp_path) == {"run.mcap": b"old"}
