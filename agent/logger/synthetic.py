"""A synthetic control run for the logger's bench and tests: JPEG frames, actions with their
traces, 50 Hz commands and statuses, with consistent sequence numbers and timestamps."""

from __future__ import annotations

import io
import math
import time

import numpy as np

from ..bus import messages as m
from ..bus.keys import Keys

TAGS = ("TASK:", "PLAN:", "VISIBLE OBJECTS:", "SUBTASK REASONING:", "SUBTASK:",
        "MOVE REASONING:", "MOVE:", "GRIPPER POSITION:", "ACTION:")


def jpeg_frames(width: int = 640, height: int = 480, count: int = 8, quality: int = 90):
    """`count` distinct JPEG images of a moving gradient scene with noise (realistic sizes)."""
    from PIL import Image
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width]
    out = []
    for i in range(count):
        img = np.stack([(xx + 8 * i) % 256, (yy + 4 * i) % 256, (xx + yy) % 256], -1)
        img = (img + rng.integers(0, 24, img.shape)).clip(0, 255).astype(np.uint8)
        cx, cy = width // 2 + int(80 * math.cos(i)), height // 2 + int(60 * math.sin(i))
        img[cy - 30:cy + 30, cx - 30:cx + 30] = (220, 40, 40)
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=quality)
        out.append(buf.getvalue())
    return out


class SyntheticRun:
    """Builds the messages of one episode; `frame()`, `action()`, `command()`... return
    (key, message). Latencies: reasoning starts 5 ms after capture and takes `infer_ms`."""

    def __init__(self, keys: Keys, episode_id: str = "ep-000", mode: str = "fast",
                 infer_ms: float = 40.0, width: int = 640, height: int = 480):
        self.keys, self.episode_id, self.mode, self.infer_ms = keys, episode_id, mode, infer_ms
        self.width, self.height = width, height
        self.jpegs = jpeg_frames(width, height)
        self.frame_seq = self.action_seq = self.cmd_seq = 0
        self.last_frame: m.Frame | None = None
        self.last_action: m.Action | None = None

    def episode(self, event: str, mcap: str = "", success: bool = False, index: int = 0):
        meta = {"mcap": mcap, "model": "twin", "model_hash": "sha256:synthetic",
                "mode": self.mode} if event == "start" else {"reason": "synthetic"}
        return self.keys.episode, m.EpisodeEvent(
            episode_id=self.episode_id, index=index, event=event, task="pick_place_cube",
            instruction="put the red cube in the bowl", t_wall_ns=time.time_ns(),
            success=success, duration_s=1.0 if event == "end" else 0.0, meta=meta)

    def camera_info(self):
        return self.keys.camera("info"), m.CameraInfo(
            camera="front", width=self.width, height=self.height, fx=600.0, fy=600.0,
            cx=self.width / 2, cy=self.height / 2, distortion=(0.0,) * 5, t_wall_ns=time.time_ns())

    def frame(self):
        self.frame_seq += 1
        mono, wall = m.now_ns()
        self.last_frame = m.Frame(seq=self.frame_seq, camera="front", t_capture_mono_ns=mono,
                                  t_capture_wall_ns=wall, width=self.width, height=self.height,
                                  encoding="jpeg",
                                  data=self.jpegs[self.frame_seq % len(self.jpegs)])
        return self.keys.camera("color"), self.last_frame

    def action_and_trace(self):
        """The action for the newest frame, with its trace: captured 5 ms before reasoning
    started, ready `infer_ms` later, now."""
        f = self.last_frame or self.frame()[1]
        self.action_seq += 1
        ready, wall = m.now_ns()  # as if inference just finished on a frame 5 ms older
        start = ready - int(self.infer_ms * 1e6)
        capture = start - 5_000_000
        k = self.action_seq
        delta = (0.01 * math.sin(k / 5), 0.01 * math.cos(k / 5), -0.002, 0.0, 0.0, 0.01, 1.0)
        action = m.Action(seq=k, episode_id=self.episode_id, frame_seq=f.seq, delta=delta,
                          t_capture_mono_ns=capture,
                          t_capture_wall_ns=wall - (ready - capture), t_start_mono_ns=start,
                          t_ready_mono_ns=ready, t_ready_wall_ns=wall, ttl_s=0.5,
                          source="synthetic", infer_ms=self.infer_ms)
        steps = tuple({"tag": tag, "text": f"{tag.lower()} step {k // 5 if i < 4 else k}",
                       "tokens_generated": 12, "tokens_processed": 300 + 12 * i,
                       "ms": self.infer_ms / len(TAGS), "cache_hit_tokens": 280}
                      for i, tag in enumerate(TAGS))
        trace = m.Trace(seq=k, episode_id=self.episode_id, frame_seq=f.seq, action_seq=k,
                        mode=self.mode, text=" ".join(f"{s['tag']} {s['text']}" for s in steps),
                        steps=steps, t_start_mono_ns=start, t_ready_mono_ns=ready,
                        t_ready_wall_ns=wall)
        self.last_action = action
        return (self.keys.action, action), (self.keys.trace, trace)

    def command(self, clamp: bool = False):
        self.cmd_seq += 1
        a = self.last_action
        mono, wall = m.now_ns()
        pose = (0.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0)
        req = a.delta if a else ()
        sent = tuple(min(x, 0.005) for x in req) if clamp else req
        clamps = ({"check": "max_step", "reason": "delta above 5 mm", "requested": list(req),
                   "sent": list(sent)},) if clamp and a else ()
        return self.keys.command, m.Command(
            seq=self.cmd_seq, episode_id=self.episode_id, action_seq=a.seq if a else -1,
            kind="move" if a else "hold", requested=req, sent_delta=sent,
            goal=tuple(p + (sent[i] if i < 3 and sent else 0.0) for i, p in enumerate(pose)),
            measured=pose, gripper_open=True, clamps=clamps, action_age_ms=12.0,
            t_capture_mono_ns=a.t_capture_mono_ns if a else mono, t_sent_mono_ns=mono,
            t_sent_wall_ns=wall)

    def status(self):
        mono, wall = m.now_ns()
        return self.keys.executor_status, m.ExecutorStatus(
            t_mono_ns=mono, t_wall_ns=wall, state="moving", armed=True, reason="",
            episode_id=self.episode_id, last_action_seq=self.action_seq, ticks=self.cmd_seq,
            overruns=0, stale_drops=0, malformed=0, ee_pose=(0.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0),
            ee_speed_mps=0.02, gripper_width_m=0.08)

    def safety(self, kind: str = "clamp"):
        mono, wall = m.now_ns()
        return self.keys.safety_event, m.SafetyEvent(
            t_mono_ns=mono, t_wall_ns=wall, kind=kind, detail="synthetic", source="executor",
            requested=(0.02,), sent=(0.005,))
