"""The key space, in one place. Every key of the agent is built here.

    ecot/<robot>/camera/<name>/{color,depth,info}
    ecot/<robot>/policy/{instruction,action,trace}
    ecot/<robot>/executor/{command,status}
    ecot/<robot>/safety/{event,estop}
    ecot/<robot>/supervisor/episode          episode start/end events
    ecot/<robot>/health/<worker>             liveliness tokens
    ecot/<robot>/twin/{state,reset}          twin only: privileged state, reset queryable
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Keys:
    robot: str
    camera_name: str = "front"

    @property
    def root(self) -> str:
        return f"ecot/{self.robot}"

    def camera(self, stream: str, name: str | None = None) -> str:
        assert stream in ("color", "depth", "info"), stream
        return f"{self.root}/camera/{name or self.camera_name}/{stream}"

    @property
    def instruction(self) -> str:
        return f"{self.root}/policy/instruction"

    @property
    def action(self) -> str:
        return f"{self.root}/policy/action"

    @property
    def trace(self) -> str:
        return f"{self.root}/policy/trace"

    @property
    def command(self) -> str:
        return f"{self.root}/executor/command"

    @property
    def executor_status(self) -> str:
        return f"{self.root}/executor/status"

    def executor_cmd(self, verb: str) -> str:
        return f"{self.root}/executor/cmd/{verb}"

    @property
    def safety_event(self) -> str:
        return f"{self.root}/safety/event"

    @property
    def estop(self) -> str:
        return f"{self.root}/safety/estop"

    @property
    def episode(self) -> str:
        return f"{self.root}/supervisor/episode"

    def health(self, worker: str) -> str:
        return f"{self.root}/health/{worker}"

    @property
    def health_all(self) -> str:
        return f"{self.root}/health/*"

    @property
    def twin_state(self) -> str:
        return f"{self.root}/twin/state"

    @property
    def twin_reset(self) -> str:
        return f"{self.root}/twin/reset"

    @property
    def all(self) -> str:
        return f"{self.root}/**"

    def worker_of(self, health_key: str) -> str:
        return health_key.rsplit("/", 1)[-1]
