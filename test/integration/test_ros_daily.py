"""The user's daily loop on a real distributed run: the run identity and layout on stderr, a
named run (refused twice), `deltasync watch` from another process, the live Foxglove view over
WebSocket (channels advertised, messages received, equal to the bag), progress off a terminal,
and a result unchanged against `simulate`."""

from __future__ import annotations

import asyncio
import json
import re
import struct
import subprocess
import threading
import time
import uuid

import numpy as np

T_FINAL = 30.0  # 3000 steps: long enough to connect a client and a watcher


def _read_lines(stream, lines: list) -> None:
    for line in stream:
        lines.append(line.rstrip("\n"))


def _wait_for(lines: list, pattern: str, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in list(lines):
            match = re.search(pattern, line)
            if match:
                return match
        time.sleep(0.05)
    raise AssertionError(f"no line matching {pattern!r} in {lines}")


async def _foxglove_client(port: int, topics: list, received: dict, stop: threading.Event):
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        channels = {}
        while not set(topics) <= {c["topic"] for c in channels.values()}:
            message = json.loads(await asyncio.wait_for(ws.recv(), 20))
            if message["op"] == "advertise":
                channels.update({c["id"]: c for c in message["channels"]})
        received["advertised"] = sorted(c["topic"] for c in channels.values())
        received["schemas"] = {c["topic"]: (c["schemaName"], c["encoding"])
                               for c in channels.values()}
        wanted = [cid for cid, c in channels.items() if c["topic"] in topics]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub, "channelId": cid} for sub, cid in enumerate(wanted)]}))
        by_sub = {sub: channels[cid]["topic"] for sub, cid in enumerate(wanted)}
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(message, bytes) and message[0] == 0x01:  # message data
                sub, log_time = struct.unpack_from("<IQ", message, 1)
                received.setdefault(by_sub[sub], []).append((log_time, bytes(message[13:])))


def test_named_run_watch_foxglove_progress_and_unchanged_result(ros_runner, paper, tmp_path):
    from deltasync_ros.bag import read_bag
    from deltasync_ros.wire.cdr import decode_float64

    scenario = paper("noncollab_vicsek_n5")
    run_id = f"daily_{uuid.uuid4().hex[:8]}"
    bag_path = tmp_path / "run.mcap"
    started = time.monotonic()
    proc = ros_runner.start(*ros_runner.command(
        "launch", scenario, "--t-final", T_FINAL, "--run-id", run_id, "--out", bag_path,
        "--foxglove", "0", "--foxglove-rate", "50", "--json"))
    stderr = []
    reader = threading.Thread(target=_read_lines, args=(proc.stderr, stderr), daemon=True)
    reader.start()
    received, stop = {}, threading.Event()
    try:
        identity = _wait_for(stderr, rf"run {run_id}: domain (\d+), namespace "
                                     rf"/deltasync/{run_id}, bag (\S+)", 60)
        assert identity.group(2) == str(bag_path)
        layout = _wait_for(stderr, r"layout: (\d+) agent processes", 5)
        assert layout.group(1) == "5"  # one process per agent at N = 5
        # the same name again, while the first is live: refused before anything starts
        again = ros_runner.launch(scenario, "--t-final", 1, "--run-id", run_id)
        assert again.returncode == 2
        assert f"--run-id {run_id}: a run of that name is live" in again.stderr
        port = int(_wait_for(stderr, r"foxglove: ws://127\.0\.0\.1:(\d+)", 60).group(1))
        topics = ["/agent_3/rho", "/agent_3/zeta_norm", "/agent_2/y"]
        client = threading.Thread(target=lambda: asyncio.run(
            _foxglove_client(port, topics, received, stop)), daemon=True)
        client.start()
        watch = ros_runner.start(*ros_runner.command("watch", "--run", run_id, "--once",
                                                     "--timeout", "60"))
        watch_out, watch_err = watch.communicate(timeout=90)
        assert watch.returncode == 0, watch_err
        stdout, _ = proc.communicate(timeout=240)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=5)
    wall = time.monotonic() - started
    assert proc.returncode == 0, "\n".join(stderr[-10:])

    # watch: one row per agent, with its step, ||zeta_i|| and rho_i
    assert f"run {run_id} (domain {identity.group(1)}, /deltasync/{run_id})" in watch_out
    assert f"bag {bag_path}" in watch_out  # the name given, not the partial one recorded
    assert bag_path.exists() and not list(tmp_path.glob("run.partial-*"))
    rows = [line.split() for line in watch_out.splitlines() if re.match(r"^\s+\d+\s+\d+\s", line)]
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4, 5]
    assert all(float(r[4]) >= 0.0 for r in rows)  # rho_i

    # progress off a terminal: plain lines (no carriage returns), step k/K and the figures
    progress = [line for line in stderr if line.startswith("deltasync launch: step ")]
    if wall > 12.0:
        assert progress, stderr
    for line in progress:
        assert re.search(r"step \d+/3000 \(.*\), t = [\d.]+ s, .* steps/s", line), line
    assert not any("\r" in line for line in stderr)

    # the result is the reference engine's, bit for bit
    summary = json.loads(stdout)
    reference = subprocess.run(ros_runner.command("simulate", scenario, "--t-final", T_FINAL,
                                                  "--json", "--quiet"),
                               capture_output=True, text=True, env=ros_runner.env)
    assert reference.returncode == 0, reference.stderr
    expected = json.loads(reference.stdout)
    for key in ("max_zeta_tail", "coherent_after", "rho_final", "steps", "coherent"):
        assert summary[key] == expected[key], key
    assert summary["ros"]["run_id"] == run_id

    # Foxglove: every per-agent topic of the bag advertised with its ROS 2 schema; the
    # decimated samples received are the bag's own values at those sample times
    bag = read_bag(bag_path)
    bag_topics = [t for t in bag.topics if t.startswith("/agent_")]
    assert set(bag_topics) <= set(received["advertised"])
    assert received["schemas"]["/agent_3/rho"] == ("std_msgs/msg/Float64", "cdr")
    rho = received.get("/agent_3/rho", [])
    assert len(rho) >= 5, f"{len(rho)} /agent_3/rho messages"
    times = np.array([t for t, _ in rho]) * 1e-9
    steps = np.rint(times / 0.01).astype(int)
    assert np.all(np.diff(steps) > 0)
    recorded = bag.signals["rho"].values[steps, 2]
    live = np.array([decode_float64(p) for _, p in rho])
    assert np.array_equal(live, recorded)
    # decimation: at most --foxglove-rate sample times per second of the run (plus the last)
    assert len(rho) <= 50 * summary["wall_s"] + 2
    assert "/agent_2/y" in received
