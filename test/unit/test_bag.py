"""Run bags: ROS 2 profile compliance, CDR bytes, independent readers, salvage and the CLI."""

from __future__ import annotations

import contextlib
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from deltasync_ros import bag as B
from deltasync_ros.errors import InputError
from deltasync_ros.wire import cdr
from deltasync_ros.wire import messages as M
from deltasync_ros.wire import topics as T

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "config" / "paper"
SCENARIOS = {"noncollaborative": PAPER / "noncollab_vicsek_n5.yaml",
             "collaborative": PAPER / "collab_vicsek_n5.yaml"}
SHARE = Path(sys.prefix) / "share"
T_FINAL = 2.0


class Tee:
    """A sink that keeps every call's arrays and forwards them to the bag writer."""

    def __init__(self, writer):
        self.writer = writer
        self.outputs, self.telemetry, self.w = [], [], []

    def sample(self, k, t, outputs, telemetry):
        self.outputs.append({k2: np.array(v) for k2, v in outputs.items()})
        self.telemetry.append({k2: np.array(v) for k2, v in telemetry.items()})
        self.writer.sample(k, t, outputs, telemetry)

    def disturbance(self, k, times, w_nodes):
        self.w.append(np.array(w_nodes))
        self.writer.disturbance(k, times, w_nodes)


def _load(path):
    from deltasync_ros.design import synthesize
    from deltasync_ros.scenario import load_scenario

    scenario = load_scenario(path)
    with contextlib.redirect_stderr(io.StringIO()):
        design = synthesize(scenario.model, scenario.protocol)
    return scenario, design


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both paper N = 5 scenarios run for 2 s into bags, with the engine's own arrays."""
    from deltasync_ros.run.lockstep import run_lockstep

    folder = tmp_path_factory.mktemp("bags")
    out = {}
    for kind, path in SCENARIOS.items():
        scenario, design = _load(path)
        bag_path = folder / f"{kind}.mcap"
        writer = B.BagWriter.for_run(bag_path, scenario, design, engine="lockstep",
                                     t_final=T_FINAL)
        tee = Tee(writer)
        try:
            result = run_lockstep(scenario, design, t_final=T_FINAL, sink=tee)
        finally:
            writer.close_with(locals().get("result"))
        out[kind] = {"path": bag_path, "scenario": scenario, "design": design,
                     "result": result, "tee": tee, "writer": writer}
    return out


def cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


# (1) ROS 2 profile compliance, field by field --------------------------------------------------
def test_embedded_msg_texts_and_hashes_equal_the_installed_ones():
    checked = 0
    for type_name, text in M.MSG_TEXTS.items():
        pkg, _, name = type_name.split("/")
        path = SHARE / pkg / "msg" / f"{name}.msg"
        if path.exists():
            assert path.read_text(encoding="utf-8") == text, type_name
            checked += 1
    for type_name, digest in M.TYPE_HASHES.items():
        pkg, _, name = type_name.split("/")
        path = SHARE / pkg / "msg" / f"{name}.json"
        if path.exists():
            hashes = json.loads(path.read_text())["type_hashes"]
            assert {"type_name": type_name, "hash_string": digest} in hashes
            checked += 1
    if not checked:
        pytest.skip("no ROS 2 share/ folder in this interpreter's prefix")


def test_message_definitions_follow_rosbag2():
    sep = "\n" + "=" * 80 + "\n"
    texts = M.MSG_TEXTS
    assert M.message_definition(M.JOINT_STATE) == (
        texts[M.JOINT_STATE] + sep + "MSG: std_msgs/Header\n" + texts["std_msgs/msg/Header"]
        + sep + "MSG: builtin_interfaces/Time\n" + texts["builtin_interfaces/msg/Time"])
    assert M.message_definition(M.FLOAT64) == texts[M.FLOAT64]
    assert M.message_definition(M.STRING) == texts[M.STRING]


def test_profile_compliance(runs):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2.metadata import parse_qos

    for kind, run in runs.items():
        dt = run["scenario"].simulation.dt
        with open(run["path"], "rb") as handle:
            reader = make_reader(handle, decoder_factories=[DecoderFactory()])
            header = reader.get_header()
            assert header.profile == "ros2"
            assert header.library.startswith("deltasync_ros/")
            summary = reader.get_summary()
            names = {s.name: s for s in summary.schemas.values()}
            assert set(names) == {M.JOINT_STATE, M.FLOAT64, M.STRING}
            for name, schema in names.items():
                assert schema.encoding == "ros2msg"
                assert schema.data.decode() == M.message_definition(name)
            assert "MSG: std_msgs/Header\n" in names[M.JOINT_STATE].data.decode()
            assert "\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\n" in \
                names[M.JOINT_STATE].data.decode()
            topics = {c.topic: c for c in summary.channels.values()}
            latched = {T.RECORDED_SCENARIO_TOPIC, T.RECORDED_DESIGN_TOPIC}
            expected = {T.EVENTS_TOPIC} | latched
            signals = B.BagLayout(5, kind, 1, 1, 1, 3, dt).signals
            for i in range(1, 6):
                expected |= {T.recorded_topic(i, s) for s in signals}
            assert set(topics) == expected
            assert ("/agent_1/xhat" in topics) == (kind == "collaborative")
            for topic, channel in topics.items():
                assert channel.message_encoding == "cdr"
                schema = summary.schemas[channel.schema_id].name
                qos = yaml.safe_load(channel.metadata["offered_qos_profiles"])
                assert isinstance(qos, list) and len(qos) == 1
                assert list(qos[0]) == ["history", "depth", "reliability", "durability",
                                        "deadline", "lifespan", "liveliness",
                                        "liveliness_lease_duration",
                                        "avoid_ros_namespace_conventions"]
                assert qos[0]["reliability"] == "reliable"
                # the scenario and the design are latched, as the supervisor publishes them
                assert qos[0]["durability"] == ("transient_local" if topic in latched
                                                else "volatile")
                assert qos[0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}
                assert parse_qos(channel.metadata["offered_qos_profiles"])
                assert channel.metadata["topic_type_hash"] == M.TYPE_HASHES[schema]
                if topic in latched:
                    assert schema == M.STRING
                elif topic != T.EVENTS_TOPIC:
                    signal_name = topic.rsplit("/", 1)[1]
                    want = M.FLOAT64 if signal_name in T.RECORDED_SCALARS else M.JOINT_STATE
                    assert schema == want
            counts, events, texts = {}, [], {}
            for schema, channel, message, decoded in reader.iter_decoded_messages(
                    log_time_order=False):
                assert message.log_time == message.publish_time
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic == T.EVENTS_TOPIC:
                    event = json.loads(decoded.data)
                    assert message.log_time == round(event["t"] * 1e9)
                    events.append(event)
                    continue
                if channel.topic in latched:
                    assert message.log_time == 0
                    texts[channel.topic] = decoded.data
                    continue
                k = message.sequence
                assert message.log_time == round((k * dt) * 1e9)
                if schema.name == M.JOINT_STATE:
                    stamp = decoded.header.stamp
                    assert stamp.sec * 10**9 + stamp.nanosec == message.log_time
                    assert decoded.header.frame_id == ""
                    assert not decoded.velocity and not decoded.effort
            steps = round(T_FINAL / dt)
            for topic, count in counts.items():
                if topic.endswith("/w"):
                    assert count == steps
                elif topic in latched:
                    assert count == 1
                elif topic != T.EVENTS_TOPIC:
                    assert count == steps + 1
            assert summary.statistics.message_count == sum(counts.values())
            attachments = {a.name: a for a in reader.iter_attachments()}
            assert attachments["scenario.yaml"].media_type == "application/yaml"
            assert attachments["scenario.yaml"].data.decode() == run["scenario"].text
            assert attachments["design.json"].media_type == "application/json"
            assert json.loads(attachments["design.json"].data)["protocol"] == kind
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            info = meta["deltasync"]
            for key in ("scenario", "N", "protocol", "d", "delta", "dt", "substeps", "seed",
                        "t_final", "engine", "version", "git_revision"):
                assert key in info, key
            assert info["N"] == "5" and info["protocol"] == kind and info["engine"] == "lockstep"
            assert float(info["t_final"]) == T_FINAL
            assert float(info["delta"]) == run["design"].delta
            assert meta["deltasync.summary"]["status"] == "ok"
            stored = json.loads(meta["deltasync.summary"]["summary"])
            assert stored["steps"] == steps
            # as rosbag2's MCAP storage writes it on close
            assert meta["rosbag2"] == {"ROS_DISTRO": M.ROS_DISTRO}
            # the copies that survive tools dropping metadata and attachments
            assert texts[T.RECORDED_SCENARIO_TOPIC] == run["scenario"].text
            assert texts[T.RECORDED_DESIGN_TOPIC] == attachments["design.json"].data.decode()
            assert events[0]["kind"] == "start" and events[0]["run"] == info
            assert events[-1]["kind"] == "stop" and events[-1]["summary"] == stored


def test_layout_labels():
    layout = B.BagLayout(3, "collaborative", 2, 4, 2, 5, 0.01)
    assert layout.labels("w")[:4] == ["w1@0", "w2@0", "w1@1", "w2@1"]
    assert len(layout.labels("w")) == 10
    assert layout.labels("zeta") == ["zeta1", "zeta2"]
    assert layout.labels("xhat") == ["xhat1", "xhat2", "xhat3", "xhat4"]
    assert layout.labels("rho") is None


# (2) CDR bytes against rclpy --------------------------------------------------------------------
def _joint_state_padding(frame_id: str, names, n_position: int) -> set:
    """Payload offsets of the alignment bytes of a JointState (independent of wire.cdr)."""
    pad, pos = set(), 4 + 8

    def align(n):
        nonlocal pos
        while (pos - 4) % n:
            pad.add(pos)
            pos += 1

    pos += 4 + len(frame_id.encode()) + 1
    align(4)
    pos += 4
    for name in names:
        align(4)
        pos += 4 + len(name.encode()) + 1
    align(4)
    pos += 4
    if n_position:
        align(8)
        pos += 8 * n_position
    return pad


def test_cdr_equals_rclpy_serialization(bit_equal):
    serialization = pytest.importorskip("rclpy.serialization")
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, String

    rng = np.random.default_rng(3)
    cases = [(12_345_000_000, ["zeta1", "zeta2"]), (10_000_000, ["y1"]),
             (1_990_000_000, ["xhat1", "xhat2", "xhat3"]),
             (7, [f"w{c}@{j}" for j in range(3) for c in (1, 2)])]
    for stamp_ns, names in cases:
        values = rng.standard_normal(len(names))
        ours = cdr.encode_joint_state(stamp_ns, names, values)
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
        msg.name = names
        msg.position = values.tolist()
        theirs = serialization.serialize_message(msg)
        padding = _joint_state_padding("", names, len(names))
        # rmw_fastrtps sizes the buffer by its estimate (empty float64 sequences aligned to 8):
        # its tail beyond the serialized data is slack, not message
        assert len(theirs) >= len(ours)
        for i, byte in enumerate(ours):
            if i in padding:
                assert byte == 0
            else:
                assert byte == theirs[i], (names, i)
        back = serialization.deserialize_message(ours, JointState)
        assert back.name == names and bit_equal(back.position, values)
        assert (back.header.stamp.sec, back.header.stamp.nanosec) == divmod(stamp_ns, 10**9)
        decoded = cdr.decode_joint_state(ours)
        assert decoded["stamp_ns"] == stamp_ns and bit_equal(decoded["position"], values)
    for value in (0.0, -0.0, 1.5, -2.25e-300, float("inf"), 1 / 3):
        ours = cdr.encode_float64(value)
        assert ours == serialization.serialize_message(Float64(data=value))
        assert bit_equal(cdr.decode_float64(ours), value)
    for text in ("", "ab", '{"t": 0.5, "kind": "fault", "agent": 3, "delta": "δ"}'):
        ours = cdr.encode_string(text)
        assert ours == serialization.serialize_message(String(data=text))
        assert serialization.deserialize_message(ours, String).data == text
        assert cdr.decode_string(ours) == text


# (3) the independent rosbags reader, bit for bit -------------------------------------------------
def test_rosbags_reads_every_message_bit_for_bit(runs, bit_equal):
    from rosbags.highlevel import AnyReader

    for kind, run in runs.items():
        arrays = run["result"].trajectory.arrays()
        tee = run["tee"]
        got = {}
        with AnyReader([Path(run["path"])]) as reader:
            assert reader.message_count == sum(B.read_bag(run["path"]).topics.values())
            for connection, timestamp, raw in reader.messages():
                msg = reader.deserialize(raw, connection.msgtype)
                got.setdefault(connection.topic, []).append((timestamp, msg))
        n_agents, steps = 5, round(T_FINAL / run["scenario"].simulation.dt)
        for i in range(1, n_agents + 1):
            def series(name, key="position", i=i, got=got):
                items = got[T.recorded_topic(i, name)]
                if key == "data":
                    return np.array([m.data for _, m in items])
                return np.array([getattr(m, key) for _, m in items])

            t = np.array([ts for ts, _ in got[T.recorded_topic(i, "y")]]) * 1e-9
            assert np.array_equal(np.rint(t * 1e9), np.rint(arrays["t"] * 1e9))
            assert bit_equal(series("y"), arrays["y"][:, i - 1])
            assert bit_equal(series("zeta"), arrays["zeta"][:, i - 1])
            assert bit_equal(series("zeta_norm", "data"), arrays["zeta_norm"][:, i - 1])
            assert bit_equal(series("rho", "data"), arrays["rho"][:, i - 1])
            w = np.stack([x[i - 1].reshape(-1) for x in tee.w])
            assert bit_equal(series("w"), w) and len(w) == steps
            names = got[T.recorded_topic(i, "w")][0][1].name
            assert names[:3] == ["w1@0", "w1@1", "w1@2"]
            if kind == "collaborative":
                assert bit_equal(series("alpha", "data"), arrays["alpha"][:, i - 1])
                assert bit_equal(series("czeta_tilde_norm", "data"),
                                 arrays["czeta_tilde_norm"][:, i - 1])
                xhat = np.stack([o["xhat"][i - 1] for o in tee.outputs])
                assert bit_equal(series("xhat"), xhat)
                assert got[T.recorded_topic(i, "xhat")][0][1].name == ["xhat1", "xhat2",
                                                                        "xhat3"]
        events = [json.loads(m.data) for _, m in got[T.EVENTS_TOPIC]]
        assert [e["kind"] for e in events] == ["start", "stop"]
        assert events[-1]["status"] == "ok"


def test_own_reader_matches_the_engine(runs, bit_equal):
    for kind, run in runs.items():
        bag = B.read_bag(run["path"])
        arrays = run["result"].trajectory.arrays()
        assert bag.finished and bag.cut_reason is None and bag.consistent
        assert bag.complete_step == round(T_FINAL / 0.01) and bag.status == "ok"
        for name in ("zeta", "y", "zeta_norm", "rho") + (
                ("alpha", "czeta_tilde_norm") if kind == "collaborative" else ()):
            assert bit_equal(bag.signals[name].values, arrays[name]), name
        assert bit_equal(bag.signals["w"].values, np.stack(run["tee"].w).reshape(200, 5, -1))
        p = 1 if kind == "collaborative" else 2
        assert bag.signals["zeta"].labels == T.component_labels("zeta", p)
        t, values = bag.signals["rho"].series(3)
        assert bit_equal(values, arrays["rho"][:, 2]) and len(t) == 201
        summary = B.rebuild_summary(bag)
        for key, value in run["result"].summary.items():
            assert summary[key] == value, key
        assert summary["topics"]["/agent_1/y"] == 201
        assert B.scenario_text(run["path"]) == run["scenario"].text
        again = B.load_stored_scenario(run["path"])
        assert again.name == run["scenario"].name and again.n_agents == 5


# (4) salvage of cut files ------------------------------------------------------------------------
def test_salvage_at_many_cuts(runs, tmp_path, bit_equal):
    path = runs["collaborative"]["path"]
    full = B.read_bag(path)
    data = path.read_bytes()
    cuts = sorted({int(f * len(data)) for f in np.linspace(0.05, 0.999, 23)} | {len(data) - 1})
    last_k = -2
    for cut in cuts:
        cut_path = tmp_path / "cut.mcap"
        cut_path.write_bytes(data[:cut])
        try:
            bag = B.read_bag(cut_path)
        except InputError as exc:  # cut inside the identity records at the very start
            assert "not a deltasync bag" in str(exc) and cut < 2000
            continue
        assert not bag.problems, (cut, bag.problems)
        assert bag.complete_step >= last_k  # more bytes never recover less
        last_k = bag.complete_step
        K = bag.complete_step
        if cut < len(data) - 1:
            assert bag.cut_reason is not None or bag.finished
        for name, signal_data in bag.signals.items():
            rows = max(K if name == "w" else K + 1, 0)
            assert bit_equal(signal_data.values[:rows], full.signals[name].values[:rows])
    assert last_k == full.complete_step


def test_inspect_warns_on_a_cut_file_and_exits_zero(runs, tmp_path):
    data = runs["noncollaborative"]["path"].read_bytes()
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[: int(0.6 * len(data))])
    bag = B.read_bag(cut_path)
    assert 0 <= bag.complete_step < 200 and bag.consistent
    out = cli("inspect", cut_path, "--json")
    assert out.returncode == 0, out.stderr
    assert "warning" in out.stderr and f"complete up to step {bag.complete_step}" in out.stderr
    assert f"t = {bag.complete_step * 0.01:g} s" in out.stderr
    summary = json.loads(out.stdout)
    assert summary["bag"]["cut"] is True and summary["steps"] == bag.complete_step
    assert summary["t_final"] == pytest.approx(bag.complete_step * 0.01)


def test_sigkill_and_sigterm_of_simulate(tmp_path):
    """A killed simulate leaves a salvageable bag; SIGTERM finishes it (exit 130)."""
    for how in (signal.SIGKILL, signal.SIGTERM):
        out = tmp_path / f"run_{how.name}.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "deltasync_ros.cli.main", "simulate",
                                 SCENARIOS["noncollaborative"], "--t-final", "1000", "--out",
                                 out], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                cwd=ROOT)
        # the bag is written as run_<how>.partial-XXXX.mcap and renamed when the run ends
        deadline = time.monotonic() + 30
        partial = []
        while time.monotonic() < deadline and (
                not partial or partial[0].stat().st_size < 60_000):
            partial = sorted(tmp_path.glob(f"run_{how.name}.partial-*.mcap"))
            time.sleep(0.05)
        proc.send_signal(how)
        _, err = proc.communicate(timeout=30)
        if how == signal.SIGKILL:  # killed: the partial bag stays under its temporary name
            assert not out.exists()
            out = partial[0]
        bag = B.read_bag(out)
        assert bag.consistent and bag.complete_step > 0, bag.problems
        if how == signal.SIGKILL:
            assert proc.returncode == -signal.SIGKILL
            assert not bag.finished and bag.status == "cut"
        else:
            assert proc.returncode == 130, err
            assert bag.finished and bag.status == "interrupted"
            assert bag.events[-1]["kind"] == "stop"


# (5) round trip through the command line --------------------------------------------------------
@pytest.mark.parametrize("kind", ["noncollaborative", "collaborative"])
def test_simulate_inspect_round_trip(kind, tmp_path):
    out = tmp_path / "x.mcap"
    sim = cli("simulate", SCENARIOS[kind], "--t-final", "2", "--out", out, "--json")
    assert sim.returncode == 0, sim.stderr
    ins = cli("inspect", out, "--json")
    assert ins.returncode == 0, ins.stderr
    a, b = json.loads(sim.stdout), json.loads(ins.stdout)
    for key in a:
        if key not in ("wall_s", "steps_per_s"):
            assert b[key] == a[key], key
    assert b["wall_s"] == pytest.approx(a["wall_s"], rel=1e-9)
    assert b["topics"]["/agent_5/w"] == 200 and b["topics"][T.EVENTS_TOPIC] == 2
    assert ins.stderr == ""
    human = cli("inspect", out)
    assert human.returncode == 0 and "delta-level coherence" in human.stdout
    assert "/agent_<i>/zeta" in human.stdout


# (6) bad input ----------------------------------------------------------------------------------
def test_bad_input_exit_two(tmp_path):
    from mcap.writer import Writer

    text = tmp_path / "notes.mcap"
    text.write_text("hello, not a bag\n")
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as handle:
        writer = Writer(handle)
        writer.start(profile="ros2", library="someone-else")
        sid = writer.register_schema(M.FLOAT64, "ros2msg", M.MSG_TEXTS[M.FLOAT64].encode())
        cid = writer.register_channel("/x", "cdr", sid, {"offered_qos_profiles": ""})
        writer.add_message(cid, 0, cdr.encode_float64(1.0), 0)
        writer.finish()
    for path, words in ((text, "not an MCAP file"), (foreign, "not a deltasync bag"),
                        (tmp_path / "missing.mcap", "no such file")):
        out = cli("inspect", path)
        assert out.returncode == 2, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], out.stderr
        assert out.stdout == ""


def test_bad_output_paths_exit_two_before_writing(runs, tmp_path):
    from deltasync_ros.cli.main import main

    path = runs["noncollaborative"]["path"]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cases = [["--plot", tmp_path / "nope" / "f.png"], ["--plot", tmp_path / "f.jpg"],
             ["--csv", blocker], ["--csv", tmp_path / "nope" / "dir"],
             ["--csv", tmp_path / "ok", "--plot", tmp_path / "nope" / "f.png"]]
    for extra in cases:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            assert main(["inspect", str(path), *map(str, extra)]) == 2, extra
        assert len(err.getvalue().strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# (7) --csv and --plot ---------------------------------------------------------------------------
def test_csv_and_plot(runs, tmp_path, bit_equal):
    run = runs["collaborative"]
    folder, figure = tmp_path / "csv", tmp_path / "fig.png"
    out = cli("inspect", run["path"], "--csv", folder, "--plot", figure)
    assert out.returncode == 0, out.stderr
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bag = B.read_bag(run["path"])
    expected = {"y": ["y1"], "xhat": ["xhat1", "xhat2", "xhat3"], "zeta": ["zeta1"],
                "zeta_norm": ["zeta_norm"], "rho": ["rho"], "alpha": ["alpha"],
                "czeta_tilde_norm": ["czeta_tilde_norm"], "w": ["w1@0", "w1@1", "w1@2"]}
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{s}.csv" for s in expected)
    for name, columns in expected.items():
        lines = (folder / f"{name}.csv").read_text().splitlines()
        assert lines[0].split(",") == ["t", "agent", *columns]
        steps = 200 if name == "w" else 201
        assert len(lines) == 1 + steps * 5
        table = np.loadtxt(folder / f"{name}.csv", delimiter=",", skiprows=1, ndmin=2)
        assert np.array_equal(table[:, 1], np.tile(np.arange(1, 6), steps))
        assert np.allclose(table[:, 0], np.repeat(np.arange(steps) * 0.01, 5), atol=1e-12)
        values = bag.signals[name].values[:steps].reshape(steps * 5, -1)
        assert bit_equal(table[:, 2:], values)


# writer behaviour -------------------------------------------------------------------------------
def _tiny_writer(path, **options):
    layout = B.BagLayout(2, "noncollaborative", 1, 2, 1, 3, 0.01)
    meta = {"N": "2", "protocol": "noncollaborative", "dt": "0.01", "steps": "10",
            "t_final": "0.1", "d": "0.5", "delta": "1.0"}
    return B.BagWriter(path, layout, metadata=meta, **options)


def _feed(writer, ks, w_ks=None):
    for k in ks:
        x = float(k)
        writer.sample(k, k * 0.01, {"y": np.array([[x], [-x]])},
                      {"zeta": np.array([[x], [x]]), "zeta_norm": np.array([x, x]),
                       "rho": np.array([1.0, 2.0])})
        if w_ks is None or k in w_ks:
            writer.disturbance(k, None, np.full((2, 3, 1), x))


def test_holes_duplicates_and_idempotent_close(tmp_path):
    good = _tiny_writer(tmp_path / "good.mcap")
    _feed(good, range(11), w_ks=range(10))
    good.close({"steps": 10}, "ok")
    good.close(None, "failed", "ignored")  # idempotent
    bag = B.read_bag(tmp_path / "good.mcap")
    assert bag.consistent and bag.complete_step == 10 and bag.status == "ok"
    with pytest.raises(ValueError):
        good.sample(11, 0.11, {}, {})

    holes = _tiny_writer(tmp_path / "holes.mcap")
    _feed(holes, [0, 1, 3, 4])
    holes.close(None, "ok")
    bag = B.read_bag(tmp_path / "holes.mcap")
    assert bag.complete_step == 1 and not bag.consistent
    assert any("step 2 is missing" in p for p in bag.problems)
    from deltasync_ros.cli.main import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main(["inspect", str(tmp_path / "holes.mcap"), "--json"]) == 1
    assert "inconsistent recording" in err.getvalue() and "step 2" in err.getvalue()

    dup = _tiny_writer(tmp_path / "dup.mcap")
    _feed(dup, [0, 1, 1, 2])
    dup.close(None, "failed", "dup")
    bag = B.read_bag(tmp_path / "dup.mcap")
    assert any("duplicated" in p for p in bag.problems)


def test_close_with_and_events(tmp_path):
    from deltasync_ros.run.lockstep import RunResult

    writer = _tiny_writer(tmp_path / "int.mcap")
    with pytest.raises(KeyboardInterrupt):
        try:
            _feed(writer, range(3))
            writer.event(0.02, "fault", agent=2, detail="late sample")
            raise KeyboardInterrupt
        finally:
            writer.close_with(None)
    bag = B.read_bag(tmp_path / "int.mcap")
    assert bag.status == "interrupted" and bag.finished
    assert [e["kind"] for e in bag.events] == ["start", "fault", "stop"]
    assert bag.events[1] == {"t": 0.02, "kind": "fault", "agent": 2, "detail": "late sample"}

    writer = _tiny_writer(tmp_path / "fail.mcap")
    _feed(writer, range(2))
    writer.close_with(RunResult({"steps": 1}, None, {}, failure=RuntimeError("diverged")))
    bag = B.read_bag(tmp_path / "fail.mcap")
    assert bag.status == "failed" and bag.reason == "diverged" and bag.consistent


def test_failed_run_bag_exits_one(tmp_path):
    from deltasync_ros.cli.main import main
    from deltasync_ros.run.lockstep import run_lockstep
    from deltasync_ros.scenario import loads_scenario

    text = SCENARIOS["noncollaborative"].read_text().replace(
        "  seed: 1", "  seed: 1\n  divergence_bound: 2.0")
    scenario = loads_scenario(text, name="diverges")
    _, design = _load(SCENARIOS["noncollaborative"])
    path = tmp_path / "div.mcap"
    writer = B.BagWriter.for_run(path, scenario, design, engine="lockstep", t_final=1.0)
    try:
        result = run_lockstep(scenario, design, t_final=1.0, sink=writer)
    finally:
        writer.close_with(locals().get("result"))
    assert result.failure is not None
    bag = B.read_bag(path)
    assert bag.status == "failed" and bag.consistent
    summary = B.rebuild_summary(bag)
    for key, value in result.summary.items():
        if key not in ("wall_s", "steps_per_s"):
            assert summary[key] == value, key
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main(["inspect", str(path)]) == 1
    assert "the recorded run failed" in err.getvalue()


def test_chunks_bound_the_loss_to_half_a_second(tmp_path):
    """Chunks close at step boundaries every 0.5 s of sim time: a cut loses at most that."""
    from mcap.stream_reader import StreamReader

    writer = _tiny_writer(tmp_path / "chunks.mcap", flush_wall_s=1e9)
    _feed(writer, range(301), w_ks=range(300))
    writer.close(None)
    spans = []
    with open(tmp_path / "chunks.mcap", "rb") as handle:
        for record in StreamReader(handle, emit_chunks=True).records:
            if type(record).__name__ == "Chunk":
                spans.append((record.message_start_time, record.message_end_time))
    sample_spans = [(a, b) for a, b in spans if b - a > 0]
    assert all(b - a < 0.5e9 for a, b in sample_spans)
    assert len(sample_spans) >= 6


def test_top_level_and_foreign_messages_are_tolerated(tmp_path, bit_equal):
    """An unchunked MCAP with our metadata and topics (another writer) reads the same."""
    from mcap.writer import Writer

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle, use_chunking=False)
        writer.start(profile="ros2", library="other")
        writer.add_metadata("deltasync", {"N": "1", "protocol": "noncollaborative",
                                          "dt": "0.5", "steps": "1", "t_final": "0.5",
                                          "d": "1", "delta": "1"})
        js = writer.register_schema(M.JOINT_STATE, "ros2msg", b"")
        f64 = writer.register_schema(M.FLOAT64, "ros2msg", b"")
        chans = {s: writer.register_channel(T.recorded_topic(1, s), "cdr",
                                            f64 if s in T.RECORDED_SCALARS else js)
                 for s in ("y", "zeta", "w", "zeta_norm", "rho")}
        for k in (0, 1):
            ns = int(round(k * 0.5 * 1e9))
            for s in ("y", "zeta"):
                writer.add_message(chans[s], ns, cdr.encode_joint_state(ns, ["a"], [k + 0.5]), ns)
            for s in ("zeta_norm", "rho"):
                writer.add_message(chans[s], ns, cdr.encode_float64(k + 0.25), ns)
            if k == 0:
                writer.add_message(chans["w"], ns, cdr.encode_joint_state(ns, ["w1@0"], [3.0]),
                                   ns)
        writer.finish()
    bag = B.read_bag(path)
    assert bag.consistent and bag.complete_step == 1
    assert bit_equal(bag.signals["y"].values[:, 0, 0], [0.5, 1.5])
    assert bit_equal(bag.signals["rho"].values[:, 0], [0.25, 1.25])
    assert bag.topics[T.recorded_topic(1, "w")] == 1 and bag.finished
