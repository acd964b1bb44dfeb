"""The Zenoh configs of a multi-host cell: "reasoning worker on a GPU host, executor on the robot
PC", with mutual TLS and access control at the robot PC's router.

    robot PC: router (`ecot-agent router`), TLS listener for remote hosts (mTLS: no
              certificate, no link) and a loopback TCP listener for the local workers
    GPU host: the reasoning worker, a client with the `gpu-host` certificate
    operator: `ecot-agent arm|disarm|estop` from another machine, with `operator`

Access control at the router, default deny, by certificate common name:
    gpu-host  may publish ecot/<robot>/policy/{action,trace}, declare its health token, and
              read the camera, instructions, episodes and the executor's status
    operator  may put/query ecot/<robot>/executor/cmd/** and put ecot/<robot>/safety/estop,
              and read everything under ecot/<robot>/**
    local     (the loopback TCP listener) everything under ecot/** and franka/**
    nobody remote reaches franka/** (an explicit deny: deny wins over any allow)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


@dataclass(frozen=True)
class CellLayout:
    certs_dir: str = "/etc/ecot/certs"
    robot: str = "*"  # ecot/<robot>/...; "*" lets one router serve several robots
    router_tls: str = "tls/0.0.0.0:7449"  # where remote hosts reach the router
    router_local: str = "tcp/127.0.0.1:7450"  # where the robot PC's workers reach it
    router_address: str = "tls/robot-pc.local:7449"  # what the GPU host and the operator dial


def _rule(rule_id, permission, messages, keys, flows=("ingress", "egress")):
    return {"id": rule_id, "permission": permission, "flows": list(flows),
            "messages": list(messages), "key_exprs": list(keys)}


def access_control(robot: str = "*") -> dict:
    k = f"ecot/{robot}"
    reads_for_reasoner = [f"{k}/camera/**", f"{k}/policy/instruction", f"{k}/supervisor/episode",
                          f"{k}/executor/status"]
    commands = [f"{k}/executor/cmd/**", f"{k}/safety/estop"]
    rules = [
        _rule("local-all", "allow", ALL_MESSAGES, ["ecot/**", "franka/**"]),
        _rule("reasoner-publish", "allow", ["put", "liveliness_token"],
              [f"{k}/policy/action", f"{k}/policy/trace", f"{k}/health/policy"], ["ingress"]),
        # Reading is declaring a subscriber (ingress) and being sent the data (egress) only:
        # a reader's own puts on those keys are denied (no fake frames, no fake commands).
        _rule("reasoner-subscribe", "allow", ["declare_subscriber"], reads_for_reasoner,
              ["ingress"]),
        _rule("reasoner-receive", "allow", ["put"], reads_for_reasoner, ["egress"]),
        _rule("operator-command", "allow", ["put", "query"], commands, ["ingress"]),
        _rule("operator-replies", "allow", ["reply"], [f"{k}/executor/cmd/**"], ["egress"]),
        _rule("operator-subscribe", "allow", ["declare_subscriber",
                                              "declare_liveliness_subscriber", "liveliness_query"],
              [f"{k}/**"], ["ingress"]),
        _rule("operator-receive", "allow", ["put", "liveliness_token", "reply"], [f"{k}/**"],
              ["egress"]),
        _rule("remote-no-franka", "deny", ALL_MESSAGES, ["franka/**"]),
    ]
    subjects = [{"id": "local", "link_protocols": ["tcp"]},
                {"id": "gpu-host", "cert_common_names": ["gpu-host"]},
                {"id": "operator", "cert_common_names": ["operator"]}]
    policies = [
        {"id": "local", "rules": ["local-all"], "subjects": ["local"]},
        {"id": "reasoner", "rules": ["reasoner-publish", "reasoner-subscribe", "reasoner-receive",
                                     "remote-no-franka"], "subjects": ["gpu-host"]},
        {"id": "operator", "rules": ["operator-command", "operator-replies", "operator-subscribe",
                                     "operator-receive", "remote-no-franka"],
         "subjects": ["operator"]},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_config(layout: CellLayout) -> dict:
    c = layout.certs_dir
    return {
        "mode": "router",
        "listen": {"endpoints": [layout.router_tls, layout.router_local]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": {
            "tx": {"lease": 1000},
            "tls": {"root_ca_certificate": f"{c}/ca.pem",
                    "listen_private_key": f"{c}/robot-pc.key",
                    "listen_certificate": f"{c}/robot-pc.pem",
                    "enable_mtls": True, "close_link_on_expiration": True}}},
        "access_control": access_control(layout.robot),
    }


def client_config(layout: CellLayout, identity: str) -> dict:
    c = layout.certs_dir
    return {
        "mode": "client",
        "connect": {"endpoints": [layout.router_address]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {
            "tx": {"lease": 1000},
            "tls": {"root_ca_certificate": f"{c}/ca.pem",
                    "connect_private_key": f"{c}/{identity}.key",
                    "connect_certificate": f"{c}/{identity}.pem",
                    "enable_mtls": True, "verify_name_on_connect": True}}},
    }


_HEADER = {
    "robot-pc-router.json5": "The robot PC's Zenoh router: mTLS for remote hosts, access control.\n"
                             "Run it with `ecot-agent router --zenoh-config THIS_FILE`.",
    "gpu-host.json5": "The GPU host's reasoning worker: a client with the gpu-host certificate.\n"
                      "Use it as bus.zenoh_config there, with bus.mode client.",
    "operator.json5": "The operator's machine: `ecot-agent arm|disarm|estop` with the operator\n"
                      "certificate. Use it as bus.zenoh_config there, with bus.mode client.",
}


def render_all(layout: CellLayout) -> dict[str, str]:
    """{file name: JSON5 text} for the router and the two remote identities."""
    configs = {"robot-pc-router.json5": router_config(layout),
               "gpu-host.json5": client_config(layout, "gpu-host"),
               "operator.json5": client_config(layout, "operator")}
    out = {}
    for name, body in configs.items():
        header = "".join(f"// {line}\n" for line in _HEADER[name].splitlines())
        header += "// Generated by `ecot-agent certs --zenoh` (agent/hardware/zenoh_acl.py).\n"
        out[name] = header + json.dumps(body, indent=2) + "\n"
    return out


def write_all(layout: CellLayout, dest: Path) -> list[Path]:
    dest.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in render_all(layout).items():
        (dest / name).write_text(text)
        paths.append(dest / name)
    return paths
