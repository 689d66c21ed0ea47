"""The `hil` command line."""

from __future__ import annotations

import argparse
import logging
import sys
import tomllib
from pathlib import Path

from hil.config import DEFAULT_CONFIG, ConfigError, load_scenario


def _emulator_config_path(config: str | None) -> tuple[Path, list[float] | None]:
    """CONFIG may be a scenario (naming its emulator file) or an emulator file itself."""
    path = Path(config) if config else DEFAULT_CONFIG
    try:
        with open(path, "rb") as handle:
            raw = tomllib.load(handle)
    except (FileNotFoundError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: {error}") from None
    if "drive" in raw:
        return path, None
    scenario = load_scenario(path)
    return scenario.emulator_path, scenario.section("trajectory").get("home_q_rad")


def cmd_emulate(args) -> int:
    import numpy as np

    from drive_emulator.config import load_emulator_config
    from drive_emulator.emulator import DriveEmulator

    emulator_path, home = _emulator_config_path(args.config)
    config = load_emulator_config(emulator_path, payload_mass_kg=args.payload, payload_com_m=args.payload_com)
    initial_q = np.array(args.initial_q if args.initial_q else (home or [0.0] * len(config.drives)), float)
    if initial_q.shape != (len(config.drives),):
        raise ConfigError(f"--initial-q has {initial_q.size} values, the arm has {len(config.drives)} joints")
    emulator = DriveEmulator(config, initial_q=initial_q)
    names = ", ".join(emulator.drive_names)
    if args.transport == "ethercat":
        from drive_emulator.ethercat.server import serve_ethercat

        if not args.ifname:
            raise ConfigError("--transport ethercat needs --ifname IF (see hil veth up)")
        print(f"hil emulate: {emulator.n_drives} drives ({names}) as EtherCAT slaves on {args.ifname}, "
              f"clock {args.clock}, payload {config.payload.mass_kg} kg; Ctrl-C to stop", flush=True)
        serve_ethercat(emulator, args.ifname, clock=args.clock,
                       watchdog_timeout_s=config.watchdog_timeout_s, install_signal_handlers=True)
        emulator.close()
        return 0
    from drive_emulator.zmq_server import ZmqServer

    server = ZmqServer(emulator, args.endpoint, clock=args.clock)
    server.install_signal_handlers()
    print(f"hil emulate: {emulator.n_drives} drives ({names}) on {args.endpoint}, clock {args.clock}, "
          f"payload {config.payload.mass_kg} kg; Ctrl-C to stop", flush=True)
    try:
        server.serve()
    finally:
        server.close()
        emulator.close()
    print(f"hil emulate: stopped after {emulator.cycle} plant cycles, {server.errors} rejected messages",
          flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop for torque-controlled arms: emulated CiA-402 EtherCAT drives on "
                    "a PyBullet arm, the paper's controllers (IDC, IDC+NDO, PPC+STDO), a 1 ms cycle monitor.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    emulate = sub.add_parser(
        "emulate", help="serve emulated drives (ZeroMQ or EtherCAT) until SIGINT/SIGTERM",
        description="Start the drive emulator: one CiA-402 CST drive per joint on a PyBullet arm. CONFIG is "
                    "a scenario (its [robot].emulator file is used) or an emulator file (drives.toml); "
                    f"default {DEFAULT_CONFIG.name}.")
    emulate.add_argument("config", nargs="?", help="scenario or emulator TOML")
    emulate.add_argument("--endpoint", default="ipc:///tmp/hil-emulator.sock",
                         help="ZeroMQ endpoint to bind (default %(default)s; tcp://127.0.0.1:PORT also works)")
    emulate.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                         help="lockstep: each exchange advances one period (deterministic); realtime: the "
                              "plant steps on its own 1 kHz clock with a zero-order hold")
    emulate.add_argument("--payload", type=float, metavar="KG", help="payload mass on the flange (hidden)")
    emulate.add_argument("--payload-com", type=float, nargs=3, metavar=("X", "Y", "Z"),
                         help="payload centre of mass in the flange frame, m")
    emulate.add_argument("--initial-q", type=float, nargs="+", metavar="RAD",
                         help="initial joint positions (default: the scenario's home pose)")
    emulate.add_argument("--transport", choices=("zmq", "ethercat"), default="zmq")
    emulate.add_argument("--ifname", help="network interface for --transport ethercat")
    emulate.set_defaults(func=cmd_emulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except (ConfigError, ValueError) as error:
        print(f"hil {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
