"""SI (joint side: rad, rad/s, N·m) ↔ drive units (encoder increments, increments/s, per mille of the
motor's rated torque), from each drive's own parameters.

The master builds a DriveScaling from what it reads over the link (0x6076, 0x608F, 0x6091, 0x6072),
the emulator from its configuration: the same numbers, so the same conversion on both sides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

INT16_MAX = 32767


@dataclass(frozen=True)
class DriveScaling:
    """Per-drive conversion factors, arrays of length n (one entry per joint)."""

    rated_torque_mnm: np.ndarray  # 0x6076, motor side
    gear_ratio: np.ndarray  # motor revolutions per joint revolution (0x6091:01 / :02)
    encoder_counts_per_rev: np.ndarray  # increments per motor revolution (0x608F:01 / :02)
    max_torque_permille: np.ndarray  # 0x6072

    @classmethod
    def from_lists(cls, rated_torque_mnm, gear_ratio, encoder_counts_per_rev, max_torque_permille):
        arrays = [
            np.asarray(v, dtype=float)
            for v in (rated_torque_mnm, gear_ratio, encoder_counts_per_rev, max_torque_permille)
        ]
        n = len(arrays[0])
        for name, values in zip(
            ("rated_torque_mnm", "gear_ratio", "encoder_counts_per_rev", "max_torque_permille"), arrays
        ):
            if values.shape != (n,):
                raise ValueError(f"{name} has {values.size} entries, expected {n}")
            if not np.all(values > 0):
                raise ValueError(f"{name} must be > 0, got {values.tolist()}")
        return cls(*arrays)

    @property
    def n(self) -> int:
        return len(self.gear_ratio)

    @property
    def counts_per_rad(self) -> np.ndarray:
        """Encoder increments per joint radian (encoder on the motor shaft, before the gear)."""
        return self.encoder_counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    @property
    def nm_per_permille(self) -> np.ndarray:
        """Joint torque of one per mille: rated motor torque / 1000, times the gear ratio."""
        return self.rated_torque_mnm * 1e-6 * self.gear_ratio

    @property
    def max_torque_nm(self) -> np.ndarray:
        return self.max_torque_permille * self.nm_per_permille

    def torque_to_permille(self, torque_nm: np.ndarray) -> np.ndarray:
        """Joint torque → int16 per mille, rounded to nearest and clamped to ±0x6072 (what goes on the wire).

        A non-finite torque is refused: on the wire it would be an arbitrary int16.
        """
        torque_nm = np.asarray(torque_nm, dtype=float)
        if not np.all(np.isfinite(torque_nm)):
            raise ValueError(f"torque command is not finite: {torque_nm.tolist()} N·m")
        permille = np.rint(torque_nm / self.nm_per_permille)
        limit = np.minimum(self.max_torque_permille, INT16_MAX)
        return np.clip(permille, -limit, limit).astype(np.int16)

    def permille_to_torque(self, permille) -> np.ndarray:
        return np.asarray(permille, dtype=float) * self.nm_per_permille

    def position_to_counts(self, position_rad) -> np.ndarray:
        return np.rint(np.asarray(position_rad) * self.counts_per_rad).astype(np.int64)

    def counts_to_position(self, counts) -> np.ndarray:
        return np.asarray(counts, dtype=float) / self.counts_per_rad

    def velocity_to_counts(self, velocity_rad_s) -> np.ndarray:
        return np.rint(np.asarray(velocity_rad_s) * self.counts_per_rad).astype(np.int64)

    def counts_to_velocity(self, counts_per_s) -> np.ndarray:
        return np.asarray(counts_per_s, dtype=float) / self.counts_per_rad


@numba.njit(
    "boolean(float64[::1], float64[::1], float64[::1], int16[::1], float64[::1])", cache=True, nogil=True
)
def _quantise(torque_nm, nm_per_permille, limit, permille, applied_nm):
    """torque_to_permille's arithmetic for every joint (rint, then the clamp), and the torque that
    per mille stands for; False (nothing written that counts) if a torque is not finite."""
    for i in range(torque_nm.shape[0]):
        if not math.isfinite(torque_nm[i]):
            return False
    for i in range(torque_nm.shape[0]):
        x = min(np.rint(torque_nm[i] / nm_per_permille[i]), limit[i])
        x = max(x, -limit[i])
        permille[i] = np.int16(x)
        applied_nm[i] = permille[i] * nm_per_permille[i]
    return True


class TorqueQuantiser:
    """``DriveScaling.torque_to_permille`` for the cyclic loop: the divisor and the limits computed
    once, one compiled call (tests/test_scaling.py pins the two equal). ``applied_nm`` is the torque
    the last per mille values stand for (what the drives are sent, for the observers)."""

    def __init__(self, scaling: DriveScaling) -> None:
        self.scaling = scaling
        self.nm_per_permille = np.array(scaling.nm_per_permille, dtype=np.float64)
        self.limit = np.minimum(scaling.max_torque_permille, INT16_MAX).astype(np.float64)
        self.applied_nm = np.zeros_like(self.nm_per_permille)

    def __call__(self, torque_nm: np.ndarray) -> np.ndarray:
        """Joint torque → int16 per mille (a new array); a non-finite torque raises ValueError."""
        permille = np.empty(len(self.limit), dtype=np.int16)
        if not _quantise(torque_nm, self.nm_per_permille, self.limit, permille, self.applied_nm):
            return self.scaling.torque_to_permille(torque_nm)  # raises, naming the torque
        return permille
