"""The arm: a fixed-base PyBullet multibody stepped at the drive period, torque-controlled.

PyBullet's traps are handled here (pybullet's defaults; bullet3 issues #1562, #1980, #2588):
gravity and the time step are set after every reset (resetSimulation sets gravity to 0); the
default velocity motors are switched off on driven joints (they hold the arm otherwise); URDF joint
damping and link damping are zeroed (unless configured; PyBullet applies them); inertias come from
the file (URDF_USE_INERTIA_FROM_FILE), never from collision shapes (recomputed by default); torques
are re-sent every step (TORQUE_CONTROL acts for one stepSimulation only).

Rotor inertia (armature). PyBullet has none, so the plant adds it exactly: each step the joint
acceleration the arm would have *with* armature, q̈ = ABA_Ia(q, q̇, τ − τ_f), is computed with a
pinocchio model of the very same URDF text, and PyBullet is given τ − τ_f − Ia∘q̈. PyBullet then
produces exactly that q̈ (its multibody step is an exact Featherstone step), and still integrates the
state, enforces joint limits and holds braked joints. This is the same as a rotor of inertia
Ir = Ia / N² spinning N times faster than its joint, which is what a geared drive is.

The payload is an extra link fixed to the flange (a solid sphere at an offset), written into the
URDF text the plant loads: PyBullet's changeDynamics cannot move a centre of mass. Changing it at run
time rebuilds the simulation with the joint state preserved.
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
import pybullet as p

from drive_emulator import kernels
from drive_emulator.joint import FlexibleJointParameters, FlexibleJoints, substeps_for
from drive_emulator.pybullet_step import TorqueStep
from hilbase.urdf import movable_joints, sanitized_urdf
from transport import pdo


@dataclass
class Payload:
    mass_kg: float = 0.0
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.05)  # in the flange link's frame
    radius_m: float = 0.03

    def validate(self) -> None:
        if not (self.mass_kg >= 0.0 and np.isfinite(self.mass_kg)):
            raise ValueError(f"payload.mass_kg must be >= 0, got {self.mass_kg}")
        if self.mass_kg > 100.0:
            raise ValueError(f"payload.mass_kg = {self.mass_kg} is above the bound 100 kg")
        if len(self.com_m) != 3 or not all(np.isfinite(self.com_m)):
            raise ValueError(f"payload.com_m must be 3 finite numbers, got {self.com_m}")
        if not self.radius_m > 0.0:
            raise ValueError(f"payload.radius_m must be > 0, got {self.radius_m}")


@dataclass
class PlantConfig:
    urdf_path: str
    joint_names: list[str]
    flange_link: str
    period_s: float = 0.001
    gravity_mps2: float = 9.81
    armature_kgm2: np.ndarray | None = None  # joint side, per driven joint
    joint_damping_nms: np.ndarray | None = None  # viscous damping PyBullet applies; default 0
    payload: Payload = field(default_factory=Payload)
    # None: rigid joints (armature on the link, as above). Otherwise each motor has its own state
    # behind the gear's spring (joint.py) and PyBullet's joint receives the gear torque.
    flexible: FlexibleJointParameters | None = None


class Plant:
    """One PyBullet world holding one arm. Not thread-safe; one per process is the intended use."""

    def __init__(self, config: PlantConfig, initial_q: np.ndarray | None = None):
        self.config = config
        self.n = len(config.joint_names)
        self.armature = (
            np.zeros(self.n)
            if config.armature_kgm2 is None
            else np.asarray(config.armature_kgm2, dtype=float)
        )
        self._has_armature = bool(self.armature.any())
        # Rigid joints: PyBullet's torque, the armature, the brake mask as rows (kernels.rigid_torque).
        self._rigid = np.zeros((kernels.PLANT_ROWS, self.n))
        self._rigid[kernels.ARMATURE] = self.armature
        self._tau = self._rigid[kernels.TAU]
        self._no_qdd = np.zeros(self.n)  # the kernel's q̈ without armature (unused)
        self._state = np.zeros((2, self.n))  # rows q, q̇ (what read_state writes)
        self._q, self._qd = self._state
        self._saved_state = np.zeros_like(self._state)  # save() / restore(), as bytes (a memcpy)
        self._state_bytes, self._saved_state_bytes = (
            pdo.byte_view(self._state),
            pdo.byte_view(self._saved_state),
        )
        self.client = p.connect(p.DIRECT)
        self._urdf_file = None
        self.joints = None if config.flexible is None else FlexibleJoints(config.flexible)
        if self.joints is not None:  # their buffer too
            self._joints_bytes = pdo.byte_view(self.joints.buffer)
            self._saved_joints_bytes = pdo.byte_view(np.zeros_like(self.joints.buffer))
        self.substeps = 1
        q0 = np.zeros(self.n) if initial_q is None else np.asarray(initial_q, float)
        self._build(q0, np.zeros(self.n))
        self._settle_motors()

    # -- construction -------------------------------------------------------------------------
    def _urdf_text(self) -> str:
        root = ET.fromstring(sanitized_urdf(self.config.urdf_path))
        # No geometry: inertias come from the file and nothing collides, and mesh paths relative to
        # the original URDF (the Panda's meshes/...) would not resolve from the temporary file.
        for link in root.iter("link"):
            for tag in ("visual", "collision"):
                for element in link.findall(tag):
                    link.remove(element)
        # A link without <inertial> gets mass 1 kg and unit inertia from PyBullet's importer (a
        # "No inertial data for link" warning); pinocchio gives it none. Make it massless for both.
        for link in root.iter("link"):
            if link.find("inertial") is None:
                inertial = ET.SubElement(link, "inertial")
                ET.SubElement(inertial, "mass", value="0")
                ET.SubElement(inertial, "inertia", ixx="0", iyy="0", izz="0", ixy="0", ixz="0", iyz="0")
        payload = self.config.payload
        payload.validate()
        if payload.mass_kg > 0.0:
            inertia = 0.4 * payload.mass_kg * payload.radius_m**2  # solid sphere
            link = ET.SubElement(root, "link", name="hil_payload")
            inertial = ET.SubElement(link, "inertial")
            ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(inertial, "mass", value=repr(float(payload.mass_kg)))
            ET.SubElement(
                inertial,
                "inertia",
                ixx=repr(inertia),
                iyy=repr(inertia),
                izz=repr(inertia),
                ixy="0",
                ixz="0",
                iyz="0",
            )
            joint = ET.SubElement(root, "joint", name="hil_payload_joint", type="fixed")
            ET.SubElement(joint, "parent", link=self.config.flange_link)
            ET.SubElement(joint, "child", link="hil_payload")
            ET.SubElement(joint, "origin", xyz=" ".join(repr(float(c)) for c in payload.com_m), rpy="0 0 0")
        return ET.tostring(root, encoding="unicode")

    def _build(self, q: np.ndarray, qd: np.ndarray) -> None:
        text = self._urdf_text()
        # PyBullet loads from a file; the file sits beside nothing (no meshes are needed).
        fd, path = tempfile.mkstemp(prefix="hil-plant-", suffix=".urdf")
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        try:
            c = self.client
            p.resetSimulation(physicsClientId=c)
            p.setGravity(0, 0, -self.config.gravity_mps2, physicsClientId=c)
            p.setTimeStep(self.config.period_s / self.substeps, physicsClientId=c)
            # The brake is a velocity motor solved by the constraint solver; its default early exit
            # (residual 1e-7, 50 iterations) lets a braked joint creep ~0.5 mrad/s under load.
            p.setPhysicsEngineParameter(
                numSolverIterations=100, solverResidualThreshold=1e-12, physicsClientId=c
            )
            self.body = p.loadURDF(
                path, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c
            )
        finally:
            os.unlink(path)

        names = {}
        for index in range(p.getNumJoints(self.body, physicsClientId=self.client)):
            info = p.getJointInfo(self.body, index, physicsClientId=self.client)
            names[info[1].decode()] = index
        missing = [j for j in self.config.joint_names if j not in names]
        if missing:
            raise ValueError(f"{self.config.urdf_path}: no joint named {missing}")
        self.joint_indices = [names[j] for j in self.config.joint_names]
        self.locked_indices = [
            names[j.name]
            for j in movable_joints(self.config.urdf_path)
            if j.name not in self.config.joint_names
        ]
        # PyBullet's inverse dynamics takes every movable DOF in joint-index order (locked ones too).
        movable = [
            index
            for index in range(p.getNumJoints(self.body, physicsClientId=self.client))
            if p.getJointInfo(self.body, index, physicsClientId=self.client)[2] != p.JOINT_FIXED
        ]
        self._n_dofs = len(movable)
        self._dof_columns = [movable.index(index) for index in self.joint_indices]
        # None where pybullet's client handle is not found: the Python functions step it (_step_torque)
        self.compiled_step = TorqueStep.attach(self.client, self.body, self.joint_indices)

        c = self.client
        damping = (
            np.zeros(self.n)
            if self.config.joint_damping_nms is None
            else np.asarray(self.config.joint_damping_nms, float)
        )
        for link in range(-1, p.getNumJoints(self.body, physicsClientId=c)):
            p.changeDynamics(
                self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0, physicsClientId=c
            )
        for j, index in enumerate(self.joint_indices):
            p.changeDynamics(self.body, index, jointDamping=float(damping[j]), physicsClientId=c)
            p.resetJointState(self.body, index, float(q[j]), float(qd[j]), physicsClientId=c)
        # Locked joints (the Panda's fingers): a stiff position motor holds them at 0.
        for index in self.locked_indices:
            p.setJointMotorControl2(
                self.body, index, p.POSITION_CONTROL, targetPosition=0.0, force=1000.0, physicsClientId=c
            )
        self._brake_force = np.zeros(self.n)
        self._braked = np.zeros(self.n, dtype=bool)
        self._rigid[kernels.BRAKED] = 0.0
        self._any_braked = False
        # Default velocity motors off: the drives decide the torque.
        p.setJointMotorControlArray(
            self.body,
            self.joint_indices,
            p.VELOCITY_CONTROL,
            targetVelocities=[0.0] * self.n,
            forces=[0.0] * self.n,
            physicsClientId=c,
        )

        # The plant's own pinocchio twin: same URDF text, plus armature, for the armature torque.
        self.model = pin.buildModelFromXML(text)
        if self.locked_indices:
            locked = [
                self.model.getJointId(j.name)
                for j in movable_joints(self.config.urdf_path)
                if j.name not in self.config.joint_names
            ]
            self.model = pin.buildReducedModel(self.model, locked, np.zeros(self.model.nq))
        order = [self.model.getJointId(j) - 1 for j in self.config.joint_names]
        if order != list(range(self.n)):
            raise ValueError(
                f"joint order in {self.config.urdf_path} differs from the drive order "
                f"{self.config.joint_names}"
            )
        if self.joints is None:
            self.model.armature[:] = self.armature
        self.data = self.model.createData()
        self._q[:] = q
        self._qd[:] = qd
        if self.joints is not None:
            self._choose_substeps()

    def _choose_substeps(self) -> None:
        """Sub-steps for this pose and payload (joint.py); PyBullet's time step follows them."""
        assert self.joints is not None and self.config.flexible is not None
        mass = pin.crba(self.model, self.data, self._q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        self.substeps, self.fastest_mode_per_s = substeps_for(
            self.config.flexible, mass, self.config.period_s
        )
        h = self.config.period_s / self.substeps
        p.setTimeStep(h, physicsClientId=self.client)
        self.joints.set_substep(h)

    def _settle_motors(self) -> None:
        """Flexible joints start in static equilibrium: each gear wound up to carry gravity at q."""
        if self.joints is not None:
            gravity = pin.computeGeneralizedGravity(self.model, self.data, self._q)
            self.joints.reset(self._q, self._qd, gravity)

    # -- state --------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        return self._q

    @property
    def qd(self) -> np.ndarray:
        return self._qd

    @property
    def motor_q(self) -> np.ndarray:
        """Motor angle / gear ratio: what the drive's motor encoder sees (the link's, if rigid)."""
        return self._q if self.joints is None else self.joints.theta

    @property
    def motor_qd(self) -> np.ndarray:
        return self._qd if self.joints is None else self.joints.omega

    @property
    def motor_state(self) -> np.ndarray:
        """Rows motor_q, motor_qd of one (2, n) array (the kernels take it whole)."""
        return self._state if self.joints is None else self.joints.state

    def torque_actual_nm(self, commanded_nm: np.ndarray) -> np.ndarray:
        """The torque the drive believes it makes (0x6077): the command if rigid, else Kt_nominal·i."""
        return commanded_nm if self.joints is None else self.joints.current_torque_nm

    def read_state(self) -> None:
        states = p.getJointStates(self.body, self.joint_indices, physicsClientId=self.client)
        # Element by element: measured faster for 6 joints than zip(*states) and slice assignments.
        q, qd = self._q, self._qd
        for j, state in enumerate(states):
            q[j] = state[0]
            qd[j] = state[1]

    def save(self) -> None:
        """Keep what step() changes (joint states; the flexible joints' buffer) for restore()."""
        self._saved_state_bytes[:] = self._state_bytes
        if self.joints is not None:
            self._saved_joints_bytes[:] = self._joints_bytes

    def restore(self) -> None:
        """Back to the last save(), made since the last brake or payload change: the joint states
        reset in PyBullet, which then steps bit for bit as if the steps since had not been made (its
        multibody step keeps no other state here: tests/test_emulator.py)."""
        state, body, client = self._saved_state, self.body, self.client
        for j, index in enumerate(self.joint_indices):
            p.resetJointState(body, index, float(state[0, j]), float(state[1, j]), physicsClientId=client)
        self._state_bytes[:] = self._saved_state_bytes
        if self.joints is not None:
            self._joints_bytes[:] = self._saved_joints_bytes

    @property
    def braked(self) -> np.ndarray:
        return self._braked

    def set_payload(self, payload: Payload) -> None:
        payload.validate()
        self.config.payload = payload
        self._build(self._q.copy(), self._qd.copy())

    def reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        self._build(np.asarray(q, float), np.zeros(self.n) if qd is None else np.asarray(qd, float))
        self._settle_motors()

    # -- stepping -----------------------------------------------------------------------------
    def set_brakes(self, braked: np.ndarray, holding_torque_nm: np.ndarray, force: bool = False) -> None:
        """Engage (velocity motor at 0 with a torque bound, as a spring-applied brake) or release;
        `force` re-applies the torques when only they changed (an injected brake fault)."""
        braked = np.asarray(braked, dtype=bool)
        if not force and np.array_equal(braked, self._braked):
            return
        self._braked = braked.copy()
        self._any_braked = bool(braked.any())
        self._rigid[kernels.BRAKED] = braked
        if self.joints is not None:  # the brake sits on the motor shaft (joint.py)
            self._brake_force = np.asarray(holding_torque_nm, float) * np.ones(self.n)
            return
        forces = np.where(braked, holding_torque_nm, 0.0)
        p.setJointMotorControlArray(
            self.body,
            self.joint_indices,
            p.VELOCITY_CONTROL,
            targetVelocities=[0.0] * self.n,
            forces=forces.tolist(),
            physicsClientId=self.client,
        )

    def step(self, joint_torque_nm: np.ndarray, friction_nm: np.ndarray | None = None) -> None:
        """Advance one period.

        Rigid: `joint_torque_nm` is the net joint torque (motor torque minus friction); braked joints
        ignore it, the brake's velocity motor holds them. Flexible: `joint_torque_nm` is the torque
        command to the current loop and `friction_nm` the motor side's friction, both held over the
        period; the brake holds the motor.
        """
        if self.joints is not None:
            if friction_nm is None:
                raise ValueError("a flexible plant steps with the motor side's friction (friction_nm)")
            self._step_flexible(joint_torque_nm, friction_nm)
            return
        tau = self._tau
        if friction_nm is None:
            tau[:] = joint_torque_nm
        else:
            np.subtract(joint_torque_nm, friction_nm, out=tau)
        self.step_rigid(tau)

    def step_rigid(self, net_torque_nm: np.ndarray) -> None:
        """Advance one period of a rigid plant with this net joint torque, a contiguous float64
        array taken as it is (the emulator's own row; step() makes one of anything else)."""
        # τ − Ia∘q̈ with q̈ = ABA_Ia(q, q̇, τ) (module docstring); 0 on braked joints
        qdd = (
            pin.aba(self.model, self.data, self._q, self._qd, net_torque_nm)
            if self._has_armature
            else self._no_qdd
        )
        kernels.rigid_torque(self._rigid, net_torque_nm, qdd, self._has_armature)
        self._step_torque(self._tau)

    def _step_torque(self, torque_nm: np.ndarray) -> None:
        """These joint torques for one stepSimulation, then the joint states read."""
        if self.compiled_step is not None:
            self.compiled_step(torque_nm, self._state)
            return
        p.setJointMotorControlArray(
            self.body,
            self.joint_indices,
            p.TORQUE_CONTROL,
            forces=torque_nm.tolist(),
            physicsClientId=self.client,
        )
        p.stepSimulation(physicsClientId=self.client)
        self.read_state()

    def _step_flexible(self, command_nm: np.ndarray, friction_nm: np.ndarray) -> None:
        joints = self.joints
        assert joints is not None
        joints.hold(
            command_nm,
            friction_nm,
            np.where(self._braked, self._brake_force, 0.0) if self._any_braked else None,
        )
        # Each sub-step's gear torque, from its start, drives the motor (joints.advance) and the link
        # (PyBullet, whose step is the same symplectic Euler).
        if self.compiled_step is not None:
            self.compiled_step.flexible_period(joints, self.substeps, self._state)
            return
        for _ in range(self.substeps):
            self._step_torque(joints.advance(self._state))

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """The plant's inverse dynamics: PyBullet's, plus the armature it emulates (for tests)."""
        full = np.zeros((3, self._n_dofs))  # locked joints (the Panda's fingers) at rest at 0
        full[:, self._dof_columns] = np.array([q, qd, qdd], dtype=float)
        tau = p.calculateInverseDynamics(
            self.body, *(row.tolist() for row in full), physicsClientId=self.client
        )
        return np.asarray(tau)[self._dof_columns] + self.armature * np.asarray(qdd)

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(physicsClientId=self.client)
            self.client = None
