"""JSON request/reply over Zenoh queryables (the executor's and the twin's verbs)."""

from __future__ import annotations

import json
import time

import zenoh


class QueryError(RuntimeError):
    """No reply, an error reply, or a reply that is not JSON."""


def query_json(session: zenoh.Session, key: str, body: dict, timeout_s: float = 5.0) -> dict:
    """The first reply to `body` on `key`, decoded; `QueryError` if none comes in time."""
    replies = session.get(key, payload=json.dumps(body), timeout=timeout_s)
    deadline = time.monotonic() + timeout_s + 1.0
    while time.monotonic() < deadline:
        try:
            reply = replies.try_recv()
        except zenoh.ZError:
            break  # the query is over without a reply
        if reply is None:
            time.sleep(0.005)
            continue
        if reply.ok is None:
            raise QueryError(f"{key}: {reply.err.payload.to_string()}")
        try:
            answer = json.loads(reply.ok.payload.to_bytes())
        except ValueError as e:
            raise QueryError(f"{key}: reply is not JSON: {e}") from None
        if not isinstance(answer, dict):
            raise QueryError(f"{key}: reply is not a JSON object")
        return answer
    raise QueryError(f"{key}: no reply within {timeout_s} s")
