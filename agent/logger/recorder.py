"""The episode recorder: runs on the writer thread, turns queued samples into MCAP files.

    idle ──start──▶ recording ──end──▶ draining (drain_s) ──▶ idle (outcome written, closed)

One file per episode at the path the start event names (`meta["mcap"]`), or
`<dir>/<episode_id>.mcap`; parts `<stem>.part002.mcap`… when a part reaches `rotate_bytes` or
`rotate_s`. Outside an episode nothing is written (counted). Each file carries the config, the
git revision, the episode, its outcome and the logger's own counts (drops included) as
metadata; `/<root>/logger/stats` has the counts once a second, for files that never close.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Callable

from ..bus import messages as m
from . import budget
from .armstate import arm_state_record
from .convert import Converter, Record, named_json_schema
from .queue import Item
from .settings import LoggerSettings
from .sink import McapFile
from .stats import Counters
from .topics import Router, topic_of

log = logging.getLogger("ecot.logger")

STATS_SCHEMA = named_json_schema("ecot.LoggerStats", {})
_RESUME_TYPES = (m.Action, m.Trace, m.Command)


class Episode:
    def __init__(self, event: m.EpisodeEvent, path: Path):
        self.event = event
        self.id = event.episode_id
        self.base_path = path
        self.part = 1
        self.file: McapFile | None = None
        self.drain_until: float | None = None
        self.outcome: dict = {}
        self.drops_at_open: dict[str, int] = {}
        self.counters = Counters()

    def part_path(self) -> Path:
        p = self.base_path
        return p if self.part == 1 else p.with_name(f"{p.stem}.part{self.part:03d}{p.suffix}")


class Recorder:
    def __init__(self, settings: LoggerSettings, root_key: str, run_meta: dict,
                 drops: Callable[[], dict[str, int]] = dict, depth=lambda: (0, 0),
                 live=None, clock=time.monotonic):
        self.s = settings
        self.root_key = root_key.rstrip("/")
        self.router = Router(self.root_key)
        self.converter = Converter(topic_of(self.root_key))
        self.run_meta = run_meta  # config_json, git_revision, robot, mode, policy_*
        self.drops, self.depth, self.live, self.clock = drops, depth, live, clock
        self.episode: Episode | None = None
        self.total = Counters()
        self.latched: dict[str, Record] = {}
        self.ended: set[str] = set()
        self.files_closed: list[str] = []
        self._last_flush = self._last_stats = self._last_budget = clock()
        self._last_warn = 0.0

    # -- per sample ----------------------------------------------------------------------

    def handle(self, item: Item) -> None:
        route = self.router.route(item.key)
        if route is None:
            self.total.unrouted += 1
            return
        try:
            if route.cls is None:
                self._write_all([arm_state_record(item.key, item.payload, item.log_ns)], item)
                return
            msg = m.decode(item.payload, route.cls)
        except (m.MessageError, ValueError) as e:
            n = self.total.bad(item.key)
            if self.episode is not None:
                self.episode.counters.bad(item.key)
            self._warn(f"dropped a malformed message on {item.key} ({n} so far): {e}")
            return
        if isinstance(msg, m.EpisodeEvent):
            self._on_episode(msg)
        elif self.episode is None and isinstance(msg, _RESUME_TYPES):
            self._maybe_resume(msg)
        records = self.converter.convert(topic_of(item.key), msg, item.log_ns)
        if route.latched:
            self.latched[records[0].topic] = records[0]
        self._write_all(records, item)

    def _write_all(self, records: list[Record], item: Item) -> None:
        if self.live is not None:
            for rec in records:
                self.live.write(rec)
        if self.episode is None or self.episode.file is None:
            self.total.outside_episode += 1
            return
        for rec in records:
            self._write(rec, item.recv_mono_ns)

    def _write(self, rec: Record, recv_mono_ns: int) -> None:
        ep = self.episode
        ep.file.write(rec)
        ms = (time.monotonic_ns() - recv_mono_ns) * 1e-6
        ep.counters.wrote(rec.topic, ms)
        self.total.wrote(rec.topic, ms)

    # -- episodes ------------------------------------------------------------------------

    def _on_episode(self, ev: m.EpisodeEvent) -> None:
        if ev.event == "start":
            if self.episode is not None:
                if self.episode.id == ev.episode_id:
                    return  # a repeated start
                self._finish("superseded: a new episode started before this one ended")
            self._open(ev)
        elif ev.event == "end":
            ep = self.episode
            if ep is None:
                self._warn(f"end of episode {ev.episode_id} with none recording")
                return
            if ep.id != ev.episode_id:
                self._warn(f"end of episode {ev.episode_id} while recording {ep.id}; ending it")
            ep.outcome = {"event": "end", "success": ev.success, "duration_s": ev.duration_s,
                          "steps": ev.steps, "episode_id": ev.episode_id,
                          "end_reason": str(ev.meta.get("end_reason", "")),
                          "meta": json.dumps(ev.meta, default=str)}
            ep.drain_until = self.clock() + self.s.drain_s
            self.ended.add(ev.episode_id)

    def _maybe_resume(self, msg) -> None:
        """The logger restarted mid-episode: record the rest into `<id>-resumed.mcap`."""
        eid = getattr(msg, "episode_id", "")
        if not eid or eid in self.ended:
            return
        ev = m.EpisodeEvent(episode_id=eid, index=-1, event="start", task="", instruction="",
                            t_wall_ns=time.time_ns(), meta={"resumed": True})
        log.warning("logger: messages of episode %s with no start seen (restarted?): "
                    "recording the rest", eid)
        self._open(ev, path=Path(self.s.dir) / f"{eid}-resumed.mcap")

    def _open(self, ev: m.EpisodeEvent, path: Path | None = None) -> None:
        if path is None:
            named = ev.meta.get("mcap") if isinstance(ev.meta, dict) else None
            path = Path(named) if named else Path(self.s.dir) / f"{ev.episode_id}.mcap"
        self.episode = Episode(ev, _free_path(path))
        self._open_part()

    def _open_part(self) -> None:
        ep = self.episode
        path = _free_path(ep.part_path())
        deleted = budget.enforce([self.s.dir, path.parent], self.s.disk_budget_bytes)
        ep.file = McapFile(path, self.s.compression, self.s.chunk_bytes)
        ep.drops_at_open = self.drops()
        log.info("logger: recording episode %s to %s", ep.id, path)
        ev, meta = ep.event, ep.event.meta if isinstance(ep.event.meta, dict) else {}
        ep.file.metadata("episode", {
            "episode_id": ep.id, "index": ev.index, "task": ev.task,
            "instruction": ev.instruction, "part": ep.part, "start_wall_ns": ev.t_wall_ns,
            "robot": self.run_meta.get("robot", ""), "mode": self.run_meta.get("mode", ""),
            "policy_kind": self.run_meta.get("policy_kind", ""),
            "policy_mode": meta.get("mode", self.run_meta.get("policy_mode", "")),
            "model": meta.get("model", self.run_meta.get("model", "")),
            "model_hash": meta.get("model_hash", ""),
            "meta": json.dumps(meta, default=str)})
        ep.file.metadata("config", {"json": self.run_meta.get("config_json", "{}")})
        ep.file.metadata("git", {"revision": self.run_meta.get("git_revision", "unknown")})
        if deleted:
            self._record_budget(deleted)
        for rec in self.latched.values():
            self._write(rec, time.monotonic_ns())

    def _record_budget(self, deleted) -> None:
        self.episode.file.metadata("disk_budget", {
            "budget_bytes": self.s.disk_budget_bytes,
            "deleted": json.dumps([d.path for d in deleted]),
            "freed_bytes": sum(d.bytes for d in deleted)})

    def _close_part(self, outcome: dict) -> None:
        ep, f = self.episode, self.episode.file
        now = self.drops()
        drops = {k: v - ep.drops_at_open.get(k, 0) for k, v in now.items()
                 if v - ep.drops_at_open.get(k, 0) > 0}
        f.flush()  # the messages first: a file that has its outcome has all its messages
        f.metadata("outcome", outcome)
        c = ep.counters
        f.metadata("logger", {
            "drops": json.dumps(drops), "dropped_total": sum(drops.values()),
            "written": json.dumps(c.written), "malformed": json.dumps(c.malformed),
            "outside_episode_total": self.total.outside_episode,
            **{k: f"{v:.3f}" for k, v in c.latency().items()}})
        f.close()
        self.files_closed.append(str(f.path))
        log.info("logger: closed %s (%d messages, %d dropped)", f.path, f.messages,
                 sum(drops.values()))
        ep.file = None

    def _finish(self, reason: str = "") -> None:
        ep = self.episode
        outcome = dict(ep.outcome) if ep.outcome else {"event": "none", "success": False}
        if reason:
            outcome["reason"] = reason
        self._close_part(outcome)
        self.episode = None

    # -- the clock -----------------------------------------------------------------------

    def tick(self) -> None:
        now = self.clock()
        ep = self.episode
        if ep is not None and ep.drain_until is not None and now >= ep.drain_until:
            self._finish()
            ep = None
        if ep is not None and now - self._last_stats >= 1.0:
            self._last_stats = now
            self._write_stats()
        if ep is not None and now - self._last_flush >= self.s.flush_s:
            self._last_flush = now
            ep.file.flush()
        if ep is not None and (ep.file.size_bytes >= self.s.rotate_bytes
                               or now - ep.file.opened_mono >= self.s.rotate_s):
            self._rotate()
        if ep is not None and now - self._last_budget >= 10.0:
            self._last_budget = now
            deleted = budget.enforce([self.s.dir, ep.file.path.parent],
                                     self.s.disk_budget_bytes, keep=[ep.file.path])
            if deleted:
                self._record_budget(deleted)

    def _rotate(self) -> None:
        ep = self.episode
        old = ep.file.path
        ep.part += 1
        self._close_part({"event": "rotated", "next_part": ep.part,
                          "next": str(ep.part_path())})
        self._open_part()
        ep.file.metadata("rotation", {"part": ep.part, "previous": str(old)})

    def _write_stats(self) -> None:
        frames, others = self.depth()
        ep = self.episode
        drops = {k: v - ep.drops_at_open.get(k, 0) for k, v in self.drops().items()
                 if v - ep.drops_at_open.get(k, 0) > 0}
        c = ep.counters
        body = {"queue_frames": frames, "queue_messages": others, "drops": drops,
                "dropped_total": sum(drops.values()), "written": sum(c.written.values()),
                "malformed_total": sum(c.malformed.values()),
                "outside_episode_total": self.total.outside_episode, **c.latency()}
        data = json.dumps(body, separators=(",", ":")).encode()
        now_ns = time.time_ns()
        rec = Record(f"/{self.root_key}/logger/stats", STATS_SCHEMA, data, now_ns, now_ns)
        self._write(rec, time.monotonic_ns())

    def close(self, reason: str = "logger stopped") -> None:
        """Closes the open episode (its outcome says why) so the file is complete."""
        if self.episode is not None:
            if self.episode.drain_until is None:
                self.episode.outcome = {"event": "interrupted", "success": False}
            self._finish(reason if self.episode.drain_until is None else "")

    def _warn(self, text: str) -> None:
        now = self.clock()
        if now - self._last_warn > 1.0:
            self._last_warn = now
            log.warning("logger: %s", text)


def _free_path(path: Path) -> Path:
    """`path`, or `<stem>-2.mcap`… if it exists (a recording is never overwritten)."""
    path = Path(path)
    if not path.exists():
        return path
    for i in range(2, 10_000):
        candidate = path.with_name(f"{path.stem}-{i}{path.suffix}")
        if not candidate.exists():
            return candidate
    raise FileExistsError(path)
