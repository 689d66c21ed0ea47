"""Process data layouts, defined once for every link (ZeroMQ bytes, EtherCAT process image).

One drive's RxPDO (master → drive, 0x1600) and TxPDO (drive → master, 0x1A00), packed little-endian
with no padding, exactly as they sit in an EtherCAT process image. A cycle's image for n drives is n
records back to back (outputs of all drives, or inputs of all drives).
"""

from __future__ import annotations

import numpy as np

from transport import cia402

# (field name, numpy type, object index, subindex) in mapping order.
RXPDO_ENTRIES = (
    ("controlword", "<u2", cia402.CONTROLWORD, 0),
    ("mode", "<i1", cia402.MODES_OF_OPERATION, 0),
    ("target_torque", "<i2", cia402.TARGET_TORQUE, 0),
    ("torque_offset", "<i2", cia402.TORQUE_OFFSET, 0),
)
TXPDO_ENTRIES = (
    ("statusword", "<u2", cia402.STATUSWORD, 0),
    ("mode_display", "<i1", cia402.MODES_OF_OPERATION_DISPLAY, 0),
    ("position", "<i4", cia402.POSITION_ACTUAL, 0),
    ("velocity", "<i4", cia402.VELOCITY_ACTUAL, 0),
    ("torque_actual", "<i2", cia402.TORQUE_ACTUAL, 0),
    ("error_code", "<u2", cia402.ERROR_CODE, 0),
)
RXPDO_INDEX = 0x1600
TXPDO_INDEX = 0x1A00

RXPDO = np.dtype([(name, kind) for name, kind, _, _ in RXPDO_ENTRIES])
TXPDO = np.dtype([(name, kind) for name, kind, _, _ in TXPDO_ENTRIES])
assert RXPDO.itemsize == 7 and TXPDO.itemsize == 15


def mapping_entries(entries) -> list[int]:
    """PDO mapping object values (index << 16 | subindex << 8 | bit length), as in 0x1600/0x1A00."""
    return [index << 16 | sub << 8 | np.dtype(kind).itemsize * 8 for _, kind, index, sub in entries]


def rx_image(n_drives: int) -> np.ndarray:
    """A zeroed RxPDO image for n drives (one record each)."""
    return np.zeros(n_drives, dtype=RXPDO)


def tx_image(n_drives: int) -> np.ndarray:
    return np.zeros(n_drives, dtype=TXPDO)


def copy_image(records: np.ndarray) -> np.ndarray:
    """A fresh, read-only copy of a process image (as parse_image gives): its bytes copied, about
    a third of what a structured copy costs for six drives."""
    return np.frombuffer(records.tobytes(), dtype=records.dtype)


def byte_view(array: np.ndarray) -> memoryview:
    """The bytes of a C-contiguous array as one flat, writable memoryview: a slice assignment
    between two of them is a memcpy (0.09 µs for 1.5 kB, where np.copyto costs 0.4 µs)."""
    return array.reshape(-1).view(np.uint8).data


def write_image(destination: memoryview, records: np.ndarray) -> None:
    """Records into the bytes of a process image of the same layout (``byte_view(image)``):
    its bytes, not a structured assignment field by field."""
    destination[:] = records.tobytes()


def parse_image(data: bytes, dtype: np.dtype, n_drives: int) -> np.ndarray:
    """Bytes of a process image → records. Raises ValueError on a size that is not n whole records."""
    expected = dtype.itemsize * n_drives
    if len(data) != expected:
        raise ValueError(
            f"process image is {len(data)} bytes, expected {expected} "
            f"({n_drives} drives × {dtype.itemsize} bytes)"
        )
    return np.frombuffer(data, dtype=dtype, count=n_drives)
