"""Writes tests/data/rigid_reference.npz: what the rigid plant produced before flexible joints existed.

Run with main's code before flexible joints (a820787; drive_emulator/ as at 6e2c1b3):
    PYTHONPATH=<that checkout> python tests/data/make_rigid_reference.py
tests/test_flexible.py replays the same inputs on today's code with the rigid drives file and asks
for identical outputs, record by record.

The cycle log's part (log_digests, log_q_head) was made again when the controller's arithmetic was
compiled (controller/kernels.py: tanh from libm, M a summed in joint order and a Cholesky solve of
its own round differently in the last bit, and PPC+STDO's observer carries that into its records),
with ``--log-only``, which keeps the plant's part (tx, q, qd: the emulator still gives those bit
for bit); and again, the same way, when configs/arm6/identified.json was rewritten by the code
that made it (its values moved in the last bits, and so the controller's torques).
"""

from __future__ import annotations

import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
sys.path.insert(0, str(HERE.parent))

from test_emulator import rx_sequence  # noqa: E402

from drive_emulator.config import load_emulator_config  # noqa: E402
from drive_emulator.emulator import DriveEmulator  # noqa: E402

HOME = (0.0, -0.6, -1.0, 0.0, 1.6, 0.0)
# What the plant and the law decide, cycle by cycle (timing and later bookkeeping fields aside).
LOG_FIELDS = (
    "t_s", "cycle", "q", "qd", "q_d", "qd_d", "qdd_d", "tau_cmd", "d_hat", "controlword",
    "target_torque", "statusword", "position_counts", "velocity_counts", "torque_actual", "error_code",
)  # fmt: skip


def emulator_run(drives_path: Path, cycles: int = 300):
    """The rx sequence of test_emulator (enable, random torques, quick stop, re-enable), noise on,
    3.2 kg payload: every tx image and the plant's state after every step."""
    config = load_emulator_config(drives_path, payload_mass_kg=3.2)
    emulator = DriveEmulator(config, initial_q=np.array(HOME))
    tx, q, qd = [], [], []
    try:
        for rx in rx_sequence(6, cycles, seed=7):
            tx.append(emulator.exchange(rx))
            q.append(emulator.plant.q.copy())
            qd.append(emulator.plant.qd.copy())
    finally:
        emulator.close()
    return np.array(tx), np.array(q), np.array(qd)


def record_digests(records) -> np.ndarray:
    """One 8-byte digest per cycle-log record over LOG_FIELDS."""
    names = LOG_FIELDS
    out = np.empty(len(records), dtype="u8")
    for i, record in enumerate(records):
        h = hashlib.blake2b(digest_size=8)
        for name in names:
            h.update(np.ascontiguousarray(record[name]).tobytes())
        out[i] = int.from_bytes(h.digest(), "little")
    return out


def lockstep_log(controller: str = "ppc_stdo", payload_kg: float = 3.2):
    """A short lockstep run of the default scenario over ZeroMQ (a real emulator process)."""
    from hil.config import load_scenario
    from hil.cyclelog import read_cycle_log
    from hil.runner import run_experiment

    scenario = load_scenario(REPO / "configs" / "default.toml")
    scenario.raw["trajectory"].update(laps=1, period_s=3.0, ramp_s=0.5, settle_s=0.2)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.cyclelog"
        run_experiment(scenario, controller, payload_kg, log_path=path)
        log = read_cycle_log(path)
    return log.records


if __name__ == "__main__":
    if "--log-only" in sys.argv[1:]:
        kept = np.load(HERE / "rigid_reference.npz")
        tx, q, qd = kept["tx"], kept["q"], kept["qd"]
    else:
        tx, q, qd = emulator_run(REPO / "configs" / "arm6" / "drives.toml")
    records = lockstep_log()
    np.savez_compressed(
        HERE / "rigid_reference.npz",
        tx=tx,
        q=q,
        qd=qd,
        log_digests=record_digests(records),
        log_q_head=np.array(records["q"][:200]),  # for a readable first difference
    )
    print(len(tx), "emulator cycles,", len(records), "log records")
