"""Fixtures for the drive-emulator and transport tests (no network beyond ipc://, no GPU)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# References computed by the IK are cached (controller/trajectory.py); the tests share one cache of
# their own, removed at the end, never the user's.
_REFERENCE_CACHE = tempfile.mkdtemp(prefix="hil-test-references-")
os.environ["HIL_CACHE_DIR"] = _REFERENCE_CACHE


def pytest_unconfigure(config):
    shutil.rmtree(_REFERENCE_CACHE, ignore_errors=True)


# -- hypothesis profiles (tests/test_fuzz_*.py) ----------------------------------------------------
# "ci" (the default): a seeded subset, the same examples on every run, so CI cannot flake on a new
# random input. "fuzz" (`make fuzz`, HIL_HYPOTHESIS_PROFILE=fuzz): the full count (HIL_FUZZ_EXAMPLES,
# default 100 000 per property), random each run.
# No example database: nothing is written into the work tree.
_FUZZ_COMMON = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", max_examples=300, derandomize=True, **_FUZZ_COMMON)
settings.register_profile(
    "fuzz", max_examples=int(os.environ.get("HIL_FUZZ_EXAMPLES", "100000")), **_FUZZ_COMMON
)

REPO = Path(__file__).resolve().parent.parent

# The compiled kernels (numba, cached in __pycache__) are built here, once, before any test starts a
# process: in a fresh clone every process the first tests start would otherwise compile them at once.
import controller.kernels  # noqa: E402, F401
import drive_emulator.emulator  # noqa: E402, F401
import transport.scaling  # noqa: E402, F401

ARM6_DRIVES = REPO / "configs" / "arm6" / "drives.toml"
ARM6_HOME = (0.0, -0.6, -1.0, 0.0, 1.6, 0.0)  # configs/default.toml [trajectory].home_q_rad

# Seven-joint arms from pybullet_data: (urdf, joint names, flange link).
ROBOTS = {
    "panda": (
        "pybullet_data:franka_panda/panda.urdf",
        [f"panda_joint{i}" for i in range(1, 8)],
        "panda_link8",
    ),
    "iiwa": (
        "pybullet_data:kuka_iiwa/model.urdf",
        [f"lbr_iiwa_joint_{i}" for i in range(1, 8)],
        "lbr_iiwa_link_7",
    ),
}


@pytest.fixture
def arm6_drives_path() -> Path:
    return ARM6_DRIVES


@pytest.fixture
def home_q() -> np.ndarray:
    return np.array(ARM6_HOME)


@pytest.fixture
def arm6_config():
    """A fresh arm6 EmulatorConfig with measurement noise switched off (exact expectations)."""
    from drive_emulator.config import NoiseConfig, load_emulator_config

    config = load_emulator_config(ARM6_DRIVES)
    config.noise = NoiseConfig(seed=1)
    return config


@pytest.fixture
def make_emulator():
    """Factory: DriveEmulator(config, initial_q); every emulator made is closed at teardown."""
    from drive_emulator.emulator import DriveEmulator

    made = []

    def make(config, initial_q=ARM6_HOME):
        emulator = DriveEmulator(
            config, initial_q=None if initial_q is None else np.asarray(initial_q, float)
        )
        made.append(emulator)
        return emulator

    yield make
    for emulator in made:
        emulator.close()


@pytest.fixture
def emulator(arm6_config, make_emulator):
    """A noise-free arm6 emulator at the home pose."""
    return make_emulator(arm6_config)


@pytest.fixture
def robot_config_path(tmp_path):
    """Factory: write a small emulator TOML for a pybullet_data arm ("panda", "iiwa") → its path."""

    def write(robot: str, payload_kg: float = 0.0, **extra) -> Path:
        urdf, joints, flange = ROBOTS[robot]
        lines = [f'urdf = "{urdf}"', f'flange_link = "{flange}"']
        lines += [f"{key} = {value}" for key, value in extra.items()]
        lines += [
            "[payload]",
            f"mass_kg = {payload_kg}",
            "com_m = [0.01, -0.02, 0.06]",
            "[noise]",
            "seed = 3",
        ]
        for i, joint in enumerate(joints):
            lines += [
                "[[drive]]",
                f'joint = "{joint}"',
                "gear_ratio = 100.0",
                f"rotor_inertia_kgm2 = {1e-5 * (1 + i % 3)}",
                "encoder_counts_per_rev = 65536",
                "rated_torque_mnm = 900",
                "max_torque_permille = 3000",
            ]
        path = tmp_path / f"{robot}.toml"
        path.write_text("\n".join(lines) + "\n")
        return path

    return write


@pytest.fixture
def ipc_dir():
    """A short directory for ipc:// endpoints (socket paths are limited to ~107 characters)."""
    path = tempfile.mkdtemp(prefix="hilt-", dir="/tmp")
    yield Path(path)
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def start_server(ipc_dir, make_emulator, arm6_config):
    """Factory: a real ZmqServer serving in a thread on ipc://; → (server, endpoint).

    Stopped, joined and closed at teardown (a server thread that died fails the test).
    """
    from drive_emulator.zmq_server import ZmqServer

    started = []

    def start(config=None, clock="lockstep", initial_q=ARM6_HOME, name="emu"):
        emulator = make_emulator(config if config is not None else arm6_config, initial_q)
        endpoint = f"ipc://{ipc_dir}/{name}.sock"
        server = ZmqServer(emulator, endpoint, clock=clock)
        failure = []

        def run():
            try:
                server.serve()
            except BaseException as error:  # noqa: BLE001 - reported at teardown
                failure.append(error)

        thread = threading.Thread(target=run, name=f"zmq-server-{name}", daemon=True)
        thread.start()
        started.append((server, thread, failure))
        return server, endpoint

    yield start
    for server, thread, failure in started:
        server.stop()
        thread.join(timeout=5)
        alive = thread.is_alive()
        if not alive:
            server.close()
        assert not alive, "server thread did not stop"
        assert not failure, f"server thread crashed: {failure!r}"


@pytest.fixture
def dealer():
    """Factory: a raw DEALER socket connected to an endpoint; closed at teardown."""
    import zmq

    sockets = []

    def connect(endpoint: str):
        socket = zmq.Context.instance().socket(zmq.DEALER)
        socket.setsockopt(zmq.LINGER, 0)
        socket.connect(endpoint)
        sockets.append(socket)
        return socket

    yield connect
    for socket in sockets:
        socket.close(linger=0)


def pytest_configure(config):
    settings.load_profile(os.environ.get("HIL_HYPOTHESIS_PROFILE", "ci"))


# -- CI policy: tests that need root are required there ---------------------------------------------
def pytest_collection_modifyitems(config, items):
    """With HIL_REQUIRE_ROOT_TESTS=1 (set by .ci/run), a root test can only pass or fail: running
    without root is an error, and its skip marker is removed so a skip cannot hide it."""
    import os

    if os.environ.get("HIL_REQUIRE_ROOT_TESTS") != "1":
        return
    if os.geteuid() != 0:
        raise pytest.UsageError("HIL_REQUIRE_ROOT_TESTS=1 but not root: the veth/raw-socket tests cannot run")
    for item in items:
        if item.get_closest_marker("root") is not None:
            for marker in list(item.own_markers):
                if marker.name in ("skip", "skipif"):
                    item.own_markers.remove(marker)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A root test that skipped anyway (pytest.skip inside it) fails the run in CI."""
    import os

    outcome = yield
    report = outcome.get_result()
    if (
        os.environ.get("HIL_REQUIRE_ROOT_TESTS") == "1"
        and report.skipped
        and item.get_closest_marker("root") is not None
    ):
        report.outcome = "failed"
        report.longrepr = f"{item.nodeid}: a root test skipped in CI (HIL_REQUIRE_ROOT_TESTS=1)"


@pytest.fixture
def veth_pair():
    """A veth pair (master side, drives side) with fresh names, removed after (root)."""
    from drive_emulator.ethercat.veth import create_veth, remove_veth

    tag = uuid.uuid4().hex[:5]
    master, drives = f"hm{tag}", f"hd{tag}"
    create_veth(master, drives)
    try:
        yield master, drives
    finally:
        remove_veth(master, drives)


@pytest.fixture(scope="module")
def patient_soem():
    """SOEM's timeouts raised to transport.ethercat_link's minimum for a module's tests: a loaded
    2-core CI machine can answer later than SOEM's default 2 ms retry time."""
    pysoem = pytest.importorskip("pysoem")
    from transport.ethercat_link import SOEM_MIN_TIMEOUTS_US

    timeouts = pysoem.settings.timeouts
    saved = {name: getattr(timeouts, name) for name in SOEM_MIN_TIMEOUTS_US}
    for name, value in SOEM_MIN_TIMEOUTS_US.items():
        setattr(timeouts, name, value)
    yield
    for name, value in saved.items():
        setattr(timeouts, name, value)


def start_ethercat_emulator(drives_if: str, *args: str) -> subprocess.Popen:
    """`hil emulate --transport ethercat` on the drives' side of a veth pair, ready once its
    banner is out and its socket bound; stop it with SIGINT."""
    emulator = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "emulate", "--transport", "ethercat", "--ifname", drives_if, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert emulator.stdout is not None and emulator.stdout.readline().startswith("hil emulate:")
    time.sleep(0.5)  # socket bound after the banner
    return emulator
