"""The `hil` command line."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from hil.config import DEFAULT_CONFIG, ETHERCAT_ANSWERS_BEFORE_STEP, load_scenario
from hilbase.errors import ConfigError, HilError
from hilbase.files import read_toml
from transport.errors import DriveFault, LinkError, SdoAbort
from transport.messages import LOCKSTEP_ANSWERS


def _emulator_config_path(config: str | None) -> tuple[Path, list[float] | None, list[str]]:
    """CONFIG may be a scenario (naming its emulator file) or an emulator file itself;
    → (emulator file, the scenario's home pose, the scenario's [faults] specs)."""
    path = Path(config) if config else DEFAULT_CONFIG
    raw = read_toml(path)
    # A scenario holds only tables (and `base`); an emulator file has [[drive]] or top-level keys.
    if "drive" in raw or any(not isinstance(v, dict) for k, v in raw.items() if k != "base"):
        return path, None, []
    scenario = load_scenario(path)
    return scenario.emulator_path, scenario.section("trajectory").get("home_q_rad"), scenario.faults.inject


DEFAULT_SHM_ENDPOINT = "shm://hil-emulator"


def cmd_emulate(args) -> int:
    import numpy as np

    from drive_emulator.config import load_emulator_config
    from drive_emulator.emulator import DriveEmulator
    from drive_emulator.faults import FaultLog, FaultSchedule, parse_faults

    emulator_path, home, scenario_faults = _emulator_config_path(args.config)
    config = load_emulator_config(emulator_path, payload_mass_kg=args.payload, payload_com_m=args.payload_com)
    initial_q = np.array(args.initial_q if args.initial_q else (home or [0.0] * len(config.drives)), float)
    if initial_q.shape != (len(config.drives),):
        raise ConfigError(f"--initial-q has {initial_q.size} values, the arm has {len(config.drives)} joints")
    # Everything the user gave is checked before the plant is built.
    faults = parse_faults(scenario_faults + (args.fault or []), len(config.drives), config.period_s)
    if args.transport == "ethercat":
        import socket

        if args.lockstep_answer == "after_step":
            raise ConfigError(f"--lockstep-answer after_step: {ETHERCAT_ANSWERS_BEFORE_STEP}")
        if not args.ifname:
            raise ConfigError("--transport ethercat needs --ifname IF (see hil veth up)")
        try:
            socket.if_nametoindex(args.ifname)
        except OSError:
            raise ConfigError(
                f"--ifname {args.ifname!r}: no such network interface (see hil veth up)"
            ) from None
    elif args.transport == "zmq":
        from drive_emulator.zmq_server import check_endpoint

        check_endpoint(args.endpoint, args.allow_remote)
    fault_log = FaultLog(args.fault_log)
    emulator = DriveEmulator(config, initial_q=initial_q)
    feed = _emulator_feed(emulator, args)
    schedule = FaultSchedule(faults, emulator, fault_log, transport=args.transport) if faults else None
    names = ", ".join(emulator.drive_names)
    injected = f", {len(faults)} fault(s) to inject" if faults else ""
    if args.transport == "ethercat":
        from drive_emulator.ethercat.server import serve_ethercat

        print(
            f"hil emulate: {emulator.n_drives} drives ({names}) as EtherCAT slaves on {args.ifname}, "
            f"clock {args.clock}, payload {config.payload.mass_kg} kg{injected}; Ctrl-C to stop",
            flush=True,
        )
        watchdog_s = (
            config.lockstep_watchdog_timeout_s if args.clock == "lockstep" else config.watchdog_timeout_s
        )
        description, layout, estop = None, None, None
        esi = args.esi
        if args.bus_layout:
            import signal
            import threading

            from drive_emulator.ethercat.device import load_bus_layout

            layout, layout_esi = load_bus_layout(args.bus_layout)
            esi = esi or layout_esi
            if "io" in layout:  # the I/O terminal's e-stop line: SIGUSR1 presses it, SIGUSR2 releases it
                estop = threading.Event()
                signal.signal(signal.SIGUSR1, lambda *_: estop.set())
                signal.signal(signal.SIGUSR2, lambda *_: estop.clear())
        if esi:
            from drive_emulator.ethercat.esi import load_esi

            description = load_esi(esi)
        try:
            serve_ethercat(
                emulator,
                args.ifname,
                clock=args.clock,
                watchdog_timeout_s=watchdog_s,
                install_signal_handlers=True,
                rt_priority=args.rt_priority,
                dma_latency=args.clock == "realtime" and not args.no_dma_latency,
                description=description,
                layout=layout,
                estop_line=estop,
                faults=schedule,
                spin_us=args.spin_us,
            )
        except OSError as error:  # PermissionError (not root), an interface that vanished
            raise ConfigError(f"--ifname {args.ifname!r}: {error}") from None
        finally:
            if schedule is not None:
                schedule.close()
            fault_log.close()
            if feed is not None:
                feed.close()
            emulator.close()
        print(
            f"hil emulate: stopped after {emulator.cycle} plant cycles; {drive_states_text(emulator)}",
            flush=True,
        )
        return 0
    try:
        if args.transport == "shm":
            from drive_emulator.shm_server import ShmServer
            from transport.shm_link import default_spin_us

            if args.spin_us is None:
                args.spin_us = default_spin_us(args.clock)

            endpoint = args.endpoint if args.endpoint.startswith("shm://") else DEFAULT_SHM_ENDPOINT
            server: ShmServer | ZmqServer = ShmServer(
                emulator,
                endpoint,
                clock=args.clock,
                spin_us=args.spin_us,
                faults=schedule,
                lockstep_answer=args.lockstep_answer or "after_step",
            )
            args.endpoint = endpoint
        else:
            from drive_emulator.zmq_server import ZmqServer

            server = ZmqServer(
                emulator,
                args.endpoint,
                clock=args.clock,
                faults=schedule,
                allow_remote=args.allow_remote,
                lockstep_answer=args.lockstep_answer or "after_step",
            )
    except BaseException:
        fault_log.close()
        emulator.close()
        raise
    server.install_signal_handlers()
    if args.clock == "realtime":
        from hilbase.rt import format_settings, prepare_realtime

        # The plant's own 1 kHz clock: no collection in its loop, fine sleeps, optional SCHED_FIFO.
        settings = prepare_realtime(priority=args.rt_priority, timer_slack_ns=1)
        print(format_settings(settings), file=sys.stderr, flush=True)
    print(
        f"hil emulate: {emulator.n_drives} drives ({names}) on {args.endpoint}, clock {args.clock}, "
        f"payload {config.payload.mass_kg} kg{injected}; Ctrl-C to stop",
        flush=True,
    )
    try:
        server.serve()
    finally:
        server.close()
        if feed is not None:
            feed.close()
        fault_log.close()
        emulator.close()
    print(
        f"hil emulate: stopped after {emulator.cycle} plant cycles, {server.errors} rejected messages; "
        f"{drive_states_text(emulator)}",
        flush=True,
    )
    return 0


def drive_states_text(emulator) -> str:
    """The drives' CiA-402 states as the emulator holds them (ground truth, e.g. after a lost bus,
    when the master's last inputs are stale): "drives: switch on disabled ×5, fault ×1"."""
    counts: dict[str, int] = {}
    for drive in emulator.drives:
        name = drive.state.name.lower().replace("_", " ")
        counts[name] = counts.get(name, 0) + 1
    return "drives: " + ", ".join(f"{name} ×{n}" for name, n in counts.items())


def _emulator_feed(emulator, args):
    """`--live`: the emulator's side on a Foxglove WebSocket (hil/emulator_feed.py), or None."""
    if args.live is None:
        return None
    from hil.emulator_feed import EmulatorFeed

    feed = EmulatorFeed(emulator, args.live, args.live_rate)
    print(f"live: the emulator's side on {feed.url}", file=sys.stderr, flush=True)
    return feed


def _progress(label: str):
    """The progress display of a long command (on stderr: stdout stays clean for --json)."""
    from hil.console import StatusLine

    return StatusLine(label)


def _format_errors(result) -> str:
    joints = len(result.rmse_deg)
    lines = ["           " + "".join(f"{'joint ' + str(j + 1):>11}" for j in range(joints)) + "       mean"]
    for name, values in (
        ("RMSE deg", result.rmse_deg),
        ("mean|e| deg", result.mean_abs_deg),
        ("max|e| deg", result.max_abs_deg),
    ):
        lines.append(f"{name:<11}" + "".join(f"{v:11.5f}" for v in values) + f"{sum(values) / joints:11.5f}")
    return "\n".join(lines)


def cmd_run(args) -> int:
    from hil.config import apply_overrides
    from hil.runner import run_experiment

    scenario = load_scenario(args.config)
    apply_overrides(scenario, args.set or [])
    if args.emulator_config:  # a private drives file (hil sweep writes one per case)
        scenario.emulator_path = args.emulator_config.resolve()
    payload = (
        args.payload
        if args.payload is not None
        else scenario.section("experiment").get("payloads_kg", [0.0])[0]
    )
    clock = args.clock or scenario.cycle.clock
    progress = _progress(f"{args.controller} {payload:g} kg")
    result = run_experiment(
        scenario,
        args.controller,
        payload,
        model_source=args.model,
        log_path=args.log,
        progress=progress,
        transport=args.transport,
        ifname=args.ifname,
        clock=clock,
        endpoint=args.endpoint,
        faults=(scenario.faults.inject + args.fault) if args.fault else None,
        payload_com_m=args.payload_com,
        live=args.live,
        live_rate_hz=args.live_rate,
        mcap_path=args.mcap,
        spin_us=args.spin_us,
    )
    if args.json:
        print(
            json.dumps(
                {
                    "controller": result.controller,
                    "payload_kg": result.payload_kg,
                    "model": result.model,
                    "log": str(result.log_path),
                    "rmse_deg": result.rmse_deg,
                    "mean_abs_deg": result.mean_abs_deg,
                    "max_abs_deg": result.max_abs_deg,
                    "cycles": result.cycles,
                    "wall_s": result.wall_s,
                    "dropped_records": result.dropped_records,
                    "notes": result.notes,
                    "dc_phase": result.dc_phase,
                    "sync_errors": result.sync_errors,
                    "fault_resets": result.fault_resets,
                    "tracking_window": list(result.tracking_window),
                    "tracking_covers": result.tracking_covers,
                }
            )
        )
        return 0
    payload = (
        "payload: whatever is on the arm (EtherCAT)"
        if args.transport == "ethercat"
        else f"payload {result.payload_kg:g} kg (hidden from the controller)"
    )
    print(
        f"{result.controller}, {payload}, model {result.model}: {result.cycles} cycles in "
        f"{result.wall_s:.1f} s"
    )
    if result.fault_resets:
        print(f"fault resets: {result.fault_resets} (drive faulted mid-run, reset, enabled again, resumed)")
    first, end = result.tracking_window
    print(f"tracking error over {result.tracking_covers}, cycles {first}..{end - 1} (q_d − q):")
    print(_format_errors(result))
    if result.dc_phase is not None:
        from hil.cyclic import format_dc_phase

        print(format_dc_phase(result.dc_phase))
    if result.sync_errors:
        from transport.ethercat_link import format_sync_errors

        print(f"sync error counters 0x1C32:0B/0C/20: {format_sync_errors(result.sync_errors, every=True)}")
    print(f"log: {result.log_path}  (hil analyze {result.log_path})")
    if result.mcap_path is not None:
        print(f"mcap: {result.mcap_path}  (open it in Foxglove with configs/foxglove_layout.json)")
    if result.dropped_records:
        print(f"warning: {result.dropped_records} cycle records were dropped by the log writer")
    return 0


def cmd_compare(args) -> int:
    from hil.compare import format_table, run_comparison

    scenario = load_scenario(args.config)
    cases = run_comparison(
        scenario, model_source=args.model, log_dir=args.log_dir, progress=None if args.json else _progress
    )
    if args.json:
        print(
            json.dumps(
                {
                    "model": cases[0].model if cases else None,
                    "cases": [
                        {
                            "payload_kg": c.payload_kg,
                            "controller": c.controller,
                            "rmse_deg": c.rmse_deg,
                            "mean_abs_deg": c.mean_abs_deg,
                            "max_abs_deg": c.max_abs_deg,
                        }
                        for c in cases
                    ],
                }
            )
        )
        return 0
    print(format_table(cases))
    return 0


def cmd_identify(args) -> int:
    from hil.identify import run_identification

    scenario = load_scenario(args.config)
    out = args.out or scenario.resolve(scenario.section("experiment").get("model_file", "identified.json"))

    def progress(text: str) -> None:
        if not args.json:
            print(f"\r{text:<70}", end="", file=sys.stderr, flush=True)

    report = run_identification(
        scenario,
        Path(out),
        log_dir=args.log_dir,
        progress=progress,
        say=(lambda text: None) if args.json else (lambda text: print(f"\r{text:<70}", file=sys.stderr)),
    )
    if not args.json:
        print("", file=sys.stderr)
    if args.json:
        print(
            json.dumps(
                {
                    "base_parameters": report.base_parameters,
                    "condition_number": report.condition_number,
                    "validation_nrmse": report.validation_nrmse,
                    "friction_rel_error": report.friction_rel_error,
                }
            )
        )
        return 0
    n = len(report.validation_nrmse)
    print(f"model file: {report.model_file}  ({report.wall_s:.0f} s)")
    print(
        f"base parameters: {report.base_parameters}, condition number of the data regressor: "
        f"{report.condition_number:.1f}"
    )
    print("joint            " + "".join(f"{j + 1:>9}" for j in range(n)))
    print("fit NRMSE %      " + "".join(f"{100 * v:9.2f}" for v in report.fit_nrmse))
    print("validation NRMSE %" + "".join(f"{100 * v:9.2f}" for v in report.validation_nrmse)[1:])
    print("armature kg·m²   " + "".join(f"{v:9.4f}" for v in report.armature_identified))
    print("  hidden (true)  " + "".join(f"{v:9.4f}" for v in report.armature_true))
    for key in ("fv1", "fv2", "fc", "fo"):
        print(f"{key:<4} identified  " + "".join(f"{v:9.4f}" for v in report.friction_identified[key]))
        print(f"{key:<4} hidden      " + "".join(f"{v:9.4f}" for v in report.friction_true[key]))
    for violation in report.violations:
        print(f"physical consistency: {violation}")
    return 0


def cmd_analyze(args) -> int:
    from hil.analyze import analyze, format_report, json_safe
    from hil.timeline import read_injected

    result, log = analyze(args.log, read_injected(f"{args.log}.faults.jsonl"))
    if args.plot:
        from hil.plots import write_plots

        result["plots"] = [str(p) for p in write_plots(log, args.plot)]
    if args.json:
        print(json.dumps(json_safe(result), allow_nan=False))
        return 0
    print(format_report(result, log))
    if args.plot:
        print("\nplots: " + ", ".join(result["plots"]))
    return 0


class _StdoutToStderr:
    """fd 1 → fd 2 while measuring, so that C libraries and child processes (pybullet prints its
    build time on stdout) cannot corrupt the --json output."""

    def __enter__(self):
        import os

        sys.stdout.flush()
        self.saved = os.dup(1)
        os.dup2(2, 1)
        return self

    def __exit__(self, *exc):
        import os

        sys.stdout.flush()
        os.dup2(self.saved, 1)
        os.close(self.saved)


def cmd_bench(args) -> int:
    from hil import bench

    if args.transport == "ethercat":
        with _StdoutToStderr():
            scenario = load_scenario(args.config) if args.config else None
            result = {
                "ethercat": bench.ethercat_bench(
                    args.seconds, clock=args.ethercat_clock, scenario=scenario, esi_path=args.esi
                )
            }
        if args.json:
            print(json.dumps(result))
            return 0
        from hil.ethercat_bench import format_result

        print(format_result(result["ethercat"]))
        return 0
    from hil.console import StatusLine

    scenario = load_scenario(args.config)
    say = (lambda text: None) if args.json else (lambda text: print(f"hil bench: {text}", file=sys.stderr))
    with _StdoutToStderr():
        result = bench.run_bench(
            scenario,
            args.seconds,
            progress=StatusLine("realtime"),
            say=say,
            cyclictest=not args.no_cyclictest,
            lockstep_seconds=args.lockstep_seconds,
            live=not args.no_live,
            transport=args.transport,
        )
    if args.json:
        from hil.analyze import json_safe

        print(json.dumps(json_safe(result), allow_nan=False))
        return 0
    print(bench.format_bench(result))
    return 0


def cmd_sweep(args) -> int:
    from hil.sweep import dry_run, format_summary, load_sweep, run_sweep

    sweep = load_sweep(args.sweep)
    out = args.out or Path(args.sweep).with_suffix(".parquet").name
    out = Path(out)
    if args.dry_run:
        print(dry_run(sweep, out, args.limit))
        return 0
    summary = run_sweep(
        sweep,
        out,
        address=args.address,
        workers=args.workers,
        limit=args.limit,
        log_dir=args.log_dir,
        retry_failed=args.retry_failed,
    )
    print(format_summary(summary, out))
    print(f"report: hil sweep-report {out}")
    return 0


def cmd_sweep_report(args) -> int:
    from hil.sweep_report import format_report, json_safe, load_rows, summarize, write_plots

    rows = load_rows(args.results)
    report = summarize(rows)
    if args.plot:
        report["plots"] = [str(p) for p in write_plots(rows, report, args.plot)]
    if args.json:
        print(json.dumps(json_safe(report), allow_nan=False))
        return 0
    print(format_report(report))
    if args.plot:
        print("\nplots: " + ", ".join(report["plots"]))
    return 0


def cmd_export(args) -> int:
    from hil.mcap_export import export_mcap

    result = export_mcap(args.log, args.mcap, progress=None if args.json else _progress("export"))
    if args.json:
        print(json.dumps({"mcap": str(args.mcap), **result}))
        return 0
    print(
        f"{args.mcap}: {result['cycles']} cycles, {result['messages']} messages, {result['bytes'] / 1e6:.1f} MB"
    )
    return 0


def _add_live_flags(parser: argparse.ArgumentParser) -> None:
    from hil.live import DEFAULT_LISTEN
    from hil.telemetry import DEFAULT_RATE_HZ

    parser.add_argument(
        "--live",
        nargs="?",
        const=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help=f"serve a Foxglove WebSocket while running (default {DEFAULT_LISTEN}; port 0 picks a free "
        "one); a separate process follows the cycle log, nothing is added to the loop",
    )
    parser.add_argument(
        "--live-rate",
        type=float,
        metavar="HZ",
        help=f"live messages per second of run time (default {DEFAULT_RATE_HZ:g}); timing maxima and "
        "fault checks still cover every cycle",
    )


def cmd_veth(args) -> int:
    from drive_emulator.ethercat.veth import VethError, create_veth, remove_veth

    try:
        return _veth(args, create_veth, remove_veth)
    except VethError as error:
        print(f"hil veth: error: {error}", file=sys.stderr)
        return 2


def _veth(args, create_veth, remove_veth) -> int:
    if args.action == "up":
        create_veth(args.master_if, args.emulator_if, netns=args.netns)
        where = f" (in network namespace {args.netns})" if args.netns else ""
        print(
            f"veth pair up: master side {args.master_if}, emulator side {args.emulator_if}{where}\n"
            f"  hil emulate --transport ethercat --ifname {args.emulator_if}\n"
            f"  hil run --transport ethercat --ifname {args.master_if}"
        )
    else:
        remove_veth(args.master_if, args.emulator_if, netns=args.netns, delete_netns=args.netns is not None)
        print(f"veth pair {args.master_if}/{args.emulator_if} removed")
    return 0


def cmd_bus_scan(args) -> int:
    from hil.config import load_scenario
    from transport.bus import bus_to_toml, load_bus
    from transport.ethercat_link import bus_from_scan, compare_bus, format_scan, scan_bus

    scenario = load_scenario(args.config)
    print(f"hil bus scan: reading the bus on {args.ifname} ...", flush=True)
    scan = scan_bus(args.ifname)
    print(format_scan(scan))
    table = scenario.section("transport")
    cycle_ns = round(scenario.period_s * 1e9)
    status = 0
    if table.get("bus"):
        bus = load_bus(scenario.resolve(table["bus"]), cycle_ns)
        diffs = compare_bus(scan, bus)
        print(f"against {bus.source}: " + ("no difference" if not diffs else f"{len(diffs)} differences"))
        for line in diffs:
            print(f"  - {line}")
        status = 1 if diffs else 0
    if args.write:
        found = bus_from_scan(scan, list(scenario.joint_names), cycle_ns, args.write)
        Path(args.write).write_text(
            bus_to_toml(
                found,
                f"Bus description written by `hil bus scan --ifname {args.ifname}` from what was on the wire.",
            )
        )
        print(f"wrote {args.write}: {len(found.slaves)} slaves, {len(found.drives)} drives")
    return status


def microseconds(text: str) -> float:
    """An argument in µs, >= 0 (argparse names the option in its error)."""
    value = float(text)
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"must be >= 0 µs, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop for torque-controlled arms: emulated CiA-402 EtherCAT drives on "
        "a PyBullet arm, the paper's controllers (IDC, IDC+NDO, PPC+STDO), a 1 ms cycle monitor.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    emulate = sub.add_parser(
        "emulate",
        help="serve emulated drives (ZeroMQ or EtherCAT) until SIGINT/SIGTERM",
        description="Start the drive emulator: one CiA-402 CST drive per joint on a PyBullet arm. CONFIG is "
        "a scenario (its [robot].emulator file is used) or an emulator file (drives.toml); "
        f"default {DEFAULT_CONFIG.name}.",
    )
    emulate.add_argument("config", nargs="?", help="scenario or emulator TOML")
    emulate.add_argument(
        "--endpoint",
        default="ipc:///tmp/hil-emulator.sock",
        help="ZeroMQ endpoint to bind (default %(default)s; tcp://127.0.0.1:PORT also works)",
    )
    emulate.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: each exchange advances one period (deterministic); realtime: the "
        "plant steps on its own 1 kHz clock with a zero-order hold",
    )
    emulate.add_argument(
        "--lockstep-answer",
        choices=LOCKSTEP_ANSWERS,
        help="lockstep over zmq/shm: reply with the inputs sampled after the period the outputs act "
        "in (after_step, the default), or with those of the period before, the plant stepping "
        "after the reply is sent, beside the controller's compute, as an ESC answers (before_step: "
        "one cycle more of delay; EtherCAT always does this); the controller's scenario must say the "
        "same ([transport].lockstep_answer)",
    )
    emulate.add_argument("--payload", type=float, metavar="KG", help="payload mass on the flange (hidden)")
    emulate.add_argument(
        "--payload-com",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="payload centre of mass in the flange frame, m",
    )
    emulate.add_argument(
        "--initial-q",
        type=float,
        nargs="+",
        metavar="RAD",
        help="initial joint positions (default: the scenario's home pose)",
    )
    emulate.add_argument(
        "--transport",
        choices=("zmq", "shm", "ethercat"),
        default="zmq",
        help="zmq: ZeroMQ+msgpack on --endpoint (any machine); shm: shared memory on this machine "
        f"(--endpoint shm://NAME, default {DEFAULT_SHM_ENDPOINT}: /dev/shm/NAME), the fastest "
        "hand-off; ethercat: EtherCAT slaves on --ifname (default %(default)s)",
    )
    emulate.add_argument(
        "--spin-us",
        type=microseconds,
        metavar="US",
        help="--transport shm: spin this long for the next request before sleeping in futex "
        "(default: 500 in lockstep on two CPUs or more, else 0); --transport ethercat --clock "
        "realtime: poll the socket in a window this wide around the next cyclic frame instead of "
        "sleeping (default: 200 with --rt-priority on two CPUs or more, else 0); 0 on a machine "
        "busy with other work",
    )
    emulate.add_argument("--ifname", help="network interface for --transport ethercat")
    emulate.add_argument(
        "--bus-layout",
        metavar="FILE",
        help="with --transport ethercat: the emulated line (TOML: slaves in bus order, coupler/drive/io, "
        "and the drives' esi), e.g. configs/arm6/emulated_bus_mixed.toml; with an I/O terminal, "
        "SIGUSR1 presses its e-stop input and SIGUSR2 releases it (default: one drive per joint)",
    )
    emulate.add_argument(
        "--esi",
        metavar="FILE",
        help="with --transport ethercat: every drive is a twin of this ESI file's device (identity, "
        "PDOs, DC requirement), e.g. configs/profiles/hil_dc_drive.esi.xml (default: the CST drive)",
    )
    emulate.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a tcp:// endpoint reachable from other machines (the protocol is unauthenticated: "
        "whoever reaches it commands the drives); without it only loopback and ipc:// bind",
    )
    emulate.add_argument(
        "--fault",
        action="append",
        metavar="SPEC",
        help="inject a fault (repeatable; added to the scenario's [faults].inject). SPEC is "
        "KIND:KEY=VALUE,...; times are seconds ('2s', '150ms') or cycles ('500c') since the session's "
        "first process data. Kinds: link_loss (at, for); frame_loss (rate, seed, at, for); delay (by, at, "
        "for); op_loss (joint, code = AL status code, at, for); drive_fault (joint, code = 0x603F: 0x2310 "
        "overcurrent, 0x3220 undervoltage, 0x4310 temperature (warning bit 7 first, warn=0.2s), 0x7305 "
        "encoder, 0x8611 following error; at, for); encoder_glitch (joint, counts, at, for); "
        "torque_derate (joint, permille, at, for); brake_fail (joint, hold = fraction, at, for); stall "
        "(at, for). Joints count from 1. E.g. drive_fault:joint=3,code=0x2310,at=2s or "
        "frame_loss:rate=0.01,from=1s,for=2s",
    )
    emulate.add_argument(
        "--fault-log",
        metavar="FILE",
        help="where the injected faults are recorded (the ground truth, JSON lines: session, inject, "
        "clear, drop, summary; appended); default: not written",
    )
    emulate.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="SCHED_FIFO priority for the server loop with --clock realtime or --transport ethercat (root)",
    )
    emulate.add_argument(
        "--no-dma-latency",
        action="store_true",
        help="--transport ethercat --clock realtime: do not hold /dev/cpu_dma_latency at 0 while serving "
        "(held by default: the request is machine-wide, so idle CPUs poll instead of halting and a "
        "master's round trip is shorter, as hil run's own loop holds it)",
    )
    _add_live_flags(emulate)
    emulate.set_defaults(func=cmd_emulate)

    run = sub.add_parser(
        "run",
        help="run one controller along the scenario's trajectory against emulated drives",
        description="Start an emulator process, enable the drives (CiA-402), run one law along the "
        "reference (in lockstep unless --clock realtime) over the scenario's link (shared memory on "
        "Linux x86-64 unless [transport] says otherwise), log every cycle, print per-joint tracking errors.",
        epilog="exit codes: 0 finished, 1 another error, 2 bad command line or configuration, "
        "3 a drive faulted or refused, or a following error, 4 the bus or the emulator was lost, 5 real time: the machine "
        "did not hold the cycle ([cycle].max_skipped_fraction), 130 interrupted (drives stopped, "
        "log complete)",
    )
    run.add_argument("config", nargs="?", help=f"scenario TOML (default {DEFAULT_CONFIG.name})")
    run.add_argument("--controller", choices=("idc", "idc_ndo", "ppc_stdo"), default="ppc_stdo")
    run.add_argument(
        "--payload",
        type=float,
        metavar="KG",
        help="payload on the flange, hidden from the controller (default: the first case)",
    )
    run.add_argument(
        "--payload-com",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="payload centre of mass in the flange frame, m (default: [experiment].payload_com_m)",
    )
    run.add_argument(
        "--emulator-config",
        type=Path,
        metavar="FILE",
        help="drives file for the emulator instead of the scenario's [robot].emulator (hidden "
        "truths: friction, rotor inertia, noise); hil sweep writes one per case",
    )
    run.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="replace one scenario value, VALUE in TOML syntax, e.g. trajectory.period_s=4.0 or "
        "controllers.ppc_stdo.tp_s=0.03; the key must exist; repeatable",
    )
    run.add_argument(
        "--model",
        choices=("auto", "identified", "urdf"),
        help="controller model: identified (from hil identify), urdf (nominal), or auto: "
        "identified when the model file exists (default: [experiment].model)",
    )
    run.add_argument(
        "--log", type=Path, help="cycle log path (default logs/<controller>-<payload>-<time>.cyclelog)"
    )
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.add_argument(
        "--transport",
        choices=("zmq", "shm", "ethercat"),
        help="zmq or shm: hil starts an emulator process and reaches it over ZeroMQ or shared "
        "memory (default: [transport].kind; unset: the scheme of an endpoint to attach to, else shm "
        "on Linux x86-64 and zmq elsewhere); ethercat: pysoem master on "
        "--ifname, to real drives or to `hil emulate --transport ethercat`",
    )
    run.add_argument("--ifname", help="network interface of the EtherCAT bus")
    run.add_argument(
        "--spin-us",
        type=microseconds,
        metavar="US",
        help="shared memory: how long each side spins for the other's answer before sleeping in "
        "futex (default: [transport].spin_us; unset: 500 in lockstep on two CPUs or more, else 0); "
        "0 where several runs share the CPUs (hil sweep)",
    )
    run.add_argument(
        "--endpoint",
        help="attach to a `hil emulate` already serving at this endpoint (ZeroMQ ipc:// or tcp://, or "
        "shm://NAME: shared memory) instead of starting one (default: [transport].endpoint or "
        "shm_endpoint; none: hil starts its own emulator)",
    )
    run.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="a fault the emulator injects (repeatable; added to [faults].inject), e.g. "
        "drive_fault:joint=3,code=0x2310,at=2s — see `hil emulate --help` for the kinds",
    )
    run.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        help="lockstep: each exchange advances the plant one period, as fast as it goes "
        "(deterministic, the CI default); realtime: the loop runs on 1 ms absolute "
        "deadlines against an emulator on its own 1 kHz clock, with SCHED_FIFO, "
        "mlockall, /dev/cpu_dma_latency when permitted (see [cycle] in the scenario; "
        "default: [cycle].clock)",
    )
    _add_live_flags(run)
    run.add_argument(
        "--mcap",
        type=Path,
        metavar="OUT.mcap",
        help="also write the cycle log as MCAP (every cycle, the live feed's channels) when the run ends",
    )
    run.set_defaults(func=cmd_run)

    compare = sub.add_parser(
        "compare",
        help="the paper's Table 2: three controllers × light and heavy payload",
        description="Run IDC, IDC+NDO and PPC+STDO under each payload of [experiment].payloads_kg "
        "(hidden from the controllers) and print Table 2's layout with improvements.",
    )
    compare.add_argument("config", nargs="?", help=f"scenario TOML (default {DEFAULT_CONFIG.name})")
    compare.add_argument(
        "--model", choices=("auto", "identified", "urdf"), help="as for hil run (default: [experiment].model)"
    )
    compare.add_argument("--log-dir", type=Path, default=Path("logs"), help="where the cycle logs go")
    compare.add_argument(
        "--json", action="store_true", help='print {"cases": [{"payload_kg", "controller", "rmse_deg", ...}]}'
    )
    compare.set_defaults(func=cmd_compare)

    ident = sub.add_parser(
        "identify",
        help="identify the arm's dynamics on the emulated drives (the paper's §3.1)",
        description="Optimise a Fourier excitation, run it and a validation excitation on the drives with "
        "no payload, fit base parameters, armature and friction by least squares, and write "
        "the model file the controllers load.",
    )
    ident.add_argument("config", nargs="?", help=f"scenario TOML (default {DEFAULT_CONFIG.name})")
    ident.add_argument("--out", type=Path, help="model file (default: [experiment].model_file)")
    ident.add_argument("--log-dir", type=Path, default=Path("logs"), help="where the data-run logs go")
    ident.add_argument(
        "--json",
        action="store_true",
        help='print {"base_parameters", "condition_number", "validation_nrmse", "friction_rel_error"}',
    )
    ident.set_defaults(func=cmd_identify)

    analyze = sub.add_parser(
        "analyze",
        help="timing and tracking summary of a cycle log (text, --json, --plot PNGs)",
        description="Timing: p50/p99/p99.9/max wake lateness and cycle time, overruns, skipped ticks, "
        "read/compute/write split, log-count histograms. Tracking: per-joint RMSE, mean and "
        "max error over the curve, peak torque and disturbance estimate.",
    )
    analyze.add_argument("log", type=Path, help="a .cyclelog written by hil run / compare / bench")
    analyze.add_argument(
        "--plot",
        type=Path,
        metavar="DIR",
        help="write PNGs to DIR: lateness_hist, cycle_time, tracking, tracking_error, disturbance, torque",
    )
    analyze.add_argument("--json", action="store_true", help="print one JSON object")
    analyze.set_defaults(func=cmd_analyze)

    export = sub.add_parser(
        "export",
        help="convert a cycle log to MCAP (Foxglove, PlotJuggler, ...)",
        description="Write every cycle of LOG as MCAP: the channels and schemas of the live feed "
        "(joints, torque, disturbance estimate, timing, drive states, log, /tf and the arm in 3D), "
        "log time = the cycle's deadline.",
    )
    export.add_argument("log", type=Path, help="a .cyclelog written by hil run / compare / bench")
    export.add_argument("--mcap", type=Path, required=True, metavar="OUT.mcap", help="MCAP file to write")
    export.add_argument("--json", action="store_true", help='print {"mcap", "cycles", "messages", "bytes"}')
    export.set_defaults(func=cmd_export)

    bench_cmd = sub.add_parser(
        "bench",
        help="measure the 1 kHz loop: real time vs cyclictest, lockstep speed, the parts",
        description="In one run on this machine: (a) a real-time run of --seconds against the emulator "
        "process, (b) cyclictest beside it (rt-tests: apt-get install rt-tests; null if "
        "missing), (c) lockstep speed in-process, over shared memory and over ZeroMQ, (d) controller step per "
        "law, plant step, exchange round trip. --transport ethercat (root): LRW round trip "
        "with 6 drives on a veth pair hil creates and removes.",
    )
    bench_cmd.add_argument("config", nargs="?", help=f"scenario TOML (default {DEFAULT_CONFIG.name})")
    bench_cmd.add_argument("--seconds", type=float, default=60.0, help="real-time run length (default 60)")
    bench_cmd.add_argument(
        "--lockstep-seconds",
        type=float,
        default=20.0,
        help="simulated seconds of each lockstep speed run (default 20: a run of a second or so, "
        "the length of a hil compare case, in which a 10 ms stall of the machine weighs under 2 %%)",
    )
    bench_cmd.add_argument("--no-cyclictest", action="store_true", help="do not run cyclictest")
    bench_cmd.add_argument(
        "--no-live",
        action="store_true",
        help="skip the second real-time run with the live feed and a WebSocket client connected",
    )
    bench_cmd.add_argument(
        "--transport",
        choices=("zmq", "shm", "ethercat"),
        help="the real-time run's link to its emulator, zmq or shm (default: the scenario's, as hil "
        "run takes it; lockstep is measured over both); ethercat: the LRW round trip on a veth pair",
    )
    bench_cmd.add_argument(
        "--ethercat-clock",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="emulated ESCs' clock for --transport ethercat (default realtime)",
    )
    bench_cmd.add_argument(
        "--esi",
        metavar="ESI_XML",
        help="--transport ethercat: the emulated ESCs' device description, as hil emulate --esi "
        "(e.g. configs/profiles/hil_dc_drive.esi.xml for the DC bus of configs/ethercat_dc.toml; "
        "with a config whose [transport].bus names a bus, the master brings that bus up)",
    )
    bench_cmd.add_argument(
        "--json",
        action="store_true",
        help='print {"realtime", "cyclictest", "lockstep_x_realtime", "controller_step_us", "parts_us"}',
    )
    bench_cmd.set_defaults(func=cmd_bench)

    sweep = sub.add_parser(
        "sweep",
        help="many lockstep hil runs over payload, friction, inertia, gains... on Ray, into one Parquet table",
        description="Run every case of SWEEP.toml (a base scenario, controllers and axes: grids, ranges, "
        "uniform/normal/loguniform draws, Latin hypercube) once per controller, each an ordinary "
        "lockstep `hil run` in a Ray task of 1 CPU. Rows stream into --out; cases already there "
        "(by the hash of their inputs) are skipped, so an interrupted sweep resumes.",
    )
    sweep.add_argument("sweep", type=Path, help="sweep TOML, e.g. configs/sweeps/monte_carlo.toml")
    sweep.add_argument(
        "--address",
        help="an existing Ray cluster: auto, or ray://HOST:PORT (default: Ray in this process, "
        "as many workers as CPUs)",
    )
    sweep.add_argument(
        "--workers", type=int, metavar="N", help="runs at once (default: every CPU of the Ray cluster)"
    )
    sweep.add_argument(
        "--out",
        type=Path,
        help="results table (default: SWEEP's name with .parquet, in the current directory)",
    )
    sweep.add_argument("--limit", type=int, metavar="N", help="only the first N cases (to try a sweep file)")
    sweep.add_argument("--dry-run", action="store_true", help="list the cases and what they would cost")
    sweep.add_argument("--log-dir", type=Path, help="keep every run's cycle log here (default: none kept)")
    sweep.add_argument(
        "--retry-failed", action="store_true", help="run again the rows that failed (default: keep them)"
    )
    sweep.set_defaults(func=cmd_sweep)

    sweep_report = sub.add_parser(
        "sweep-report",
        help="a sweep's results: RMSE distribution per controller, PPC+STDO win rates, worst cases",
        description="Per controller the median, p90 and worst mean RMSE; the win rate of PPC+STDO "
        "against each baseline and where it loses; the worst cases, each with the hil run "
        "command that reproduces it (run it from the project root).",
    )
    sweep_report.add_argument("results", type=Path, help="the Parquet table hil sweep wrote")
    sweep_report.add_argument(
        "--plot", type=Path, metavar="DIR", help="write rmse_vs_payload.png and win_rate_map.png to DIR"
    )
    sweep_report.add_argument("--json", action="store_true", help="print one JSON object")
    sweep_report.set_defaults(func=cmd_sweep_report)

    veth = sub.add_parser(
        "veth",
        help="create or remove a veth pair for EtherCAT frames between master and emulator (root)",
        description="A virtual Ethernet cable: pysoem opens one end, `hil emulate --transport ethercat` the "
        "other. Optionally the emulator's end sits in its own network namespace.",
    )
    veth.add_argument("action", choices=("up", "down"))
    veth.add_argument("--master-if", default="hil-master", help="master end (default %(default)s)")
    veth.add_argument("--emulator-if", default="hil-drives", help="emulator end (default %(default)s)")
    veth.add_argument("--netns", help="put the emulator end in this network namespace")
    veth.set_defaults(func=cmd_veth)

    bus = sub.add_parser(
        "bus",
        help="commission an EtherCAT bus: what is on the wire, compared with the scenario (root)",
        description="scan: enumerate the bus through pysoem and print, per position, identity, name, AL state "
        "and status code, mailbox protocols, DC capability, PDO assignment and mapping, and the drive "
        "parameters 0x6076/0x6072/0x608F/0x6091/0x6502; compare with the scenario's bus description "
        "([transport].bus) naming every difference (exit status 1 if any). Read-only, except that SOEM's "
        "enumeration resets the slaves to INIT (said in the output): do not scan a bus another master runs.",
    )
    bus_sub = bus.add_subparsers(dest="bus_command", required=True, metavar="ACTION")
    scan = bus_sub.add_parser("scan", help="list the slaves on --ifname and compare with the scenario")
    scan.add_argument("config", nargs="?", help=f"scenario TOML (default {DEFAULT_CONFIG.name})")
    scan.add_argument("--ifname", required=True, help="network interface of the bus (e.g. hil-master, eth0)")
    scan.add_argument(
        "--write",
        metavar="FILE",
        help="write a starting bus description (TOML, as [transport].bus reads it) from what was found",
    )
    scan.set_defaults(func=cmd_bus_scan)
    return parser


# Exit codes (README "Faults"): what a script or CI job running hil can act on.
EXIT_OK = 0
EXIT_ERROR = 1  # any other error hil explains (HilError)
EXIT_USAGE = 2  # bad command line or configuration (argparse also exits 2)
EXIT_DRIVE_FAULT = 3  # a drive faulted or refused (statusword, 0x603F, SDO abort), following error
EXIT_LINK_LOST = 4  # the bus or the emulator was lost (frames missing, peer gone)
EXIT_DEADLINE_LOST = 5  # real time: the machine did not hold the cycle (skipped ticks)
EXIT_INTERRUPTED = 130  # SIGINT or SIGTERM: drives stopped, logs complete


def exit_code(error: BaseException) -> int:
    if isinstance(error, ConfigError):
        return EXIT_USAGE
    if isinstance(error, (DriveFault, SdoAbort)):
        return EXIT_DRIVE_FAULT
    if isinstance(error, LinkError):
        return EXIT_LINK_LOST
    from hil.cyclic import DeadlineLost, FollowingError

    if isinstance(error, FollowingError):
        return EXIT_DRIVE_FAULT
    if isinstance(error, DeadlineLost):
        return EXIT_DEADLINE_LOST
    return EXIT_ERROR


def _interrupt_on_sigterm() -> None:
    """SIGTERM is handled like Ctrl-C: the loop's fault reaction stops the drives, logs close."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    if args.command != "emulate":  # the servers install their own handlers
        _interrupt_on_sigterm()
    try:
        return args.func(args)
    except HilError as error:  # explained in one line; a programming error shows its traceback
        print(f"hil {args.command}: error: {error}", file=sys.stderr)
        return exit_code(error)
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
