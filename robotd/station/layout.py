"""The Foxglove/Lichtblick layout that opens the whole station in one step.

Import it in Foxglove or Lichtblick ("Import layout from file"), then open the station's
``ws://`` address. A "fleet" tab shows the merged map in the common frame with every robot's
circle and scan, the status table and a STOP ALL button; one tab per robot shows its own map
(``<robot>/map``) with the 3D panel's publish tool set to click its centre
(``/<robot>/clicked_point``, "point") or a goal ("pose", ``/<robot>/goal``), a Teleop pad on
``/<robot>/cmd_vel`` at 10 Hz (the robot's deadman stops it 0.5 s after the last message:
the pad sends nothing once released), a goal (d, θ) and a stop button (Publish panels), and
the robot's status. The classic layout format (``configById`` + ``layout``), which both
apps import.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

TELEOP_V = 0.15
TELEOP_OMEGA = 0.6
TELEOP_RATE_HZ = 10.0
GRID = {
    "visible": True,
    "colorField": "shade",
    "colorMode": "gradient",
    "gradient": ["#000000ff", "#ffffffff"],
    "minValue": 0,
    "maxValue": 255,
}
COLORS = ["#1a99ffff", "#ff5933ff", "#33cc4dff", "#e6bf1aff", "#b34de6ff"]


def _scan(i: int) -> dict[str, Any]:
    return {"visible": True, "pointSize": 3, "colorMode": "flat", "flatColor": COLORS[i % 5]}


def _three_d(follow: str, topics: dict[str, Any], publish: dict[str, Any] | None) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "followTf": follow,
        "followMode": "follow-none",
        "cameraState": {
            "perspective": False,
            "distance": 14,
            "phi": 0,
            "thetaOffset": 90,
            "targetOffset": [0, 0, 0],
            "fovy": 45,
        },
        "topics": topics,
        "layers": {"grid": {"layerId": "foxglove.Grid", "visible": False}},
    }
    if publish is not None:
        cfg["publish"] = publish
    return cfg


def _publish(topic: str, datatype: str, value: str, text: str, color: str) -> dict[str, Any]:
    return {
        "topicName": topic,
        "datatype": datatype,
        "buttonText": text,
        "buttonColor": color,
        "advancedView": True,
        "value": value,
    }


def station_layout(robots: Sequence[str]) -> dict[str, Any]:
    """The layout for a fleet of ``robots`` (their names as in station.yaml)."""
    config: dict[str, Any] = {}
    fleet_topics: dict[str, Any] = {"/fleet/map": GRID, "/fleet/circles": {"visible": True}}
    for i, name in enumerate(robots):
        fleet_topics[f"/{name}/scan"] = _scan(i)
        fleet_topics[f"/{name}/pose"] = {"visible": True}
    config["3D!fleet"] = _three_d("fleet", fleet_topics, None)
    config["Table!fleet"] = {"topicPath": "/fleet/status.robots"}
    config["Publish!stopall"] = _publish(
        "/fleet/stop", "std_msgs/Empty", "{}", "STOP ALL", "#d32f2f"
    )
    tabs: list[dict[str, Any]] = [
        {
            "title": "fleet",
            "layout": {
                "first": "3D!fleet",
                "second": {
                    "first": "Table!fleet",
                    "second": "Publish!stopall",
                    "direction": "column",
                    "splitPercentage": 80,
                },
                "direction": "row",
                "splitPercentage": 65,
            },
        }
    ]
    for i, name in enumerate(robots):
        topics = {
            f"/{name}/map": GRID,
            f"/{name}/scan": _scan(i),
            f"/{name}/pose": {"visible": True},
            "/fleet/circles": {"visible": True},
        }
        publish = {
            "type": "point",
            "pointTopic": f"/{name}/clicked_point",
            "poseTopic": f"/{name}/goal",
            "poseEstimateTopic": f"/{name}/initialpose",
        }
        config[f"3D!{name}"] = _three_d(f"{name}/map", topics, publish)
        config[f"Teleop!{name}"] = {
            "topic": f"/{name}/cmd_vel",
            "publishRate": TELEOP_RATE_HZ,
            "upButton": {"field": "linear-x", "value": TELEOP_V},
            "downButton": {"field": "linear-x", "value": -TELEOP_V},
            "leftButton": {"field": "angular-z", "value": TELEOP_OMEGA},
            "rightButton": {"field": "angular-z", "value": -TELEOP_OMEGA},
        }
        config[f"Publish!goal-{name}"] = _publish(
            f"/{name}/goal", "robotd/Goal", '{"d": 1.5, "theta_deg": 90}', "goal", "#1976d2"
        )
        config[f"Publish!stop-{name}"] = _publish(
            f"/{name}/stop", "std_msgs/Empty", "{}", f"STOP {name}", "#d32f2f"
        )
        config[f"RawMessages!{name}"] = {"topicPath": f"/{name}/status", "expansion": "all"}
        tabs.append(
            {
                "title": name,
                "layout": {
                    "first": f"3D!{name}",
                    "second": {
                        "first": f"Teleop!{name}",
                        "second": {
                            "first": f"Publish!goal-{name}",
                            "second": {
                                "first": f"Publish!stop-{name}",
                                "second": f"RawMessages!{name}",
                                "direction": "column",
                                "splitPercentage": 20,
                            },
                            "direction": "column",
                            "splitPercentage": 35,
                        },
                        "direction": "column",
                        "splitPercentage": 35,
                    },
                    "direction": "row",
                    "splitPercentage": 65,
                },
            }
        )
    config["Tab!station"] = {"activeTabIdx": 0, "tabs": tabs}
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": "Tab!station",
    }


def layout_json(robots: Sequence[str]) -> str:
    return json.dumps(station_layout(robots), indent=2) + "\n"
