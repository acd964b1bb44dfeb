"""The task registry: `TASKS` (task id -> `Task`), explicit. It holds the two legacy tasks
(`pick_place_cube`, `pick_place_green`: the original layout, no jitter) and every suite task as
`<suite>/<task>` (`suites.SUITES`). The definitions are in `layout`."""

from __future__ import annotations

from .layout import NO_JITTER, Episode, SceneSpec, Stage, Task
from .suites import SUITES

__all__ = ["TASKS", "Episode", "Stage", "Task", "get_task"]


def _legacy(name: str, instruction: str, body: str) -> Task:
    return Task(name, instruction, (Stage(body, "in", "bowl"),),
                SceneSpec(("bowl", "red_cube", "green_cube", "blue_cube"), jitter=NO_JITTER),
                legacy=True, description=f"{instruction} (legacy layout, no jitter)")


LEGACY_TASKS: dict[str, Task] = {
    "pick_place_cube": _legacy("pick_place_cube", "put the red cube in the bowl", "red_cube"),
    "pick_place_green": _legacy("pick_place_green", "put the green cube in the bowl", "green_cube"),
}


def _all_tasks() -> dict[str, Task]:
    tasks = dict(LEGACY_TASKS)
    for suite in SUITES.values():
        for task in suite.tasks:
            tasks[task.name] = task
    return tasks


TASKS: dict[str, Task] = _all_tasks()


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise KeyError(f"unknown twin task {name!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[name]
