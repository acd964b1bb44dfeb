"""The twin's threads on a loaded host. Its lock is fair: a thread that releases it and asks
again at once queues behind the threads already waiting, so the physics thread, running behind
real time, cannot starve the arm thread's readings (which then go stale, and the executor
disarms). The arm thread's ticks, when late, cannot starve its queue (targets, commands)."""

import threading
import time

import pytest

from sim_twin.fairlock import FairRLock


def wait_for(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_reentrant_and_owned():
    lock = FairRLock()
    with lock:
        with lock:
            assert lock.acquire(blocking=False)
            lock.release()
    with pytest.raises(RuntimeError, match="does not hold"):
        lock.release()
    held = threading.Event()
    done = threading.Event()

    def other():
        with lock:
            held.set()
            done.wait(5)

    t = threading.Thread(target=other)
    t.start()
    held.wait(5)
    assert not lock.acquire(blocking=False)
    with pytest.raises(RuntimeError, match="does not hold"):
        lock.release()
    done.set()
    t.join()
    assert lock.acquire(blocking=False)
    lock.release()


def test_release_hands_the_lock_to_the_waiter():
    lock = FairRLock()
    order = []
    lock.acquire()

    def waiter(name):
        with lock:
            order.append(name)

    first = threading.Thread(target=waiter, args=("first",))
    first.start()
    wait_for(lambda: lock.waiting() == 1)
    second = threading.Thread(target=waiter, args=("second",))
    second.start()
    wait_for(lambda: lock.waiting() == 2)
    lock.release()
    # Asking again at once, as the physics thread does between batches: the lock is the first
    # waiter's already (threading.RLock would give it back to this thread).
    assert not lock.acquire(blocking=False)
    lock.acquire()  # queues behind both
    assert order == ["first", "second"]
    lock.release()
    first.join()
    second.join()


def small_twin():
    pytest.importorskip("mujoco")
    from sim_twin.scene import build_model
    from sim_twin.sim import TwinSim
    from sim_twin.tasks import get_task
    return TwinSim(build_model(1000, 64, 48), get_task("twin-object/cube_bowl"), 0)


def test_readings_get_through_while_physics_runs_flat_out():
    from sim_twin.loop import PhysicsLoop
    sim = small_twin()
    loop = PhysicsLoop(sim, realtime=False)  # batch after batch, as when behind real time
    stopping = threading.Event()
    physics = threading.Thread(target=loop.run, args=(stopping,))
    physics.start()
    waits = []
    try:
        wait_for(lambda: loop.steps > 0)
        for _ in range(40):
            t0 = time.monotonic()
            sim.reading()
            waits.append(time.monotonic() - t0)
            time.sleep(0.01)  # the arm thread's 100 Hz
    finally:
        stopping.set()
        physics.join()
    # One batch is 10 steps (a few ms); threading.RLock made readings wait up to ~1 s here.
    assert max(waits) < 0.25, f"a reading waited {max(waits):.3f} s behind physics"
    assert loop.steps > 100, "physics did not run between the readings"


def test_late_ticks_do_not_starve_the_arm_threads_queue():
    from sim_twin.machine import ArmMachine, ArmParams
    machine = ArmMachine(ArmParams(), small_twin())
    tick = machine.tick

    def slow_tick():  # longer than the 10 ms period: every tick is due when the last ends
        time.sleep(0.015)
        tick()

    machine.tick = slow_tick
    stopping = threading.Event()
    arm = threading.Thread(target=machine.run, args=(stopping,))
    arm.start()
    try:
        time.sleep(0.05)
        machine.post("lease_alive", 42)  # any event: it is handled between two ticks
        wait_for(lambda: 42 in machine.alive, timeout_s=2.0)
    finally:
        stopping.set()
        arm.join()
