"""Demonstrations -> ECoT training sequences (token ids, labels, tag of every label).

One sequence per recorded step, exactly as the reasoner's schedulers build requests:

    [BOS] + prompt_text(instruction) + TAG_1 content_1 ... TAG_8 content_8 + ACTION a_1..a_7 + EOS

(the image's 64 embeddings are inserted after BOS by `TwinPolicy.forward`). Contents are
tokenised per tag as `" " + text`, which is what a trained model emits after a tag id; labels
cover the trace and the action, never the prompt. Every label carries a group: the tag whose
content it belongs to (the next tag's id, which ends a step at run time, counts to the step it
ends), or ACTION for the 7 action ids and EOS.

With auxiliary targets (`AuxTargets`, the training-only heads of `aux.py`), every example also
carries the patch labels of its own image (`patch_labels`): per image token, the object whose
VISIBLE OBJECTS box covers it (the smallest where boxes overlap) or the gripper whose pixel is in
it, 0 for none; and its standardised TCP position and gripper opening (`state`).

A "stale" example (probability `stale_prob`) pairs the current image and action with the trace
of an earlier step of the same episode and labels only the action: what the Fast ECoT modes ask
of the model (the action conditioned on reasoning from the previous step).

A "side-flipped" example (probability `side_flip`, `flip_side`) mirrors the target's box in the
written trace about the gripper's column and swaps MOVE REASONING's sideways side word to match;
it is labelled up to that word only, and not on VISIBLE OBJECTS (whose box is no longer the
image's): the side word then has to be read off the two points the trace has written, not off
the image, the arm's place or the layout (session 20). A "fully" flipped one (`side_flip_full`,
session 21) mirrors the rest of the sideways world with it: the gripper's next points about its
first one, left and right in the move that MOVE REASONING and MOVE name, and the action's y
(`mirror_y`). It is labelled everywhere but on the mirrored box's four numbers.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from agent.reasoner import ecot
from agent.reasoner.actions import ActionStats, ActionTokenizer
from agent.reasoner.layoutshift import shift_image
from agent.reasoner.proprio import OBSERVATION_STATE_DIMS

IGNORE = -100
GROUPS: tuple[str, ...] = tuple(t for t in ecot.BRIDGE_ORDER)  # ACTION last
GROUP_INDEX = {t: i for i, t in enumerate(GROUPS)}
IMAGE_KEY = "observation.images.front_224"
BOX_IMAGE_PX = 256  # the VISIBLE OBJECTS boxes' pixel frame (sim_twin/annotate.py)
IMAGE_PX = 224      # the training images' (IMAGE_KEY) size


@dataclass
class Step:
    episode: int
    t: int
    image_jpeg: bytes
    instruction: str
    reasoning: str
    action_norm: np.ndarray  # (7,) OpenVLA-normalised, gripper as is
    state: np.ndarray | None = None  # (7,) observation.state: TCP x, y, z (m), rpy, gripper


PHASE_KEY = "expert.phase"  # the recorder's column: the expert's phase after each step's act


def gripper_by_phase(actions: np.ndarray, phases) -> np.ndarray:
    """The gripper label of a step whose recorded phase is `grasp` is closed, of one whose
    phase is `release` open. The expert advances on the step it reaches the object (or the
    release point) and still returns the old phase's gripper on that step, so the recording
    has one "at the object, fingers open, reasoning says close" step labelled open for every
    one labelled closed: to a policy without memory that is a fixed point it never leaves (in
    closed loop it sat at the cube, its trace saying "close gripper", its action open)."""
    out = actions.copy()
    phase = np.asarray(phases)
    out[phase == "grasp", 6] = 0.0
    out[phase == "release", 6] = 1.0
    return out


def parse_data_spec(spec: str) -> list[tuple[str, int]]:
    """`--data`: `DIR` or a comma list `DIR,DIR2*3`: (directory, weight) pairs; a weight K
    repeats that directory's training episodes K times (its held-out ones are not repeated)."""
    out = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        path, _, weight = part.partition("*")
        if weight and not (weight.isdigit() and int(weight) >= 1):
            raise ValueError(f"--data {spec!r}: the weight of {path!r} must be a whole number "
                             f">= 1, e.g. {path}*2")
        out.append((path, int(weight or 1)))
    if not out:
        raise ValueError("--data: name at least one demonstrations directory")
    return out


def load_data(spec: str, max_episodes: int | None = None, counts: list[int] | None = None):
    """(episodes, statistics, weights, per-directory counts) of a `--data` spec. Every action is
    normalised with the FIRST directory's dataset_statistics.json (the checkpoint's: a run that
    starts from a checkpoint must keep its action bins). `max_episodes` caps each directory;
    `counts` (a resumed run's) takes exactly that many of each, as its first start did."""
    parts = parse_data_spec(spec)
    if counts is not None and len(counts) != len(parts):
        raise ValueError(f"--data names {len(parts)} directories; the run was started with "
                         f"{len(counts)}: resume with the same --data")
    stats = json.loads((Path(parts[0][0]) / "dataset_statistics.json").read_text())
    episodes, weights, taken = [], [], []
    for i, (path, weight) in enumerate(parts):
        eps, _ = load_steps(path, counts[i] if counts is not None else max_episodes, stats=stats)
        episodes += eps
        weights += [weight] * len(eps)
        taken.append(len(eps))
    return episodes, stats, weights, taken


def position_only_data(spec: str) -> bool:
    """Whether every episode of a `--data` spec was recorded with the hand kept pointing down
    (`--no-turn`: meta/episodes.jsonl's "turn" false on each): a policy trained on them only
    learns positions, and its checkpoint says so ("position_only", agent/reasoner/orientation.py).
    False where any directory lacks the metadata."""
    for path, _ in parse_data_spec(spec):
        meta = Path(path) / "meta" / "episodes.jsonl"
        if not meta.is_file():
            return False
        rows = [json.loads(line) for line in meta.read_text().splitlines() if line.strip()]
        if not rows or any(row.get("turn", True) for row in rows):
            return False
    return True


def episode_files(root: str | Path) -> list[Path]:
    """A recorded dataset's episode files, in index order."""
    return sorted(Path(root).glob("data/chunk-*/episode_*.parquet"))


def load_steps(root: str | Path, max_episodes: int | None = None,
               indices: list[int] | None = None, stats: dict | None = None
               ) -> tuple[list[list[Step]], dict]:
    """Every complete episode's steps (images kept as JPEG bytes) and dataset_statistics.json;
    `indices`: only those episodes (negative: from the end); `stats`: normalise with these
    statistics instead of the directory's own. Recorded grasp and release steps get their
    phase's gripper (`gripper_by_phase`)."""
    import pyarrow.parquet as pq
    root = Path(root)
    if stats is None:
        stats = json.loads((root / "dataset_statistics.json").read_text())
    norm = ActionStats.from_dict(next(iter(stats.values()))["action"])  # built once
    paths = episode_files(root)
    paths = [paths[i] for i in indices if -len(paths) <= i < len(paths)] if indices else \
        paths[:max_episodes]
    if not paths:
        raise FileNotFoundError(f"{root}: no episodes under data/chunk-*/ (record some with "
                                "`ecot-agent twin record --out DIR`)")
    episodes = []
    for ei, path in enumerate(paths):
        columns = [IMAGE_KEY, "action", "reasoning", "language_instruction"]
        f = pq.ParquetFile(path)  # the footer is read once, for the schema and the columns
        names = f.schema_arrow.names
        has_state, has_phase = "observation.state" in names, PHASE_KEY in names
        t = f.read(columns=columns + ["observation.state"] * has_state
                   + [PHASE_KEY] * has_phase).to_pydict()
        acts = norm.normalize(np.asarray(t["action"], np.float32))
        if has_phase:
            acts = gripper_by_phase(acts, t[PHASE_KEY])
        states = np.asarray(t["observation.state"], np.float32) if has_state else \
            [None] * len(acts)
        episodes.append([Step(ei, i, img["bytes"], instr, reas, acts[i], states[i])
                         for i, (img, instr, reas) in enumerate(
                             zip(t[IMAGE_KEY], t["language_instruction"], t["reasoning"]))])
    return episodes, stats


def tokenizer_texts(episodes: list[list[Step]]) -> list[str]:
    """The text the twin's BPE is trained on: every distinct trace and prompt."""
    texts = {s.reasoning for ep in episodes for s in ep}
    texts |= {ecot.prompt_text(s.instruction) for ep in episodes for s in ep[:1]}
    return sorted(texts)


def visible_boxes(reasoning: str) -> list[tuple[str, tuple[int, int, int, int]]]:
    return ecot.parse_boxes(ecot.parse_trace(reasoning).get(ecot.VISIBLE))


def object_names(episodes: list[list[Step]]) -> list[str]:
    """Every object name of the episodes' VISIBLE OBJECTS, sorted: the box classes (1..n; 0 is
    no object)."""
    return sorted({name for ep in episodes for s in ep for name, _ in visible_boxes(s.reasoning)})


def object_order(episodes: list[list[Step]]) -> list[str]:
    """The object names in the order the traces list them (by each name's mean place in its
    VISIBLE OBJECTS list, 0 first, 1 last): the order a layout head writes them in."""
    places: dict[str, list[float]] = {}
    for ep in episodes:
        for s in ep:
            names = [n for n, _ in visible_boxes(s.reasoning)]
            for i, n in enumerate(names):
                places.setdefault(n, []).append(i / max(1, len(names) - 1))
    return sorted(places, key=lambda n: (float(np.mean(places[n])), n))


def patch_labels(reasoning: str, classes: dict[str, int], grid: int,
                 gripper_class: int = 0) -> np.ndarray:
    """[grid * grid] int64, row-major like the image tokens: the class of the smallest box that
    overlaps each patch (a box marks every patch it touches, so even a 10 px cube has one), 0
    elsewhere; names outside `classes` are left out. With `gripper_class`, the patch of the
    TCP's pixel (GRIPPER POSITION's first point) is that class, over any box."""
    out = np.zeros((grid, grid), np.int64)
    cell = BOX_IMAGE_PX / grid
    trace = ecot.parse_trace(reasoning)
    boxes = [(n, b) for n, b in ecot.parse_boxes(trace.get(ecot.VISIBLE)) if n in classes]
    for name, (x1, y1, x2, y2) in sorted(boxes, key=lambda nb: -(nb[1][2] - nb[1][0]) *
                                          (nb[1][3] - nb[1][1])):  # largest first, smallest wins
        c1, c2 = int(min(x1, x2) // cell), int(min(max(x1, x2) // cell, grid - 1))
        r1, r2 = int(min(y1, y2) // cell), int(min(max(y1, y2) // cell, grid - 1))
        out[max(r1, 0):r2 + 1, max(c1, 0):c2 + 1] = classes[name]
    points = ecot.parse_gripper(trace.get(ecot.GRIPPER))
    if gripper_class and points:
        col, row = (int(np.clip(v // cell, 0, grid - 1)) for v in points[0])
        out[row, col] = gripper_class
    return out.reshape(-1)


class PointTargets(NamedTuple):
    offsets: np.ndarray   # [grid * grid, K, 2] float32: the point from the patch's centre, cells
    mask: np.ndarray      # [grid * grid, K] bool: the patch is near a point of that class
    extents: np.ndarray   # [grid * grid, K, 2] float32: that box's half width and height, cells
                          # (0 for the gripper's pixel, which has no box)


def point_targets(reasoning: str, classes: dict[str, int], grid: int,
                  gripper_class: int = 0, radius_cells: int = 1) -> PointTargets:
    """K = the classes: for each patch within `radius_cells` (Chebyshev) of a point of class k
    (k - 1 in the arrays: an object's box centre, or the gripper's pixel, GRIPPER POSITION's
    first point), where that point is from the patch's centre and, for a box, its half size,
    in cells (x, y). A name that appears twice is the nearer one to each patch. The head that
    regresses these has to place things to a fraction of a patch, which a class per patch
    (`patch_labels`) cannot ask of the tower; with the extents a box can be written from the
    heads alone (agent/reasoner/models/heads.py)."""
    k = max([*classes.values(), gripper_class])
    offsets = np.zeros((grid * grid, k, 2), np.float32)
    extents = np.zeros((grid * grid, k, 2), np.float32)
    best = np.full((grid * grid, k), np.inf)
    cell = BOX_IMAGE_PX / grid
    trace = ecot.parse_trace(reasoning)
    points = [(classes[n], ((x1 + x2) / 2, (y1 + y2) / 2), (abs(x2 - x1) / 2, abs(y2 - y1) / 2))
              for n, (x1, y1, x2, y2) in ecot.parse_boxes(trace.get(ecot.VISIBLE)) if n in classes]
    grip = ecot.parse_gripper(trace.get(ecot.GRIPPER))
    if gripper_class and grip:
        points.append((gripper_class, tuple(float(v) for v in grip[0]), (0.0, 0.0)))
    rows, cols = np.divmod(np.arange(grid * grid), grid)
    centres = np.stack([(cols + 0.5) * cell, (rows + 0.5) * cell], 1)
    for c, (x, y), half in points:
        d = (np.array([x, y]) - centres) / cell
        near = np.abs(d).max(1) <= radius_cells + 0.5
        dist = np.hypot(d[:, 0], d[:, 1])
        take = near & (dist < best[:, c - 1])
        offsets[take, c - 1], best[take, c - 1] = d[take], dist[take]
        extents[take, c - 1] = np.asarray(half, np.float32) / cell
    return PointTargets(offsets, np.isfinite(best), extents)


def keep_points(gripper_text: str, n: int) -> str:
    """GRIPPER POSITION's content with its first `n` points: `[x1, y1, x2, y2, ...]` ->
    `[x1, y1]` for 1 (unchanged when it is not a list of points). With one point the trace
    holds the gripper's place alone, no path toward the target that MOVE REASONING's side could
    be read off instead of the two places (session 25)."""
    points = ecot.parse_gripper(gripper_text)
    if not points:
        return gripper_text
    return "[" + ", ".join(str(v) for p in points[:n] for v in p) + "]"


class Encoder:
    """Builds (ids, labels, groups) for one step; caches the per-text encodings."""

    def __init__(self, tokenizer, order: tuple[str, ...] = ecot.BRIDGE_ORDER,
                 gripper_points: int = 0):
        """`gripper_points`: GRIPPER POSITION keeps its first N points (`keep_points`; 0: all)."""
        if sorted(order) != sorted(ecot.TAGS) or order[-1] != ecot.ACTION:
            raise ValueError(f"order {order}: every tag once, {ecot.ACTION} last")
        if not gripper_points >= 0:
            raise ValueError(f"gripper_points = {gripper_points}: a count of points, >= 0 "
                             "(0: all of them)")
        self.tok, self.order, self.gripper_points = tokenizer, order, gripper_points
        self.actions = ActionTokenizer(len(tokenizer))
        self.tag_id = {t: tokenizer.convert_tokens_to_ids(t) for t in ecot.TAGS}
        for tag, tid in self.tag_id.items():
            if not isinstance(tid, int) or tid == tokenizer.unk_token_id:
                raise ValueError(f"the tokenizer has no single token for {tag!r}")
        self._cache: dict[str, list[int]] = {}
        self._side_ids: tuple[int, ...] | None = None

    @property
    def side_ids(self) -> tuple[int, ...]:
        """`side_token_ids` of this encoder's tokenizer."""
        if self._side_ids is None:
            self._side_ids = side_token_ids(self.tok)
        return self._side_ids

    def _enc(self, text: str) -> list[int]:
        ids = self._cache.get(text)
        if ids is None:
            ids = self._cache[text] = self.tok.encode(text, add_special_tokens=False)
        return ids

    def token_indices(self, text: str, start: int, end: int) -> list[int]:
        """The indices, in `_enc(" " + text)` (a tag's content as encoded), of the tokens that
        overlap `text[start:end]`."""
        enc = self.tok(" " + text, add_special_tokens=False, return_offsets_mapping=True)
        if enc["input_ids"] != self._enc(" " + text):
            raise ValueError(f"the tokenizer's offsets do not match its encoding of {text!r}")
        return [j for j, (a, b) in enumerate(enc["offset_mapping"])
                if a < end + 1 and b > start + 1]

    def trace_ids(self, reasoning: str) -> list[tuple[str, list[int]]]:
        """The trace's steps in this encoder's order (whatever order the label wrote them in)."""
        texts = dict(ecot.parse_trace(reasoning).steps)
        if self.gripper_points and texts.get(ecot.GRIPPER):
            texts[ecot.GRIPPER] = keep_points(texts[ecot.GRIPPER], self.gripper_points)
        return [(tag, self._enc(" " + texts[tag]) if texts[tag] else [])
                for tag in self.order[:-1] if tag in texts]

    def encode(self, step: Step, trace_from: Step | None = None):
        """ids, labels, groups (group index per label, -1 where unlabelled)."""
        prompt = [self.tok.bos_token_id] + self._enc(ecot.prompt_text(step.instruction))
        ids, labels, groups = list(prompt), [IGNORE] * len(prompt), [-1] * len(prompt)
        train_trace = trace_from is None
        prev_group = -1
        for tag, content in self.trace_ids((trace_from or step).reasoning):
            g = GROUP_INDEX[tag]
            # The tag id ends the previous step: it is that step's stop token.
            ids.append(self.tag_id[tag])
            labels.append(self.tag_id[tag] if train_trace and prev_group >= 0 else IGNORE)
            groups.append(prev_group if train_trace and prev_group >= 0 else -1)
            ids += content
            labels += content if train_trace else [IGNORE] * len(content)
            groups += [g if train_trace else -1] * len(content)
            prev_group = g
        ga = GROUP_INDEX[ecot.ACTION]
        ids.append(self.tag_id[ecot.ACTION])
        labels.append(self.tag_id[ecot.ACTION] if train_trace and prev_group >= 0 else IGNORE)
        groups.append(prev_group if train_trace and prev_group >= 0 else -1)
        act = self.actions.encode(step.action_norm) + [self.tok.eos_token_id]
        ids += act
        labels += act
        groups += [ga] * len(act)
        return ids, labels, groups


def side_token_ids(tokenizer) -> tuple[int, ...]:
    """The ids that decide MOVE REASONING's side of the target on each axis: of each pair of
    `ecot.RELATION_PAIRS` (" behind" / " in front of", " to the right of" / " to the left of",
    ...), the first token where the two phrases differ ("Ġright" against "Ġleft")."""
    out = []
    for neg, pos in ecot.RELATION_PAIRS:
        a, b = (tokenizer.encode(" " + w, add_special_tokens=False) for w in (neg, pos))
        k = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), None)
        if k is None:
            raise ValueError(f"the tokenizer cannot tell {neg!r} from {pos!r}")
        out += [a[k], b[k]]
    return tuple(out)


def relation_token_ids(tokenizer) -> tuple[int, ...]:
    """The ids that decide WHICH sides MOVE REASONING's relation names, where `side_token_ids`
    decide which of a pair: each phrase's first token and "at"'s (the none relation), and
    what may follow a phrase ("," / " and": another phrase; " the": the end, " the gripper"),
    less the side ids ("Ġbehind" / "Ġin", "Ġbelow" / "Ġa" tell a pair's sides apart as well).
    For the sideways axis that is "Ġto" of "to the left of", which the side ids leave out: in
    "in front of, to the left of and below", whether a y side is named at all is "," against
    " and" after "of", then "Ġto" against "Ġbelow" (session 25's closed-loop error: no side
    named where the label names one)."""
    phrases = [w for pair in ecot.RELATION_PAIRS for w in pair] + ["at", ",", "and", "the"]
    side = set(side_token_ids(tokenizer))
    out: list[int] = []
    for w in phrases:
        first = tokenizer.encode(w if w == "," else " " + w, add_special_tokens=False)[0]
        if first not in side and first not in out:
            out.append(first)
    return tuple(out)


def decode_image(blob: bytes) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"), dtype=np.uint8)


@dataclass(frozen=True)
class AuxTargets:
    """What `collate` adds for the auxiliary heads: patch labels when `box_classes` (with the
    gripper's pixel as `gripper_class` when non-zero), the standardised state when
    `state_mean` is given (over `state_dims` of observation.state), each class's point offsets
    when `points`."""
    box_classes: dict | None = None
    grid: int = 0
    gripper_class: int = 0
    state_dims: tuple[int, ...] = ()
    state_mean: np.ndarray | None = None
    state_std: np.ndarray | None = None
    points: bool = False  # with box_classes: each class's point offsets (`point_targets`)


class Batcher:
    """Seeded sampling of (step, stale?) pairs; the whole state is the numpy generator's."""

    def __init__(self, episodes: list[list[Step]], encoder: Encoder, batch_size: int,
                 seed: int, stale_prob: float = 0.0, max_lag: int = 2, shift_px: int = 0,
                 brightness: float = 0.0, targets: AuxTargets | None = None,
                 shift_labels: bool = False, proprio_dims: tuple[int, ...] = (),
                 proprio_noise_m: float = 0.0, side_flip: float = 0.0,
                 side_flip_full: bool = False, action_stats: dict | None = None):
        if not 0.0 <= side_flip < 1.0:
            raise ValueError(f"side_flip = {side_flip}: a probability in [0, 1) (0: off)")
        if side_flip_full and not side_flip:
            raise ValueError("side_flip_full mirrors the side-flipped examples: set side_flip > 0")
        if side_flip_full and action_stats is None:
            raise ValueError("side_flip_full mirrors the action's y: pass the dataset's action "
                             "statistics (action_stats)")
        if side_flip and list(encoder.order).index(ecot.MOVE_REASONING) < max(
                list(encoder.order).index(t) for t in (ecot.VISIBLE, ecot.GRIPPER)):
            raise ValueError("side_flip: the flipped side is read off VISIBLE OBJECTS and GRIPPER "
                             "POSITION, which this order writes after MOVE REASONING; use "
                             "order gripper-first")
        self.side_flip, self.side_flip_full = side_flip, side_flip_full
        self.action_stats = None if action_stats is None else \
            ActionStats.from_dict(action_stats)
        self.steps = [s for ep in episodes for s in ep]
        self.episodes, self.enc, self.batch_size = episodes, encoder, batch_size
        self.stale_prob, self.max_lag = stale_prob, max_lag
        self.shift_px, self.brightness, self.shift_labels = shift_px, brightness, shift_labels
        self.targets = targets
        # The model's proprioception input (observation.state's dims), with Gaussian noise of
        # `proprio_noise_m` on its positions so the image keeps its say.
        self.proprio_dims, self.proprio_noise_m = tuple(proprio_dims), proprio_noise_m
        self.rng = np.random.default_rng(seed)

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def sample(self):
        idx = self.rng.integers(0, len(self.steps), self.batch_size)
        stale = self.rng.random(self.batch_size) < self.stale_prob
        lags = self.rng.integers(1, self.max_lag + 1, self.batch_size)
        items = []
        for i, s_, lag in zip(idx, stale, lags):
            step = self.steps[i]
            src = self.episodes[step.episode][step.t - lag] if s_ and step.t >= lag else None
            items.append((step, src))
        augment = None
        if self.shift_labels and self.shift_px:
            # The boxes and gripper points move with the image: a layout is no longer one
            # fixed text to remember.
            moves = self.rng.integers(-self.shift_px, self.shift_px + 1, (len(items), 2))
            scale = BOX_IMAGE_PX / IMAGE_PX

            def moved(step, mx, my):
                return step and replace(step, reasoning=shift_trace(step.reasoning, mx * scale,
                                                                    my * scale))
            items = [(moved(step, mx, my), moved(src, mx, my))
                     for (step, src), (mx, my) in zip(items, moves)]
            queue = iter(moves)
            augment = lambda img: augment_image(img, self.rng, self.shift_px, self.brightness,
                                                next(queue))
        elif self.shift_px or self.brightness:
            augment = lambda img: augment_image(img, self.rng, self.shift_px, self.brightness)
        flipped = [False] * len(items)
        if self.side_flip:
            full = self.side_flip_full
            for b, (draw, (step, src)) in enumerate(zip(self.rng.random(len(items)), items)):
                trace = flip_side(step.reasoning, full) if src is None and draw < self.side_flip \
                    else None
                if trace is not None:
                    action = mirror_y(step.action_norm, self.action_stats) if full else \
                        step.action_norm
                    items[b] = (replace(step, reasoning=trace, action_norm=action), None)
                    flipped[b] = True
        batch = collate(self.enc, items, augment, self.targets, self.proprio_dims, flipped,
                        self.side_flip_full)
        if self.proprio_dims and self.proprio_noise_m:
            import torch
            noise = self.rng.normal(0.0, self.proprio_noise_m, tuple(batch["proprio"].shape))
            noise[:, [i for i, d in enumerate(self.proprio_dims) if d not in POSITION_DIMS]] = 0.0
            batch["proprio"] += torch.from_numpy(noise.astype(np.float32))
        return batch


def augment_image(img: np.ndarray, rng: np.random.Generator, shift_px: int,
                  brightness: float, move: tuple[int, int] | None = None) -> np.ndarray:
    """A random shift of up to `shift_px` each way (edge-padded, the size kept; `move`: the
    content's shift (dx, dy) in pixels instead of a random one) and a brightness factor in
    1 +- `brightness`; uint8 in, uint8 out."""
    out = img
    if shift_px:
        if move is None:  # a crop's offset (dx, dy) of the padded image, as the content's move
            dy, dx = rng.integers(0, 2 * shift_px + 1, 2)
            move = (shift_px - int(dx), shift_px - int(dy))
        out = shift_image(img, move)  # the reasoner's own (policy.heads_shift_px)
    if brightness:
        factor = 1.0 + rng.uniform(-brightness, brightness)
        out = np.clip(out.astype(np.float32) * factor, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out)


_POINTS_RE = re.compile(r"\[([-\d,\s]+)\]")


def shift_trace(reasoning: str, dx_px: float, dy_px: float) -> str:
    """The trace with its VISIBLE OBJECTS boxes and GRIPPER POSITION points moved by (dx, dy)
    pixels of the 256 px label frame (clipped to it): the labels of an image shifted so."""
    def move(m):
        nums = [int(v) for v in m.group(1).split(",") if v.strip()]
        out = [int(np.clip(round(v + (dx_px if i % 2 == 0 else dy_px)), 0, BOX_IMAGE_PX - 1))
               for i, v in enumerate(nums)]
        return "[" + ", ".join(str(v) for v in out) + "]"
    points = (ecot.VISIBLE, ecot.GRIPPER)
    return ecot.format_trace([(tag, _POINTS_RE.sub(move, text) if tag in points else text)
                              for tag, text in ecot.parse_trace(reasoning).steps])


SIDE_FLIP_MIN_PX = 4  # a flipped target is this far from the gripper's column at least (the
                      # labels' 1.5 cm sideways threshold is ~2 px of the 256 px frame)
_ARTICLES = ("a ", "an ", "the ")


def _target_box(trace: "ecot.Trace") -> tuple[int, str] | None:
    """(index in VISIBLE OBJECTS, sideways side named) of the object MOVE REASONING names the
    sideways side of, or None: no side named, no "X is ..." sentence, or X not listed exactly
    once by name."""
    move = trace.get(ecot.MOVE_REASONING)
    side = ecot.relation_words(move)[1]
    if side is None or " is " not in move:
        return None
    noun = move.split(" is ", 1)[0].strip()
    noun = noun[4:] if noun.lower().startswith("the ") else noun
    boxes = ecot.parse_boxes(trace.get(ecot.VISIBLE))
    bare = [next((n[len(a):] for a in _ARTICLES if n.lower().startswith(a)), n) for n, _ in boxes]
    hits = [i for i, n in enumerate(bare) if n == noun]
    return (hits[0], side) if len(hits) == 1 else None


_LEFT_RIGHT = re.compile(r"\b(left|right)\b")


def _swap_left_right(text: str) -> str:
    return _LEFT_RIGHT.sub(lambda m: "right" if m.group(1) == "left" else "left", text)


def flip_side(reasoning: str, full: bool = False) -> str | None:
    """The trace with its target's VISIBLE OBJECTS box mirrored about the column of the
    gripper's first GRIPPER POSITION point and MOVE REASONING's sideways side swapped to match
    ("to the left of" <-> "to the right of"; the left is the image's larger x): a trace whose
    side word follows from the two points it has written, not from the image. The rest of the
    text is kept; with `full`, the rest of the sideways world is mirrored too: the gripper's
    next points about its first one, and left <-> right in the move MOVE REASONING ends with and
    in MOVE (`mirror_y` mirrors the action to match). None where no flip is clean: MOVE
    REASONING names no sideways side, its target is not listed exactly once by name (two red
    cubes), the box's centre is not on the named side of the gripper's column by
    `SIDE_FLIP_MIN_PX`, or the mirrored box (with `full`, a mirrored point) leaves the frame."""
    trace = ecot.parse_trace(reasoning)
    points = ecot.parse_gripper(trace.get(ecot.GRIPPER))
    target = _target_box(trace)
    if target is None or not points:
        return None
    index, side = target
    neg, pos = ecot.RELATION_PAIRS[1]
    visible, move = trace.get(ecot.VISIBLE), trace.get(ecot.MOVE_REASONING)
    boxes = ecot.parse_boxes(visible)
    x1, y1, x2, y2 = boxes[index][1]
    gap = (x1 + x2) / 2 - points[0][0]
    if abs(gap) < SIDE_FLIP_MIN_PX or (gap > 0) != (side == pos):
        return None
    shift = -int(round(2 * gap))
    if not (0 <= x1 + shift and x2 + shift <= BOX_IMAGE_PX - 1):
        return None
    lists = iter(range(len(boxes)))
    mirrored = [x1 + shift, y1, x2 + shift, y2]

    def box(m):
        return ("[" + ", ".join(str(v) for v in mirrored) + "]" if next(lists) == index
                else m.group(0))
    head, so, tail = move.partition(", so ")
    other = neg if side == pos else pos
    texts = {ecot.VISIBLE: _POINTS_RE.sub(box, visible),
             ecot.MOVE_REASONING: head.replace(side, other, 1) + so +
             (_swap_left_right(tail) if full else tail)}
    if full:
        x0 = points[0][0]
        path = [(2 * x0 - x if k else x, y) for k, (x, y) in enumerate(points)]
        if not all(0 <= x <= BOX_IMAGE_PX - 1 for x, _ in path):
            return None
        texts[ecot.GRIPPER] = "[" + ", ".join(str(v) for p in path for v in p) + "]"
        texts[ecot.MOVE] = _swap_left_right(trace.get(ecot.MOVE))
    return ecot.format_trace([(tag, texts.get(tag, text)) for tag, text in trace.steps])


def mirror_y(action_norm: np.ndarray, stats: ActionStats) -> np.ndarray:
    """The normalised action with its y (base frame, sideways) move mirrored: -y in metres,
    normalised again with the same statistics (so clipped to the bins' [-1, 1]).
    The rest is kept: the twin's no-turn demonstrations hardly roll or yaw, so their mirror is
    left out."""
    out = np.array(action_norm, np.float32, copy=True)
    out[1] = stats.normalize(-stats.unnormalize(action_norm))[1]
    return out


def flipped_labels(enc: "Encoder", ids: list[int], labels: list[int], groups: list[int],
                   full_trace: str | None = None) -> list[int]:
    """A side-flipped example's labels (`flip_side`): none on VISIBLE OBJECTS (its mirrored
    box is not the image's) nor after MOVE REASONING's sideways side word (the move and the
    action follow the image's side); ValueError where the encoded trace has no such word.
    `full_trace` (the trace of a `flip_side(..., full=True)`, whose move and action follow the
    flipped side): every label but those on the mirrored box's four numbers is kept."""
    visible = GROUP_INDEX[ecot.VISIBLE]
    if full_trace is not None:
        trace = ecot.parse_trace(full_trace)
        target = _target_box(trace)
        if target is None:
            raise ValueError("a fully side-flipped trace whose MOVE REASONING names no "
                             "sideways side of an object listed once")
        text = trace.get(ecot.VISIBLE)
        match = list(_POINTS_RE.finditer(text))[target[0]]
        masked = set(enc.token_indices(text, match.start(1), match.end(1)))
        k = ids.index(enc.tag_id[ecot.VISIBLE]) + 1  # VISIBLE OBJECTS' text starts here
        return [IGNORE if j - k in masked else lab for j, lab in enumerate(labels)]
    sideways = set(enc.side_ids[2:4])  # the pairs are per axis x, y, z: y's two words
    move = GROUP_INDEX[ecot.MOVE_REASONING]
    k = next((j for j, (t, g) in enumerate(zip(ids, groups)) if g == move and t in sideways),
             None)
    if k is None:
        raise ValueError("a side-flipped trace whose MOVE REASONING has no sideways side word")
    return [IGNORE if g == visible or j > k else lab
            for j, (lab, g) in enumerate(zip(labels, groups))]


POSITION_DIMS = OBSERVATION_STATE_DIMS[:3]  # observation.state's TCP x, y, z (m)


def collate(enc: Encoder, items, augment=None, targets: AuxTargets | None = None,
            proprio_dims: tuple[int, ...] = (), flipped: list[bool] | None = None,
            flip_full: bool = False):
    """Right-padded tensors: input_ids, attention_mask, labels, groups, pixel_values (each image
    through `augment`, uint8 HxWx3 -> same, when given), per `targets` the patch_labels
    [B, grid**2] of each example's own image and its standardised state [B, len(state_dims)],
    and with `proprio_dims` the model's raw proprioception input `proprio` [B, len(dims)].
    `flipped`: per item, whether its trace is side-flipped (`flipped_labels`); `flip_full`:
    those are `flip_side(..., full=True)` traces."""
    import torch
    from agent.reasoner.models.twin import preprocess
    seqs = [enc.encode(step, src) for step, src in items]
    for b, flip in enumerate(flipped or []):
        if flip:
            i, l, g = seqs[b]
            full = items[b][0].reasoning if flip_full else None
            seqs[b] = (i, flipped_labels(enc, i, l, g, full), g)
    n = max(len(s[0]) for s in seqs)
    pad = enc.tok.pad_token_id
    ids = torch.full((len(seqs), n), pad, dtype=torch.long)
    labels = torch.full((len(seqs), n), IGNORE, dtype=torch.long)
    groups = torch.full((len(seqs), n), -1, dtype=torch.long)
    mask = torch.zeros((len(seqs), n), dtype=torch.long)
    for b, (i, l, g) in enumerate(seqs):
        ids[b, :len(i)] = torch.tensor(i)
        labels[b, :len(l)] = torch.tensor(l)
        groups[b, :len(g)] = torch.tensor(g)
        mask[b, :len(i)] = 1
    augment = augment or (lambda img: img.copy())
    pixels = torch.cat([preprocess(augment(decode_image(step.image_jpeg))) for step, _ in items])
    batch = {"input_ids": ids, "attention_mask": mask, "labels": labels, "groups": groups,
             "pixel_values": pixels}
    t = targets or AuxTargets()
    if t.box_classes:
        batch["patch_labels"] = torch.from_numpy(np.stack(
            [patch_labels(step.reasoning, t.box_classes, t.grid, t.gripper_class)
             for step, _ in items]))
    if t.box_classes and t.points:
        pts = [point_targets(step.reasoning, t.box_classes, t.grid, t.gripper_class)
               for step, _ in items]
        batch["points"] = torch.from_numpy(np.stack([p.offsets for p in pts]))
        batch["point_mask"] = torch.from_numpy(np.stack([p.mask for p in pts]))
        batch["extents"] = torch.from_numpy(np.stack([p.extents for p in pts]))
    if t.state_mean is not None:
        if any(step.state is None for step, _ in items):
            raise ValueError("the state head needs observation.state in every recorded step")
        x = np.stack([step.state[list(t.state_dims)] for step, _ in items])
        batch["state"] = torch.from_numpy(((x - t.state_mean) / t.state_std).astype(np.float32))
    if proprio_dims:
        if any(step.state is None for step, _ in items):
            raise ValueError("a policy with proprioception needs observation.state in every "
                             "recorded step")
        batch["proprio"] = torch.from_numpy(np.stack(
            [step.state[list(proprio_dims)] for step, _ in items]).astype(np.float32))
    return batch
