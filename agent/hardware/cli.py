"""`ecot-agent devices | preflight | install-service | certs | router`: the hardware path's
commands. Registered by `agent.cli.COMMAND_MODULES` through `add_commands(subparsers)`."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ..commands.common import CommandError, config_or_exit


def add_commands(sub) -> None:
    p = sub.add_parser("devices", help="list the RealSense cameras visible (name, serial, firmware, USB)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_devices)

    p = sub.add_parser("preflight", help="check arm, lease, robot mode, camera rate, model, GPU, "
                       "disk; exit non-zero if any item fails")
    p.add_argument("--config", required=True)
    p.add_argument("--skip", default="", help="comma-separated groups to leave out: "
                   "arm,camera,model,gpu,disk (e.g. model,gpu when the reasoner is remote)")
    p.add_argument("--camera-window", type=float, default=2.0, metavar="S",
                   help="seconds to measure the camera's rate (default 2)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_preflight)

    p = sub.add_parser("install-service", help="write the systemd units (Type=notify, watchdog)")
    p.add_argument("--config", default="configs/real.yaml", help="the run config the unit runs")
    p.add_argument("--user", action="store_true", help="a user unit (~/.config/systemd/user)")
    p.add_argument("--dest", default="", help="write the units here instead")
    p.add_argument("--run-as", default="", help="system unit: the account (default: you, or SUDO_USER)")
    p.add_argument("--router", default="", metavar="ZENOH_JSON5",
                   help="also write ecot-zenoh-router.service for this router config")
    p.set_defaults(func=_install_service)

    p = sub.add_parser("certs", help="generate a CA and the robot-pc, gpu-host, operator "
                       "certificates (mutual TLS) and the Zenoh configs that use them")
    p.add_argument("--out", required=True, help="directory for the certificates")
    p.add_argument("--router-host", action="append", default=[], metavar="HOST",
                   help="a name or address clients dial for the router (repeat); "
                   "default localhost and 127.0.0.1")
    p.add_argument("--days", type=int, default=365)
    p.add_argument("--force", action="store_true", help="replace an existing CA and certificates")
    p.add_argument("--robot", default="*", help="the robot namespace the ACL allows (default *)")
    p.add_argument("--router-address", default="", metavar="ENDPOINT",
                   help="what the clients dial (default tls/<first --router-host>:7449)")
    p.set_defaults(func=_certs)

    p = sub.add_parser("router", help="run a Zenoh router (mTLS + access control) until SIGTERM")
    p.add_argument("--zenoh-config", required=True, help="the router's JSON5 (configs/zenoh/)")
    p.set_defaults(func=_router)


def _devices(args) -> int:
    from drivers.errors import SdkMissingError
    from drivers.realsense_sdk import list_devices

    try:
        devices = list_devices()
    except SdkMissingError as e:
        raise CommandError(str(e), code=1) from None
    if args.json:
        print(json.dumps([d.__dict__ for d in devices], indent=2))
    elif not devices:
        print("no RealSense camera visible: check the USB 3 cable and port, the udev rules "
              "(99-realsense-libusb.rules) and `lsusb | grep 8086`", file=sys.stderr)
    else:
        rows = [("NAME", "SERIAL", "FIRMWARE", "USB", "PORT")] + [
            (d.name, d.serial, d.firmware, d.usb_type or "?", d.physical_port) for d in devices]
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        for r in rows:
            print("  ".join(c.ljust(w) for c, w in zip(r[:4], widths)))
        for d in devices:
            if d.usb_type and not d.usb_type.startswith("3"):
                print(f"warning: {d.serial} is on USB {d.usb_type}: 640x480 color + depth at 30 fps "
                      "needs USB 3", file=sys.stderr)
    return 0 if devices else 1


def _preflight(args) -> int:
    from .preflight import CHECK_GROUPS, all_passed, format_results, run_preflight

    cfg = config_or_exit(args.config)
    skip = [s.strip() for s in args.skip.split(",") if s.strip()]
    bad = [s for s in skip if s not in CHECK_GROUPS]
    if bad:
        raise CommandError(f"--skip {','.join(bad)}: not a check group; use {','.join(CHECK_GROUPS)}")
    results = run_preflight(cfg, skip=skip, camera_window_s=args.camera_window)
    if args.json:
        print(json.dumps([{**r.__dict__, "status": r.status} for r in results], indent=2))
    else:
        print(format_results(results))
    return 0 if all_passed(results) else 1


def _install_service(args) -> int:
    from .systemd import SYSTEM_DIR, UnitParams, install_units, next_steps, render_units, user_dir

    config_or_exit(args.config)  # never install a unit around a config that does not load
    if args.router and not Path(args.router).is_file():
        raise CommandError(f"--router {args.router}: no such file")
    dest = Path(args.dest) if args.dest else (user_dir() if args.user else SYSTEM_DIR)
    if not args.dest and not args.user and os.geteuid() != 0:
        raise CommandError(f"writing {SYSTEM_DIR} needs root: run it with sudo, or pass --user "
                           "or --dest DIR")
    run_as = args.run_as or os.environ.get("SUDO_USER", "")
    params = UnitParams(config=str(Path(args.config).resolve()), user=run_as,
                        zenoh_config=str(Path(args.router).resolve()) if args.router else "")
    try:
        units = render_units(params, user=args.user)
    except (FileNotFoundError, ValueError) as e:
        raise CommandError(str(e), code=1) from None
    for path in install_units(units, dest):
        print(f"wrote {path}")
    print("next:\n" + next_steps(args.user, units))
    return 0


def _certs(args) -> int:
    from .certs import generate
    from .zenoh_acl import CellLayout, write_all

    out = Path(args.out).resolve()
    hosts = args.router_host or ["localhost", "127.0.0.1"]
    if args.days < 1:
        raise CommandError("--days must be at least 1")
    try:
        issued = generate(out, router_hosts=hosts, days=args.days, force=args.force)
    except (FileExistsError, RuntimeError) as e:
        raise CommandError(str(e), code=1) from None
    address = args.router_address or f"tls/{hosts[0]}:7449"
    layout = CellLayout(certs_dir=str(out), robot=args.robot, router_address=address)
    configs = write_all(layout, out / "zenoh")
    print(f"wrote {out}/ca.pem and ca.key (keep ca.key offline)")
    for i in issued:
        print(f"wrote {i.cert} and {i.key.name} (CN {i.name})")
    for path in configs:
        print(f"wrote {path}")
    return 0


def _router(args) -> int:
    import signal
    import threading

    import zenoh

    path = Path(args.zenoh_config)
    if not path.is_file():
        raise CommandError(f"--zenoh-config {path}: no such file")
    try:
        conf = zenoh.Config.from_file(str(path))
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        raise CommandError(f"cannot start the router with {path}: {e}", code=1) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with session:
        print(f"router {session.info.zid()} up with {path}; SIGTERM stops it", flush=True)
        stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m agent.hardware.cli COMMAND ...`: these commands without the full CLI."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m agent.hardware.cli")
    add_commands(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
