"""`hil emulate --live`: the drives' far side on a Foxglove WebSocket — the plant's true joint state,
the motor torque, each drive's CiA-402 state and error code (over EtherCAT its ESC's AL state and
code too), the arm and its payload in 3D.

A thread of the emulator process samples it ``rate_hz`` times a second (about ten numpy copies
into a preallocated cycle record, a few µs under the GIL) and pushes the record into a cycle log
(hil/cyclelog.py: shared-memory ring, writer process); the live server (hil/live.py) follows that
file in its own process and publishes it with the channels of hil/telemetry.py (``source =
"emulator"``: no reference, observer or loop timing — the emulator has none). A sample may mix
two consecutive plant steps: the thread does not lock against the plant loop, which it must
never delay; in lockstep over shared memory, it may show a step made ahead that is then undone
(DriveEmulator.step_ahead), one period later than the drives' answer.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

from hil.cyclelog import CycleLogWriter
from hil.live import LiveProcess
from hil.telemetry import DEFAULT_RATE_HZ


class EmulatorFeed:
    """Start with the emulator built, before it serves; close() when it stops."""

    def __init__(self, emulator, listen: str, rate_hz: float | None = None) -> None:
        self.emulator = emulator
        self.rate_hz = float(rate_hz or DEFAULT_RATE_HZ)
        config = emulator.config
        self._tmp = tempfile.TemporaryDirectory(prefix="hil-emulate-live-")
        path = Path(self._tmp.name) / "emulator.cyclelog"
        self.server = LiveProcess(path, listen, self.rate_hz)
        metadata = {
            "source": "emulator",
            "joints": list(emulator.drive_names),
            "period_s": 1.0 / self.rate_hz,  # one record per sample: the server sends each
            "start_unix_ns": time.time_ns(),
            "urdf": str(config.urdf_path),
            "flange_frame": config.flange_link,
            "payload_kg": float(config.payload.mass_kg),
            "payload_com_m": [float(v) for v in config.payload.com_m],
        }
        self.writer = CycleLogWriter(path, emulator.n_drives, metadata)
        self._start_ns = time.monotonic_ns()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-emulate-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return self.server.url

    def _run(self) -> None:
        emulator, f = self.emulator, self.writer.fields
        period_s = 1.0 / self.rate_hz
        k = 0
        while not self._stop.wait(period_s):
            tx, rx, plant = emulator.tx, emulator.rx, emulator.plant
            f["t_s"][...] = k * period_s  # sample time since the feed started (wall clock)
            f["cycle"][...] = k
            f["q"][...] = plant.q
            f["qd"][...] = plant.qd
            f["tau_cmd"][...] = emulator.motor_torque_nm
            f["controlword"][...] = rx["controlword"]
            f["target_torque"][...] = rx["target_torque"]
            f["statusword"][...] = tx["statusword"]
            f["position_counts"][...] = tx["position"]
            f["velocity_counts"][...] = tx["velocity"]
            f["torque_actual"][...] = tx["torque_actual"]
            f["error_code"][...] = tx["error_code"]
            if emulator.al_registers is not None:  # EtherCAT: the ESCs' AL state (else 0, not known)
                f["al_state"][...], f["al_status_code"][...] = emulator.al_registers()
            self.writer.push()
            k += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.writer.close()  # footer: the server publishes the rest and exits
        self.server.wait(10.0)
        self._tmp.cleanup()
