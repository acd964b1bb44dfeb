"""Every mode on the real transformers engine (continuous batching) and a tiny random twin."""

import contextlib

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from agent.reasoner import ecot  # noqa: E402
from agent.reasoner.budget import Budget  # noqa: E402
from agent.reasoner.checkpoints import tiny_checkpoint  # noqa: E402
from agent.reasoner.engines import make_engine  # noqa: E402
from agent.reasoner.models.load import load_policy  # noqa: E402
from agent.reasoner.schedulers import SCHEDULERS, Observation, make_scheduler  # noqa: E402

INSTRUCTION = "put the carrot in the pot"
# Short budgets keep the tests quick; the benchmark uses ECoT's real step lengths.
SHORT = Budget(seed=1, ranges={t: (3, 6) for t in ecot.TAGS} | {ecot.ACTION: (8, 8)})


def frames(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    out = []
    for t in range(n):
        f = base.copy()
        f[100:130, 60 + 4 * t:90 + 4 * t] = (220, 40, 40)
        out.append(f)
    return out


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint("twin", tmp_path_factory.getbasetemp() / "reasoner-ckpt")


@pytest.fixture(scope="module")
def engine(ckpt):
    eng = make_engine("transformers", load_policy(ckpt))
    yield eng
    eng.close()


@contextlib.contextmanager
def spied(engine):
    """The requests of every `engine.submit` call while inside, in a list per call."""
    calls, submit = [], engine.submit

    def spy(reqs):
        calls.append(list(reqs))
        return submit(reqs)

    engine.submit = spy
    try:
        yield calls
    finally:
        del engine.submit


def run(sched, fs, budget=SHORT):
    return [sched.step(Observation(f, INSTRUCTION, t)) for t, f in enumerate(fs)]


@pytest.mark.parametrize("mode", sorted(SCHEDULERS))
def test_every_mode_decides(mode, engine, ckpt):
    eng = engine
    if SCHEDULERS[mode].quantize:
        eng = make_engine("transformers", load_policy(ckpt, quantize=SCHEDULERS[mode].quantize))
    try:
        sched = make_scheduler(mode, eng, SHORT)
        for d in run(sched, frames(3)):
            assert len(d.action_ids) == 7
            assert [t for t, _ in d.steps] == list(ecot.BRIDGE_ORDER[:-1])
            assert d.tokens_generated > 0 and d.latency_ms > 0
            assert d.stats[-1].tag == ecot.ACTION
        sched.close()
    finally:
        if eng is not engine:
            eng.close()


@pytest.mark.parametrize("budget", [SHORT, None], ids=["forced", "natural"])
def test_fast_exact_reproduces_ecot(engine, budget):
    fs = frames(3)
    ref = run(make_scheduler("ecot", engine, budget), fs)
    got = run(make_scheduler("fast-exact", engine, budget), fs)
    for a, b in zip(ref, got):
        assert a.steps == b.steps
        assert a.action_ids == b.action_ids


def test_fast_is_n_plus_one_concurrent_requests(engine):
    sched = make_scheduler("fast", engine, SHORT)
    run(sched, frames(1))  # the first step has no previous trace: sequential
    with spied(engine) as calls:
        d = run(sched, frames(2))[1]
    fan = calls[-1]
    assert len(fan) == len(ecot.BRIDGE_ORDER)  # N + 1, in one submission
    if engine.admits_in_order:  # the ACTION prompt first: it warms the cache for the rest
        assert fan[0].prompt_ids[-1] == engine.policy.tag_ids[ecot.ACTION][0]
        fan = fan[1:] + fan[:1]
    tag_ids = {engine.policy.tag_ids[t][0] for t in ecot.TAGS}
    for req, tag in zip(fan, ecot.BRIDGE_ORDER):
        assert req.prompt_ids[-1] == engine.policy.tag_ids[tag][0]  # ends with its own tag
        assert sum(1 for i in req.prompt_ids if i in tag_ids) == ecot.BRIDGE_ORDER.index(tag) + 1
    assert fan[-1].prompt_ids[:len(fan[3].prompt_ids) - 1] == fan[3].prompt_ids[:-1]  # prefixes
    assert sum(s.cache_hit_tokens for s in d.stats) > 0  # the shared prefix was served from cache


def test_fast_async_answers_first_and_refreshes_in_background(engine):
    sched = make_scheduler("fast-async", engine, SHORT)
    fs = frames(3)
    first = sched.step(Observation(fs[0], INSTRUCTION, 0))
    assert first.tokens_generated > 8  # the whole trace, sequentially
    second = sched.step(Observation(fs[1], INSTRUCTION, 1))
    assert [s.tag for s in second.stats] == [ecot.ACTION]
    assert second.steps == first.steps  # acted on the cached reasoning R^c
    sched.drain()
    assert sched.refreshes == 1
    third = sched.step(Observation(fs[2], INSTRUCTION, 2))
    assert third.steps != first.steps  # R^c was refreshed on frame 1
    sched.drain()
    sched.reset()
    assert sched._cache == []


def test_fast_async_action_has_priority_until_the_refresh_waited_too_long(engine, monkeypatch):
    """The action is a priority request while no refresh is in flight or the one in flight is
    young; a refresh older than REFRESH_PATIENCE_S gets to share the steps (never starved)."""
    import agent.reasoner.schedulers.fast as fast
    sched = make_scheduler("fast-async", engine, SHORT)
    fs = frames(3)
    sched.step(Observation(fs[0], INSTRUCTION, 0))  # sequential bootstrap
    try:
        with spied(engine) as calls:
            sched.step(Observation(fs[1], INSTRUCTION, 1))  # no refresh in flight: priority
            assert calls[0][0].tag == ecot.ACTION and calls[0][0].priority
            assert not any(r.priority for r in calls[1])     # the refresh it started
            monkeypatch.setattr(fast, "REFRESH_PATIENCE_S", 0.0)
            sched.drain()
            with sched._lock:
                sched._inflight = 1                           # as if a refresh were in flight
            sched.step(Observation(fs[2], INSTRUCTION, 2))
        action = [c for c in calls[2:] if c[0].tag == ecot.ACTION][0][0]
        assert not action.priority
    finally:
        with sched._lock:
            sched._inflight = 0
    sched.reset()


def test_the_tail_splits_after_the_last_high_level_step():
    from agent.reasoner.schedulers.tail import split_order
    head, tail = split_order(ecot.BRIDGE_ORDER[:-1])
    assert tail == (ecot.MOVE_REASONING, ecot.MOVE, ecot.GRIPPER)
    assert head + tail == ecot.BRIDGE_ORDER[:-1] and head[-1] == ecot.SUBTASK
    assert split_order((ecot.VISIBLE, ecot.MOVE)) == ((), (ecot.VISIBLE, ecot.MOVE))


@pytest.mark.parametrize("mode", ["fast-tail", "fast-async-tail"])
def test_tail_modes_decode_the_tail_on_this_frame_before_the_action(mode, engine):
    """After the first step the tail (MOVE REASONING, MOVE, GRIPPER in Bridge's order) and the
    action are what `ecot` decodes on this frame given the head the step reused; the head is
    refreshed beside them (`fast-tail`, on the previous trace) or after the action returns
    (`fast-async-tail`, on this frame, the tail and action first as priority requests)."""
    from agent.reasoner.schedulers.base import Ctx
    from agent.reasoner.schedulers.sequential import run_action, run_steps
    from agent.reasoner.schedulers.tail import split_order
    head_tags, tail_tags = split_order(ecot.BRIDGE_ORDER[:-1])
    sched = make_scheduler(mode, engine, SHORT)
    fs = frames(3)
    first = sched.step(Observation(fs[0], INSTRUCTION, 0))
    assert [s.tag for s in first.stats] == list(ecot.BRIDGE_ORDER)  # sequential bootstrap
    for t in (1, 2):
        obs = Observation(fs[t], INSTRUCTION, t)
        with spied(engine) as calls:
            d = sched.step(obs)
            if hasattr(sched, "drain"):
                sched.drain()
        head = [(tag, c) for tag, c in d.steps if tag in head_tags]
        ref_steps = run_steps(Ctx(sched, obs), ecot.BRIDGE_ORDER[:-1], [], [], keep=dict(head))
        ref_action = run_action(Ctx(sched, obs), ref_steps, [])
        assert d.steps == ref_steps and d.action_ids == ref_action
        asked = [r for c in calls for r in c]
        tail = [r for r in asked if r.tag in tail_tags + (ecot.ACTION,)]
        assert [r.tag for r in tail] == list(tail_tags) + [ecot.ACTION]  # one each, in order
        assert sorted(r.tag for r in asked if r not in tail) == sorted(head_tags)  # the refresh
        # The action's prompt holds the step's trace: this frame's MOVE just before ACTION's tag.
        ctx = Ctx(sched, obs)  # (its image placeholders are its own: compared past the prefix)
        want = ctx.ids_upto(d.steps + [(ecot.ACTION, [])], ecot.ACTION)[len(ctx.prefix):]
        assert list(tail[-1].prompt_ids[len(ctx.prefix):]) == want
        if mode == "fast-async-tail":
            assert all(r.priority for r in tail) and not any(r.priority for r in asked
                                                             if r not in tail)
            assert [s.tag for s in d.stats] == list(tail_tags) + [ecot.ACTION]
            if t == 2:  # the head refreshed on frame 1 is the one this step read
                assert head != [(tag, c) for tag, c in first.steps if tag in head_tags]
        else:
            assert [s.tag for s in d.stats] == list(ecot.BRIDGE_ORDER)
    sched.close()
    sched.reset()


def test_static_batching_same_tokens_more_work(engine, ckpt):
    static = make_engine("transformers-static", engine.policy)
    try:
        for name, eng in (("continuous", engine), ("static", static)):
            sched = make_scheduler("fast", eng, SHORT)
            out = run(sched, frames(2))
            if name == "continuous":
                ref = out
        assert [d.steps for d in out] == [d.steps for d in ref]
        assert out[1].tokens_processed > ref[1].tokens_processed
    finally:
        static.close()


def test_openvla_layout_runs_fast(tmp_path_factory):
    """The OpenVLA-layout path (the checkpoint's own model code) through the same engine."""
    ckpt = tiny_checkpoint("openvla", tmp_path_factory.getbasetemp() / "reasoner-ckpt")
    eng = make_engine("transformers", load_policy(ckpt))
    try:
        sched = make_scheduler("fast", eng, SHORT)
        ds = run(sched, frames(2))
        assert all(len(d.action_ids) == 7 for d in ds)
    finally:
        eng.close()


def test_registries_name_the_choices(engine):
    with pytest.raises(ValueError, match="fast-async"):
        make_scheduler("fastest", engine)
    with pytest.raises(ValueError, match="transformers"):
        make_engine("tensorrt", engine.policy)


def test_a_reasoning_step_stops_at_an_action_token(engine):
    """A reasoning step never holds an action token: its generation stops at the first one,
    which the step's content leaves out (a model off its data, a twin checkpoint low down,
    would otherwise write action tokens up to the step's cap), and the next tag follows."""
    from agent.reasoner.engines.base import GenRequest
    policy = engine.policy
    actions = set(range(policy.actions.first_id, policy.actions.vocab_size))
    stops = policy.stop_ids()
    assert actions <= set(stops) and policy.eos_id in stops
    assert not actions & {ids[0] for ids in policy.tag_ids.values()}  # no tag is an action
    prompt = tuple(policy.prefix_ids(INSTRUCTION, policy.encode_image(frames(1)[0], None)))
    free = engine.generate([GenRequest(prompt, 80)])[0].ids
    first = next(i for i, t in enumerate(free) if t in set(stops))
    assert free[first] in actions  # the random model writes an action token before any stop
    out = engine.generate([GenRequest(prompt, 80, stops)])[0].ids
    assert out == free[:first + 1]
    sched = make_scheduler("ecot", engine)  # natural lengths: each step ends at a stop id
    d = sched.step(Observation(frames(1)[0], INSTRUCTION, 0))
    for tag, content in d.steps:
        assert not actions & set(content), tag
    assert len(d.action_ids) == 7
