"""The transformers engine's own continuous batching (engines/batched.py): the same greedy tokens
as a full forward without a cache, whether a request runs alone or among others that finish at
other times (a finished row's slot is refilled by the last row), prefix sharing, and clear
failures."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner.checkpoints import SHIPPED_TWIN  # noqa: E402
from agent.reasoner.engines import make_engine  # noqa: E402
from agent.reasoner.engines.base import GenRequest  # noqa: E402
from agent.reasoner.models.load import load_policy  # noqa: E402

# The shipped checkpoint: trained, so its greedy choices are decisive (a random model's near-ties
# would make "the same tokens" a test of float rounding rather than of the cache).
SHIPPED = SHIPPED_TWIN


@pytest.fixture(scope="module")
def policy():
    return load_policy(SHIPPED)


@pytest.fixture(scope="module")
def engine(policy):
    eng = make_engine("transformers", policy)
    yield eng
    eng.close()


def _prompts(policy, n):
    rng = np.random.default_rng(0)
    # twin-v3 takes the arm's state with each image: its training data's mean, a neutral one
    img = policy.encode_image(rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
                              policy.proprio_mean or None)
    base = policy.prefix_ids("put the red cube in the bowl", img)
    tag = list(policy.tag_ids["TASK:"])
    return [base + tag + rng.integers(3, 1700, k).tolist() for k in range(1, n + 1)]


def _reference(policy, prompt, n):
    """Greedy by full forwards over the whole sequence, no cache at all."""
    ids = list(prompt)
    with torch.no_grad():
        for _ in range(n):
            ids.append(int(policy.lm(input_ids=torch.tensor([ids])).logits[0, -1].argmax()))
    return ids[len(prompt):]


def test_batched_rows_match_uncached_greedy(policy, engine):
    budgets = [12, 40, 5, 25, 33]           # rows finish at different steps and are compacted
    reqs = [GenRequest(tuple(p), b) for p, b in zip(_prompts(policy, len(budgets)), budgets)]
    together = engine.generate(reqs)
    for req, res in zip(reqs, together):
        assert res.ids == _reference(policy, req.prompt_ids, req.max_new_tokens)
        assert len(res.ids) == req.max_new_tokens       # no stop ids: exactly the budget
    # Every request after the first shares the frame's prefix (BOS + image + instruction + tag).
    shared = len(reqs[0].prompt_ids) - 1
    assert all(r.cached_tokens >= shared for r in together[1:])


def test_a_priority_row_decodes_alone_and_nothing_changes_but_the_order(policy):
    """fast-async's action: while a priority request is live, each decode step runs its row
    alone (the others wait in their slots); every row still gets its uncached greedy tokens."""
    from dataclasses import replace
    eng = make_engine("transformers", policy)
    steps = []  # (decode step's slots, a priority row live then)
    inner = eng._dec.forward

    def forward(ids, slots, starts):
        if ids.shape[1] == 1:
            steps.append((list(slots), any(r.req.priority for r in eng._rows)))
        return inner(ids, slots, starts)

    eng._dec.forward = forward
    try:
        prompts = _prompts(policy, 3)
        reqs = [GenRequest(tuple(prompts[0]), 30), GenRequest(tuple(prompts[1]), 30),
                replace(GenRequest(tuple(prompts[2]), 8), priority=True)]
        out = [f.result(timeout=120) for f in eng.submit(reqs)]
    finally:
        eng.close()
    for req, res in zip(reqs, out):
        assert res.ids == _reference(policy, req.prompt_ids, req.max_new_tokens)
    with_priority = [s for s, live in steps if live]
    assert len(with_priority) == 8 and all(len(s) == 1 for s in with_priority)
    assert out[2].t_done_ns < min(out[0].t_done_ns, out[1].t_done_ns)
    assert any(len(s) == 2 for s, live in steps if not live)  # then the two others, together


def test_stop_ids_end_a_row_and_are_included(policy, engine):
    prompt = tuple(_prompts(policy, 1)[0])
    free = engine.generate([GenRequest(prompt, 30)])[0].ids
    stop = free[6]
    first = free.index(stop)
    out = engine.generate([GenRequest(prompt, 30, stop_ids=(stop,))])[0].ids
    assert out == free[:first + 1]


def test_too_long_is_refused_and_close_fails_pending(policy):
    eng = make_engine("transformers", policy, max_len=64)
    try:
        fut = eng.submit([GenRequest(tuple(range(3, 60)), 10)])[0]
        with pytest.raises(ValueError, match="max_len 64"):
            fut.result(timeout=5)
    finally:
        eng.close()
    late = eng.submit([GenRequest((1, 2, 3), 4)])[0]
    with pytest.raises(RuntimeError, match="closed"):
        late.result(timeout=5)


def test_a_failed_prefill_fails_its_futures_and_the_engine_goes_on(policy):
    eng = make_engine("transformers", policy)
    try:
        prompts = _prompts(policy, 2)
        real = eng._dec.forward

        def broken(ids, slots, starts):
            if ids.shape[1] > 1:
                raise RuntimeError("prefill broke")
            return real(ids, slots, starts)

        eng._dec.forward = broken
        futs = eng.submit([GenRequest(tuple(p), 4) for p in prompts])
        for fut in futs:
            with pytest.raises(RuntimeError, match="prefill broke"):
                fut.result(timeout=10)
        eng._dec.forward = real
        out = eng.generate([GenRequest(tuple(prompts[0]), 4)])[0].ids
        assert out == _reference(policy, prompts[0], 4)
    finally:
        eng.close()
