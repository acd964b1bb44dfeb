"""`review --video OUT.mp4`: the camera frames with the current trace, action and safety state
beside them (opencv)."""

from __future__ import annotations

import textwrap

from .protowire import compressed_image
from .reader import messages

PANEL_W = 560
FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX
WHITE, GREY, RED, GREEN, YELLOW = (255, 255, 255), (170, 170, 170), (60, 60, 235), \
    (90, 200, 90), (60, 210, 235)


class Overlay:
    """The latest trace, action, command, status and safety event, as of a frame."""

    def __init__(self):
        self.trace = self.action = self.command = self.status = self.safety = None
        self.safety_ns = 0
        self.estop = None
        self.episode = ""

    def update(self, topic: str, msg) -> None:
        obj = msg.json()
        if topic.endswith("/policy/trace"):
            self.trace = obj
        elif topic.endswith("/policy/action"):
            self.action = obj
        elif topic.endswith("/executor/command"):
            self.command = obj
        elif topic.endswith("/executor/status"):
            self.status = obj
        elif topic.endswith("/safety/event"):
            self.safety, self.safety_ns = obj, msg.log_ns
        elif topic.endswith("/safety/estop"):
            self.estop = obj
        elif topic.endswith("/supervisor/episode"):
            self.episode = f"{obj.get('episode_id', '')} {obj.get('event', '')}"


def _text(img, s, xy, color=WHITE, scale=0.5, thick=1, outline=True):
    import cv2
    if outline:  # legible on any image
        cv2.putText(img, s, xy, FONT, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, s, xy, FONT, scale, color, thick, cv2.LINE_AA)


def _panel(o: Overlay, height: int, now_ns: int):
    import numpy as np
    p = np.full((height, PANEL_W, 3), 28, np.uint8)
    y = 26

    def line(s, color=WHITE, scale=0.5, gap=20):
        nonlocal y
        if y < height - 6:
            _text(p, s, (12, y), color, scale, outline=False)
        y += gap

    line(f"episode {o.episode}", GREY, 0.45)
    if o.status:
        st = o.status.get("state", "?")
        line(f"executor: {st}{' (' + o.status['reason'] + ')' if o.status.get('reason') else ''}",
             GREEN if st == "moving" else YELLOW, 0.55, 24)
    if o.estop:
        line(f"E-STOP: {o.estop.get('reason', '')}", RED, 0.6, 26)
    if o.safety and now_ns - o.safety_ns < 1_500_000_000:
        line(f"safety: {o.safety.get('kind')} - {o.safety.get('detail', '')}"[:64], RED, 0.5, 24)
    else:
        line("safety: ok", GREEN, 0.5, 24)
    if o.action:
        d = o.action.get("delta") or []
        line(f"action #{o.action.get('seq')} (frame {o.action.get('frame_seq')}, "
             f"{o.action.get('infer_ms', 0):.0f} ms)", WHITE, 0.5)
        if len(d) == 7:
            line("dxyz mm " + " ".join(f"{1000 * v:+6.1f}" for v in d[:3]), GREY, 0.45, 18)
            line("drot mrad " + " ".join(f"{1000 * v:+6.1f}" for v in d[3:6])
                 + f"  grip {d[6]:.2f}", GREY, 0.45, 22)
    if o.command and o.command.get("clamps"):
        line("clamped: " + ", ".join(c.get("check", "?") for c in o.command["clamps"])[:60],
             YELLOW, 0.45, 22)
    if o.trace:
        line(f"trace #{o.trace.get('seq')} mode {o.trace.get('mode')}", WHITE, 0.5, 22)
        for s in o.trace.get("steps") or []:
            wrapped = textwrap.wrap(f"{s.get('tag', '')} {s.get('text', '')}", 70) or [""]
            for i, chunk in enumerate(wrapped[:3]):
                line(("  " if i else "") + chunk, YELLOW if i == 0 else WHITE, 0.42, 17)
            y += 3
    return p


def render(paths, out: str, fps: float | None = None) -> int:
    """Writes the video; returns the number of frames."""
    import cv2
    import numpy as np
    writer, frames, overlay = None, 0, Overlay()
    stamps = []
    for path in paths:
        for msg in messages(path):
            if msg.encoding == "json":
                overlay.update(msg.topic, msg)
                continue
            if msg.schema != "foxglove.CompressedImage" or not msg.topic.endswith("/color"):
                continue
            data, _ = compressed_image(msg.data)
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                continue
            stamps.append(msg.publish_ns)
            h = max(img.shape[0], 480)
            canvas = np.zeros((h, img.shape[1] + PANEL_W, 3), np.uint8)
            canvas[:img.shape[0], :img.shape[1]] = img
            canvas[:, img.shape[1]:] = _panel(overlay, h, msg.log_ns)
            recent = overlay.safety and msg.log_ns - overlay.safety_ns < 1_500_000_000
            if recent or overlay.estop:
                cv2.rectangle(canvas, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), RED, 6)
            t_s = (msg.publish_ns - stamps[0]) * 1e-9
            _text(canvas, f"{msg.topic.rsplit('/', 2)[-2]}  t={t_s:7.2f}s",
                  (10, img.shape[0] - 12), WHITE, 0.55)
            if writer is None:
                rate = fps or 15.0
                writer = cv2.VideoWriter(out, cv2.VideoWriter_fourcc(*"mp4v"), rate,
                                         (canvas.shape[1], canvas.shape[0]))
                if not writer.isOpened():
                    raise RuntimeError(f"opencv cannot write {out} (mp4v)")
            writer.write(canvas)
            frames += 1
    if writer is not None:
        writer.release()
    return frames
