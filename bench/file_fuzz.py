"""Seeded corruption of episode MCAP files and what each reader makes of them (no rclpy needed to read).

    corrupt_file(path, rng, kind, out) -> (out, description)
    fuzz_files(good, n, seed, folder, task="goal_nav") -> {READER: {KIND: counts}}
    craft_file(path, rng, kind, out) -> (out, description)
    craft_files(good, seed, folder, task="goal_nav") -> {READER: {CRAFTED KIND: counts}}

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

CRAFTED kinds are well-formed files (every CRC valid, metadata consistent) that are not what the
recorder writes, so only the layout checks can refuse them, and a finished file with a damaged
footer: ``schema_text`` (one schema's definition text changed: a comment line added, a float64
made float32, its last character dropped), ``renamed_topic`` (one of the five channels renamed),
``extra_channel`` (a sixth channel, with or without messages), ``footer_length`` (the footer
record's length field changed: the file no longer looked finished and was replayed as a prefix,
exit 0). Each must be ``rejected`` by both readers: ``partial`` and ``applied`` 0 (never read in
part). ``duplicate``: every good file copied under another name and into a second folder, the
learner reading both folders with one EpisodeIndex (what RolloutLearner keeps): ``rejected`` the
copies skipped as the same episode, ``applied`` a copy ingested again (must be 0); replay reads
each copy whole (``identical``).

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=87 python bench/file_fuzz.py [--n 200] [--seed 0] [--crafted 3]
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
CRAFTED = ("schema_text", "renamed_topic", "extra_channel", "footer_length")
READERS = ("replay", "learner")
OUTCOMES = ("sent", "rejected", "identical", "partial", "applied")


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


def _rewrite(source, out, topics=None, definition=None, extra_messages=0) -> Path:
    """Write ``source``'s episode again through EpisodeWriter (valid CRCs, consistent metadata) with
    ``topics`` ({old topic: new topic}, or new topics: type added), ``definition(type_name, text) -> text``
    for the schema texts, and ``extra_messages`` step messages copied onto the first added topic."""
    from mcap.reader import make_reader
    from safeplan_sim import mcap_io
    recorded = mcap_io.read_file(source)
    with open(source, "rb") as stream:
        summary = make_reader(stream).get_summary()
    types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    renamed = {old: new for old, new in (topics or {}).items() if old in types}
    added = {topic: kind for topic, kind in (topics or {}).items() if topic not in types}
    channels = {renamed.get(topic, topic): kind for topic, kind in types.items()} | added
    original = mcap_io.message_definition
    if definition is not None:
        mcap_io.message_definition = lambda type_name: definition(type_name, original(type_name))
    try:
        with mcap_io.EpisodeWriter(out, channels, recorded.custom) as writer:
            for message in recorded.messages:
                writer.write_cdr(renamed.get(message.topic, message.topic), message.cdr, message.log_time_ns)
            steps = [m for m in recorded.messages if m.type == mcap_io.STEP]
            for message in steps[:extra_messages]:
                writer.write_cdr(next(iter(added)), message.cdr, message.log_time_ns)
    finally:
        mcap_io.message_definition = original
    return Path(out)


def craft_file(path, rng: np.random.Generator, kind: str, out) -> tuple[Path, str]:
    """Write a well-formed file that is not what the recorder writes (or a finished file whose footer
    length is damaged) to ``out``; returns (out, what was done)."""
    from safeplan_sim.mcap_io import ACTION, MAGIC, STEP, TOPIC_TYPES, _FOOTER
    out = Path(out)
    if kind == "schema_text":
        target = sorted(set(TOPIC_TYPES.values()))[int(rng.integers(0, 4))]
        how = ("a comment line added", "a float64 made float32", "its last character dropped")[int(rng.integers(0, 3))]
        change = {"a comment line added": lambda t: t + "\n# edited\n",
                  "a float64 made float32": lambda t: t.replace("float64", "float32", 1),
                  "its last character dropped": lambda t: t[:-1]}[how]
        _rewrite(path, out, definition=lambda name, text: change(text) if name == target else text)
        return out, f"schema {target}: {how}"
    if kind == "renamed_topic":
        name = list(TOPIC_TYPES)[int(rng.integers(0, len(TOPIC_TYPES)))]
        new = ("/" + name + "s", "/" + name.upper(), "/robot9/" + name + "_x")[int(rng.integers(0, 3))]
        _rewrite(path, out, topics={"/" + name: new})
        return out, f"/{name} renamed {new}"
    if kind == "extra_channel":
        topic, kind_name, n = (("/extra_step", STEP, 3), ("/robot0/executed_action", ACTION, 0),
                               ("/step_debug", STEP, 0))[int(rng.integers(0, 3))]
        _rewrite(path, out, topics={topic: kind_name}, extra_messages=n)
        return out, f"extra channel {topic} ({kind_name.rsplit('/', 1)[-1]}, {n} messages)"
    if kind == "footer_length":
        data = bytearray(Path(path).read_bytes())
        at = len(data) - len(MAGIC) - _FOOTER.size + 1  # the footer record's uint64 length
        length = int(rng.choice([0, 19, 21, 2**32, int(rng.integers(22, 2**40))]))
        data[at:at + 8] = length.to_bytes(8, "little")
        out.write_bytes(bytes(data))
        return out, f"footer length 20 -> {length}"
    raise ValueError(f"unknown crafted kind {kind!r}; one of {', '.join(CRAFTED)}")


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
    table = {r: {k: dict.fromkeys(OUTCOMES, 0) for k in kinds} for r in READERS}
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


def craft_files(good, seed: int, folder, task: str = "goal_nav", per_file: int = 3, examples: list | None = None) -> dict:
    """``per_file`` crafted files of every CRAFTED kind from each ``good`` file (seeded), read by both
    readers, and the ``duplicate`` case: {READER: {KIND: {"sent", "rejected", "identical", "partial",
    "applied"}}}; ``examples`` collects (reader, kind, description, outcome, path) of every outcome other
    than ``rejected`` for the crafted kinds."""
    from safeplan_learner.recorded.episodes import EpisodeIndex, finished_episode_files, load_episode, load_episodes
    from safeplan_sim.replay import read_recording
    rng, folder = np.random.default_rng(seed), Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sizes = task_sizes(task)
    good = [Path(p) for p in good]
    originals = {p: (read_recording(p), load_episode(p, *sizes)) for p in good}
    table = {r: {k: dict.fromkeys(OUTCOMES, 0) for k in (*CRAFTED, "duplicate")} for r in READERS}
    for kind in CRAFTED:
        for i, source in enumerate(good * per_file):
            path, text = craft_file(source, rng, kind, folder / f"episode_{i:06d}.mcap")
            for reader in READERS:
                outcome = (_replay_outcome(originals[source][0], path) if reader == "replay"
                           else _learner_outcome(originals[source][1], path, sizes))
                table[reader][kind]["sent"] += 1
                table[reader][kind][outcome] += 1
                if outcome != "rejected" and examples is not None:
                    examples.append((reader, kind, text, outcome, str(path)))
            path.unlink()
    first, second = folder / "first", folder / "second"  # each good file, a copy under another name, one in a 2nd folder
    copies = []
    for directory in (first, second):
        directory.mkdir()
    for i, source in enumerate(good):
        (first / source.name).write_bytes(source.read_bytes())
        for target in (first / f"episode_{900000 + i:06d}.mcap", second / source.name):
            target.write_bytes(source.read_bytes())
            copies.append((target, source))
    index = EpisodeIndex()
    episodes, skipped = load_episodes(finished_episode_files([first, second]), *sizes[:3], action_space=sizes[3],
                                      index=index)
    learner, replay = table["learner"]["duplicate"], table["replay"]["duplicate"]
    # applied: a copy ingested a second time, or an original not ingested once
    learner.update(sent=len(copies), rejected=index.duplicates,
                   applied=len(copies) - index.duplicates + abs(len(episodes) - len(good)))
    for path, source in copies:
        replay["sent"] += 1
        replay[_replay_outcome(originals[source][0], path)] += 1
    return table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=4, help="good files recorded first")
    parser.add_argument("--crafted", type=int, default=3, help="files of each crafted kind per good file")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from episode_helpers import record_episodes
    with tempfile.TemporaryDirectory() as tmp:
        good = record_episodes(Path(tmp) / "good", episodes=args.episodes, max_episode_steps=150, copies=2, seed=args.seed)
        examples: list = []
        table = fuzz_files(good, args.n, args.seed, Path(tmp) / "bad", examples=examples)
        crafted_examples: list = []
        crafted = craft_files(good, args.seed, Path(tmp) / "crafted", per_file=args.crafted, examples=crafted_examples)
    for reader in READERS:
        table[reader].update(crafted[reader])
    for reader, rows in table.items():
        for kind, row in rows.items():
            print(f"{reader:8s} {kind:13s} " + "  ".join(f"{k} {v}" for k, v in row.items()))
    for example in examples[:10]:
        print("APPLIED:", *example)
    for example in crafted_examples[:10]:
        print("NOT REFUSED:", *example)
    print(json.dumps({"files": table}))
    bad = any(row["applied"] for rows in table.values() for row in rows.values())
    in_part = any(table[r][k]["partial"] or table[r][k]["identical"] for r in READERS for k in CRAFTED)
    return 1 if bad or in_part else 0


if __name__ == "__main__":
    sys.exit(main())
