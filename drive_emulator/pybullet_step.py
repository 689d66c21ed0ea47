"""PyBullet's torque step in one compiled call: the joint torques in, one stepSimulation, the joint
states out, through the PyBullet C API that pybullet's own Python functions call.

    step = TorqueStep.attach(client, body, joint_indices)   # None: use the Python functions
    step(torque_nm, state)                                   # state: rows q, q̇ written

The three Python calls it replaces (setJointMotorControlArray, stepSimulation, getJointStates)
cost 5–6 µs a step on top of Bullet's own work: keyword parsing, a b3GetJointInfo copy per joint,
and two tuples and eight floats per joint read back (README: The plant's torque step compiled). The
C calls are those the Python functions make, in the same order, so the physics is bit for bit the
same (tests/test_plant.py).

The C functions are found by name in pybullet's extension module (numba ExternalFunction, so the
kernel caches on disk like the others). The client's handle is what pybullet's `getPhysicsClient`
returns; that function is local to the module, so its address is read from the module's symbol
table, as a debugger would. A pybullet built without one gets None here, and the plant steps
through the Python functions, as before.
"""

from __future__ import annotations

import ctypes
import mmap
import struct
from collections.abc import Callable
from pathlib import Path

import llvmlite.binding
import numpy as np
import pybullet
from numba import boolean, float64, intc, types, uintp

from drive_emulator import kernels

CONTROL_MODE_TORQUE = 1  # SharedMemoryPublic.h, enum after POSITION_CONTROL
ACTUAL_STATE_UPDATE_COMPLETED = 21  # SharedMemoryPublic.h, EnumSharedMemoryServerStatus
STEP_FORWARD_SIMULATION_COMPLETED = 26
SENSOR_DOUBLES = 9  # struct b3JointSensorState: position, velocity, reaction wrench [6], motor torque

_handle, _int, _double = uintp, intc, float64
_C_FUNCTIONS = {
    "b3JointControlCommandInit2": _handle(_handle, _int, _int),
    "b3JointControlSetDesiredForceTorque": _int(_handle, _int, _double),
    "b3SubmitClientCommandAndWaitStatus": _handle(_handle, _handle),
    "b3InitStepSimulationCommand": _handle(_handle),
    "b3GetStatusType": _int(_handle),
    "b3RequestActualStateCommandInit": _handle(_handle, _int),
    "b3GetJointState": _int(_handle, _handle, _int, _handle),
}


def _elf_symbol_values(path: Path, names: set[str]) -> dict[str, int]:
    """st_value of each of `names` in a 64-bit little-endian ELF file's .symtab (local symbols too)."""
    with open(path, "rb") as handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
        if data[:6] != b"\x7fELF\x02\x01":
            return {}
        (section_at,) = struct.unpack_from("<Q", data, 0x28)
        section_size, sections = struct.unpack_from("<HH", data, 0x3A)
        headers = [
            struct.unpack_from("<IIQQQQIIQQ", data, section_at + i * section_size) for i in range(sections)
        ]
        found = {}
        for _, kind, _, _, offset, size, link, _, _, _ in headers:
            if kind != 2:  # SHT_SYMTAB
                continue
            strings_at = headers[link][4]
            for at in range(offset, offset + size, 24):
                name_at, _, _, _, value, _ = struct.unpack_from("<IBBHQQ", data, at)
                start = strings_at + name_at
                name = data[start : data.find(b"\0", start)].decode(errors="replace")
                if name in names:
                    found[name] = value
        return found


def _address(function) -> int:
    return ctypes.cast(function, ctypes.c_void_p).value or 0


def _bind() -> tuple[Callable[[int], int | None] | None, str]:
    """Register the C functions with numba's linker; pybullet's getPhysicsClient, or why not."""
    path = Path(pybullet.__file__)
    library = ctypes.CDLL(str(path))  # the module pybullet loaded (the same file, the same handle)
    for name in _C_FUNCTIONS:
        llvmlite.binding.add_symbol(name, _address(getattr(library, name)))
    values = _elf_symbol_values(path, {"getPhysicsClient", "b3GetStatusType"})
    if len(values) < 2:
        return None, f"{path.name} has no symbol table with getPhysicsClient"
    load_bias = _address(library.b3GetStatusType) - values["b3GetStatusType"]
    return ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_int)(load_bias + values["getPhysicsClient"]), ""


_get_physics_client, UNAVAILABLE = _bind()
_c = {name: types.ExternalFunction(name, signature) for name, signature in _C_FUNCTIONS.items()}
_control_init = _c["b3JointControlCommandInit2"]
_set_torque = _c["b3JointControlSetDesiredForceTorque"]
_submit = _c["b3SubmitClientCommandAndWaitStatus"]
_step_init = _c["b3InitStepSimulationCommand"]
_status_type = _c["b3GetStatusType"]
_state_init = _c["b3RequestActualStateCommandInit"]
_joint_state = _c["b3GetJointState"]


# Signatures explicit: both compile (or load from numba's cache) at import, not at a first step that
# a real-time run could not wait for.
_BINDING = (uintp, intc, intc[::1], intc[::1])  # TorqueStep.args: client handle, body, DOF indices, joints


@kernels.kernel(intc(*_BINDING, float64[::1], float64[:, ::1], float64[::1]))
def torque_step(client, body, u_indices, joint_indices, torque_nm, state, sensor):
    """setJointMotorControlArray(TORQUE_CONTROL), stepSimulation, getJointStates, as pybullet.c makes
    them; q and q̇ into rows 0 and 1 of `state`. Returns 0, or which call failed (1 step, 2 state
    request, 3 a joint's state)."""
    command = _control_init(client, body, CONTROL_MODE_TORQUE)
    for j in range(torque_nm.size):
        _set_torque(command, u_indices[j], torque_nm[j])
    _submit(client, command)
    if _status_type(_submit(client, _step_init(client))) != STEP_FORWARD_SIMULATION_COMPLETED:
        return 1
    status = _submit(client, _state_init(client, body))
    if _status_type(status) != ACTUAL_STATE_UPDATE_COMPLETED:
        return 2
    for j in range(joint_indices.size):
        if _joint_state(client, status, joint_indices[j], sensor.ctypes.data) == 0:
            return 3
        state[0, j] = sensor[0]
        state[1, j] = sensor[1]
    return 0


@kernels.kernel(
    intc(float64[:, ::1], float64[:, ::1], float64, boolean, boolean, boolean, intc, *_BINDING, float64[::1])
)
def flexible_period(
    joints, state, h, hysteresis, voltage_limited, brake, substeps, client, body, u, indices, sensor
):
    """Plant._step_flexible's sub-steps: each the joints' sub-step (kernels.flexible_substep, from
    the link state) and the link's torque step with their gear torque. Returns torque_step's code."""
    for _ in range(substeps):
        kernels.flexible_substep(joints, state, h, hysteresis, voltage_limited, brake)
        failed = torque_step(client, body, u, indices, joints[kernels.J_GEAR], state, sensor)
        if failed:
            return failed
    return 0


class TorqueStep:
    """torque_step bound to one client, body and joint list."""

    FAILED = {1: "stepSimulation", 2: "the actual-state request", 3: "a joint's state"}

    def __init__(self, client_handle: int, body: int, joint_indices, u_indices) -> None:
        self.args = (
            client_handle,
            body,
            np.asarray(u_indices, dtype=np.intc),
            np.asarray(joint_indices, dtype=np.intc),
        )
        self.sensor = np.zeros(SENSOR_DOUBLES)

    @classmethod
    def attach(cls, client: int, body: int, joint_indices) -> TorqueStep | None:
        """For pybullet's client `client` (its physicsClientId); None if the handle is not found."""
        if _get_physics_client is None:
            return None
        handle = _get_physics_client(client)
        if not handle:
            return None
        u_indices = [pybullet.getJointInfo(body, index, physicsClientId=client)[4] for index in joint_indices]
        return cls(handle, body, joint_indices, u_indices)

    def __call__(self, torque_nm: np.ndarray, state: np.ndarray) -> None:
        self._check(torque_step(*self.args, torque_nm, state, self.sensor))

    def flexible_period(self, joints, substeps: int, state: np.ndarray) -> None:
        """One period of flexible joints (FlexibleJoints, after hold()) in `substeps` sub-steps."""
        flags = joints.substep_flags
        self._check(
            flexible_period(joints.buffer, state, joints.h, *flags, substeps, *self.args, self.sensor)
        )

    def _check(self, failed: int) -> None:
        if failed:
            raise RuntimeError(f"PyBullet: {self.FAILED[failed]} failed in the compiled torque step")
