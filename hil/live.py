"""Live feed: a Foxglove WebSocket server (foxglove-sdk) fed from the cycle log as it is written.

Nothing of it runs in the real-time loop or in its process. The loop pushes each cycle's record
into the shared-memory ring, the writer process drains the ring into the cycle log every 10 ms
(hil/cyclelog.py); this process (``python -m hil.live``, started by ``hil run --live``) follows
that file as it grows — the bytes the writer already drained, read back from the page cache —
decodes each complete chunk and publishes the channels of hil/telemetry.py, decimated to
``--rate-hz`` of run time (timing maxima and fault checks still see every cycle). It stops when
the log's footer arrives or its parent goes away.

Following the file rather than the ring keeps both the loop and the writer exactly as they were:
a slow or crashed live server can neither fill the ring nor stall a flush.

``python -m hil.live watch HOST:PORT`` is a minimal WebSocket client (the ``websockets`` package)
that subscribes to every channel and counts what arrives: ``hil bench`` uses it as the connected
client of its with-live measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np

from hil.cyclelog import FORMAT, _dtype_from_lists
from hil.telemetry import DEFAULT_RATE_HZ, Telemetry
from hilbase.errors import ConfigError
from hilbase.rt import helper_env

DEFAULT_LISTEN = "127.0.0.1:8765"
POLL_S = 0.005
BACKLOG_MESSAGES = 8192  # per client (SDK default 1024): ~1 s of a lockstep run's messages
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


def parse_listen(text: str) -> tuple[str, int]:
    """'HOST:PORT', ':PORT' or 'PORT' -> (host, port); host defaults to 127.0.0.1."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ConfigError(f"--live {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}") from None
    if not 0 <= number <= 65535:
        raise ConfigError(f"--live {text!r}: port {number} is outside 0..65535")
    return host or "127.0.0.1", number


class LogFollower:
    """Reads a cycle log while it is written: the header, then each chunk once it is complete."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.file: BinaryIO | None = None
        self.buffer = bytearray()
        self.header: dict | None = None
        self.dtype: np.dtype | None = None
        self.footer: dict | None = None

    def poll(self) -> np.ndarray | None:
        """Records completed since the last call (maybe none); None until the header is there."""
        if self.file is None:
            try:
                self.file = open(self.path, "rb")  # noqa: SIM115 - held for the follower's life
            except FileNotFoundError:
                return None
        self.buffer += self.file.read()
        if self.header is None:
            unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
            unpacker.feed(bytes(self.buffer))
            try:
                header = unpacker.unpack()
            except msgpack.OutOfData:
                return None
            if not isinstance(header, dict) or header.get("format") != FORMAT:
                raise ValueError(f"{self.path}: not a {FORMAT} file")
            self.header = header
            self.dtype = _dtype_from_lists(header["dtype"])
            del self.buffer[: unpacker.tell()]
        assert self.dtype is not None
        parts = []
        while self.buffer and self.footer is None:
            tag = self.buffer[0]
            if tag in (0xC4, 0xC5, 0xC6):
                width = {0xC4: 1, 0xC5: 2, 0xC6: 4}[tag]
                if len(self.buffer) < 1 + width:
                    break
                n = int.from_bytes(self.buffer[1 : 1 + width], "big")
                if len(self.buffer) < 1 + width + n:
                    break  # the rest of this chunk is still being written
                raw = bytes(self.buffer[1 + width : 1 + width + n])
                parts.append(np.frombuffer(raw, dtype=self.dtype))
                del self.buffer[: 1 + width + n]
            else:
                unpacker = msgpack.Unpacker(raw=False, strict_map_key=False)
                unpacker.feed(bytes(self.buffer))
                try:
                    obj = unpacker.unpack()
                except msgpack.OutOfData:
                    break
                del self.buffer[: unpacker.tell()]
                if isinstance(obj, dict) and obj.get("end"):
                    self.footer = obj
        if not parts:
            return np.zeros(0, dtype=self.dtype)
        return np.concatenate(parts)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


class LiveServer:
    """The Foxglove WebSocket server and one SDK channel per telemetry channel."""

    def __init__(self, host: str, port: int) -> None:
        import foxglove

        self.foxglove = foxglove
        self.context = foxglove.Context()
        self.resend_description = False
        outer = self

        class Listener:  # foxglove.websocket.ServerListener protocol (the methods it calls)
            def on_subscribe(self, client, channel) -> None:
                if channel.topic == "/robot_description":
                    outer.resend_description = True

            def on_unsubscribe(self, client, channel) -> None:
                pass

        listener: Any = Listener()
        self.server = foxglove.start_server(
            name="hil",
            host=host,
            port=port,
            context=self.context,
            server_listener=listener,
            message_backlog_size=BACKLOG_MESSAGES,
        )
        self.channels: dict = {}

    @property
    def port(self) -> int:
        return self.server.port

    def advertise(self, telemetry: Telemetry) -> None:
        for spec in telemetry.channels():
            schema = self.foxglove.Schema(
                name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data
            )
            self.channels[spec.topic] = self.foxglove.Channel(
                spec.topic, schema=schema, message_encoding=spec.message_encoding, context=self.context
            )

    def publish(self, messages) -> None:
        for topic, log_ns, data in messages:
            self.channels[topic].log(data, log_time=log_ns)

    def stop(self) -> None:
        for channel in self.channels.values():
            channel.close()
        self.server.stop()


def serve_log(
    log_path: Path,
    host: str,
    port: int,
    rate_hz: float = DEFAULT_RATE_HZ,
    parent_pid: int | None = None,
    ready=None,
    linger_s: float = 0.5,
) -> dict:
    """Follow log_path and publish it until its footer (or the parent's exit). Returns counts."""
    server = LiveServer(host, port)
    if ready is not None:
        ready(server.port)
    follower = LogFollower(log_path)
    telemetry: Telemetry | None = None
    published = cycles = 0
    last_description = 0.0
    try:
        while True:
            records = follower.poll()
            if records is not None and telemetry is None:
                assert follower.header is not None
                period_s = float(follower.header.get("metadata", {}).get("period_s", 0.001))
                decimation = max(1, int(round(1.0 / (rate_hz * period_s))))
                telemetry = Telemetry.for_log(follower.header, decimation)
                server.advertise(telemetry)
            if telemetry is not None:
                now = time.monotonic()
                if server.resend_description or now - last_description > 2.0:
                    server.resend_description = False
                    last_description = now
                    description = telemetry.robot_description()
                    if description is not None:
                        server.publish([description])
                if records is not None and len(records):
                    messages = telemetry.feed(records)
                    server.publish(messages)
                    published += len(messages)
                    cycles += len(records)
            if follower.footer is not None:
                break
            if parent_pid is not None and os.getppid() != parent_pid:
                break
            time.sleep(POLL_S)
        time.sleep(linger_s)  # let the server's queues reach the clients before it stops
    finally:
        follower.close()
        server.stop()
    return {"cycles": cycles, "messages": published}


class LiveProcess:
    """``python -m hil.live serve`` in a child process; ready once its server is listening."""

    def __init__(
        self, log_path: Path, listen: str, rate_hz: float = DEFAULT_RATE_HZ, timeout_s: float = 30.0
    ):
        import subprocess

        host, port = parse_listen(listen)
        if rate_hz <= 0:
            raise ConfigError(f"--live-rate {rate_hz:g}: must be > 0 Hz")
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "hil.live",
                "serve",
                str(log_path),
                "--listen",
                f"{host}:{port}",
                "--rate-hz",
                repr(float(rate_hz)),
                "--parent",
                str(os.getpid()),
            ],
            stdout=subprocess.PIPE,
            text=True,
            env=helper_env(),
        )
        assert self.process.stdout is not None
        deadline = time.monotonic() + timeout_s
        line = ""
        while not line.startswith("hil live:"):
            line = self.process.stdout.readline()
            if not line and self.process.poll() is not None:
                raise ConfigError(f"the live server did not start on {host}:{port} (see its error above)")
            if time.monotonic() > deadline:
                self.process.kill()
                raise ConfigError(f"the live server did not start on {host}:{port} within {timeout_s:g} s")
        self.url = line.split()[-1]

    def wait(self, timeout_s: float = 30.0) -> None:
        """After the log's footer: the server publishes the rest and exits; stopped if it does not."""
        import subprocess

        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.terminate()
            self.process.wait(5.0)
        if self.process.stdout is not None:
            self.process.stdout.close()

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
        self.wait(5.0)


# --------------------------------------------------------------------------- a minimal client
async def _watch(url: str, seconds: float, topics: set[str] | None = None) -> dict:
    """Subscribe to every advertised channel (or `topics`) and count messages for `seconds`."""
    import asyncio

    import websockets
    from websockets.typing import Subprotocol

    counts: dict[str, int] = {}
    by_id: dict[int, str] = {}
    async with websockets.connect(
        url, subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS], max_size=None
    ) as ws:
        end = time.monotonic() + seconds
        next_id = 1
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                break
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                message = json.loads(frame)
                if message.get("op") == "advertise":
                    subscriptions = []
                    for channel in message["channels"]:
                        if topics is None or channel["topic"] in topics:
                            by_id[next_id] = channel["topic"]
                            subscriptions.append({"id": next_id, "channelId": channel["id"]})
                            next_id += 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            elif frame[:1] == b"\x01":  # message data: opcode, u32 subscription id, u64 log time
                topic = by_id.get(int.from_bytes(frame[1:5], "little"), "?")
                counts[topic] = counts.get(topic, 0) + 1
    return {"messages": sum(counts.values()), "by_topic": counts}


def watch(listen: str, seconds: float) -> dict:
    import asyncio

    host, port = parse_listen(listen)
    return asyncio.run(_watch(f"ws://{host}:{port}", seconds))


def _connect_retry(listen: str, seconds: float, timeout_s: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return watch(listen, seconds)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def _cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.live", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="action", required=True)
    serve = sub.add_parser("serve", help="follow a cycle log and serve it as a Foxglove WebSocket")
    serve.add_argument("log", type=Path)
    serve.add_argument(
        "--listen", default=DEFAULT_LISTEN, help="HOST:PORT (default %(default)s; port 0: any)"
    )
    serve.add_argument(
        "--rate-hz", type=float, default=DEFAULT_RATE_HZ, help="messages per second of run time"
    )
    serve.add_argument("--parent", type=int, help="stop when this process is no longer the parent")
    client = sub.add_parser("watch", help="subscribe to everything on HOST:PORT and count messages")
    client.add_argument("listen")
    client.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    if args.action == "watch":
        print(json.dumps(_connect_retry(args.listen, args.seconds)), flush=True)
        return 0
    host, port = parse_listen(args.listen)

    def ready(bound: int) -> None:
        print(f"hil live: Foxglove WebSocket on ws://{host}:{bound}", flush=True)

    result = serve_log(args.log, host, port, args.rate_hz, args.parent, ready)
    print(f"hil live: {result['cycles']} cycles, {result['messages']} messages published", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(_cli())
