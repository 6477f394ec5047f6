"""Write ``docs/foxglove-layout.json``, the Foxglove layout for a session's recording.

The layout (Foxglove's layout file format: ``configById`` of the panels and the
``layout`` tree that places them; import it with *Layout → Import from file*):

- a cyclogram, knee against hip angle of the trained leg, with the reference path
  (``reference_*`` is the point of the path closest to the pose, so it traces the path);
- the angles against their reference over time, hip and knee;
- the assistance torques of the four joints;
- the stiffness: commanded for each sample, applied for each completed trial;
- the cost of each trial (Eq. 1, and its three terms);
- the optimiser's mean (hip, knee) and step size σ after each generation;
- the engine's events as they were journaled.

The trained leg is taken to be the left; each panel has the right leg's series too,
disabled (enable them for a participant trained on the right).

    python bench/docs_foxglove_layout.py
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

OUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
S = "/joint_samples"
COLOURS = {"left_hip": "#1f77b4", "left_knee": "#ff7f0e", "right_hip": "#2ca02c",
           "right_knee": "#d62728"}


def series(value: str, label: str, *, enabled: bool = True, color: str | None = None,
           x: str | None = None, line: bool = True) -> dict[str, Any]:
    """One series of a Plot panel (``x``: its x-axis message path, for XY plots)."""
    out: dict[str, Any] = {"value": value, "enabled": enabled, "label": label,
                           "timestampMethod": "receiveTime", "showLine": line}
    if color:
        out["color"] = color
    if x:
        out["xValuePath"] = x
    return out


def plot(title: str, paths: list[dict[str, Any]], y_label: str, **extra: Any
         ) -> dict[str, Any]:
    """A Plot panel's config: a time series unless ``extra`` says otherwise."""
    return {"foxglovePanelTitle": title, "paths": paths, "showLegend": True,
            "legendDisplay": "floating", "showXAxisLabels": True, "showYAxisLabels": True,
            "isSynced": True, "xAxisVal": "timestamp", "yAxisLabel": y_label, **extra}


def cyclogram(leg: str, enabled: bool) -> list[dict[str, Any]]:
    """Knee against hip of ``leg``: the actual pose and the reference path."""
    return [series(f"{S}.angle_{leg}_knee", f"{leg}: actual", enabled=enabled,
                   x=f"{S}.angle_{leg}_hip", line=False, color=COLOURS[f"{leg}_hip"]),
            series(f"{S}.reference_{leg}_knee", f"{leg}: reference path", enabled=enabled,
                   x=f"{S}.reference_{leg}_hip", line=False, color="#7f7f7f")]


def layout() -> dict[str, Any]:
    """The layout as a JSON-able dict."""
    config = {
        "Plot!cyclogram": plot(
            "Cyclogram: knee vs hip angle [rad], with the reference path",
            [*cyclogram("left", True), *cyclogram("right", False)], "knee angle [rad]",
            xAxisVal="custom", xAxisPath={"value": f"{S}.angle_left_hip", "enabled": True},
            xAxisLabel="hip angle [rad]", axisScalesMode="lockedScales", isSynced=False),
        "Plot!angles": plot("Joint angles and their reference [rad]", [
            series(f"{S}.angle_left_hip", "left hip", color=COLOURS["left_hip"]),
            series(f"{S}.reference_left_hip", "left hip reference", color="#aec7e8"),
            series(f"{S}.angle_left_knee", "left knee", color=COLOURS["left_knee"]),
            series(f"{S}.reference_left_knee", "left knee reference", color="#ffbb78"),
            series(f"{S}.angle_right_hip", "right hip", enabled=False),
            series(f"{S}.reference_right_hip", "right hip reference", enabled=False),
            series(f"{S}.angle_right_knee", "right knee", enabled=False),
            series(f"{S}.reference_right_knee", "right knee reference", enabled=False),
        ], "angle [rad]"),
        "Plot!torques": plot("Assistance torques [Nm]", [
            series(f"{S}.torque_{j}", j.replace("_", " "), color=c)
            for j, c in COLOURS.items()], "torque [Nm]"),
        "Plot!stiffness": plot("Stiffness [Nm/rad]: commanded per sample, applied per trial", [
            series(f"{S}.stiffness_left_hip", "left hip (commanded)",
                   color=COLOURS["left_hip"]),
            series(f"{S}.stiffness_left_knee", "left knee (commanded)",
                   color=COLOURS["left_knee"]),
            series(f"{S}.stiffness_right_hip", "right hip (commanded)", enabled=False),
            series(f"{S}.stiffness_right_knee", "right knee (commanded)", enabled=False),
            series("/costs.trained_stiffness[0]", "trained hip (applied)", line=False),
            series("/costs.trained_stiffness[1]", "trained knee (applied)", line=False),
        ], "stiffness [Nm/rad]"),
        "Plot!cost": plot("Cost of each trial (Eq. 1)", [
            series("/costs.cost.total", "total", color="#000000"),
            series("/costs.cost.effort", "effort"),
            series("/costs.cost.tracking", "tracking"),
            series("/costs.cost.stiffness", "stiffness"),
        ], "cost"),
        "Plot!optimizer": plot("Optimiser after each generation: mean and σ [Nm/rad]", [
            series("/optimizer.mean[0]", "mean hip"),
            series("/optimizer.mean[1]", "mean knee"),
            series("/optimizer.sigma", "σ"),
        ], "stiffness [Nm/rad]"),
        "RawMessages!events": {"foxglovePanelTitle": "Events", "topicPath": "/events",
                               "diffEnabled": False,
                               "diffMethod": "custom", "diffTopicPath": "",
                               "showFullMessageForDiff": False, "expansion": "all"},
    }
    tree = {
        "direction": "row", "splitPercentage": 40,
        "first": {"direction": "column", "splitPercentage": 60,
                  "first": "Plot!cyclogram", "second": "RawMessages!events"},
        "second": {
            "direction": "column", "splitPercentage": 60,
            "first": {"direction": "column", "splitPercentage": 50,
                      "first": "Plot!angles",
                      "second": {"direction": "row", "first": "Plot!torques",
                                 "second": "Plot!stiffness"}},
            "second": {"direction": "row", "first": "Plot!cost",
                       "second": "Plot!optimizer"}},
    }
    return {"configById": config, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}, "layout": tree}


def main() -> None:
    """Write the layout file."""
    OUT.write_text(json.dumps(layout(), indent=2, ensure_ascii=False) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
