"""Scenario files: the shipped default, variants laid over it, and clear errors."""

from pathlib import Path

import pytest

from hil.config import DEFAULT_CONFIG, ConfigError, load_scenario


def test_variant_overrides_only_its_tables():
    base = load_scenario()
    variant = load_scenario(DEFAULT_CONFIG.parent / "damped_baselines.toml")
    assert variant.controller_gains("idc_ndo")["kd"][0] == 83.0
    assert variant.controller_gains("idc_ndo")["kp"] == base.controller_gains("idc_ndo")["kp"]
    assert variant.controller_gains("ppc_stdo") == base.controller_gains("ppc_stdo")
    assert variant.emulator_path == base.emulator_path
    assert variant.resolve("arm6/identified.json") == base.resolve("arm6/identified.json")


def test_unknown_section_is_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(f'base = "{DEFAULT_CONFIG}"\n[controlers.idc]\nkp = 1.0\n')
    with pytest.raises(ConfigError, match="controlers"):
        load_scenario(path)


def test_missing_urdf_is_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[robot]\nurdf = "nowhere.urdf"\nemulator = "nowhere.toml"\n')
    with pytest.raises(ConfigError, match="robot.urdf = 'nowhere.urdf'"):
        load_scenario(path)


def test_a_variant_of_a_variant_resolves_paths_where_the_root_scenario_is(tmp_path):
    """tests/data/realtime_gentle.toml is a variant of configs/default.toml; a variant of it (in
    another folder) still finds arm6/arm6.urdf beside default.toml."""
    repo = Path(__file__).resolve().parent.parent
    variant = tmp_path / "v.toml"
    variant.write_text(f'base = "{repo / "tests" / "data" / "realtime_gentle.toml"}"\n')
    scenario = load_scenario(variant)
    assert scenario.urdf_path == (repo / "configs" / "arm6" / "arm6.urdf").resolve()
    assert (
        scenario.resolve("arm6/identified.json") == (repo / "configs" / "arm6" / "identified.json").resolve()
    )
    assert scenario.raw["controllers"]["idc"]["kd"] == [40.0] * 6


@pytest.mark.parametrize(
    "faults, named",
    [
        ("resettable_codes = [0x4310, -1]", r"faults.resettable_codes\[1\] = -1"),
        ("resettable_codes = [0x4310, 'x']", r"faults.resettable_codes\[1\] = 'x'"),
        ("max_start_offset_deg = 0.0", "max_start_offset_deg"),
    ],
)
def test_fault_policy_errors_name_the_key_and_the_value(tmp_path, faults, named):
    path = tmp_path / "bad.toml"
    path.write_text(f'base = "{DEFAULT_CONFIG}"\n[faults]\n{faults}\n')
    with pytest.raises(ConfigError, match=named):
        load_scenario(path)


def _with_transport(tmp_path, lines: str):
    path = tmp_path / "answer.toml"
    path.write_text(f'base = "{DEFAULT_CONFIG}"\n[transport]\n{lines}\n')
    return load_scenario(path).cycle


def test_lockstep_answer_before_step_pairs_the_observer_one_cycle_later(tmp_path):
    """[transport].lockstep_answer: before_step answers with the inputs of the period before the
    outputs act, one cycle more (as EtherCAT, as a pipelined real-time cycle); real time unchanged."""
    default = load_scenario().cycle
    assert not default.answers_before_step() and default.observer_delay_cycles("lockstep") == 2
    before = _with_transport(tmp_path, 'lockstep_answer = "before_step"')
    assert before.answers_before_step() and before.observer_delay_cycles("lockstep") == 3
    assert not before.answers_before_step("realtime") and before.observer_delay_cycles("realtime") == 3
    after = _with_transport(tmp_path, 'lockstep_answer = "after_step"')
    assert after.observer_delay_cycles("lockstep") == 2
    with pytest.raises(ConfigError, match="transport.lockstep_answer = 'after_step': EtherCAT slaves answer"):
        after.observer_delay_cycles("lockstep", transport="ethercat")


@pytest.mark.parametrize(
    "lines, named",
    [
        (
            'lockstep_answer = "before"',
            r"transport.lockstep_answer = 'before'; expected one of \('after_step'",
        ),
        ("lockstep_answer = 1", "transport.lockstep_answer = 1; expected one of"),
        ('kind = "ethercat"\nlockstep_answer = "after_step"', "EtherCAT slaves answer before_step"),
    ],
)
def test_a_bad_lockstep_answer_is_named(tmp_path, lines, named):
    with pytest.raises(ConfigError, match=named):
        _with_transport(tmp_path, lines)
