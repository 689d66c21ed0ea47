"""What a run looks like from outside: the channels, their schemas and the messages of each cycle.

One definition for both sinks: the live Foxglove WebSocket (hil/live.py, decimated) and the MCAP
file (hil/mcap_export.py, every cycle). Records come from the cycle log (hil/cyclelog.py), so
nothing here runs in the real-time loop.

Channels (custom ones JSON with a JSON Schema; the 3D and log ones Foxglove's own protobuf schemas,
encoded by the Foxglove SDK):

==========================  ==========================  ===============================================
topic                       schema                      content
==========================  ==========================  ===============================================
``/hil/cycle``              ``hil.Cycle``               every field of the cycle record, as logged
``/hil/joints``             ``hil.Joints``              q, q̇, references q_d, q̇_d, q̈_d, error q_d − q
``/hil/torque``             ``hil.Torque``              commanded N·m and per mille (0x6071), actual
                                                        per mille of rated torque (0x6077)
``/hil/disturbance``        ``hil.Disturbance``         the observer's d̂, N·m
``/hil/timing``             ``hil.Timing``              this cycle's lateness, cycle time and split;
                                                        max, overruns and skipped ticks over the
                                                        decimation window; running p99 and totals
``/hil/drives``             ``hil.Drives``              CiA-402 state, statusword, controlword,
                                                        error code (0x603F), EtherCAT AL state
                                                        (0x0130) and AL status code (0x0134) per drive
``/hil/timing_histogram``   ``hil.TimingHistogram``     lateness and cycle-time counts since the
                                                        start, 25 µs bins to 2 ms (every 100 ms of
                                                        run time: an aggregate needs no more)
``/hil/log``                ``foxglove.Log``            state changes (CiA-402 and AL) and faults
                                                        (every cycle is checked, whatever the
                                                        decimation)
``/tf``                     ``foxglove.FrameTransforms``  parent → child link of every URDF joint,
                                                        pinocchio forward kinematics of measured q
``/hil/arm``                ``foxglove.SceneUpdate``    the arm as a stick figure, payload sphere
``/robot_description``      ``hil.RobotDescription``    the URDF text (``data``), as ROS publishes it
==========================  ==========================  ===============================================

Log time of a cycle's messages: ``start_unix_ns + t_s`` — the cycle's deadline on the run's grid
(``t_s`` = grid tick × period), counted from the log's start (metadata ``start_unix_ns``; 0 for
logs written without it).
"""

from __future__ import annotations

import functools
import heapq
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from transport import al, cia402
from transport.al import al_state_name, al_status_text

DEFAULT_RATE_HZ = 100.0
HISTOGRAM_BIN_NS = 25_000
HISTOGRAM_BINS = 80  # 0 .. 2 ms; what lies beyond is counted apart
HISTOGRAM_EVERY_CYCLES = 100

# Error codes the emulated drives report in 0x603F (CiA 402 / EN 50325-4 error code groups).
ERROR_NAMES = {0x8130: "communication (heartbeat / watchdog)", 0x8400: "velocity (overspeed)"}


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    message_encoding: str  # "json" | "protobuf"
    schema_name: str
    schema_encoding: str  # "jsonschema" | "protobuf"
    schema_data: bytes


Message = tuple[str, int, bytes]
LOOP_ONLY = (
    "/hil/disturbance",
    "/hil/timing",
    "/hil/timing_histogram",
)  # not on the emulator's feed  # topic, log time ns, encoded message


def _array(item: dict, description: str) -> dict:
    return {"type": "array", "items": item, "description": description}


_NUM = {"type": "number"}
_INT = {"type": "integer"}


def _schema(title: str, properties: dict) -> bytes:
    head = {
        "cycle": {"type": "integer", "description": "grid tick (reference index)"},
        "t_s": {"type": "number", "description": "cycle deadline on the run's grid, s"},
    }
    return json.dumps({"title": title, "type": "object", "properties": {**head, **properties}}).encode()


def _json_schemas(record_fields: Sequence[str]) -> dict[str, tuple[str, bytes]]:
    per_joint = {
        "name": _array({"type": "string"}, "joint names"),
    }
    return {
        "/hil/cycle": (
            "hil.Cycle",
            _schema(
                "hil.Cycle",
                {name: {"description": "cycle-log field, as logged"} for name in record_fields},
            ),
        ),
        "/hil/joints": (
            "hil.Joints",
            _schema(
                "hil.Joints",
                {
                    **per_joint,
                    "q_rad": _array(_NUM, "measured position"),
                    "qd_rad_s": _array(_NUM, "measured velocity"),
                    "q_ref_rad": _array(_NUM, "reference position"),
                    "qd_ref_rad_s": _array(_NUM, "reference velocity"),
                    "qdd_ref_rad_s2": _array(_NUM, "reference acceleration"),
                    "error_rad": _array(_NUM, "q_ref - q"),
                    "error_deg": _array(_NUM, "q_ref - q in degrees"),
                },
            ),
        ),
        "/hil/torque": (
            "hil.Torque",
            _schema(
                "hil.Torque",
                {
                    **per_joint,
                    "commanded_nm": _array(_NUM, "the law's torque"),
                    "commanded_permille": _array(_INT, "target torque 0x6071 as sent, per mille of rated"),
                    "actual_permille": _array(_INT, "torque actual 0x6077, per mille of rated"),
                },
            ),
        ),
        "/hil/disturbance": (
            "hil.Disturbance",
            _schema("hil.Disturbance", {**per_joint, "d_hat_nm": _array(_NUM, "disturbance estimate")}),
        ),
        "/hil/timing": (
            "hil.Timing",
            _schema(
                "hil.Timing",
                {
                    "lateness_us": _NUM,
                    "cycle_us": _NUM,
                    "read_us": _NUM,
                    "compute_us": _NUM,
                    "write_us": _NUM,
                    "window_cycles": {"type": "integer", "description": "cycles since the last message"},
                    "window_lateness_max_us": _NUM,
                    "window_cycle_max_us": _NUM,
                    "window_overruns": _INT,
                    "window_skipped": _INT,
                    "lateness_p99_us": {"type": "number", "description": "running p99 (nearest rank)"},
                    "cycle_p99_us": {"type": "number", "description": "running p99 (nearest rank)"},
                    "lateness_max_us": _NUM,
                    "cycle_max_us": _NUM,
                    "overruns": {"type": "integer", "description": "since the start"},
                    "skipped": {"type": "integer", "description": "ticks skipped since the start"},
                    "cycles": {"type": "integer", "description": "cycles run since the start"},
                },
            ),
        ),
        "/hil/drives": (
            "hil.Drives",
            _schema(
                "hil.Drives",
                {
                    **per_joint,
                    "state": _array({"type": "string"}, "CiA-402 state from the statusword"),
                    "statusword": _array(_INT, "0x6041"),
                    "controlword": _array(_INT, "0x6040"),
                    "error_code": _array(_INT, "0x603F"),
                    "enabled": _array({"type": "boolean"}, "Operation enabled"),
                    "al_state": _array(
                        {"type": "string"}, "EtherCAT AL state: INIT, PRE-OP, SAFE-OP, OP (+ ERROR); UNKNOWN"
                    ),
                    "al_state_code": _array(_INT, "AL status register 0x0130 (0: not known)"),
                    "al_status_code": _array(_INT, "AL status code 0x0134"),
                },
            ),
        ),
        "/hil/timing_histogram": (
            "hil.TimingHistogram",
            _schema(
                "hil.TimingHistogram",
                {
                    "bin_us": _array(_NUM, "bin centres"),
                    "bin_width_us": _NUM,
                    "lateness_counts": _array(_INT, "cycles whose wake lateness fell in each bin"),
                    "cycle_counts": _array(_INT, "cycles whose cycle time fell in each bin"),
                    "lateness_beyond": {"type": "integer", "description": "cycles beyond the last bin"},
                    "cycle_beyond": {"type": "integer", "description": "cycles beyond the last bin"},
                },
            ),
        ),
        "/robot_description": (
            "hil.RobotDescription",
            json.dumps(
                {
                    "title": "hil.RobotDescription",
                    "type": "object",
                    "properties": {"data": {"type": "string", "description": "URDF text"}},
                }
            ).encode(),
        ),
    }


class RunningP99:
    """Exact running 99th percentile (nearest rank) in O(log n) per value: two heaps split at it."""

    def __init__(self) -> None:
        self._low: list[int] = []  # max-heap (negated) of the values below the p99 rank
        self._high: list[int] = []  # min-heap of the values at or above it
        self.n = 0

    def add(self, value: int) -> None:
        self.n += 1
        if self._high and value >= self._high[0]:
            heapq.heappush(self._high, value)
        else:
            heapq.heappush(self._low, -value)
        keep = self.n - math.ceil(0.99 * self.n) + 1  # sorted[rank - 1:], rank = ceil(0.99 n)
        while len(self._high) > keep:
            heapq.heappush(self._low, -heapq.heappop(self._high))
        while len(self._high) < keep:
            heapq.heappush(self._high, -heapq.heappop(self._low))

    @property
    def value(self) -> int:
        return self._high[0] if self._high else 0


@functools.lru_cache(maxsize=256)
def _state_name(statusword: int) -> str:
    try:
        return cia402.state_from_statusword(statusword).name
    except ValueError:
        return f"UNKNOWN_0x{statusword:04X}"


class Arm3D:
    """Link frames of the URDF from pinocchio forward kinematics of the measured joint positions."""

    def __init__(self, urdf_path: Path, joint_names: Sequence[str], flange_frame: str, payload) -> None:
        import pinocchio as pin

        from hilbase.urdf import build_pinocchio_model, sanitized_urdf

        self.pin = pin
        self.urdf_text = sanitized_urdf(urdf_path)
        self.model = build_pinocchio_model(urdf_path, list(joint_names))
        self.data = self.model.createData()
        self.q_index = [self.model.joints[self.model.getJointId(name)].idx_q for name in joint_names]
        self.q = pin.neutral(self.model)
        root = ET.fromstring(self.urdf_text)
        self.links = [str(link.get("name")) for link in root.iter("link")]
        self.root_link = self.links[0] if self.links else "world"
        self.joints = []  # (parent link, child link, parent frame id, child frame id)
        for joint in root.iter("joint"):
            parent = next((e.get("link") for e in joint.iter("parent")), None)
            child = next((e.get("link") for e in joint.iter("child")), None)
            if parent and child and self.model.existFrame(parent) and self.model.existFrame(child):
                self.joints.append(
                    (parent, child, self.model.getFrameId(parent), self.model.getFrameId(child))
                )
        chain = [self.root_link]
        children = {p: c for p, c, _, _ in self.joints}
        while chain[-1] in children and len(chain) <= len(self.links):
            chain.append(children[chain[-1]])
        self.chain_ids = [self.model.getFrameId(name) for name in chain if self.model.existFrame(name)]
        self.flange_id = self.model.getFrameId(flange_frame) if self.model.existFrame(flange_frame) else None
        self.payload_kg, self.payload_com_m = payload

    def update(self, q: Sequence[float]) -> None:
        for i, value in zip(self.q_index, q):
            self.q[i] = value
        self.pin.framesForwardKinematics(self.model, self.data, self.q)

    def transforms(self, stamp):
        from foxglove import messages as fm

        out = []
        for parent, child, pid, cid in self.joints:
            placement = self.data.oMf[pid].actInv(self.data.oMf[cid])
            t = placement.translation
            x, y, z, w = self.pin.Quaternion(placement.rotation).coeffs()
            out.append(
                fm.FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                    rotation=fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
                )
            )
        return fm.FrameTransforms(transforms=out)

    def scene(self, stamp):
        from foxglove import messages as fm

        points = [self.data.oMf[i].translation for i in self.chain_ids]
        grey = fm.Color(r=0.75, g=0.75, b=0.78, a=1.0)
        orange = fm.Color(r=1.0, g=0.55, b=0.1, a=1.0)
        spheres = [
            fm.SpherePrimitive(
                pose=fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))),
                size=fm.Vector3(x=0.07, y=0.07, z=0.07),
                color=grey,
            )
            for p in points
        ]
        if self.payload_kg > 0 and self.flange_id is not None:
            at = self.data.oMf[self.flange_id].act(np.asarray(self.payload_com_m, dtype=float))
            # a steel sphere of the payload's mass: its size says how heavy it is
            d = 2.0 * max((3.0 * self.payload_kg / (4.0 * math.pi * 7850.0)) ** (1.0 / 3.0), 0.015)
            spheres.append(
                fm.SpherePrimitive(
                    pose=fm.Pose(position=fm.Vector3(x=float(at[0]), y=float(at[1]), z=float(at[2]))),
                    size=fm.Vector3(x=d, y=d, z=d),
                    color=orange,
                )
            )
        line = fm.LinePrimitive(
            thickness=0.04,
            points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points],
            color=grey,
        )
        entity = fm.SceneEntity(
            timestamp=stamp, frame_id=self.root_link, id="arm", lines=[line], spheres=spheres
        )
        return fm.SceneUpdate(entities=[entity])


class Telemetry:
    """Turns cycle records into channel messages; keeps the running statistics between batches.

    ``decimation``: one message set per ``decimation`` grid ticks (the first record of each window);
    timing maxima, overruns and skipped ticks are aggregated over the window, state changes and
    faults are checked on every record.
    """

    def __init__(
        self,
        header: dict,
        decimation: int = 1,
        urdf_path: Path | None = None,
        flange_frame: str = "flange",
        payload: tuple[float, Sequence[float]] = (0.0, (0.0, 0.0, 0.0)),
    ) -> None:
        if decimation < 1:
            raise ValueError("decimation must be >= 1")
        self.header = header
        self.metadata = header.get("metadata", {})
        self.n = int(header["n_joints"])
        self.names = list(self.metadata.get("joints") or [f"joint{i + 1}" for i in range(self.n)])
        self.start_ns = int(self.metadata.get("start_unix_ns", 0))
        self.decimation = int(decimation)
        # "emulator": the drives' far side (hil emulate --live) — plant truth, no reference, no loop
        self.loop = self.metadata.get("source", "loop") == "loop"
        self.fields = [row[0] for row in header["dtype"]]
        self.arm = Arm3D(urdf_path, self.names, flange_frame, payload) if urdf_path is not None else None
        self._p99_late = RunningP99()
        self._p99_cycle = RunningP99()
        self._window = -1
        self._win = [0, 0, 0, 0, 0]  # cycles, max lateness, max cycle, overruns, skipped
        self._totals = [0, 0, 0, 0, 0]  # cycles, max lateness, max cycle, overruns, skipped
        self._states: list[str] | None = None
        self._histogram = np.zeros((2, HISTOGRAM_BINS + 1), dtype=np.int64)  # lateness, cycle; + beyond
        self._histogram_window = -1
        self._errors: list[int] | None = None
        self._al: tuple[list[int], list[int]] | None = None  # the last AL states and codes per drive
        # a log of format version 1 did not record the AL state: every drive's reads as not known
        self._al_unknown = None if "al_state" in self.fields else [0] * self.n

    @classmethod
    def for_log(cls, header: dict, decimation: int = 1) -> Telemetry:
        """Telemetry of a cycle log; the URDF, flange and payload offset come from its scenario."""
        metadata = header.get("metadata", {})
        urdf, flange, com = None, "flange", (0.0, 0.0, 0.0)
        scenario_path = metadata.get("scenario")
        if metadata.get("urdf"):  # written by the emulator's own feed (hil/emulator_feed.py)
            urdf, flange = Path(metadata["urdf"]), metadata.get("flange_frame", flange)
            com = metadata.get("payload_com_m") or com
        elif scenario_path and Path(scenario_path).exists():
            from hil.config import load_scenario

            scenario = load_scenario(scenario_path)
            urdf, flange = scenario.urdf_path, scenario.flange_frame
            com = scenario.section("experiment").get("payload_com_m") or com
        payload = (float(metadata.get("payload_kg", 0.0) or 0.0), tuple(com))
        return cls(header, decimation, urdf, flange, payload)

    # --- definitions ----------------------------------------------------------------------------
    def channels(self) -> list[ChannelSpec]:
        specs = [
            ChannelSpec(topic, "json", name, "jsonschema", data)
            for topic, (name, data) in _json_schemas(self.fields).items()
            if (topic != "/robot_description" or self.arm is not None)
            and (self.loop or topic not in LOOP_ONLY)
        ]
        from foxglove import messages as fm

        wkt: list[tuple[str, Any]] = [("/hil/log", fm.Log)]
        if self.arm is not None:
            wkt += [("/tf", fm.FrameTransforms), ("/hil/arm", fm.SceneUpdate)]
        for topic, cls in wkt:
            schema = cls.get_schema()
            specs.append(ChannelSpec(topic, "protobuf", schema.name, schema.encoding, bytes(schema.data)))
        return specs

    def robot_description(self) -> Message | None:
        if self.arm is None:
            return None
        return ("/robot_description", self.start_ns, json.dumps({"data": self.arm.urdf_text}).encode())

    # --- messages -------------------------------------------------------------------------------
    def feed(self, records: np.ndarray) -> list[Message]:
        """The messages of a batch of consecutive records (in order)."""
        if len(records) == 0:
            return []
        cols = {name: records[name].tolist() for name in self.fields}
        out: list[Message] = []
        names = self.names
        for i in range(len(records)):
            cycle, t_s = cols["cycle"][i], cols["t_s"][i]
            log_ns = self.start_ns + int(round(t_s * 1e9))
            late, cyc = cols["lateness_ns"][i], cols["cycle_ns"][i]
            over, skipped = cols["overrun"][i], cols["skipped"][i]
            self._p99_late.add(late)
            self._p99_cycle.add(cyc)
            for acc in (self._win, self._totals):
                acc[0] += 1
                acc[1] = max(acc[1], late)
                acc[2] = max(acc[2], cyc)
                acc[3] += over
                acc[4] += skipped
            self._histogram[0, min(late // HISTOGRAM_BIN_NS, HISTOGRAM_BINS)] += 1
            self._histogram[1, min(cyc // HISTOGRAM_BIN_NS, HISTOGRAM_BINS)] += 1
            out += self._events(cycle, log_ns, cols["statusword"][i], cols["error_code"][i])
            al_states = cols["al_state"][i] if self._al_unknown is None else self._al_unknown
            al_codes = cols["al_status_code"][i] if self._al_unknown is None else self._al_unknown
            out += self._al_events(cycle, log_ns, al_states, al_codes)
            every = max(HISTOGRAM_EVERY_CYCLES, self.decimation)
            if self.loop and cycle // every != self._histogram_window:
                self._histogram_window = cycle // every
                out.append(self._histogram_message(cycle, t_s, log_ns))
            window = cycle // self.decimation
            if window == self._window:
                continue
            self._window = window
            enc = json.dumps
            head = {"cycle": cycle, "t_s": t_s}
            q, q_d = cols["q"][i], cols["q_d"][i]
            error = [r - m for r, m in zip(q_d, q)]
            out.append(("/hil/cycle", log_ns, enc({name: cols[name][i] for name in self.fields}).encode()))
            joints = {**head, "name": names, "q_rad": q, "qd_rad_s": cols["qd"][i]}
            if self.loop:
                joints["q_ref_rad"] = q_d
                joints["qd_ref_rad_s"] = cols["qd_d"][i]
                joints["qdd_ref_rad_s2"] = cols["qdd_d"][i]
                joints["error_rad"] = error
                joints["error_deg"] = [math.degrees(e) for e in error]
            out.append(("/hil/joints", log_ns, enc(joints).encode()))
            torque = {
                **head,
                "name": names,
                "commanded_nm": cols["tau_cmd"][i],
                "commanded_permille": cols["target_torque"][i],
                "actual_permille": cols["torque_actual"][i],
            }
            out.append(("/hil/torque", log_ns, enc(torque).encode()))
            if self.loop:
                disturbance = {**head, "name": names, "d_hat_nm": cols["d_hat"][i]}
                out.append(("/hil/disturbance", log_ns, enc(disturbance).encode()))
            win, tot = self._win, self._totals
            timing = {
                **head,
                "lateness_us": late / 1e3,
                "cycle_us": cyc / 1e3,
                "read_us": cols["read_ns"][i] / 1e3,
                "compute_us": cols["compute_ns"][i] / 1e3,
                "write_us": cols["write_ns"][i] / 1e3,
                "window_cycles": win[0],
                "window_lateness_max_us": win[1] / 1e3,
                "window_cycle_max_us": win[2] / 1e3,
                "window_overruns": win[3],
                "window_skipped": win[4],
                "lateness_p99_us": self._p99_late.value / 1e3,
                "cycle_p99_us": self._p99_cycle.value / 1e3,
                "lateness_max_us": tot[1] / 1e3,
                "cycle_max_us": tot[2] / 1e3,
                "overruns": tot[3],
                "skipped": tot[4],
                "cycles": tot[0],
            }
            self._win = [0, 0, 0, 0, 0]
            if self.loop:
                out.append(("/hil/timing", log_ns, enc(timing).encode()))
            statuswords = cols["statusword"][i]
            drives = {
                **head,
                "name": names,
                "state": [_state_name(s) for s in statuswords],
                "statusword": statuswords,
                "controlword": cols["controlword"][i],
                "error_code": cols["error_code"][i],
                "enabled": [_state_name(s) == "OPERATION_ENABLED" for s in statuswords],
                "al_state": [al_state_name(a) for a in al_states],
                "al_state_code": al_states,
                "al_status_code": al_codes,
            }
            out.append(("/hil/drives", log_ns, enc(drives).encode()))
            if self.arm is not None:
                stamp = _stamp(log_ns)
                self.arm.update(q)
                out.append(("/tf", log_ns, self.arm.transforms(stamp).encode()))
                out.append(("/hil/arm", log_ns, self.arm.scene(stamp).encode()))
        return out

    def _histogram_message(self, cycle: int, t_s: float, log_ns: int) -> Message:
        width_us = HISTOGRAM_BIN_NS / 1e3
        lateness, cycle_time = self._histogram.tolist()
        message = {
            "cycle": cycle,
            "t_s": t_s,
            "bin_us": [(k + 0.5) * width_us for k in range(HISTOGRAM_BINS)],
            "bin_width_us": width_us,
            "lateness_counts": lateness[:-1],
            "cycle_counts": cycle_time[:-1],
            "lateness_beyond": lateness[-1],
            "cycle_beyond": cycle_time[-1],
        }
        return ("/hil/timing_histogram", log_ns, json.dumps(message).encode())

    def _events(self, cycle: int, log_ns: int, statuswords: list[int], errors: list[int]) -> list[Message]:
        """Log messages for drive state changes and new error codes (checked every cycle)."""
        states = [_state_name(s) for s in statuswords]
        out: list[Message] = []
        if self._states is None:
            self._states, self._errors = states, [0] * self.n
            text = ", ".join(f"{n} {s}" for n, s in zip(self.names, states))
            out.append(self._log(log_ns, 2, f"cycle {cycle}: drives {text}"))
        assert self._errors is not None
        for j in range(self.n):
            if states[j] != self._states[j]:
                fault = states[j] in ("FAULT", "FAULT_REACTION_ACTIVE")
                text = (
                    f"cycle {cycle}: {self.names[j]} {self._states[j]} -> {states[j]} "
                    f"(statusword 0x{statuswords[j]:04X})"
                )
                out.append(self._log(log_ns, 4 if fault else 2, text))
            if errors[j] != self._errors[j] and errors[j]:
                what = ERROR_NAMES.get(errors[j], "see the drive's manual")
                out.append(
                    self._log(
                        log_ns, 4, f"cycle {cycle}: {self.names[j]} error code 0x{errors[j]:04X}: {what}"
                    )
                )
        self._states, self._errors = states, list(errors)
        return out

    def _al_events(self, cycle: int, log_ns: int, states: list[int], codes: list[int]) -> list[Message]:
        """Log messages for AL state changes and new non-zero AL status codes (checked every cycle;
        error level when the error bit is set). At the start, only a drive neither in OP nor not
        known is news (the CiA-402 message says how the drives start)."""
        previous = self._al
        if previous is not None and previous == (states, codes):
            return []  # the common case, cheaply
        out: list[Message] = []
        for j in range(self.n):
            state, code = states[j], codes[j]
            if previous is None:
                news = state not in (al.OP, al.UNKNOWN) or code != 0
                what = al_state_name(state)
            else:
                was_state, was_code = previous[0][j], previous[1][j]
                news = state != was_state or (code != was_code and code != 0)
                what = al_state_name(state)
                if state != was_state:
                    what = f"{al_state_name(was_state)} -> {what}"
            if news:
                text = f"cycle {cycle}: {self.names[j]} AL {what} (0x{state:02X})"
                if code:
                    text += f", AL status code 0x{code:04X}: {al_status_text(code)}"
                out.append(self._log(log_ns, 4 if state & al.ERROR else 2, text))
        self._al = (list(states), list(codes))
        return out

    def _log(self, log_ns: int, level: int, text: str) -> Message:
        from foxglove import messages as fm

        message = fm.Log(
            timestamp=_stamp(log_ns),
            level=fm.LogLevel.Error if level >= 4 else fm.LogLevel.Info,
            message=text,
            name="hil",
        )
        return ("/hil/log", log_ns, message.encode())


def _stamp(log_ns: int):
    from foxglove import messages as fm

    return fm.Timestamp(sec=log_ns // 1_000_000_000, nsec=log_ns % 1_000_000_000)
