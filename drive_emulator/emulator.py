"""The drive emulator: one CiA-402 drive per joint around a PyBullet arm.

Every server (ZeroMQ, EtherCAT) fronts one DriveEmulator, so physics, drive model and state machine
exist once. Two ways to drive it:
- lockstep: exchange(rx) applies the outputs, advances the plant one period, returns the inputs;
- real time: the server calls set_outputs(rx) whenever outputs arrive (zero-order hold) and step()
  on its own 1 kHz clock, and answers with inputs().

What happens in one period, in order (as in a drive sampling at the SYNC event):
1. the controlword of each drive is applied to its state machine; the mode is checked;
2. the target torque enters the transport delay line (delay d cycles: the command received in
   cycle k acts during cycle k + d);
3. the motor torque is the delayed target + offset in per mille, saturated at 0x6072, when the drive
   is in Operation enabled in CST; a quick-stop ramp brakes with a velocity loop; otherwise the
   brake holds the joint;
4. the plant steps with motor torque − friction − ripple. Friction is the paper's model (4) plus
   what model (4) leaves out on a real harmonic-drive joint, each configurable and zero if unset:
   breakaway (Stribeck) friction fs·exp(−(q̇/v_s)²)·sign(q̇), load-dependent friction
   μ·|τ_motor|·sign(q̇) (meshing friction grows with the transmitted torque, so an unmodelled payload
   also changes friction), and a position-periodic torque ripple a·sin(k·q + φ) (the gear's
   kinematic error, k = 2·N cycles per joint revolution);
5. position, velocity and torque actual are sampled, quantised to drive units, noise added.

How a step is computed: the arithmetic of steps 2-5 runs in a few compiled loops over the joints
(kernels.py: command, friction, sample; the rigid plant's armature and brake torque in plant.py) on
preallocated buffers, rows = quantities, columns = drives, instead of some forty numpy calls on
6-element arrays. The friction's tanh, exp and sin are libm's, called from the kernel (numpy's SIMD
ones give other last bits on CPUs with and without AVX-512); pinocchio, PyBullet and the noise
generator are called as before (the noise drawn for 32 samples at a time: the same numbers), so the
results are bit for bit those of the plain expressions of the model with libm's functions
(tests/test_emulator_kernels.py holds them). The Python loop over the drives' state machines runs
only when a controlword or mode changed (the command kernel says so) or a transition is timed.
"""

from __future__ import annotations

import numpy as np

from drive_emulator import kernels
from drive_emulator.config import EmulatorConfig
from drive_emulator.drive import (
    ERROR_COMMUNICATION,
    ERROR_OVERSPEED,
    QUICK_STOP_TIMEOUT_S,
    STANDSTILL_RAD_S,
    Drive,
)
from drive_emulator.objects import ObjectDictionary
from drive_emulator.plant import Payload, Plant, PlantConfig
from transport import cia402, pdo
from transport.scaling import DriveScaling

INT32_MODULUS = 2**32
NOISE_BLOCK_SAMPLES = 32  # measurement noise drawn for this many samples at a time (a 6 µs draw)
# The kernels of a step, on the emulator's own buffers (types fixed for their life): without the
# dispatcher's type resolution (kernels.unchecked), 0.7 µs a step less.
_command, _enqueue, _friction, _sample = map(
    kernels.unchecked, (kernels.command, kernels.enqueue, kernels.friction, kernels.sample)
)
ADDITIONAL_POSITION_ACTUAL = 0x60E4  # CiA 402: additional position actual value (here the link encoder)


class DriveEmulator:
    # () → (AL status, AL status code) per drive, set by a front with EtherCAT slave controllers
    # (drive_emulator/ethercat/chain.py); None: the drives have no AL state (ZeroMQ, shared memory)
    al_registers = None

    def __init__(self, config: EmulatorConfig, initial_q: np.ndarray | None = None):
        self.config = config
        self.n_drives = len(config.drives)
        self.drive_names = config.joint_names
        self.period_s = config.period_s
        self.identity = dict(config.identity)
        self.drives = [Drive(i, d, self.identity) for i, d in enumerate(config.drives)]
        self.scaling = DriveScaling.from_lists(
            config.array("rated_torque_mnm"),
            config.array("gear_ratio"),
            config.array("encoder_counts_per_rev"),
            config.array("max_torque_permille"),
        )
        self.plant = Plant(
            PlantConfig(
                urdf_path=str(config.urdf_path),
                joint_names=config.joint_names,
                flange_link=config.flange_link,
                period_s=config.period_s,
                gravity_mps2=config.gravity_mps2,
                armature_kgm2=config.array("armature_kgm2"),
                joint_damping_nms=config.array("joint_damping_nms"),
                payload=config.payload,
                flexible=config.flexible_parameters(),
            ),
            initial_q=initial_q,
        )
        n = self.n_drives
        # The per-cycle numbers live in one float64 buffer (rows = quantities, kernels.py); the
        # parameters below are views of its rows.
        self._f = np.zeros((kernels.ROWS, n))
        f = self._f
        for row, key in (
            (kernels.FV1, "fv1"),
            (kernels.FV2, "fv2"),
            (kernels.FC, "fc"),
            (kernels.FO, "fo"),
            (kernels.STRIBECK_VELOCITY, "stribeck_velocity_rad_s"),
            (kernels.STICTION_VELOCITY, "stiction_velocity_rad_s"),
            (kernels.STICTION_NM, "stiction_nm"),
            (kernels.LOAD_FRICTION, "load_friction_coefficient"),
            (kernels.RIPPLE_NM, "ripple_nm"),
            (kernels.RIPPLE_CYCLES, "ripple_cycles_per_rev"),
            (kernels.RIPPLE_PHASE, "ripple_phase_rad"),
        ):
            f[row] = config.array(key)
        self.fv1, self.fv2, self.fc, self.fo = f[kernels.FV1], f[kernels.FV2], f[kernels.FC], f[kernels.FO]
        self.stribeck_velocity = f[kernels.STRIBECK_VELOCITY]
        self.stiction_nm = f[kernels.STICTION_NM]
        self.stiction_velocity = f[kernels.STICTION_VELOCITY]
        self.load_friction = f[kernels.LOAD_FRICTION]
        self.ripple_nm = f[kernels.RIPPLE_NM]
        self.ripple_cycles = f[kernels.RIPPLE_CYCLES]
        self.ripple_phase = f[kernels.RIPPLE_PHASE]
        self.overspeed_rad_s = f[kernels.OVERSPEED_RAD_S]
        self.overspeed_rad_s[:] = config.array("overspeed_factor") * config.array("velocity_limit_rad_s")
        # Brake: holds up to twice the drive's max torque; quick stop: velocity loop with a gain of
        # one rated output torque per rad/s, bounded by the max torque.
        self.brake_torque_nm = 2.0 * self.scaling.max_torque_nm
        self.quick_stop_gain_nms = config.array("rated_torque_mnm") * 1e-3 * config.array("gear_ratio")
        self.rng = np.random.default_rng(config.noise.seed)
        self.noise = config.noise

        self.cycle = 0
        self.time_s = 0.0
        self.communication_faults = 0
        self.rx = pdo.rx_image(n)  # last outputs received
        self._rx_bytes = pdo.byte_view(self.rx)
        self.tx = pdo.tx_image(n)
        self._tx_bytes = pdo.byte_view(self.tx)
        self._tx_ahead = pdo.tx_image(n)  # the inputs of a step made ahead (step_ahead)
        self._tx_ahead_bytes = pdo.byte_view(self._tx_ahead)
        self._ahead_over = 0
        # Outputs arrive as the drive sees them; `delay` extra cycles pass before they act.
        delay = config.transport_delay_cycles
        self._i = np.zeros((kernels.DELAY_LINE + delay + 1, n), dtype=np.int32)  # 0x6072, delay line
        self._delay_head = 0
        self.motor_torque_nm = f[kernels.MOTOR_TORQUE]  # joint side, after saturation (what the motor makes)
        self.friction_torque_nm = f[kernels.FRICTION]
        self._net_torque_nm = f[kernels.NET_TORQUE]
        # What the drives sense, views of the plant's buffers for its life: rows q, q̇ as the drive's
        # own (motor) encoder sees them (the link's, if rigid), and the torque it believes it makes.
        self._rigid_plant = self.plant.joints is None
        self._motor = self.plant.motor_state
        self._torque_actual_nm = self.plant.torque_actual_nm(self.motor_torque_nm)
        self._add_process_objects()
        self.counts_per_rad = f[kernels.COUNTS_PER_RAD]
        self.counts_per_rad[:] = self.scaling.counts_per_rad
        self.scaling_nm_per_permille = f[kernels.NM_PER_PERMILLE]
        self.scaling_nm_per_permille[:] = self.scaling.nm_per_permille
        self.max_torque_nm = self.scaling.max_torque_nm
        self._stop_cycles = np.zeros(n, dtype=np.int64)
        self._stop_limit = int(round(QUICK_STOP_TIMEOUT_S / config.period_s))
        self._i[kernels.APPLIED_CONTROLWORD] = -1  # no controlword yet: the first step runs the machines
        self._delay_cycles = delay
        # a step made ahead of its outputs (step_ahead): the delay line's head and the cycle before
        # it, the noise row its sample took, and its undo (the buffers as they were)
        self._ahead: tuple[int, int, int] | None = None
        # ... copied as bytes (a memcpy; np.copyto of each costs 0.4 µs)
        self._f_bytes, self._saved_f_bytes = pdo.byte_view(self._f), pdo.byte_view(np.zeros_like(self._f))
        self._i_bytes, self._saved_i_bytes = pdo.byte_view(self._i), pdo.byte_view(np.zeros_like(self._i))
        self.steps_ahead_kept = 0
        self.steps_ahead_undone = 0
        self._prepare_cycle_buffers()
        self._encoder_offset_counts = f[kernels.ENCODER_OFFSET]  # injected glitch (faults.py), else 0
        self._rated_max_torque_permille = [d.max_torque_permille for d in self.drives]
        for drive in self.drives:
            drive.on_change = self._drive_state_changed
        self._drive_state_changed()  # power-up: Switch on disabled, brakes on
        self._sample()

    def _prepare_cycle_buffers(self) -> None:
        """Views of the buffers the kernels fill, and the measurement noise's layout."""
        f = self._f
        self._enabled = f[kernels.ENABLED]
        self._released = f[kernels.RELEASED]
        self._limit_permille = self._i[kernels.LIMIT_PERMILLE]
        self._rx_controlword = self.rx["controlword"]
        self._rx_mode = self.rx["mode"]
        # Measurement noise: the generator's stream as three calls normal(0, std, n) a sample, in
        # the order position, velocity, torque (each is 0 + std·z), drawn NOISE_BLOCK_SAMPLES
        # samples at a time (the same numbers: a generator fills an array in order; one call a
        # sample cost 0.65-0.85 µs, a block 0.2 µs a sample); `sample` adds std·z to each.
        noise = self.noise
        n = self.n_drives
        stds = []
        self._sample_flags = 0
        if noise.position_counts_std:
            stds.append(np.full(n, float(noise.position_counts_std)))
            self._sample_flags |= kernels.NOISE_POSITION
        if noise.velocity_rad_s_std:
            stds.append(noise.velocity_rad_s_std * self.counts_per_rad)
            self._sample_flags |= kernels.NOISE_VELOCITY
        if noise.torque_permille_std:
            stds.append(np.full(n, float(noise.torque_permille_std)))
            self._sample_flags |= kernels.NOISE_TORQUE
        if stds:
            f[kernels.NOISE_STD : kernels.NOISE_STD + len(stds)] = stds
        self._noise = np.zeros((NOISE_BLOCK_SAMPLES if stds else 1, len(stds) * n))
        self._noise_row = len(self._noise)  # the row the next sample takes; drawn when all are taken
        self._noisy = bool(stds)

    # -- object dictionary -----------------------------------------------------------------------
    def object_dictionary(self, drive: int) -> ObjectDictionary:
        self.undo_step_ahead()
        return self.drives[drive].od

    def _add_process_objects(self) -> None:
        for j, drive in enumerate(self.drives):
            od = drive.od
            od.add(
                cia402.TARGET_TORQUE, 0, "target torque", "i16", lambda j=j: int(self.rx["target_torque"][j])
            )
            od.add(
                cia402.TORQUE_OFFSET, 0, "torque offset", "i16", lambda j=j: int(self.rx["torque_offset"][j])
            )
            link_counts_per_rad = drive.parameters.link_encoder_counts_per_rev / (2.0 * np.pi)
            if link_counts_per_rad:  # a second encoder, on the link side of the gear
                od.add(
                    ADDITIONAL_POSITION_ACTUAL,
                    1,
                    "additional position actual value",
                    "i32",
                    lambda j=j, c=link_counts_per_rad: (
                        (int(round(self.plant.q[j] * c)) + 2**31) % INT32_MODULUS - 2**31
                    ),
                )
            od.add(
                cia402.POSITION_ACTUAL,
                0,
                "position actual value",
                "i32",
                lambda j=j: int(self.tx["position"][j]),
            )
            od.add(
                cia402.VELOCITY_ACTUAL,
                0,
                "velocity actual value",
                "i32",
                lambda j=j: int(self.tx["velocity"][j]),
            )
            od.add(
                cia402.TORQUE_ACTUAL,
                0,
                "torque actual value",
                "i16",
                lambda j=j: int(self.tx["torque_actual"][j]),
            )

    # -- cycles ----------------------------------------------------------------------------------
    def exchange(self, rx: np.ndarray) -> np.ndarray:
        """Lockstep: outputs in, one period, inputs out (a copy)."""
        self.set_outputs(rx)
        self.step()
        return pdo.copy_image(self.tx)

    def set_outputs(self, rx: np.ndarray) -> None:
        if rx.shape != (self.n_drives,) or (rx.dtype is not pdo.RXPDO and rx.dtype != pdo.RXPDO):
            raise ValueError(f"outputs must be {self.n_drives} RxPDO records, got {rx.dtype} {rx.shape}")
        pdo.write_image(self._rx_bytes, rx)

    def inputs(self) -> np.ndarray:
        """The inputs sampled last (a read-only copy)."""
        return pdo.copy_image(self.tx)

    def step(self) -> None:
        self._advance()
        self._sample(overspeed_check=True)

    # -- a lockstep step made ahead of its outputs ---------------------------------------------------
    # A torque acts `delay` cycles after it is received, so with a delay of one or more, the next
    # period's physics does not depend on the next outputs' torque, only on their controlword and
    # mode. A lockstep server can make the next period's step and its sampling while the master
    # computes (step_ahead), and keep them when the outputs come with the same controlword and mode
    # (keep_step_ahead: their torque goes into the delay line, the inputs sampled ahead become the
    # inputs); else, or before anything else is asked of the drives, the step is undone
    # (undo_step_ahead) and made as usual. The inputs and the plant are bit for bit those of the
    # ordinary step (tests/test_emulator.py).
    def step_ahead(self) -> bool:
        """Make the next period's step, and sample it aside, with the last outputs' controlword
        and mode; False (nothing done) when no step can be made ahead: no transport delay, or a
        drive in a timed transition."""
        if self._ahead is not None or self._delay_cycles < 1 or self._busy or self._any_stopping:
            return False
        head, cycle = self._delay_head, self.cycle
        self.plant.save()
        self._saved_f_bytes[:] = self._f_bytes
        self._saved_i_bytes[:] = self._i_bytes
        self._advance()
        self._tx_ahead_bytes[:] = self._tx_bytes  # the statuswords as they are; the samples below
        self._ahead_over = self._sample(tx=self._tx_ahead)
        self._ahead = (head, cycle, self._noise_row - 1)  # and the noise row that sample took
        return True

    def keep_step_ahead(self) -> bool:
        """The outputs now set (set_outputs) take the step made ahead if they command what it
        assumed: True, the step and its inputs are theirs. Else it is undone (False): call step()."""
        ahead = self._ahead
        if ahead is None:
            return False
        if not _enqueue(self.rx, self._i, kernels.DELAY_LINE + ahead[0]):  # the step's entry
            self.undo_step_ahead()
            return False
        self._ahead = None
        self.steps_ahead_kept += 1
        self._tx_bytes[:] = self._tx_ahead_bytes
        if self._ahead_over:
            self._overspeed_faults()
        return True

    def undo_step_ahead(self) -> None:
        """Back to before the step made ahead, if one was (nothing else has changed since)."""
        ahead = self._ahead
        if ahead is None:
            return
        self._ahead = None
        self.steps_ahead_undone += 1
        self._delay_head, self.cycle, noise_row = ahead
        if self._noisy:  # the next sample takes the draws the one made ahead took
            self._noise_row = noise_row
        self.time_s = self.cycle * self.period_s
        self.plant.restore()
        self._f_bytes[:] = self._saved_f_bytes
        self._i_bytes[:] = self._saved_i_bytes

    def _run_state_machines(self) -> None:
        """Each drive's mode and controlword applied; what they ran on kept (kernels.enqueue
        compares the next outputs with it)."""
        controlword, mode = self._rx_controlword, self._rx_mode
        for i, drive in enumerate(self.drives):
            drive.apply_mode(int(mode[i]))
            drive.apply_controlword(int(controlword[i]))
        self._i[kernels.APPLIED_CONTROLWORD] = controlword
        self._i[kernels.APPLIED_MODE] = mode
        self._drive_state_changed()

    def _advance(self) -> None:
        """One period: state machines, command, friction, plant (not the sampling)."""
        # The state machines only run when a controlword or mode changed (kernels.command says so,
        # having done nothing), or a drive is mid-way through a timed transition (fault reaction,
        # quick stop): a steady cycle costs no Python loop.
        if self._busy:
            self._run_state_machines()
        # Transport delay (the command received now acts `delay` cycles later), saturation at 0x6072,
        # enable; and the arguments of the friction's transcendentals (kernels.command).
        plant, motor = self.plant, self._motor
        head = _command(self.rx, self._i, self._delay_head, self._f, motor)
        if head < 0:
            self._run_state_machines()
            head = _command(self.rx, self._i, self._delay_head, self._f, motor)
        self._delay_head = head
        torque = self.motor_torque_nm
        if self._any_stopping:
            qd = plant.motor_qd
            ramp = np.clip(-self.quick_stop_gain_nms * qd, -self.max_torque_nm, self.max_torque_nm)
            torque[:] = np.where(self._stopping, ramp, torque)
            self._stop_cycles[self._stopping] += 1
            # Standstill, or the ramp's time is up (a joint under load may creep below the
            # threshold only slowly with a pure velocity loop): the brake takes over.
            done = self._stopping & ((np.abs(qd) < STANDSTILL_RAD_S) | (self._stop_cycles > self._stop_limit))
            for j in np.flatnonzero(done):
                self.drives[j].quick_stop_completed()
                self._drive_state_changed()

        _friction(self._f, motor)
        # Friction acts on the motor side: the joint's, if rigid (the net torque), else the rotor's.
        if self._rigid_plant:
            plant.step_rigid(self._net_torque_nm)
        else:
            plant.step(torque, self.friction_torque_nm)
        self.cycle += 1
        self.time_s = self.cycle * self.period_s

    def _drive_state_changed(self) -> None:
        """Refresh what the cyclic path reads from the drive objects (enable masks, statuswords)."""
        drives = self.drives
        self._enabled[:] = [d.torque_enabled for d in drives]
        self._stopping = np.array([d.stopping for d in drives], dtype=bool)
        self._any_stopping = bool(self._stopping.any())
        self._stop_cycles[~self._stopping] = 0  # the next quick stop's ramp time starts from zero
        np.maximum(self._enabled, self._stopping, out=self._released)
        self._limit_permille[:] = [d.max_torque_permille for d in drives]
        self._busy = any(d.state == cia402.State.FAULT_REACTION_ACTIVE for d in drives)
        self.plant.set_brakes(self._released == 0.0, self.brake_torque_nm)
        self.tx["statusword"] = [d.statusword for d in drives]
        self.tx["mode_display"] = [d.mode_display for d in drives]
        self.tx["error_code"] = [d.error_code for d in drives]

    def _sample(self, overspeed_check: bool = False, tx: np.ndarray | None = None) -> int:
        """Position, velocity and torque actual into the TxPDO (kernels.sample; or into ``tx``);
        after a step, the drives whose motor turns faster than their overspeed limit fault.
        Returns how many do."""
        row = 0
        if self._noisy:
            row = self._noise_row
            if row == NOISE_BLOCK_SAMPLES:
                self.rng.standard_normal(out=self._noise)
                row = 0
            self._noise_row = row + 1
        over = _sample(
            self.tx if tx is None else tx,
            self._f,
            self._motor,
            self._torque_actual_nm,
            self._noise,
            row,
            self._sample_flags,
        )
        if over and overspeed_check:
            self._overspeed_faults()
        return over

    def _overspeed_faults(self) -> None:
        for j in np.flatnonzero(self._f[kernels.OVERSPEED]):
            self.drives[j].fault(ERROR_OVERSPEED)
        self._drive_state_changed()

    # -- events ----------------------------------------------------------------------------------
    def communication_lost(self) -> None:
        """Watchdog expiry: every drive faults, torque goes off and the brakes engage."""
        self.undo_step_ahead()
        self.communication_faults += 1
        for drive in self.drives:
            drive.fault(ERROR_COMMUNICATION)
        self.rx[:] = np.zeros(1, dtype=pdo.RXPDO)  # outputs are invalid until the master writes again
        self.motor_torque_nm[:] = 0.0
        self._drive_state_changed()  # the fault reaction engages the brakes now, not next step

    # -- injected faults (drive_emulator/faults.py decides what and when) ---------------------------
    def inject_drive_fault(self, drive: int, error_code: int) -> None:
        if self.drives[drive].state not in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE):
            self.drives[drive].fault(error_code)
            self._drive_state_changed()

    def inject_warning(self, drive: int, on: bool) -> None:
        """Statusword bit 7 (e.g. a drive temperature warning before the 0x4310 fault)."""
        self.drives[drive].warning = on
        self._drive_state_changed()

    def inject_encoder_offset(self, drive: int, counts: int) -> None:
        self._encoder_offset_counts[drive] = counts
        if self._encoder_offset_counts.any():
            self._sample_flags |= kernels.ENCODER_GLITCH
        else:
            self._sample_flags &= ~kernels.ENCODER_GLITCH
        self._sample()

    def inject_torque_limit(self, drive: int, permille: int | None) -> None:
        """Derating: 0x6072 lowered to `permille`; None restores the value it had before."""
        current = self.drives[drive]
        if permille is None:
            current.max_torque_permille = self._rated_max_torque_permille[drive]
        else:
            self._rated_max_torque_permille[drive] = current.max_torque_permille
            current.max_torque_permille = min(permille, current.max_torque_permille)
        self._drive_state_changed()

    def inject_brake_hold(self, drive: int, fraction: float) -> None:
        """A brake that slips: it holds `fraction` of its rated torque (1.0 = healthy)."""
        self.brake_torque_nm[drive] = fraction * 2.0 * self.scaling.max_torque_nm[drive]
        self.plant.set_brakes(self._released == 0.0, self.brake_torque_nm, force=True)

    def set_payload(self, mass_kg: float, com_m=None) -> None:
        self.undo_step_ahead()
        payload = Payload(
            mass_kg=float(mass_kg),
            com_m=tuple(com_m) if com_m is not None else self.config.payload.com_m,
            radius_m=self.config.payload.radius_m,
        )
        braked = self.plant.braked.copy()
        self.plant.set_payload(payload)  # rebuilds the world with brakes released
        self.config.payload = payload
        self.plant.set_brakes(braked, self.brake_torque_nm)
        self._sample()

    def close(self) -> None:
        self.plant.close()
