"""`hil run --mcap` / `hil export --mcap`: the MCAP file read back with the `mcap` reader holds every
cycle of the msgpack log, field by field, and passes the reader's CRC validation."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from hil.config import load_scenario
from hil.cyclelog import read_cycle_log, record_dtype, write_cycle_log
from hil.runner import run_experiment
from hil.telemetry import Telemetry

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_live import write_short_config  # noqa: E402

PER_CYCLE = ("/hil/cycle", "/hil/joints", "/hil/torque", "/hil/disturbance", "/hil/timing", "/hil/drives")


def protobuf_class(schema):
    """The message class of a protobuf schema record (a FileDescriptorSet, as MCAP stores it)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


@pytest.fixture(scope="module")
def run_with_mcap(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    scenario = load_scenario(write_short_config(tmp, lap_s=2.0))
    log_path, mcap_path = tmp / "run.cyclelog", tmp / "run.mcap"
    result = run_experiment(scenario, "ppc_stdo", 0.25, log_path=log_path, mcap_path=mcap_path)
    assert result.mcap_path == mcap_path
    return read_cycle_log(log_path), log_path, mcap_path


@pytest.mark.slow
def test_mcap_has_every_cycle_field_by_field(run_with_mcap):
    log, _, mcap_path = run_with_mcap
    start_ns = int(log.metadata["start_unix_ns"])
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[i]: n for i, n in summary.statistics.channel_message_counts.items()}
        for topic in PER_CYCLE + ("/tf", "/hil/arm"):
            assert counts[topic] == len(log), topic
        assert counts["/robot_description"] == 1
        assert counts["/hil/timing_histogram"] == len(np.unique(log["cycle"] // 100))
        *_, (_, _, last) = reader.iter_messages(topics=["/hil/timing_histogram"], log_time_order=True)
        histogram = json.loads(last.data)
        upto = int(np.searchsorted(log["cycle"], histogram["cycle"])) + 1  # every cycle so far
        assert sum(histogram["cycle_counts"]) + histogram["cycle_beyond"] == upto
        in_range = log["cycle_ns"][:upto] < 80 * 25_000
        assert (
            histogram["cycle_counts"]
            == np.histogram(log["cycle_ns"][:upto][in_range], bins=np.arange(81) * 25_000)[0].tolist()
        )
        cycles = [
            (message.log_time, json.loads(message.data))
            for _, _, message in reader.iter_messages(topics=["/hil/cycle"], log_time_order=True)
        ]
        drives = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/hil/drives"])]
    # a run without faults: every drive in OP, AL status code 0, on every cycle
    assert np.all(log["al_state"] == 8) and np.all(log["al_status_code"] == 0)
    assert len(drives) == len(log)
    assert all(d["al_state"] == ["OP"] * 6 and d["al_state_code"] == [8] * 6 for d in drives)
    assert all(d["al_status_code"] == [0] * 6 for d in drives)
    assert len(cycles) == len(log) > 2000
    dtype = log.records.dtype
    for i, (log_time, fields) in enumerate(cycles):
        assert set(fields) == set(dtype.names)
        record = log.records[i]
        for name in dtype.names:
            got = np.asarray(fields[name], dtype=dtype[name].base)
            np.testing.assert_array_equal(got, record[name], err_msg=f"cycle {i} field {name}")
        assert log_time == start_ns + round(float(record["t_s"]) * 1e9)  # the cycle's deadline


@pytest.mark.slow
def test_mcap_passes_the_readers_validation(run_with_mcap):
    _, _, mcap_path = run_with_mcap
    with open(mcap_path, "rb") as stream:  # streaming read: data-section CRC and every chunk CRC
        records = list(NonSeekingReader(stream, validate_crcs=True).iter_messages())
    assert len(records) > 0
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(records)
        for schema in summary.schemas.values():
            assert schema.data, schema.name
            if schema.encoding == "jsonschema":
                assert json.loads(schema.data)["type"] == "object"


@pytest.mark.slow
def test_mcap_frames_follow_the_measured_joints(run_with_mcap):
    """/tf decoded with its own schema: link6 -> flange chain equals pinocchio's flange placement."""
    import pinocchio as pin

    log, _, mcap_path = run_with_mcap
    telemetry = Telemetry.for_log(log.header)
    arm = telemetry.arm
    assert arm is not None
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream)
        schema = next(
            s for s in reader.get_summary().schemas.values() if s.name == "foxglove.FrameTransforms"
        )
        FrameTransforms = protobuf_class(schema)
        picked = [len(log) // 3, len(log) - 1]
        for k, (_, _, message) in enumerate(reader.iter_messages(topics=["/tf"], log_time_order=True)):
            if k not in picked:
                continue
            pose = pin.SE3.Identity()
            for t in FrameTransforms.FromString(message.data).transforms:  # world → ... → flange, in order
                rotation = pin.Quaternion(t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z).matrix()
                pose = pose * pin.SE3(rotation, np.array([t.translation.x, t.translation.y, t.translation.z]))
            arm.update(log["q"][k])
            flange = arm.data.oMf[arm.model.getFrameId("flange")]
            np.testing.assert_allclose(pose.translation, flange.translation, atol=1e-12)
            np.testing.assert_allclose(pose.rotation, flange.rotation, atol=1e-12)


@pytest.mark.slow
def test_hil_export_writes_the_same_file_as_run_mcap(run_with_mcap, tmp_path):
    _, log_path, mcap_path = run_with_mcap
    out = tmp_path / "exported.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "hil.cli", "export", str(log_path), "--mcap", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert report["cycles"] == len(read_cycle_log(log_path))
    assert out.read_bytes() == mcap_path.read_bytes()


def export_synthetic(stem, records) -> tuple[list, list[dict]]:
    """Write records (joints a, b; 1 ms; start at 10**18 ns) as STEM.cyclelog, export STEM.mcap, and
    read back (log time, foxglove.Log) of /hil/log and the decoded /hil/drives messages."""
    from hil.mcap_export import export_mcap

    log_path, mcap_path = stem.with_suffix(".cyclelog"), stem.with_suffix(".mcap")
    write_cycle_log(log_path, records, {"joints": ["a", "b"], "period_s": 0.001, "start_unix_ns": 10**18})
    export_mcap(log_path, mcap_path)
    with open(mcap_path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        schema = next(s for s in reader.get_summary().schemas.values() if s.name == "foxglove.Log")
        Log = protobuf_class(schema)
        logs = [(m.log_time, Log.FromString(m.data)) for _, _, m in reader.iter_messages(topics=["/hil/log"])]
        drives = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/hil/drives"])]
    return logs, drives


def test_faults_and_state_changes_become_log_messages(tmp_path):
    """A synthetic log (no scenario, so no 3D): a drive faults with 0x8130 at cycle 5."""

    records = np.zeros(10, dtype=record_dtype(2))
    records["cycle"] = np.arange(10)
    records["t_s"] = np.arange(10) * 1e-3
    records["statusword"] = 0x0237  # Operation enabled
    records["statusword"][5:, 1] = 0x0218  # Fault
    records["error_code"][5:, 1] = 0x8130
    logs, _ = export_synthetic(tmp_path / "fault", records)
    texts = [entry.message for _, entry in logs]
    assert texts[0] == "cycle 0: drives a OPERATION_ENABLED, b OPERATION_ENABLED"
    assert any("b OPERATION_ENABLED -> FAULT" in t and "0x0218" in t for t in texts)
    assert any("b error code 0x8130" in t for t in texts)
    fault_times = [t for t, entry in logs if "FAULT" in entry.message and "->" in entry.message]
    assert fault_times == [10**18 + 5_000_000]
    assert all(entry.level == 4 for _, entry in logs if "0x8130" in entry.message)  # ERROR


def test_al_state_changes_become_log_messages(tmp_path):
    """A synthetic log: drive b leaves OP at cycle 4 (SAFE-OP + ERROR, 0x001B), reports another code
    at cycle 6 and is back in OP at cycle 8."""

    records = np.zeros(10, dtype=record_dtype(2))
    records["cycle"] = np.arange(10)
    records["t_s"] = np.arange(10) * 1e-3
    records["statusword"] = 0x0237  # Operation enabled
    records["al_state"] = 8
    records["al_state"][4:8, 1] = 0x14
    records["al_status_code"][4:6, 1] = 0x001B
    records["al_status_code"][6:8, 1] = 0x001A
    logs, drives = export_synthetic(tmp_path / "al", records)
    al_logs = [(t, entry) for t, entry in logs if " AL " in entry.message]
    assert [entry.message for _, entry in al_logs] == [
        "cycle 4: b AL OP -> SAFE-OP + ERROR (0x14), AL status code 0x001B: Sync manager watchdog",
        "cycle 6: b AL SAFE-OP + ERROR (0x14), AL status code 0x001A: Synchronization error",
        "cycle 8: b AL SAFE-OP + ERROR -> OP (0x08)",
    ]
    assert [entry.level for _, entry in al_logs] == [4, 4, 2]  # ERROR while the error bit is set
    assert [t for t, _ in al_logs] == [10**18 + k * 1_000_000 for k in (4, 6, 8)]
    assert drives[4]["al_state"] == ["OP", "SAFE-OP + ERROR"] and drives[4]["al_state_code"] == [8, 0x14]
    assert drives[4]["al_status_code"] == [0, 0x001B] and drives[9]["al_state"] == ["OP", "OP"]


def test_a_version_1_log_exports_with_the_al_state_unknown(tmp_path):
    from test_cyclelog import v1_dtype, write_v1_log

    from hil.mcap_export import export_mcap

    records = np.zeros(5, dtype=v1_dtype(2))
    records["cycle"] = np.arange(5)
    records["statusword"] = 0x0237
    write_v1_log(tmp_path / "v1.cyclelog", records, {"joints": ["a", "b"], "period_s": 0.001})
    export_mcap(tmp_path / "v1.cyclelog", tmp_path / "v1.mcap")
    with open(tmp_path / "v1.mcap", "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        drives = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/hil/drives"])]
        cycle = json.loads(next(reader.iter_messages(topics=["/hil/cycle"]))[2].data)
    assert len(drives) == 5 and all(d["al_state"] == ["UNKNOWN", "UNKNOWN"] for d in drives)
    assert "al_state" not in cycle  # /hil/cycle: the fields as logged
