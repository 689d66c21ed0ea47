"""The cyclic executive: one reference sample per cycle — measure, compute, send, log.

Pure loop over a DriveSession-like object (attributes scaling, link, rx, tx, scenario); it does not
know which link it drives.
"""

from __future__ import annotations

import time

from controller.cia402_master import check_enabled
from hil.cyclelog import CycleLogWriter


def track(session, law, reference, writer: CycleLogWriter, progress=None) -> None:
    """The cyclic loop: measure, compute, send, log — one reference sample per cycle.

    Runs from the drives' first Operation-enabled cycle; fails with DriveFault if a drive leaves
    Operation enabled. In lockstep the exchange holds both the write and the read; its duration is
    logged as read_ns.
    """
    scaling, link, rx = session.scaling, session.link, session.rx
    tx = session.tx
    fields = writer.fields
    period_s = session.scenario.period_s
    steps = len(reference.t_s)
    report_every = max(1, steps // 50)
    applied = getattr(law, "set_applied_torque", None)
    law.reset(scaling.counts_to_position(tx["position"]), scaling.counts_to_velocity(tx["velocity"]))
    clock = time.perf_counter_ns
    for k in range(steps):
        t0 = clock()
        q = scaling.counts_to_position(tx["position"])
        qd = scaling.counts_to_velocity(tx["velocity"])
        q_d, qd_d, qdd_d = reference.sample(k)
        tau = law.step(q, qd, q_d, qd_d, qdd_d)
        permille = scaling.torque_to_permille(tau)  # quantised and clamped at 0x6072, as sent
        if applied is not None:
            applied(scaling.permille_to_torque(permille))
        rx["target_torque"] = permille
        t1 = clock()
        tx = link.exchange(rx)
        t2 = clock()
        fields["t_s"][...] = k * period_s
        fields["cycle"][...] = k
        fields["q"][:] = q
        fields["qd"][:] = qd
        fields["q_d"][:] = q_d
        fields["qd_d"][:] = qd_d
        fields["qdd_d"][:] = qdd_d
        fields["tau_cmd"][:] = tau
        fields["d_hat"][:] = law.d_hat
        fields["controlword"][:] = rx["controlword"]
        fields["target_torque"][:] = permille
        fields["statusword"][:] = tx["statusword"]
        fields["position_counts"][:] = tx["position"]
        fields["velocity_counts"][:] = tx["velocity"]
        fields["torque_actual"][:] = tx["torque_actual"]
        fields["error_code"][:] = tx["error_code"]
        fields["read_ns"][...] = t2 - t1
        fields["compute_ns"][...] = t1 - t0
        fields["write_ns"][...] = 0
        fields["cycle_ns"][...] = t2 - t0
        writer.push()
        check_enabled(tx["statusword"], tx["error_code"])
        if progress is not None and k % report_every == 0:
            progress(k / steps)
    session.tx = tx
    if progress is not None:
        progress(1.0)
