"""`ecot-agent arm | disarm | estop`: the operator's verbs, over the bus."""

from __future__ import annotations

import sys

from .common import CommandError, config_or_exit


def add_commands(sub) -> None:
    arm = sub.add_parser("arm", help="arm the executor (resets a latched e-stop); asks to confirm")
    arm.add_argument("--config", required=True)
    arm.add_argument("--yes", action="store_true", help="confirm without asking (scripts only)")
    arm.set_defaults(func=_arm)
    disarm = sub.add_parser("disarm", help="hold, then stop the arm's session")
    disarm.add_argument("--config", required=True)
    disarm.set_defaults(func=_disarm)
    estop = sub.add_parser("estop", help="latched software e-stop (the hardware e-stop comes first)")
    estop.add_argument("--config", required=True)
    estop.add_argument("--reason", default="operator")
    estop.set_defaults(func=_estop)


def _session(cfg):
    from ..bus.keys import Keys
    from ..bus.session import BusError, open_session
    try:
        return open_session(cfg.bus), Keys(cfg.robot, cfg.camera.name)
    except BusError as e:
        raise CommandError(str(e), code=1) from None


def _query(cfg, verb: str, body: dict) -> int:
    from ..bus.query import QueryError, query_json
    session, keys = _session(cfg)
    with session:
        try:
            reply = query_json(session, keys.executor_cmd(verb), body, timeout_s=15.0)
        except QueryError as e:
            raise CommandError(f"{verb}: no executor answered ({e}); is the agent running?",
                               code=1) from None
    if not reply.get("ok"):
        raise CommandError(f"{verb} refused: {reply.get('error')}", code=1)
    print(f"{verb}: ok (executor {reply.get('state')})")
    return 0


def _arm(args) -> int:
    cfg = config_or_exit(args.config)
    if not args.yes:
        if not sys.stdin.isatty():
            raise CommandError("arm: confirm at a terminal, or pass --yes")
        print(f"Arming robot {cfg.robot} ({cfg.mode}): the arm will move on the policy's actions.")
        print("Check the workspace is clear and the hardware e-stop is in reach.")
        if input("Type ARM to confirm: ").strip() != "ARM":
            raise CommandError("arm: not confirmed", code=1)
    return _query(cfg, "arm", {"confirmed": True, "source": "ecot-agent arm"})


def _disarm(args) -> int:
    return _query(config_or_exit(args.config), "disarm", {"reason": "ecot-agent disarm"})


def _estop(args) -> int:
    import time

    from ..bus.messages import EStop
    cfg = config_or_exit(args.config)
    session, keys = _session(cfg)
    with session:
        pub = session.declare_publisher(keys.estop)
        msg = EStop(t_wall_ns=time.time_ns(), source="ecot-agent estop", reason=args.reason)
        for _ in range(5):  # a few times: a put has no acknowledgement
            pub.put(msg.encode())
            time.sleep(0.02)
        time.sleep(0.2)
        pub.undeclare()
    print("e-stop sent; re-arm with `ecot-agent arm` once it is safe")
    return 0
