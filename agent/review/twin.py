"""What the arm did to the scene in a twin episode, from its privileged `TwinState`s (sim only).

    object               the task's (first stage's) object
    lifted               that object rose LIFT_M above where it started
    low_far_z_m          the TCP's lowest height while more than FAR_M (horizontally) from the
                         object, before it was first lifted: how low the approach came while
                         still beside it (the twin's expert stays at its hover height, 0.10 m
                         over the object, until it is over it)
    others_pushed_m      the largest horizontal displacement of any other object on the table
    success              the last state's

A policy that dives early and sweeps the table reads as a low `low_far_z_m` and a large
`others_pushed_m`, an episode that never reached the grasp as `lifted: false`.
"""

from __future__ import annotations

import numpy as np

LIFT_M = 0.03
FAR_M = 0.05
OFF_TABLE_Z_M = -0.5  # the twin parks the objects a task does not use below the table


def task_object(info: dict) -> str:
    """The task's first object: `info["object"]`, else the first stage's."""
    if info.get("object"):
        return str(info["object"])
    stages = info.get("stages") or []
    return str(stages[0][0]) if stages else ""


def twin_episode(states: list[dict]) -> dict | None:
    """The scene summary of one episode's TwinState dicts in time order (None: none, or no
    object to follow)."""
    if not states:
        return None
    try:
        target = task_object(states[0].get("info") or {})
        start = {k: np.asarray(v[:3], float) for k, v in states[0]["objects"].items()
                 if v[2] > OFF_TABLE_Z_M}
    except (AttributeError, KeyError, TypeError, ValueError, IndexError):
        return None  # the first state is malformed: nothing to measure from
    if target not in start:
        return None
    low_far, lifted, pushed = None, False, 0.0
    for s in states:
        try:
            ee = np.asarray(s["ee_pose"][:3], float)
            obj = np.asarray(s["objects"][target][:3], float)
        except (KeyError, TypeError, ValueError):  # a malformed state: not counted
            continue
        if ee.shape != (3,) or obj.shape != (3,):
            continue
        lifted = lifted or obj[2] > start[target][2] + LIFT_M
        if not lifted and np.linalg.norm(ee[:2] - obj[:2]) > FAR_M:
            low_far = ee[2] if low_far is None else min(low_far, ee[2])
        for name, p0 in start.items():
            where = s["objects"].get(name)
            if name != target and where is not None and len(where) >= 2:
                moved = np.linalg.norm(np.asarray(where[:2], float) - p0[:2])
                pushed = max(pushed, float(moved))
    return {"object": target, "lifted": bool(lifted),
            "low_far_z_m": None if low_far is None else round(float(low_far), 4),
            "others_pushed_m": round(pushed, 4), "success": bool(states[-1]["success"])}
