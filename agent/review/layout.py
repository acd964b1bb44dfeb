"""The Foxglove layout for a robot's recordings and live view (built with foxglove-sdk's typed
`foxglove.layouts`): camera, reasoning trace, actions, latency spans, commands, safety.

    python -m agent.review.layout [ROBOT] [CAMERA] > configs/foxglove/ecot-<ROBOT>.json
"""

from __future__ import annotations

import json
import sys


def build(robot: str = "panda1", camera: str = "front") -> str:
    import foxglove.layouts as fl
    r = f"/ecot/{robot}"

    def plot(title, series):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime")
            for v, label in series]))

    def raw(title, topic):
        return fl.RawMessagesPanel(title=title, config=fl.RawMessagesConfig(
            topic_path=topic, expansion="all"))

    def col(*items):
        return fl.SplitContainer(direction="column",
                                 items=[fl.SplitItem(proportion=p, content=c) for p, c in items])

    camera_panel = fl.ImagePanel(title="camera", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic=f"{r}/camera/{camera}/color",
                                      calibration_topic=f"{r}/camera/{camera}/info")))
    latency = plot("latency per stage (ms)", [
        (f"{r}/latency.capture_to_start_ms", "capture → reasoning start"),
        (f"{r}/latency.start_to_ready_ms", "reasoning"),
        (f"{r}/latency.ready_to_sent_ms", "action ready → command sent"),
        (f"{r}/latency.capture_to_sent_ms", "capture → command sent")])
    actions = plot("action delta (m, gripper)", [
        (f"{r}/policy/action.delta[0]", "dx"), (f"{r}/policy/action.delta[1]", "dy"),
        (f"{r}/policy/action.delta[2]", "dz"), (f"{r}/policy/action.delta[6]", "gripper")])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=col((3, camera_panel),
                                               (2, raw("reasoning trace", f"{r}/policy/trace")))),
        fl.SplitItem(proportion=2, content=col(
            (2, latency), (2, actions),
            (1, raw("command (requested, sent, clamps)", f"{r}/executor/command")),
            (1, raw("safety events", f"{r}/safety/event")))),
    ]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"


def topics(layout_json: str) -> set[str]:
    """The topics a layout reads (for checks that they are the ones the logger writes)."""
    found = set()

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("imageTopic", "calibrationTopic", "topicPath", "value") and \
                        isinstance(v, str):
                    found.add(v.split(".", 1)[0])
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(json.loads(layout_json))
    return found


if __name__ == "__main__":
    sys.stdout.write(build(*sys.argv[1:3]))
