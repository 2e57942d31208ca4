"""Write config/foxglove/hilctl-layout.json, the Foxglove / Lichtblick layout of a hilctl run
(live or from run.mcap). Each panel's settings come from foxglove-sdk's layout model (its
key names are the apps'); the file is the layout format both apps import (Layouts → Import):
``configById`` (panel id → settings) and ``layout`` (the split tree). Its panels:

- the tip against depth, the plan dashed (the paper's Fig 14), from /needle/path;
- F* and the force reference against the load cell (Fig 15);
- the needle's shape in 3D (/needle/shape, frame "needle");
- the loop's state and fault events (/hilctl/events).

    .venv/bin/python tools/foxglove_layout.py          # writes the file
    .venv/bin/python tools/foxglove_layout.py --check  # exit 1 if the file is not this
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from foxglove import layouts as L  # noqa: N812 (the SDK's own examples' name)

OUT = Path(__file__).resolve().parent.parent / "config" / "foxglove" / "hilctl-layout.json"
CYCLE = "/hilctl/cycle"
PATH = "/needle/path"


def _series(field: str, label: str, color: str, **more: Any) -> L.PlotSeries:
    """A series of /hilctl/cycle by receive time, said to be on: Lichtblick (a fork of
    Foxglove Studio 1.87) draws a series or an x axis only when its ``enabled`` is set, and
    takes its time from ``timestampMethod``; Foxglove assumes both."""
    return L.PlotSeries(
        value=f"{CYCLE}.{field}", label=label, color=color, enabled=True,
        timestamp_method="receiveTime", **more,
    )  # fmt: skip


def _depth_series(field: str, label: str, color: str, style: str = "solid") -> L.PlotSeries:
    """An array of the latest /needle/path message against its ``depth_mm``: the panel's
    x axis in Lichtblick, the series' own in Foxglove. (A series of /hilctl/cycle against
    its depth drew in Lichtblick 1.28 on the live view but not from a file: its
    CustomDatasetsBuilder drops a file's preloaded messages.) Lichtblick draws every line
    solid (it has no ``lineStyle``)."""
    return L.PlotSeries(
        value=f"{PATH}.{field}[:]", label=label, color=color, enabled=True,
        timestamp_method="receiveTime", x_value_path=f"{PATH}.depth_mm[:]", line_style=style,
    )  # fmt: skip


def panels() -> dict[str, Any]:
    """The five panels, by the id the layout gives them."""
    tip = L.PlotPanel(
        title="Tip deflection against depth (Fig 14)",
        config=L.PlotConfig(
            paths=[
                _depth_series("tip_estimate_mm", "tip, FBG estimate", "#1f77b4"),
                _depth_series("tip_true_mm", "tip, simulator's truth", "#2ca02c"),
                _depth_series("tip_planned_mm", "plan", "#7f7f7f", "dashed"),
            ],
            x_axis_val="currentCustom",
            x_axis_path=L.PlotXAxisPath(value=f"{PATH}.depth_mm[:]", enabled=True),
            x_axis_label="depth (mm)",
            y_axis_label="tip deflection (mm)",
            is_synced=False,  # its x is depth, not the time the other plot shares
            show_legend=True,
        ),
    )
    force = L.PlotPanel(
        title="Corrective force (Fig 15)",
        config=L.PlotConfig(
            paths=[
                _series("f_star_n", "F* (reverse model)", "#ff7f0e"),
                _series("force_reference_n", "reference", "#d62728"),
                _series("force_measured_n", "load cell", "#9467bd"),
            ],
            x_axis_val="timestamp",
            y_axis_label="force (N)",
            show_legend=True,
        ),
    )
    shape = L.ThreeDeePanel(
        title="Needle shape (mm)",
        config=L.ThreeDeeConfig(
            follow_tf="needle",
            # From above, the whole needle in view: guide (x = 0) to tip at full depth
            camera_state=L.ThreeDeeCameraState(
                distance=150.0,
                perspective=False,
                phi=0.0,
                theta_offset=0.0,
                target=(0.0, 0.0, 0.0),
                target_offset=(60.0, 0.0, 0.0),
                target_orientation=(0.0, 0.0, 0.0, 1.0),
                fovy=45.0,
                near=0.5,
                far=5000.0,
            ),
            topics={"/needle/shape": L.BaseRendererSceneUpdateTopicSettings(visible=True)},
        ),
    )
    events = L.StateTransitionsPanel(
        title="Loop state and faults",
        config=L.StateTransitionsConfig(
            paths=[
                L.StateTransitionsSeries(
                    value="/hilctl/events.event",
                    label="event",
                    enabled=True,
                    timestamp_method="receiveTime",
                )
            ],
            show_points=True,
        ),
    )
    reasons = L.RawMessagesPanel(
        title="Last event (stop reason, fault)",
        config=L.RawMessagesConfig(topic_path="/hilctl/events"),
    )
    return {
        "Plot!tip": tip,
        "Plot!force": force,
        "3D!shape": shape,
        "StateTransitions!events": events,
        "RawMessages!last": reasons,
    }


def layout_json() -> dict[str, Any]:
    """The importable layout: panel id → settings, and the split tree (tip and force on the
    left; shape, states and the last event on the right)."""
    config_by_id = {}
    for panel_id, panel in panels().items():
        settings = json.loads(panel.config.to_json())
        settings["foxglovePanelTitle"] = panel.title
        config_by_id[panel_id] = settings
    return {
        "configById": config_by_id,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "direction": "row",
            "splitPercentage": 60,
            "first": {"direction": "column", "first": "Plot!tip", "second": "Plot!force"},
            "second": {
                "direction": "column",
                "splitPercentage": 50,
                "first": "3D!shape",
                "second": {
                    "direction": "column",
                    "first": "StateTransitions!events",
                    "second": "RawMessages!last",
                },
            },
        },
    }


def text() -> str:
    return json.dumps(layout_json(), indent=1, sort_keys=True) + "\n"


def main() -> int:
    if "--check" in sys.argv[1:]:
        ok = OUT.exists() and OUT.read_text(encoding="utf-8") == text()
        print(f"{OUT}: {'up to date' if ok else 'differs from tools/foxglove_layout.py'}")
        return 0 if ok else 1
    OUT.write_text(text(), encoding="utf-8")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
