"""The Foxglove layout shipped as ``configs/foxglove/spray-hil.json``, built with the SDK's types.

One layout for the live stream (:mod:`spray_hil.runtime.foxglove`, ``--foxglove``) and
for a recorded MCAP: both carry the same topics and schemas
(:mod:`spray_hil.runtime.recorder_proc`). Panels:

* 3D, top-down on ``odom``: estimated pose (green arrow), reference pose (red arrow),
  the ``odom`` -> ``base_link`` transform, and both paths as lines. The paths are two
  user scripts in the layout that accumulate ``/pose`` and ``/reference_pose`` into a
  ``foxglove.PosesInFrame`` (no extra topic in the record; a seek backwards restarts them);
* an x-y plot of the estimated and the reference path from ``/state``;
* plots of the tracking errors, the wheel voltages, the motor currents;
* a fault log: state transitions of the fault text, the safe state and both drive
  states, and the latest ``/faults`` message.

``python -m spray_hil.runtime.foxglove_layout`` prints it; a test keeps the shipped
file equal to :func:`layout_json` and checks every message path against the schemas.
"""

from __future__ import annotations

import json
import sys
from typing import Any, Final

SCRIPT_PREFIX: Final = "/foxglove_script"

_PATH_SCRIPT: Final = """\
// Accumulates {source} into one foxglove.PosesInFrame, drawn as a line by the 3D panel.
import {{ Input }} from "./types.ts";
import {{ Pose, PosesInFrame }} from "@foxglove/schemas";

export const inputs = ["{source}"];
export const output = "{output}";

const MAX_POSES = 20000;
let poses: Pose[] = [];
let lastNs = -1;

export default function script(event: Input<"{source}">): PosesInFrame {{
  const msg = event.message;
  const ns = msg.timestamp.sec * 1e9 + msg.timestamp.nsec;
  if (ns < lastNs) {{
    poses = [];  // the playhead went back: draw the path again from there
  }}
  lastNs = ns;
  poses.push(msg.pose);
  if (poses.length > MAX_POSES) {{
    poses.shift();
  }}
  return {{ timestamp: msg.timestamp, frame_id: msg.frame_id, poses }};
}}
"""

ROBOT_PATH: Final = f"{SCRIPT_PREFIX}/robot_path"
REFERENCE_PATH: Final = f"{SCRIPT_PREFIX}/reference_path"
GREEN, RED, BLUE, ORANGE = "#3cb371ff", "#e5484dff", "#3e63ddff", "#f76b15ff"


def build_layout() -> Any:
    """The layout as a ``foxglove.layouts.Layout`` (needs the ``foxglove`` extra)."""
    import foxglove.layouts as fl

    def plot(title: str, series: list[tuple[str, str]], y_label: str) -> Any:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime") for v, label in series],
            show_legend=True, legend_display="floating", y_axis_label=y_label, is_synced=True))

    three_d = fl.ThreeDeePanel(title="pose and paths (odom, top-down)", config=fl.ThreeDeeConfig(
        follow_tf="odom", fixed_frame="odom", follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=6.0, target_offset=(1.0, 1.0, 0.0)),
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=True)},
        topics={
            "/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color=GREEN,
                                                      arrow_scale=(0.3, 0.05, 0.05)),
            "/reference_pose": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color=RED,
                                                                arrow_scale=(0.3, 0.05, 0.05)),
            ROBOT_PATH: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.02,
                                                          gradient=(GREEN, GREEN)),
            REFERENCE_PATH: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.02,
                                                              gradient=(RED, RED)),
        }))
    xy = fl.PlotPanel(title="path x-y [m]", config=fl.PlotConfig(
        x_axis_val="custom", axis_scales_mode="lockedScales", show_legend=True, legend_display="floating",
        x_axis_label="x [m]", y_axis_label="y [m]",
        paths=[fl.PlotSeries(value="/state.y_m", x_value_path="/state.x_m", label="estimated", color=GREEN),
               fl.PlotSeries(value="/state.ref_y_m", x_value_path="/state.ref_x_m", label="reference",
                             color=RED)]))
    errors = plot("tracking errors", [
        ("/state.err_x_m", "e_x [m]"), ("/state.err_y_m", "e_y [m]"), ("/state.err_theta_rad", "e_θ [rad]"),
        ("/state.position_error_m", "|e| [m]"), ("/state.left.error_rad", "left motor e [rad]"),
        ("/state.right.error_rad", "right motor e [rad]")], "error")
    voltages = plot("wheel voltages", [("/state.left.voltage_v", "left [V]"),
                                       ("/state.right.voltage_v", "right [V]")], "V")
    currents = plot("motor currents", [("/state.left.current_a", "left [A]"),
                                       ("/state.right.current_a", "right [A]")], "A")
    transitions = fl.StateTransitionsPanel(title="fault log", config=fl.StateTransitionsConfig(
        is_synced=True, show_legend=True, legend_display="left",
        paths=[fl.StateTransitionsSeries(value=v, label=label, timestamp_method="receiveTime") for v, label in (
            ("/state.fault", "fault"), ("/state.safe_state", "safe state"),
            ("/state.left.drive_state", "left drive"), ("/state.right.drive_state", "right drive"))]))
    last_fault = fl.RawMessagesPanel(title="latest fault", config=fl.RawMessagesConfig(
        topic_path="/faults", expansion="all"))

    def column(*items: tuple[float, Any]) -> Any:
        return fl.SplitContainer(direction="column",
                                 items=[fl.SplitItem(proportion=p, content=c) for p, c in items])

    content = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=column((2, three_d), (1, xy))),
        fl.SplitItem(proportion=2, content=column((1, errors), (1, voltages), (1, currents),
                                                  (1, transitions), (0.6, last_fault))),
    ])
    scripts = {
        "robot_path": fl.UserScript(name="robot path",
                                    source_code=_PATH_SCRIPT.format(source="/pose", output=ROBOT_PATH)),
        "reference_path": fl.UserScript(name="reference path", source_code=_PATH_SCRIPT.format(
            source="/reference_pose", output=REFERENCE_PATH)),
    }
    return fl.Layout(content=content, user_scripts=scripts)


def layout_json() -> str:
    """The shipped file's text: the layout as indented JSON with a final newline."""
    return json.dumps(json.loads(build_layout().to_json()), indent=2, ensure_ascii=False) + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_json())
