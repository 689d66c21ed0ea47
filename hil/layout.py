"""The Foxglove layout shipped as configs/foxglove_layout.json, built with the SDK's layout types.

``python -m hil.layout OUT.json`` writes it; a test keeps the shipped file equal to this output.
Topics and fields are those of hil/telemetry.py, for the live feed and MCAP files alike.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "configs" / "foxglove_layout.json"


def _per_joint(path: str, label: str):
    import foxglove.layouts as fl

    return fl.PlotSeries(value=path, label=label, array_expansion="byIndex", timestamp_method="receiveTime")


def build_layout():
    import foxglove.layouts as fl

    arm = fl.ThreeDeePanel(
        title="arm (measured joints)",
        config=fl.ThreeDeeConfig(
            follow_tf="world",
            topics={
                "/hil/arm": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/tf": fl.BaseRendererBaseSettings(visible=True),
            },
            layers={
                "urdf": fl.BaseRendererUrdfLayerSettings(
                    instance_id="urdf",
                    label="URDF (/robot_description)",
                    source_type="topic",
                    topic="/robot_description",
                    show_axis=True,
                    axis_scale=0.3,
                ),
                "grid": fl.BaseRendererGridLayerSettings(instance_id="grid", label="grid"),
            },
        ),
    )
    tracking = fl.PlotPanel(
        title="tracking error q_d − q, deg",
        config=fl.PlotConfig(paths=[_per_joint("/hil/joints.error_deg", "joint")], show_legend=True),
    )
    positions = fl.PlotPanel(
        title="q and q_d, rad",
        config=fl.PlotConfig(
            paths=[_per_joint("/hil/joints.q_rad", "q"), _per_joint("/hil/joints.q_ref_rad", "q_d")],
            show_legend=True,
        ),
    )
    torque = fl.PlotPanel(
        title="torque: commanded and actual, ‰ of rated",
        config=fl.PlotConfig(
            paths=[
                _per_joint("/hil/torque.commanded_permille", "commanded"),
                _per_joint("/hil/torque.actual_permille", "actual"),
            ],
            show_legend=True,
        ),
    )
    disturbance = fl.PlotPanel(
        title="disturbance estimate d̂, N·m",
        config=fl.PlotConfig(paths=[_per_joint("/hil/disturbance.d_hat_nm", "d̂")], show_legend=True),
    )
    timing = fl.PlotPanel(
        title="timing, µs (max over each window; running p99)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/hil/timing.window_lateness_max_us", label="lateness max"),
                fl.PlotSeries(value="/hil/timing.window_cycle_max_us", label="cycle time max"),
                fl.PlotSeries(value="/hil/timing.lateness_p99_us", label="lateness p99"),
                fl.PlotSeries(value="/hil/timing.cycle_p99_us", label="cycle time p99"),
            ],
            show_legend=True,
        ),
    )
    histogram = fl.PlotPanel(
        title="timing histogram since the start (cycles per 25 µs bin)",
        config=fl.PlotConfig(
            x_axis_val="currentCustom",
            x_axis_path=fl.PlotXAxisPath(value="/hil/timing_histogram.bin_us[:]"),
            x_axis_label="µs",
            paths=[
                fl.PlotSeries(value="/hil/timing_histogram.lateness_counts[:]", label="lateness"),
                fl.PlotSeries(value="/hil/timing_histogram.cycle_counts[:]", label="cycle time"),
            ],
            show_legend=True,
        ),
    )
    overruns = fl.PlotPanel(
        title="overruns and skipped ticks since the start",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/hil/timing.overruns", label="overruns", line_interpolation="step"),
                fl.PlotSeries(value="/hil/timing.skipped", label="skipped ticks", line_interpolation="step"),
            ],
            show_legend=True,
        ),
    )
    states = fl.StateTransitionsPanel(
        title="drive CiA-402 states",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value="/hil/drives.state", label="drive", array_expansion="byIndex")
            ]
        ),
    )
    al_states = fl.StateTransitionsPanel(
        title="drive EtherCAT AL states",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(
                    value="/hil/drives.al_state", label="drive", array_expansion="byIndex"
                )
            ]
        ),
    )
    drives = fl.RawMessagesPanel(
        title="drives: statusword, error code, AL status",
        config=fl.RawMessagesConfig(topic_path="/hil/drives"),
    )
    log = fl.LogPanel(title="faults and state changes", config=fl.LogConfig(topic_to_render="/hil/log"))

    def split(direction, *items):
        return fl.SplitContainer(
            direction=direction, items=[fl.SplitItem(proportion=p, content=c) for p, c in items]
        )

    return fl.Layout(
        content=split(
            "row",
            (1.2, split("column", (2, arm), (1, log))),
            (
                1.5,
                fl.TabContainer(
                    tabs=[
                        fl.TabItem(
                            title="tracking",
                            content=split(
                                "column", (1, tracking), (1, positions), (1, torque), (1, disturbance)
                            ),
                        ),
                        fl.TabItem(
                            title="timing",
                            content=split("column", (1, timing), (1, histogram), (1, overruns)),
                        ),
                        fl.TabItem(
                            title="drives", content=split("column", (1, states), (1, al_states), (1, drives))
                        ),
                    ]
                ),
            ),
        )
    )


def layout_json() -> str:
    """The layout as the shipped file holds it (indented, one trailing newline)."""
    return json.dumps(json.loads(build_layout().to_json()), indent=1, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else SHIPPED
    out.write_text(layout_json(), encoding="utf-8")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
