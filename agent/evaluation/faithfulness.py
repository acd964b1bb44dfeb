"""Action faithfulness (Fast ECoT, Sec. "Action Faithfulness"): AF_i = ||A_i - A||_1, where A is
the mode's action and A_i the action forced right after the first i reasoning steps of the trace
that A was conditioned on (i = 0..N). Higher = the action depends more on the later steps.

Measured in process on consecutive recorded frames (windows of a few steps, the scheduler reset
at each window's start, so the Fast ECoT modes carry their cache across the window), with the
actions in the model's normalised [-1, 1] space (7 dims, as decoded from the bins). A_i is decoded greedily over the action bins only.
"""

from __future__ import annotations

import numpy as np

from agent.reasoner import ecot


def frame_windows(data_dir: str, n_episodes: int, window: int, seed: int = 0):
    """[(instruction, [(rgb224, t, proprio), ...]), ...]: one window of consecutive steps from
    each of the dataset's last `n_episodes` episodes (recorded last: the least likely to be
    trained on); `proprio` is the recorded arm state (for a policy that takes it) or None."""
    from agent.reasoner.proprio import OBSERVATION_STATE_DIMS
    from agent.training.data import decode_image, load_steps
    episodes, _ = load_steps(data_dir, indices=list(range(-n_episodes, 0)))
    rng = np.random.default_rng(seed)
    out = []
    for ep in episodes:
        start = int(rng.integers(0, max(1, len(ep) - window + 1)))
        steps = ep[start:start + window]
        out.append((steps[0].instruction, [
            (decode_image(s.image_jpeg), s.t,
             None if s.state is None else tuple(float(v) for v in s.state[list(OBSERVATION_STATE_DIMS)]))
            for s in steps]))
    return out


def forced_action(policy, ids: list[int]) -> list[int]:
    """7 greedy ids after `ids`, each restricted to the 256 action bins (the decoder in process:
    a forced ACTION after a middle tag is off the training distribution, and unconstrained
    decoding may emit text ids there)."""
    import torch
    acts = policy.actions
    device = next(policy.lm.parameters()).device
    out: list[int] = []
    with torch.no_grad():
        res = policy.lm(input_ids=torch.tensor([ids], device=device), use_cache=True)
        for _ in range(7):
            nid = int(res.logits[0, -1, acts.first_id:acts.vocab_size].argmax()) + acts.first_id
            out.append(nid)
            res = policy.lm(input_ids=torch.tensor([[nid]], device=device),
                            past_key_values=res.past_key_values, use_cache=True)
    return out


def measure(reasoner, windows) -> dict:
    """{"af": [[AF_0 samples], ..., [AF_N samples]], "tags": [tag after which A_i is forced]}."""
    from agent.reasoner.schedulers.base import Ctx, Observation
    sched, policy = reasoner.scheduler, reasoner.policy
    order = [t for t in policy.order if t != ecot.ACTION]
    af: list[list[float]] = [[] for _ in range(len(order) + 1)]
    for instruction, frames in windows:
        reasoner.reset()
        for rgb, t, proprio in frames:
            obs = Observation(rgb, instruction, t, proprio if policy.proprio_dims else None)
            decision = sched.step(obs)
            final = policy.actions.decode(decision.action_ids)
            steps = [(tag, c) for tag, c in decision.steps if tag != ecot.ACTION]
            ctx = Ctx(sched, obs)
            for i in range(len(steps) + 1):
                forced = policy.actions.decode(forced_action(policy, ctx.ids_upto(steps[:i],
                                                                                 ecot.ACTION)))
                af[i].append(float(np.abs(forced - final).sum()))
    return {"af": af, "tags": ["nothing"] + order}


def action_faithfulness(checkpoint: str, modes: list[str], windows, engine: str = "transformers",
                        log=print) -> dict:
    """{mode: {"mean": [...], "std": [...], "n": int, "tags": [...]}} for each mode."""
    from agent.reasoner.runtime import ReasonerSpec, build_reasoner
    out = {}
    for mode in modes:
        reasoner = build_reasoner(ReasonerSpec(model=checkpoint, engine=engine, mode=mode))
        try:
            m = measure(reasoner, windows)
        finally:
            reasoner.close()
        out[mode] = {"mean": [round(float(np.mean(x)), 4) if x else None for x in m["af"]],
                     "std": [round(float(np.std(x)), 4) if x else None for x in m["af"]],
                     "n": len(m["af"][0]), "tags": m["tags"]}
        log(f"  AF {mode}: " + " ".join(f"{v:.3f}" for v in out[mode]["mean"] if v is not None))
    return out
