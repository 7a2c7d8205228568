"""Writes replay logs with dopamine-rl's own OutOfGraphReplayBuffer, logged the
way the DQN Replay Dataset's logger did, plus the counts a reader must find
(tests/dopamine_logs.rs compares `build_from_replay_dir` with them).

Run by hand, in a venv with the real TensorFlow (dopamine's buffer module
imports it, and its `save` writes through `tf.io.gfile`):

    python3 -m venv /work/venvs/tf
    /work/venvs/tf/bin/pip install tensorflow-cpu==2.21.0 gin-config==0.5.0
    /work/venvs/tf/bin/pip install --no-deps dopamine-rl==4.1.2
    /work/venvs/tf/bin/python crates/replay/tests/data/make_dopamine_logs.py

The logger: after every `add()` call it checks whether the buffer's cursor
stands at slot capacity - 1 and, if so, saves a checkpoint numbered by how
many it saved before; at the end of training it saves one more with
`add_count` replaced by the cursor. Dopamine's `add()` writes three zero
padding transitions before an episode's first one, inside that one call, so
the check can step over a trigger: that cycle is never logged.

Runs written (capacity 64, stack size 4 as in the dataset, 2x2 observations
to keep the files small):
- `regular`: no trigger skipped, with the final cursor checkpoint;
- `skipped`: one trigger skipped between two regular checkpoints;
- `skipped_last`: one trigger skipped after the last regular checkpoint, so
  only the final cursor checkpoint follows the lost cycle;
- `no_final`: no final checkpoint (the run stopped after a regular one).

The expected counts come from the transitions as they were added, not from
the logs: a transition is logged if it was in the buffer at some save; an
episode (the transitions up to and including a terminal, its padding first)
counts when all of it is logged and so is the terminal before it (else a
reader cannot see where it starts). Returns are summed, rounded half away
from zero and clamped to the class grid -20..99.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile

import numpy as np
from dopamine.tf.replay_memory.circular_replay_buffer import OutOfGraphReplayBuffer

CAPACITY = 64
STACK = 4
OBS = (2, 2)
EXPERT_FRACTION = 0.1
RETURN_MIN, NUM_RETURNS = -20, 120
HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "dopamine")


def episodes_for(seed: int, cycles: float):
    """Random episodes of ~`cycles` x capacity transitions (lengths 1..30,
    rewards in {-1, 0, 1})."""
    rng = np.random.default_rng(seed)
    total, eps = 0, []
    while total < cycles * CAPACITY:
        n = int(rng.integers(1, 31))
        rewards = rng.choice([-1.0, 0.0, 0.0, 1.0, 1.0], size=n)
        eps.append(rewards)
        total += n + STACK - 1
    return eps


def log_run(episodes, final: bool, cut: int, log_dir: str):
    """Plays `episodes` (their first `cut` transitions) into a
    dopamine buffer, logging it; returns the ground truth."""
    buf = OutOfGraphReplayBuffer(
        observation_shape=OBS,
        stack_size=STACK,
        replay_capacity=CAPACITY,
        batch_size=1,
        # save() deletes the file `checkpoint_duration` saves older; keep all
        checkpoint_duration=10**9,
    )
    stream = []  # (reward, terminal) of every transition, padding included
    saves = []  # add_count at each save (the true one)
    skipped = []  # cycles whose trigger was stepped over
    log_count = 0
    added = 0
    for rewards in episodes:
        for j, r in enumerate(rewards):
            if added >= cut:
                break
            term = int(j == len(rewards) - 1)
            before = int(buf.add_count)
            obs = np.full(OBS, (added * 7) % 256, dtype=np.uint8)
            buf.add(obs, int(added % 18), np.float32(r), term)
            added += 1
            after = int(buf.add_count)
            if before == 0 or stream and stream[-1][1] == 1:
                stream.extend([(0.0, 0)] * (STACK - 1))
            stream.append((float(r), term))
            assert len(stream) == after, (len(stream), after)
            # a trigger add_count = m C + C - 1 passed inside this call but not at its end
            for a in range(before + 1, after):
                if a % CAPACITY == CAPACITY - 1:
                    skipped.append(a // CAPACITY)
            if after % CAPACITY == CAPACITY - 1:
                buf.save(log_dir, log_count)
                log_count += 1
                saves.append(after)
    if final and int(buf.add_count) % CAPACITY != CAPACITY - 1:
        true_count = buf.add_count
        buf.add_count = np.array(buf.cursor())
        buf.save(log_dir, log_count)
        buf.add_count = true_count
        log_count += 1
        saves.append(int(true_count))
    return stream, saves, skipped, log_count


def truth(stream, saves, skipped):
    n_all = len(stream)
    logged = np.zeros(n_all, dtype=bool)
    for a in saves:
        logged[max(0, a - CAPACITY) : a] = True
    # checkpoint 0's slot C-1 was never written: nothing to mark
    episodes, start = [], 0
    for i, (_, t) in enumerate(stream):
        if t == 1:
            episodes.append((start, i + 1))
            start = i + 1
    counted, dropped, fragments = [], [], 0
    for s, e in episodes:
        seen = logged[s:e].all() and (s == 0 or logged[s - 1])
        if seen:
            counted.append(sum(min(1.0, max(-1.0, stream[i][0])) for i in range(s, e)))
        elif e <= saves[-1] and logged[s:e].any():
            dropped.append(int(logged[s:e].sum()))
            # each run of logged transitions is a part a reader sees
            part = logged[s:e].astype(int)
            fragments += int(part[0]) + int((np.diff(part) == 1).sum())
    end = saves[-1]
    last_cut = max([e for s, e in episodes if e <= end] + [0])
    unlogged = np.flatnonzero(~logged[:end])
    if len(unlogged):
        last_cut = max(last_cut, int(unlogged[-1]) + 1)
    n = [0] * NUM_RETURNS
    n_expert = [0] * NUM_RETURNS
    x = EXPERT_FRACTION * len(counted)
    experts = round(x) if abs(x - round(x)) <= 1e-9 * max(x, 1.0) else math.ceil(x)
    for idx, ret in enumerate(counted):
        r = math.floor(abs(ret) + 0.5) * (1 if ret >= 0 else -1)
        k = min(max(int(r) - RETURN_MIN, 0), NUM_RETURNS - 1)
        n[k] += 1
        if idx >= len(counted) - experts:
            n_expert[k] += 1
    lost = int((~logged[: saves[-1]]).sum())
    return {
        "episodes": len(counted),
        "expert_episodes": experts,
        "n": n,
        "n_expert": n_expert,
        "skipped_cycles": skipped,
        # transitions never in any saved buffer, up to the last save
        "lost_transitions": lost,
        # logged transitions of episodes that touch lost data (not the
        # trailing episode after the last save)
        "dropped_fragment_transitions": sum(dropped),
        "dropped_fragments": fragments,
        # logged transitions up to the last save, and those after the last
        # terminal (and after the last lost one): the trailing episode
        "transitions": int(logged[:end].sum()),
        "trailing_incomplete_transitions": end - last_cut,
        "checkpoints": len(saves),
    }


def find(pred, cycles, final):
    for seed in range(10_000):
        eps = episodes_for(seed, cycles)
        # training stops inside the last episode
        cut = sum(len(e) for e in eps) - 3
        with tempfile.TemporaryDirectory() as d:
            stream, saves, skipped, _ = log_run(eps, final, cut, d)
        if pred(stream, saves, skipped):
            return seed, eps, cut
    raise SystemExit("no seed fits")


def main() -> int:
    C = CAPACITY
    runs = {
        "regular": find(lambda st, sv, sk: not sk and len(st) % C not in (C - 1, 0), 8, True),
        # the skip in the middle, a regular checkpoint after it
        "skipped": find(
            lambda st, sv, sk: len(sk) == 1 and 2 <= sk[0] <= 5 and len(st) // C > sk[0] + 1
            and len(st) % C not in (C - 1, 0),
            8,
            True,
        ),
        # the skip after the last regular checkpoint: the final one follows it
        "skipped_last": find(
            lambda st, sv, sk: len(sk) == 1 and sk[0] == len(st) // C - 1 and len(st) % C > 2,
            8,
            True,
        ),
        "no_final": find(lambda st, sv, sk: not sk, 7, False),
    }
    if os.path.isdir(OUT):
        shutil.rmtree(OUT)
    expected = {}
    for name, (seed, eps, cut) in runs.items():
        d = os.path.join(OUT, name)
        os.makedirs(d)
        stream, saves, skipped, count = log_run(eps, name != "no_final", cut, d)
        # dopamine >= 3 also pickles `episode_end_indices`; the dataset's files
        # (dopamine 2) have no such file, and a reader ignores it anyway
        for f in os.listdir(d):
            if f.startswith("episode_end_indices"):
                os.remove(os.path.join(d, f))
        t = truth(stream, saves, skipped)
        t["seed"] = seed
        t["final_checkpoint"] = name != "no_final"
        expected[name] = t
        print(name, "seed", seed, "checkpoints", count, "skipped", skipped, file=sys.stderr)
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1, sort_keys=True)
        f.write("\n")
    import dopamine
    import tensorflow as tf

    print("dopamine-rl", getattr(dopamine, "__version__", "?"), "tensorflow", tf.__version__, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
