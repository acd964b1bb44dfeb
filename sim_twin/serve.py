"""`python -m sim_twin.serve --config FILE`: the twin as one process.

It serves franka-node's protocol on `arm.endpoint` (its own Zenoh session, as the real node on
the RT PC), renders the camera and publishes the twin's privileged keys on the agent bus
(`bus.anchor`), then declares `ecot/<robot>/health/twin`. SIGTERM or SIGINT stops it; both
sessions are closed on every path. Exit codes: 0 clean stop, 2 bad config, 3 bus, 4 arm
endpoint (port in use), 5 the Panda model is missing.
"""

from __future__ import annotations

import argparse
import ctypes.util
import logging
import os
import sys
import threading

log = logging.getLogger("sim_twin.serve")


def choose_gl() -> str:
    """MUJOCO_GL as set, else egl, else osmesa when only that is installed. Before mujoco."""
    if "MUJOCO_GL" not in os.environ:
        has_egl = ctypes.util.find_library("EGL") is not None
        has_osmesa = ctypes.util.find_library("OSMesa") is not None
        os.environ["MUJOCO_GL"] = "osmesa" if (has_osmesa and not has_egl) else "egl"
    return os.environ["MUJOCO_GL"]


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m sim_twin.serve", description=__doc__.split(
        "\n")[0])
    parser.add_argument("--config", required=True, help="the run's YAML config")
    parser.add_argument("--no-camera", action="store_true", help="do not render (tests)")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    choose_gl()
    from agent.worker import install_stop_signals, setup_logging
    setup_logging("twin")
    from agent.config import ConfigError, load_config
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        log.error("twin: bad config: %s", e)
        return 2
    from .assets import TwinAssetError
    try:
        from .tasks import get_task
        from .scene import build_model
        task = get_task(cfg.twin.task)
        model = build_model(cfg.twin.physics_hz, cfg.camera.width, cfg.camera.height)
    except TwinAssetError as e:
        log.error("twin: %s", e)
        return 5
    except KeyError as e:
        log.error("twin: twin.task: %s", e.args[0])
        return 2
    stopping = threading.Event()
    install_stop_signals(stopping)
    return serve(cfg, model, task, stopping, camera=not args.no_camera)


def serve(cfg, model, task, stopping: threading.Event, camera: bool = True) -> int:
    from agent.bus.keys import Keys
    from agent.bus.session import Bus, BusError, open_session
    from .node import NodeError, NodeServer, open_node_session
    try:
        franka_session = open_node_session(cfg.arm.endpoint)
    except NodeError as e:
        log.error("twin: %s", e)
        return 4
    with franka_session:
        try:
            bus_session = open_session(cfg.bus)
        except BusError as e:
            log.error("twin: %s", e)
            return 3
        with bus_session:
            run_twin(cfg, model, task, stopping, franka_session, Bus(bus_session),
                     Keys(cfg.robot, cfg.camera.name), camera)
    log.info("twin: stopped")
    return 0


def run_twin(cfg, model, task, stopping, franka_session, bus, keys, camera: bool) -> None:
    from .camera import CameraRenderer, frame_publisher
    from .loop import PhysicsLoop
    from .machine import ArmMachine, ArmParams
    from .node import NodeServer
    from .services import (INFO_PERIOD_S, TWIN_STATE_HZ, ResetHandler, info_publisher,
                           publish_loop, state_publisher)
    from .control import Budget
    from .sim import TwinSim

    budget = Budget(velocity_mps=cfg.twin.budget_velocity_mps,
                    acceleration_mps2=cfg.twin.budget_accel_mps2)
    sim = TwinSim(model, task, cfg.twin.seed, budget=budget)
    machine = ArmMachine(ArmParams(name=cfg.arm.name, state_hz=cfg.twin.state_hz), sim)
    node = NodeServer(franka_session, machine)
    physics = PhysicsLoop(sim, realtime=cfg.twin.realtime)
    renderer = CameraRenderer(sim, cfg.camera) if camera else None

    def stats() -> dict:
        out = {"physics_hz": round(physics.achieved_hz, 1), "physics_overruns": physics.overruns}
        if renderer is not None:
            out.update(render_fps=round(renderer.fps, 2), render_ms=round(renderer.render_ms, 1))
        return out

    threads = [threading.Thread(target=physics.run, args=(stopping,), name="physics")]
    if renderer is not None:
        threads.append(threading.Thread(target=renderer.run, name="camera",
                                        args=(stopping, frame_publisher(bus, keys))))
        threads.append(threading.Thread(target=publish_loop, name="camera-info", args=(
            stopping, INFO_PERIOD_S, info_publisher(bus, keys, cfg.camera))))
    threads.append(threading.Thread(target=publish_loop, name="twin-state", args=(
        stopping, 1.0 / TWIN_STATE_HZ, state_publisher(bus, keys, sim, stats))))
    try:
        for thread in threads:
            thread.daemon = True
            thread.start()
        node.start()
        reset = bus.session.declare_queryable(keys.twin_reset, ResetHandler(sim, machine))
        bus.token(keys.health("twin"))
        log.info("twin: serving arm %s on %s, task %s, physics %d Hz%s", cfg.arm.name,
                 cfg.arm.endpoint, task.name, cfg.twin.physics_hz,
                 "" if renderer else ", no camera")
        while not stopping.wait(10.0):
            log.info("twin: %s", stats())
        reset.undeclare()
    finally:
        stopping.set()
        node.close()
        for thread in threads:
            thread.join(timeout=3.0)
        bus.close()


if __name__ == "__main__":
    raise SystemExit(main())
