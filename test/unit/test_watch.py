"""deltasync watch's pure parts: telemetry topics found in the graph, samples parsed (single
and grouped layouts), hellos ignored, the table rendered."""

from deltasync_ros.cli.watch import render
from deltasync_ros.ros.watcher import LiveTable, parse_telemetry, telemetry_topics
from deltasync_ros.wire import topics


def test_telemetry_topics_by_run():
    names = ["/deltasync/demo/agent_1/telemetry", "/deltasync/demo/group_2to4/telemetry",
             "/deltasync/demo/agent_1/y", "/deltasync/run_1_ab/group_1_3/telemetry",
             "/rosout", "/deltasync/demo/status"]
    assert telemetry_topics(names) == {
        "demo": ["/deltasync/demo/agent_1/telemetry", "/deltasync/demo/group_2to4/telemetry"],
        "run_1_ab": ["/deltasync/run_1_ab/group_1_3/telemetry"]}


def test_parse_single_and_grouped_samples():
    single = parse_telemetry("/deltasync/demo/agent_3/telemetry", ["zeta1", "zeta_norm", "rho"],
                             [0.1, 0.2, 1.5])
    assert single == {3: {"zeta1": 0.1, "zeta_norm": 0.2, "rho": 1.5}}
    labels = topics.group_labels([4, 5], ["zeta_norm", "rho"])
    grouped = parse_telemetry("/deltasync/demo/group_4to5/telemetry", labels,
                              [0.4, 4.0, 0.5, 5.0])
    assert grouped == {4: {"zeta_norm": 0.4, "rho": 4.0}, 5: {"zeta_norm": 0.5, "rho": 5.0}}


def test_table_keeps_the_newest_and_renders():
    table = LiveTable()
    topic = "/deltasync/demo/group_1to2/telemetry"
    labels = topics.group_labels([1, 2], ["zeta_norm", "rho"])
    assert not table.add(topic, topics.HELLO_FRAME_ID, 0.0, labels, [0, 0, 0, 0])
    assert table.add(topic, topics.step_frame_id(7), 0.07, labels, [0.0, 0.0, 2.0, 1.25])
    assert not table.add(topic, topics.step_frame_id(6), 0.06, labels, [9, 9, 9, 9]) or \
        table.rows[2].k == 7
    assert table.rows[2].values == {"zeta_norm": 2.0, "rho": 1.25}
    assert table.step() == 7
    text = render(table, {"run_id": "demo", "domain_id": 5, "N": 2, "delta": 1.5,
                          "protocol": "noncollaborative", "steps": 100})
    assert "run demo (domain 5, /deltasync/demo)" in text
    assert "step 7/100, t = 0.07 s" in text and "(agent 2)" in text
    assert "1/2" in text  # within delta
    rows = [line.split() for line in text.splitlines()[-2:]]
    assert rows[0][:2] == ["1", "7"] and rows[1][-1] == "NO"
    few = render(table, {"run_id": "demo", "domain_id": 5, "N": 2}, max_rows=1)
    assert "(1 of 2 agents shown" in few and few.splitlines()[-2].split()[0] == "2"
