"""hil identify: the paper's offline identification (§3.1) on the emulated drives.

1. Optimise a Swevers excitation (finite Fourier series) for the condition number of the base
   regressor, within the URDF limits shrunk by a margin.
2. Run it on the drives with no payload, through the same transport and drive units a real robot
   gives (encoder counts, per-mille torque actual 0x6077, noise on), under a joint PD.
3. Run a second excitation (another optimisation seed) for validation.
4. Filter, differentiate, fit base parameters (OLS, then WLS), check physical consistency, validate,
   write the model file the controllers load.
The emulator's hidden values are read only by the report (identified vs true friction), after the
model file is written — never by the model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.excitation import ExcitationLimits, FourierExcitation, optimise_excitation
from controller.identification import identify, validate
from controller.laws import JointPd
from controller.measurements import MeasuredSamples
from controller.model import RigidBodyModel
from controller.model_file import save_model_file
from controller.trajectory import Reference, _approach
from hil.config import ConfigError, Scenario, _integer, _number
from hil.cyclelog import CycleLogWriter, read_cycle_log
from hil.runner import DriveSession, track

SETTLE_S = 0.5
WHERE = "identification"  # the table named in configuration errors
# The excitation optimisation's budget in cost evaluations: the same excitation however fast the
# machine (OpenBLAS's CPU-chosen kernels aside: README, On another CPU; a wall-clock budget, the
# default before, stopped it wherever the machine had got to). The shipped scenario's two
# optimisations converge in 6 836 and 3 811 (50 s and 29 s on the 2-core VM).
DEFAULT_MAX_EVALUATIONS = 10_000
FRICTION_KEYS = ("fv1", "fv2", "fc", "fo")


@dataclass
class IdentifyReport:
    model_file: Path
    base_parameters: int
    condition_number: float
    fit_nrmse: list[float]
    validation_nrmse: list[float]
    friction_identified: dict
    friction_true: dict
    friction_rel_error: list[float]
    armature_identified: list[float]
    armature_true: list[float]
    violations: list[str]
    wall_s: float


def excitation_reference(
    excitation: FourierExcitation, home_q, trajectory_table: dict, period_s: float
) -> Reference:
    """Home → (ruckig) excitation start → hold → the excitation, sampled at the control period."""
    n = excitation.n
    q_a, qd_a, qdd_a, _ = _approach(
        np.asarray(home_q, float), excitation.start_position, trajectory_table, period_s, n
    )
    settle = int(round(SETTLE_S / period_s))
    t_x = np.arange(int(round(excitation.duration / period_s)) + 1) * period_s
    q_x, qd_x, qdd_x = excitation.sample(t_x)
    hold = np.repeat(q_a[-1:], settle, axis=0)
    q = np.vstack([q_a, hold, q_x])
    qd = np.vstack([qd_a, np.zeros_like(hold), qd_x])
    qdd = np.vstack([qdd_a, np.zeros_like(hold), qdd_x])
    start = len(q_a) + settle
    t = np.arange(len(q)) * period_s
    return Reference(
        t_s=t,
        q_rad=np.ascontiguousarray(q),
        qd_rad_s=np.ascontiguousarray(qd),
        qdd_rad_s2=np.ascontiguousarray(qdd),
        curve_start_index=start,
        position_m=np.zeros((len(q), 3)),
        period_s=period_s,
        n_joints=n,
        curve_end_index=len(q) - 1,
        approach_end_index=len(q_a),
    )


def collect(scenario: Scenario, reference: Reference, law, log_path: Path, progress=None) -> MeasuredSamples:
    """One data run on the drives (no payload); the measurements a real drive would give."""
    with CycleLogWriter(log_path, len(scenario.joint_names), {"purpose": "identification"}) as writer:
        session = DriveSession(scenario, 0.0, None, scenario.section("trajectory")["home_q_rad"])
        with session:
            track(
                session, law, reference, writer, progress, bring_up=lambda: session.start(law.model.gravity)
            )
        scaling = session.scaling
    log = read_cycle_log(log_path)
    start = reference.curve_start_index
    return MeasuredSamples(
        t=log["t_s"][start:],
        q=scaling.counts_to_position(log["position_counts"][start:]),
        qd=scaling.counts_to_velocity(log["velocity_counts"][start:]),
        tau=scaling.permille_to_torque(log["torque_actual"][start:]),
    )


def run_identification(
    scenario: Scenario, out: Path, log_dir: Path = Path("logs"), progress=None, say=print
) -> IdentifyReport:
    started = time.monotonic()
    table = scenario.section("identification")
    if not table:
        raise ConfigError(f"{scenario.path}: no [identification] table")
    nominal = RigidBodyModel.from_urdf(scenario.urdf_path)
    limits = ExcitationLimits.from_pin_model(
        nominal.pin_model,
        np.asarray(table.get("max_acceleration_rad_s2", 3.0), float),
        position_margin_rad=float(table.get("position_margin_rad", 0.25)),
        velocity_fraction=float(table.get("velocity_fraction", 0.5)),
    )
    seed = int(table.get("seed", 0))
    options: dict[str, Any] = dict(  # keyword arguments of optimise_excitation
        harmonics=int(table.get("harmonics", 5)),
        base_frequency_hz=float(table.get("base_frequency_hz", 0.1)),
        periods=int(table.get("periods", 2)),
        max_evaluations=_integer(table, "max_evaluations", 1, 10**9, DEFAULT_MAX_EVALUATIONS, WHERE),
        time_budget_s=(
            None
            if table.get("time_budget_s") is None
            else float(_number(table, "time_budget_s", 1e-3, 86_400.0, None, WHERE))
        ),
    )

    def optimise(seed_value: int, label: str) -> FourierExcitation:
        last = [0.0]

        def report(info):
            if progress is not None and time.monotonic() - last[0] > 0.5:
                last[0] = time.monotonic()
                progress(
                    f"{label}: {info.get('stage')} cond {info.get('best_cond', float('nan')):.1f} "
                    f"({info.get('elapsed_s', 0):.0f} s)"
                )

        return optimise_excitation(nominal, limits, seed=seed_value, progress=report, **options)

    excitation = optimise(seed, "excitation")
    validation_excitation = optimise(seed + 1, "validation excitation")
    for label, optimised in (("excitation", excitation), ("validation excitation", validation_excitation)):
        if optimised.meta.get("stopped_by") == "time":
            say(
                f"warning: the {label}'s optimisation stopped at [identification].time_budget_s = "
                f"{options['time_budget_s']:g} s after {optimised.meta['evaluations']} evaluations: the "
                "model now depends on this machine's speed; max_evaluations alone gives the same "
                "model however fast the machine"
            )
    say(
        f"excitation: {options['harmonics']} harmonics at {options['base_frequency_hz']} Hz, "
        f"{excitation.duration:.0f} s, cond(W_b) = {excitation.meta.get('cond', float('nan')):.1f}"
    )

    law = JointPd(nominal, table.get("kp_nm_rad"), table.get("kd_nms_rad"))
    trajectory = scenario.section("trajectory")
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    for name, exc in (("identification", excitation), ("validation", validation_excitation)):
        reference = excitation_reference(exc, trajectory["home_q_rad"], trajectory, scenario.period_s)
        runs.append(
            collect(
                scenario,
                reference,
                law,
                log_dir / f"identify-{name}.cyclelog",
                progress=(lambda f, name=name: progress(f"{name} run {f * 100:5.1f}%")) if progress else None,
            )
        )
    result = identify(runs[0], nominal.pin_model)
    validation = validate(result, runs[1])
    save_model_file(out, result, scenario.urdf_path)

    # Report only: the emulator's hidden truth, read after the model is final.
    from drive_emulator.config import load_emulator_config

    truth = load_emulator_config(scenario.emulator_path)
    friction = result.to_model().friction
    identified = {key: getattr(friction, key).tolist() for key in FRICTION_KEYS}
    true = {key: truth.array(key).tolist() for key in FRICTION_KEYS}
    rel = []
    for key in FRICTION_KEYS:
        for est, ref in zip(identified[key], true[key]):
            rel.append(abs(est - ref) / abs(ref) if ref != 0 else float("nan"))
    return IdentifyReport(
        model_file=Path(out),
        base_parameters=int(result.base.rank),
        condition_number=float(result.condition_number),
        fit_nrmse=list(map(float, result.fit_nrmse_wls)),
        validation_nrmse=list(map(float, validation)),
        friction_identified=identified,
        friction_true=true,
        friction_rel_error=rel,
        armature_identified=list(map(float, result.armature)),
        armature_true=truth.array("armature_kgm2").tolist(),
        violations=list(result.violations),
        wall_s=time.monotonic() - started,
    )
