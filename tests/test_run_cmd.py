"""`ecot-agent run`'s live line per reasoning step."""

from __future__ import annotations

from agent.bus.messages import Trace
from agent.commands.run_cmd import _Progress

TWIN_TRACE = (
    "TASK: Put the red cube in the bowl and the green cube on the plate. PLAN: 1. Move to the "
    "red cube. 2. Grasp the red cube. 3. Move the red cube to the bowl. VISIBLE OBJECTS: a bowl "
    "[126, 158, 154, 191], a red cube [111, 147, 119, 159] SUBTASK REASONING: The red cube has to "
    "be grasped before it can be put in the bowl, and the gripper is not at it yet. SUBTASK: Move "
    "to the red cube. MOVE REASONING: The red cube is in front of, to the right of and below the "
    "gripper, so the arm should move down. MOVE: move down GRIPPER POSITION: [120, 107, 119, 111, "
    "118, 115, 117, 118, 116, 121]")


def _trace(text: str, steps=()) -> Trace:
    return Trace(seq=7, episode_id="e", frame_seq=3, action_seq=7, mode="fast-async", text=text,
                 steps=steps, t_start_mono_ns=1_000_000, t_ready_mono_ns=81_000_000)


def test_live_line_shows_the_subtask_and_move_of_the_trace_the_action_used(capsys):
    # A fast-async action step carries only its own ACTION stats; the text is the cached trace.
    _Progress(1, 10.0).trace(_trace(TWIN_TRACE, steps=({"tag": "ACTION:", "text": "", "ms": 80},)))
    line = capsys.readouterr().err.strip()
    assert line == ("step    7 [fast-async] subtask: Move to the red cube. | move: move down "
                    "(80 ms)")


def test_live_line_falls_back_to_the_text_when_it_has_no_subtask(capsys):
    _Progress(1, 10.0).trace(_trace("TASK: Pick up the cube. PLAN: 1. Grasp it."))
    assert capsys.readouterr().err.strip() == (
        "step    7 [fast-async] TASK: Pick up the cube. PLAN: 1. Grasp it. (80 ms)")
