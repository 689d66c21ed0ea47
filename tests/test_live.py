"""`hil run --live`: a real run in a subprocess, a real WebSocket client (the `websockets` package)
speaking the Foxglove protocol, messages checked against the cycle log of the same run."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.cyclelog import read_cycle_log
from hil.live import LogFollower, parse_listen
from hil.telemetry import RunningP99
from hilbase.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
EXPECTED_TOPICS = {
    "/hil/cycle": "hil.Cycle",
    "/hil/joints": "hil.Joints",
    "/hil/torque": "hil.Torque",
    "/hil/disturbance": "hil.Disturbance",
    "/hil/timing": "hil.Timing",
    "/hil/drives": "hil.Drives",
    "/hil/timing_histogram": "hil.TimingHistogram",
    "/hil/log": "foxglove.Log",
    "/tf": "foxglove.FrameTransforms",
    "/hil/arm": "foxglove.SceneUpdate",
    "/robot_description": "hil.RobotDescription",
}


def write_short_config(tmp_path, lap_s: float = 3.0) -> Path:
    """The default scenario with a short lap (as tests/test_experiment.py), paths made absolute, and
    a lockstep watchdog of 10 s: a CI machine shared by many jobs can stall a process for over the
    default 1 s, and the watchdog is not what these tests are about."""
    drives = (REPO / "configs" / "arm6" / "drives.toml").read_text()
    drives = drives.replace('urdf = "arm6.urdf"', f'urdf = "{REPO / "configs" / "arm6" / "arm6.urdf"}"')
    drives = drives.replace("lockstep_watchdog_timeout_s = 1.0", "lockstep_watchdog_timeout_s = 10.0")
    (tmp_path / "drives.toml").write_text(drives)
    text = (REPO / "configs" / "default.toml").read_text()
    for key, value in (
        ("urdf", "arm6/arm6.urdf"),
        ("emulator", "arm6/drives.toml"),
        ("model_file", "arm6/identified.json"),
    ):
        path = tmp_path / "drives.toml" if key == "emulator" else REPO / "configs" / value
        text = text.replace(f'{key} = "{value}"', f'{key} = "{path}"')
    text = text.replace("laps = 2", "laps = 1").replace("period_s = 8.0", f"period_s = {lap_s}")
    text = text.replace("ramp_s = 1.0", "ramp_s = 0.5").replace("settle_s = 0.5", "settle_s = 0.2")
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def foxglove_client(port: int, timeout_s: float, enough=None) -> dict:
    """Connect (retrying until the server listens), subscribe to every advertised channel, collect
    every binary message until the server closes the connection (or enough(messages) is true)."""
    import websockets

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            ws = await websockets.connect(
                f"ws://127.0.0.1:{port}",
                subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                max_size=None,
            )
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)
    channels: dict[int, dict] = {}
    topic_of_subscription: dict[int, str] = {}
    messages: list[tuple[str, int, bytes]] = []
    server_info = None
    async with ws:
        subprotocol = ws.subprotocol
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=deadline - time.monotonic())
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "serverInfo":
                    server_info = op
                elif op["op"] == "advertise":
                    subscriptions = []
                    for channel in op["channels"]:
                        channels[channel["id"]] = channel
                        subscription = 1000 + channel["id"]
                        topic_of_subscription[subscription] = channel["topic"]
                        subscriptions.append({"id": subscription, "channelId": channel["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            else:  # opcode 0x01 message data: u32 subscription id, u64 log time (little endian)
                assert frame[0] == 0x01
                subscription = int.from_bytes(frame[1:5], "little")
                log_time = int.from_bytes(frame[5:13], "little")
                messages.append((topic_of_subscription[subscription], log_time, frame[13:]))
                if enough is not None and enough(messages):
                    break
    return {
        "subprotocol": subprotocol,
        "server_info": server_info,
        "channels": channels,
        "messages": messages,
    }


@pytest.mark.slow
def test_live_feed_carries_the_runs_joint_positions(tmp_path):
    config = write_short_config(tmp_path)
    port = free_port()
    log_path = tmp_path / "live.cyclelog"
    run = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "run",
            str(config),
            "--log",
            str(log_path),
            "--live",
            f"127.0.0.1:{port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        got = asyncio.run(foxglove_client(port, timeout_s=400))
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err[-3000:]
    assert f"ws://127.0.0.1:{port}" in err
    assert got["subprotocol"] in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    assert got["server_info"]["name"] == "hil"

    # every channel advertised, each with its schema
    advertised = {c["topic"]: c for c in got["channels"].values()}
    assert set(advertised) == set(EXPECTED_TOPICS)
    for topic, schema_name in EXPECTED_TOPICS.items():
        channel = advertised[topic]
        assert channel["schemaName"] == schema_name
        assert channel["schema"], topic
        assert channel["schemaEncoding"] == (
            "protobuf" if schema_name.startswith("foxglove.") else "jsonschema"
        )

    log = read_cycle_log(log_path)
    assert log.complete
    by_cycle = {int(c): i for i, c in enumerate(log["cycle"])}
    start_ns = int(log.metadata["start_unix_ns"])
    joints = [(t, json.loads(data)) for topic, t, data in got["messages"] if topic == "/hil/joints"]
    assert len(joints) > 100  # a 4.7 s run at 100 Hz: ~470 windows
    for log_time, message in joints:
        i = by_cycle[message["cycle"]]
        assert message["cycle"] % 10 == 0  # 100 Hz of a 1 kHz run
        np.testing.assert_array_equal(message["q_rad"], log["q"][i])  # exact: JSON floats round-trip
        np.testing.assert_array_equal(message["q_ref_rad"], log["q_d"][i])
        assert log_time == start_ns + round(float(log["t_s"][i]) * 1e9)

    # the timing channel's window maximum covers every cycle of its window, not a sample
    timing = [json.loads(data) for topic, _, data in got["messages"] if topic == "/hil/timing"]
    adjacent = [(a, b) for a, b in zip(timing, timing[1:]) if b["cycle"] - a["cycle"] == 10]
    assert len(adjacent) > 50
    for previous, current in adjacent:  # (a message the client was too slow for is dropped)
        window = slice(by_cycle[previous["cycle"]] + 1, by_cycle[current["cycle"]] + 1)
        assert current["window_cycles"] == window.stop - window.start == 10
        assert current["window_cycle_max_us"] == log["cycle_ns"][window].max() / 1e3
        assert current["cycles"] == window.stop

    # drive states: Operation enabled throughout the tracked part
    drives = [json.loads(data) for topic, _, data in got["messages"] if topic == "/hil/drives"]
    assert drives and all(d["state"] == ["OPERATION_ENABLED"] * 6 for d in drives)
    assert all(d["al_state"] == ["OP"] * 6 and d["al_status_code"] == [0] * 6 for d in drives)
    assert any(topic == "/tf" for topic, _, _ in got["messages"])
    description = [json.loads(data) for topic, _, data in got["messages"] if topic == "/robot_description"]
    assert description and "<robot" in description[0]["data"]


def test_listen_addresses_parse_and_bad_ones_are_refused():
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_listen(":0") == ("127.0.0.1", 0)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    with pytest.raises(ConfigError, match="HOST:PORT"):
        parse_listen("localhost")
    with pytest.raises(ConfigError, match="65535"):
        parse_listen("127.0.0.1:70000")


def test_running_p99_is_the_nearest_rank_percentile():
    rng = np.random.default_rng(3)
    values = rng.integers(0, 10_000, 2500)
    p99 = RunningP99()
    for n, v in enumerate(values, start=1):
        p99.add(int(v))
        if n % 97 == 0 or n < 20:
            ordered = np.sort(values[:n])
            assert p99.value == ordered[int(np.ceil(0.99 * n)) - 1]


def test_follower_returns_only_complete_chunks(tmp_path):
    from hil.cyclelog import encode_chunk, encode_footer, encode_header, record_dtype

    path = tmp_path / "growing.cyclelog"
    records = np.zeros(30, dtype=record_dtype(2))
    records["cycle"] = np.arange(30)
    follower = LogFollower(path)
    assert follower.poll() is None  # no file yet
    header = encode_header(2, {"period_s": 0.001})
    path.write_bytes(header[:5])
    assert follower.poll() is None  # torn header
    chunk = encode_chunk(records[:20])
    with open(path, "ab") as f:
        f.write(header[5:] + chunk[:-7])
    assert len(follower.poll()) == 0  # the chunk is still being written
    with open(path, "ab") as f:
        f.write(chunk[-7:] + encode_chunk(records[20:]) + encode_footer(30, 0, 20, "close"))
    got = follower.poll()
    np.testing.assert_array_equal(got["cycle"], np.arange(30))
    assert follower.footer["records"] == 30
    follower.close()


def test_shipped_layout_is_the_generators_and_names_only_real_topics():
    import re

    from hil.layout import SHIPPED, layout_json
    from hil.telemetry import _json_schemas

    assert SHIPPED.read_text(encoding="utf-8") == layout_json(), "run python -m hil.layout"
    named = set(re.findall(r'"(/[a-z_]+(?:/[a-z_]+)?)[.:"]', SHIPPED.read_text(encoding="utf-8")))
    known = set(_json_schemas([])) | {"/hil/log", "/tf", "/hil/arm"}
    assert named and named <= known, named - known
    fields = {
        topic: set(json.loads(data)["properties"]) for topic, (_, data) in _json_schemas(["cycle"]).items()
    }
    for topic, field in re.findall(r'"(/hil/[a-z_]+)\.([a-z_0-9]+)', SHIPPED.read_text(encoding="utf-8")):
        assert field in fields[topic], f"{topic}.{field}"


@pytest.mark.slow
def test_emulate_live_serves_the_plants_side(tmp_path):
    """`hil emulate --live`: the plant at rest at the home pose, drives not yet enabled."""
    import signal

    port = free_port()
    emulate = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "emulate",
            "--endpoint",
            f"ipc://{tmp_path}/emulator.sock",
            "--live",
            f"127.0.0.1:{port}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        got = asyncio.run(
            foxglove_client(
                port, timeout_s=120, enough=lambda m: sum(t == "/hil/joints" for t, _, _ in m) >= 20
            )
        )
        emulate.send_signal(signal.SIGINT)
        out, err = emulate.communicate(timeout=60)
    finally:
        if emulate.poll() is None:
            emulate.kill()
            emulate.wait()
    assert emulate.returncode == 0, err[-3000:]
    topics = {c["topic"] for c in got["channels"].values()}
    assert topics == set(EXPECTED_TOPICS) - {"/hil/disturbance", "/hil/timing", "/hil/timing_histogram"}
    joints = [json.loads(d) for t, _, d in got["messages"] if t == "/hil/joints"]
    home = [0.0, -0.6, -1.0, 0.0, 1.6, 0.0]  # configs/default.toml [trajectory].home_q_rad
    for message in joints:
        assert "q_ref_rad" not in message  # the emulator has no reference
        np.testing.assert_allclose(message["q_rad"], home, atol=1e-3)  # braked at home
    drives = [json.loads(d) for t, _, d in got["messages"] if t == "/hil/drives"]
    assert drives and all(state == "SWITCH_ON_DISABLED" for state in drives[-1]["state"])


@pytest.mark.slow
@pytest.mark.root
@pytest.mark.skipif(os.geteuid() != 0, reason="needs root for veth pairs and raw sockets")
def test_emulate_live_over_ethercat_shows_each_escs_al_state(veth_pair, patient_soem):
    """Before: `hil emulate --transport ethercat --live` showed every drive's AL state as UNKNOWN
    (the feed read only the CiA-402 side). Now the ESCs' AL status and code, as a master reads
    them: INIT before any master, OP while one exchanges process data."""
    import signal
    import threading

    from conftest import start_ethercat_emulator

    from transport import pdo
    from transport.errors import FrameMissed
    from transport.ethercat_link import EthercatLink

    master_if, drives_if = veth_pair
    port = free_port()
    emulate = start_ethercat_emulator(drives_if, "--live", f"127.0.0.1:{port}")
    done = threading.Event()

    def master() -> None:  # after the first INIT samples: OP, process data for a few seconds
        time.sleep(2.0)
        link = EthercatLink(master_if, 6)
        link.open()
        try:
            rx = pdo.rx_image(6)
            while not done.wait(0.001):
                try:
                    link.exchange(rx)
                except FrameMissed:  # one frame lost on a loaded machine: go on, as a master does
                    pass
        finally:
            link.close()

    def al(messages) -> list[list[str]]:
        return [json.loads(d)["al_state"] for t, _, d in messages if t == "/hil/drives"]

    thread = threading.Thread(target=master, daemon=True)
    thread.start()
    try:
        got = asyncio.run(foxglove_client(port, timeout_s=120, enough=lambda m: ["OP"] * 6 in al(m)[-3:]))
    finally:
        done.set()
        thread.join(30)
        emulate.send_signal(signal.SIGINT)
        out, err = emulate.communicate(timeout=60)
    assert emulate.returncode == 0, err[-3000:]
    states = [tuple(row) for row in al(got["messages"])]
    # (the feed's first samples may come before the ESCs exist: UNKNOWN, not known yet)
    assert ("INIT",) * 6 in states and states[-1] == ("OP",) * 6, (states[0], states[-1])
    assert states.index(("INIT",) * 6) < states.index(("OP",) * 6)
