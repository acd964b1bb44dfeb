"""`ecot-agent twin ...`: the MuJoCo twin on its own (serve), and its tasks."""

from __future__ import annotations

from .common import CommandError


def add_commands(sub) -> None:
    p = sub.add_parser("twin", help="the MuJoCo twin: serve it alone, list its tasks")
    tsub = p.add_subparsers(dest="twin_command", metavar="ACTION", required=True)
    serve = tsub.add_parser("serve", help="serve the twin as franka-node does, and its camera")
    serve.add_argument("--config", required=True)
    serve.set_defaults(func=_serve)
    tasks = tsub.add_parser("tasks", help="list the twin's tasks")
    tasks.set_defaults(func=_tasks)


def _twin_module(name: str):
    import importlib
    try:
        return importlib.import_module(f"sim_twin.{name}")
    except ModuleNotFoundError as e:
        if e.name in ("mujoco", "gymnasium_robotics"):
            raise CommandError(f"the twin needs {e.name}: pip install 'fast-ecot-agent[sim]'") from None
        raise


def _serve(args) -> int:
    return _twin_module("serve").main(["--config", args.config])


def _tasks(args) -> int:
    tasks = _twin_module("tasks")
    for name, task in tasks.TASKS.items():
        print(f"{name}: {getattr(task, 'description', '')}")
    return 0
