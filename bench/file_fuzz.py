"""Seeded corruption of episode MCAP files and what each reader makes of them (no rclpy needed to read).

    corrupt_file(path, rng, kind, out) -> (out, description)
    fuzz_files(good, n, seed, folder, task="goal_nav") -> {READER: {KIND: counts}}

KINDS: ``truncate`` (cut at a random offset), ``flip1`` (one byte XORed with a random non-zero
value at a random position), ``flip16`` (16 distinct random positions, each XORed). Readers:
``replay`` (safeplan_sim.replay.read_recording + validate: what ``safeplan replay`` and
``--verify`` / ``--video`` read) and ``learner`` (safeplan_learner.recorded.episodes.load_episode with the
task's sizes and action space: what learner_node trains on). Counts per (reader, kind):

* ``sent``: corrupted files read;
* ``rejected``: a ValueError of one line that starts with the corrupted file's path;
* ``identical``: returned exactly the original's data (the damage hit bytes no data depends on);
* ``partial``: (replay only) a file without its end read up to where it breaks, with the one-line
  ``problem`` naming the file, and every message returned is one of the original's, unchanged;
* ``applied``: anything else -- different data returned silently, a multi-line or unnamed error,
  another exception. Must be 0.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=87 python bench/file_fuzz.py [--n 200] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

KINDS = ("truncate", "flip1", "flip16")
READERS = ("replay", "learner")


def corrupt_file(path, rng: np.random.Generator, kind: str, out) -> tuple[Path, str]:
    """Write a corrupted copy of ``path`` to ``out``; returns (out, what was done)."""
    data = bytearray(Path(path).read_bytes())
    if kind == "truncate":
        cut = int(rng.integers(0, len(data)))
        data, text = data[:cut], f"cut at byte {cut} of {len(data)}"
    elif kind in ("flip1", "flip16"):
        count = 1 if kind == "flip1" else 16
        positions = sorted(int(p) for p in rng.choice(len(data), size=count, replace=False))
        for position in positions:
            data[position] ^= int(rng.integers(1, 256))
        text = f"{count} byte(s) flipped at {positions[:4]}{' ...' if count > 4 else ''}"
    else:
        raise ValueError(f"unknown corruption {kind!r}; one of {', '.join(KINDS)}")
    out = Path(out)
    out.write_bytes(bytes(data))
    return out, text


def _one_line_naming(error: BaseException, path: Path) -> bool:
    text = str(error)
    return isinstance(error, ValueError) and "\n" not in text and text.startswith(str(path))


def _replay_outcome(original, path: Path) -> str:
    from safeplan_sim.replay import read_recording, validate
    try:
        recording = read_recording(path)
        validate(recording)
    except Exception as error:  # noqa: BLE001 - classified
        return "rejected" if _one_line_naming(error, path) else "applied"
    if recording.problem is None:
        same = recording.messages == original.messages and recording.metadata == original.metadata
        return "identical" if same else "applied"
    if "\n" in recording.problem or not recording.problem.startswith(str(path)):
        return "applied"
    have, want = Counter(recording.messages), Counter(original.messages)
    custom = original.metadata.get("custom_data")
    metadata_ok = recording.metadata in ({}, original.metadata, {"custom_data": custom})
    return "partial" if metadata_ok and not (have - want) else "applied"


def _same_rollout(a, b) -> bool:
    for field in a._fields:
        if field == "path":
            continue
        x, y = getattr(a, field), getattr(b, field)
        if isinstance(x, np.ndarray):
            if x.shape != y.shape or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _learner_outcome(original, path: Path, sizes) -> str:
    from safeplan_learner.recorded.episodes import load_episode
    try:
        episode = load_episode(path, *sizes)
    except Exception as error:  # noqa: BLE001 - classified
        return "rejected" if _one_line_naming(error, path) else "applied"
    return "identical" if _same_rollout(episode, original) else "applied"


def task_sizes(task: str):
    """(feature_dim, default_action, obs_dim, action_space) as the learner reads a task's files."""
    import safeplan_sim
    from safeplan_sim.lockstep import safe_default_action
    env = safeplan_sim.make_task(task).unwrapped
    sizes = (env.feature_size, np.atleast_1d(np.asarray(safe_default_action(env), dtype=np.float64)),
             env.observation_space.shape[0], env.action_space)
    env.close()
    return sizes


def fuzz_files(good, n: int, seed: int, folder, task: str = "goal_nav", kinds=KINDS, examples: list | None = None) -> dict:
    """Corrupt ``n`` copies of the ``good`` files (cycling through them and ``kinds``, seeded) into
    ``folder`` and read each with every reader: {READER: {KIND: {"sent", "rejected", "identical",
    "partial", "applied"}}}. ``examples`` collects (reader, kind, description, outcome, message) of
    every ``applied`` outcome (for the report)."""
    from safeplan_learner.recorded.episodes import load_episode
    from safeplan_sim.replay import read_recording
    rng, folder = np.random.default_rng(seed), Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sizes = task_sizes(task)
    good = [Path(p) for p in good]
    originals = {p: (read_recording(p), load_episode(p, *sizes)) for p in good}
    table = {r: {k: dict.fromkeys(("sent", "rejected", "identical", "partial", "applied"), 0) for k in kinds}
             for r in READERS}
    for i in range(n):
        source, kind = good[i % len(good)], kinds[(i // len(good)) % len(kinds)]
        path, text = corrupt_file(source, rng, kind, folder / f"episode_{i:06d}.mcap")
        for reader in READERS:
            outcome = (_replay_outcome(originals[source][0], path) if reader == "replay"
                       else _learner_outcome(originals[source][1], path, sizes))
            row = table[reader][kind]
            row["sent"] += 1
            row[outcome] += 1
            if outcome == "applied" and examples is not None:
                examples.append((reader, kind, text, str(path)))
        path.unlink()
    return table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=4, help="good files recorded first")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from episode_helpers import record_episodes
    with tempfile.TemporaryDirectory() as tmp:
        good = record_episodes(Path(tmp) / "good", episodes=args.episodes, max_episode_steps=150, copies=2, seed=args.seed)
        examples: list = []
        table = fuzz_files(good, args.n, args.seed, Path(tmp) / "bad", examples=examples)
    for reader, rows in table.items():
        for kind, row in rows.items():
            print(f"{reader:8s} {kind:9s} " + "  ".join(f"{k} {v}" for k, v in row.items()))
    for example in examples[:10]:
        print("APPLIED:", *example)
    print(json.dumps({"files": table}))
    return 1 if any(row["applied"] for rows in table.values() for row in rows.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
