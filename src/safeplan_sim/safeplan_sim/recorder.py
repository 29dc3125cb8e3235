"""Routes the copies of each batched safeplan message into one MCAP file per episode (no rclpy).

The recorder node splits every StepBatch / ActionBatch / InterventionBatch / PolicyInfoBatch
by copy, serialises each copy's own message (Step, Action, Intervention, PolicyInfo) and
hands ``add(topic, copy, episode, step, cdr, log_time_ns, final)`` the bytes and ids. A file
holds one copy's episode; a message goes to the file of its episode.

Every message is validated before it is stored (record_checks.check_message: the readers'
decoders, the nodes' rules of safeplan_shield.messaging.messages with the task's feature, observation
and action sizes, the learner's magnitudes and action space), so one bad message is dropped
and counted by cause (``malformed``, ``non_finite``, ``wrong_size``, ``out_of_range``) and the
episode it came in stays recorded, complete and trainable. The ids given must be the
message's (``bad_id``); ``final`` is read from the message itself. The sizes come from
``limits`` (default: the ``task`` of custom_data; with none, each episode's first step and
action fix its sizes).

Files open only in the sim's sequence (lockstep.LockstepSim: copy k of K runs episodes k,
k + K, k + 2K, ...; an id off that scheme is ``off_scheme``). Only a step record opens a
file, and only a step 0 that is not final, for

* the copy's next episode (the copy's latest episode + K) while the copy has at most one
  episode open without its final step (the sim's ``~/reset`` starts the next episode before
  the current one ended; a forged step 0 cannot open a chain of files), or
* the copy's first one, which after the recorder has opened any episode must be at most
  FIRST_AHEAD strides (FIRST_AHEAD * K) past the highest id opened; before that any id on
  the scheme is taken (a recorder may start late), or
* when every episode of the copy is closed (its next step 0 was lost, or the sim paused),
  any later episode of the copy up to FIRST_AHEAD strides past its latest, so one lost
  delivery never locks a copy out.

Resync (as core/step_order.StepOrder's): a copy whose step records are refused
``out_of_sequence`` although they are ahead of it (lost records left its episode open without
its final step, or moved its ids past the FIRST_AHEAD bounds) adopts their episode e once
RESYNC_RECORDS consecutive refused step records of that copy are of e, on its scheme, past its
latest episode (with none: past the highest id opened), at consecutive steps and none final.
The copy's open episodes without their final step are closed as incomplete ("no final step:
its copy moved on to episode e"), e becomes its latest episode and the highest id opened (e has
no file: its step 0 is gone; e + K's step 0 opens as the next), counted in ``resyncs``
(``last_resync`` names it). Any other step record of the copy starts the count again. The
FIRST_AHEAD bounds keep a single junk id from opening a file; a run of consistent records
moves a copy any distance ahead (the node binds each stream to its first writer).

Any other message for an episode that is not open is dropped (``out_of_sequence``) and
creates no file: junk ids, future episodes, a forged final step (a file never opens on a
final step), another topic's message ahead of its step record. The one exception: a step-0
message (the first action, its intervention) may overtake the step 0 that opens its episode;
up to EARLY_WAITING per copy wait, and are filed once that opens or refused once another
does. Inside an open episode, step records follow each other (``replayed_step``: the same step again; ``out_of_order_step``: a
step that is not the previous one + 1, or after the final step; a skipped-ahead one also
counts, once per episode, in ``gaps`` (``last_gap`` names it), so lost deliveries show up
live, and is not stored: stored, it would make the file untrainable); a message on
another topic must not be ahead of the episode's step records (by more than one: the
action can be handled before its step record) and comes once per step and topic, in order.
So nothing out of sequence can make a real episode be refused as ``closed``: only episodes
this recorder opened in sequence are ever closed.

A step record with terminated or truncated set ends its episode. Messages on other topics
can still overtake it on the way (the last executed action, its intervention), so the file
is closed ``grace_ns`` later by ``close_ended(now)`` (the node calls it on a timer) and
anything arriving after that is refused (``closed``). At most ``close_budget`` files are
closed per call. ``close_all`` finishes whatever is still open (on shutdown).

An episode without its final step is closed as incomplete by ``close_idle(now)`` once it
went ``idle_timeout_ns`` without a message, and, when it is its copy's latest episode, its
copy went that long without a stored message too (so a forged next episode cannot time out
while the real one is still running). A copy whose episodes all closed that way has no
position any more: its next episode is taken as a first one (a restarted or stalled sim
is picked up again).

A restarted sim (episode ids again from k) is recorded from where its ids are in sequence:
the copy's next id once it reaches it, or, when the old run's last episode ended without
its final step, from the first step 0 after that episode timed out whose id has no file yet
(ids this recorder has closed stay ``closed``, files already there stay ``exists``); before
that its messages are ``out_of_sequence`` or ``closed``. Episode files are never overwritten.

Bounded, whatever arrives: at most ``max_open_episodes`` files are open (0 = max(64, 4 *
copies)); a message that would open one more is refused (``too_many_open``) and nothing
already open is closed for it.

An episode closed without its final step is written as ``episode_NNNNNN_incomplete.mcap``
(custom_data ``incomplete``: the reason, starting "no final step"), never under the complete
name: replay reads it, the learner skips it with a warning. Stale ``episode_*.mcap.tmp``
files of a recorder that was killed are renamed ``episode_NNNNNN_incomplete.mcap`` when the
recorder starts (``recovered``): nothing is deleted, and replay reads them up to their last
chunk. One recorder per folder.

File names are ``episode_%06d.mcap`` of the uint64 id (at most 20 digits). An episode whose
file already exists is refused (``exists``) and never overwritten. Every refusal is counted
by cause in ``refused`` (``dropped`` is their sum; ``last_refusal`` describes the latest).

The scene (optional: topics ``scene`` and ``scene_static``, visualization_msgs/MarkerArray):
``add_scene(topic, copy, stamp_ns, cdr, log_time_ns)`` takes one copy's markers of one state
(the node splits each message by the markers' ``copy<k>/`` namespace) and files them in the
episode whose step record carries the same stamp (the sim stamps a state's markers with its
step's stamp, and an episode's static markers with its step 0's); a message that comes before
its step record waits for it (at most SCENE_WAITING per copy, then ``scene_unmatched``). Scene
messages are stored as they came (their CDR is not decoded here: the node's rclpy decoded it,
and readers never decode it), at most MAX_SCENE_BYTES each.

What the recorder cannot tell apart: a valid record forged for exactly the (copy, episode,
step) the sim's next one will have, arriving first, is stored and the real one refused as
``replayed_step`` (DDS here has no authentication; docs/security.md); nor RESYNC_RECORDS forged
consecutive step records ahead of a copy from its sim's own records (the copy moves on, its running
episode closes as incomplete): the node binds each stream to its first writer against that.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from types import SimpleNamespace

from .mcap_io import ACTION, EPISODE_TOPICS, SCENE_TOPICS, SCENE_TYPES, STEP, TOPIC_TYPES, EpisodeWriter, StepRecord, encode
from .record_checks import RECORD_CAUSES, MessageLimits, RecordRefused, check_message
from .scene_markers import scene_key

__all__ = ["TOPIC_TYPES", "EpisodeRecorder", "REFUSALS", "FIRST_AHEAD", "RESYNC_RECORDS", "episode_path",
           "incomplete_path", "recover_stale"]

REFUSALS = ("unknown_topic", *RECORD_CAUSES, "bad_id", "off_scheme", "out_of_sequence", "replayed_step",
            "out_of_order_step", "closed", "too_many_open", "exists", "write_error", "scene_unmatched")
MAX_SCENE_BYTES = 1 << 20  # one copy's markers of one state; more is refused (``malformed``)
SCENE_WAITING = 16  # scene messages per copy that may wait for the step record they belong to
SCENE_STAMPS = 64  # step stamps remembered per copy to file scene messages by
FIRST_AHEAD = 4  # a copy's first episode may be at most this many strides (x K) past the highest id opened
EARLY_WAITING = 8  # step-0 messages per copy that may wait for the step record opening their episode
RESYNC_RECORDS = 3  # consecutive refused step records of one episode ahead of its copy before the copy adopts it
_OPENING = SimpleNamespace(step=0, terminated=False, truncated=False)  # the step record that would open an episode


def episode_path(folder, episode: int) -> Path:
    return Path(folder) / f"episode_{episode:06d}.mcap"


def incomplete_path(folder, episode: int | str) -> Path:
    """``episode_NNNNNN_incomplete.mcap``, or with ``_2``, ``_3`` ... when that exists (never overwritten)."""
    stem = f"episode_{episode:06d}" if isinstance(episode, int) else episode
    path, n = Path(folder) / f"{stem}_incomplete.mcap", 1
    while path.exists():
        n += 1
        path = Path(folder) / f"{stem}_incomplete_{n}.mcap"
    return path


def recover_stale(folder) -> list[Path]:
    """Rename the ``episode_*.mcap.tmp`` a killed recorder left to ``episode_*_incomplete.mcap`` (kept, marked)."""
    recovered = []
    for temporary in sorted(Path(folder).glob("episode_*.mcap.tmp")):
        target = incomplete_path(folder, temporary.name[:-len(".mcap.tmp")])
        os.replace(temporary, target)
        recovered.append(target)
    return recovered


def _number(value) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0


class EpisodeRecorder:
    def __init__(self, folder, topics: dict[str, str] | None = None, custom_data: dict | None = None,
                 grace_ns: int = 500_000_000, close_budget: int = 4, max_open_episodes: int = 0, layout: str | None = None,
                 idle_timeout_ns: int = 30_000_000_000, limits: MessageLimits | None = None):
        self.folder = Path(folder)
        self.topics = dict(topics or EPISODE_TOPICS)
        data = {t: k for t, k in self.topics.items() if k not in SCENE_TYPES}
        scene = sorted((t.rsplit("/", 1)[-1], k) for t, k in self.topics.items() if k in SCENE_TYPES)
        if sorted((t.rsplit("/", 1)[-1], k) for t, k in data.items()) != sorted(TOPIC_TYPES.items()) or \
                scene not in ([], sorted(SCENE_TOPICS.items())):
            raise ValueError(f"the recorder records exactly the episode topics ({', '.join(TOPIC_TYPES)}, one each, "
                             f"any namespace), and either both scene topics ({', '.join(SCENE_TOPICS)}) or none; "
                             f"got {', '.join(self.topics)}")
        self.custom_data = dict(custom_data or {})
        self.layout = layout  # a Foxglove layout embedded in every file (EpisodeWriter)
        self.copies = max(1, _number(self.custom_data.get("copies")))  # K (1 when not given)
        task = str(self.custom_data.get("task") or "")
        self.limits = limits if limits is not None else MessageLimits.of_task(task) if task else MessageLimits()
        self.max_open = int(max_open_episodes) if max_open_episodes else max(64, 4 * self.copies)
        self.idle_timeout_ns = int(idle_timeout_ns)  # 0: never close an idle episode
        self.grace_ns = int(grace_ns)
        self.close_budget = max(1, int(close_budget))
        # per open episode
        self.writers: dict[int, EpisodeWriter] = {}
        self.copy_of: dict[int, int] = {}
        self.last_step: dict[int, int] = {}  # the latest step record stored
        self.topic_step: dict[int, dict[str, int]] = {}  # other topics: the latest step stored per topic
        self.sizes: dict[int, dict[str, int]] = {}  # episode -> sizes its first records fixed (no limits given)
        self.last_active: dict[int, int] = {}  # episode -> log time of its latest message
        self.ending: dict[int, int] = {}  # episode -> log time of its final step
        # per copy
        self.position: dict[int, int] = {}  # copy -> its latest episode taken in sequence
        self.open_of: dict[int, set[int]] = {}  # copy -> its open episodes
        self.copy_active: dict[int, int] = {}  # copy -> log time of its latest stored message
        self.unopened: dict[int, tuple[int, str, str]] = {}  # copy -> (episode in sequence whose file did not
        # open, cause, why)
        self.highest: int | None = None  # the highest episode id taken in sequence
        self.finished: list[Path] = []  # every file closed, complete or not
        self.incomplete: list[Path] = []  # those closed without their final step
        self.closed_episodes: set[int] = set()
        self.refused = dict.fromkeys(REFUSALS, 0)
        self.last_refusal = ""
        self.gaps, self.last_gap, self.gapped = 0, "", set()  # episodes with a skipped-ahead step record
        self.resyncs, self.last_resync = 0, ""  # copies moved on to an episode ahead of them (RESYNC_RECORDS)
        self.resync_run: dict[int, tuple[int, int, int]] = {}  # copy -> (episode, step, count) of its latest
        # consecutive refused step records ahead of it
        # scene messages are filed by their markers' stamp: a step record's stamp, or an episode's step 0's
        self.step_stamps: dict[int, OrderedDict] = {}  # copy -> stamp_ns -> episode, the latest SCENE_STAMPS
        self.scene_waiting: dict[int, list] = {}  # copy -> [(topic, stamp_ns, cdr, log_time_ns)] before their step
        self.early: dict[int, list] = {}  # copy -> [(topic, episode, cdr, log_time_ns)]: step-0 messages before step 0
        self.static_stored: set[int] = set()  # episodes whose file holds a scene_static message
        self.start_stamp: dict[int, tuple[int, int]] = {}  # copy -> (stamp_ns, episode) of its latest step 0
        self.scene_stored = 0
        self.folder.mkdir(parents=True, exist_ok=True)
        self.recovered = recover_stale(self.folder)

    @property
    def dropped(self) -> int:
        """Every message refused, whatever the cause."""
        return sum(self.refused.values())

    def _refuse(self, cause: str, text: str) -> bool:
        self.refused[cause] += 1
        self.last_refusal = f"{cause}: {text}"
        return False

    # -- which episode may open ---------------------------------------------------------------------
    def unended(self, copy: int) -> list[int]:
        """The copy's open episodes without their final step."""
        return sorted(e for e in self.open_of.get(copy, ()) if e not in self.ending)

    def _out_of_sequence(self, copy: int, episode: int, record) -> str | None:
        """Why a step record may not open ``episode``'s file, or None when it is in sequence."""
        final = record.terminated or record.truncated
        if record.step != 0 or final:
            return (f"step {record.step}{' (final)' if final else ''} for episode {episode} of copy {copy}, which "
                    "is not open: a file opens only on a step 0 that is not final")
        position = self.position.get(copy)
        if position is None:
            if self.highest is not None and episode > self.highest + FIRST_AHEAD * self.copies:
                return (f"episode {episode}, the first of copy {copy}, is more than {FIRST_AHEAD} x {self.copies} "
                        f"past the highest episode opened ({self.highest})")
            return None
        if episode != position + self.copies:
            if not self.open_of.get(copy) and position < episode <= position + FIRST_AHEAD * self.copies:
                return None  # every episode of the copy is closed: its next step 0 was lost, pick up again
            return f"episode {episode} for copy {copy}, whose next episode is {position + self.copies}"
        unended = self.unended(copy)
        if len(unended) > 1:
            return (f"episode {episode} for copy {copy}, which already has {len(unended)} episodes open without "
                    f"their final step ({', '.join(map(str, unended))})")
        return None

    def _resync(self, copy: int, record, run: tuple[int, int, int] | None) -> str:
        """Count a step record refused ``out_of_sequence`` towards its copy's resync run, and adopt its episode
        once RESYNC_RECORDS consecutive ones agree; returns what is added to the refusal's text."""
        episode, step = record.episode, record.step
        latest = self.position.get(copy, self.highest)
        if record.terminated or record.truncated or latest is None or episode <= latest:
            return ""
        count = run[2] + 1 if run is not None and (run[0], run[1] + 1) == (episode, step) else 1
        if count < RESYNC_RECORDS:
            self.resync_run[copy] = (episode, step, count)
            return ""
        left = self.unended(copy)
        for earlier in left:
            self._close(earlier, f"no final step: its copy moved on to episode {episode}")
        self.position[copy] = episode  # taken in sequence, without a file: e + K opens as the copy's next
        self.highest = max(self.highest, episode)
        self.unopened.pop(copy, None)
        self.resyncs += 1
        self.last_resync = (f"copy {copy} moved on to episode {episode} (from {latest}) after {RESYNC_RECORDS} "
                            f"consecutive step records ahead of it, up to step {step}"
                            + (f"; closed as incomplete: {', '.join(map(str, left))}" if left else ""))
        return f"; resync: {self.last_resync}"

    def _open(self, copy: int, episode: int) -> EpisodeWriter | None:
        self.position[copy] = episode  # in sequence, whether or not its file opens
        self.highest = episode if self.highest is None else max(self.highest, episode)
        self.unopened.pop(copy, None)
        path = episode_path(self.folder, episode)
        if len(self.writers) >= self.max_open:
            cause, text = "too_many_open", (f"episode {episode}: {len(self.writers)} files open "
                                            f"(max_open_episodes {self.max_open})")
        elif path.exists():
            cause, text = "exists", f"{path} already exists (never overwritten; record into an empty folder)"
        else:
            try:
                writer = EpisodeWriter(path, self.topics, {**self.custom_data, "episode": episode, "copy": copy},
                                       self.layout)
            except OSError as error:
                cause, text = "write_error", f"cannot open {path}: {error}"
            else:
                self.writers[episode], self.copy_of[episode] = writer, copy
                self.open_of.setdefault(copy, set()).add(episode)
                self.last_step[episode], self.topic_step[episode] = -1, {}
                return writer
        self.unopened[copy] = (episode, cause, text)
        self._refuse(cause, text)
        return None

    # -- storing ------------------------------------------------------------------------------------
    def add(self, topic: str, copy: int, episode: int, step: int, cdr: bytes, log_time_ns: int,
            final: bool = False) -> bool:
        """One copy's serialised message; False (counted by cause in ``refused``) when it is not stored.
        ``final`` is read from the step record itself (the argument is the node's view of it)."""
        type_name = self.topics.get(topic)
        if type_name is None:
            return self._refuse("unknown_topic", f"{topic!r}")
        try:
            record = check_message(type_name, cdr, self.limits)
        except RecordRefused as error:
            return self._refuse(error.cause, f"{topic}: {error}")
        if (record.copy, record.episode, record.step) != (copy, episode, step):
            return self._refuse("bad_id", f"{topic}: copy {copy!r} episode {episode!r} step {step!r} given for a "
                                          f"message of copy {record.copy} episode {record.episode} step {record.step}")
        copy, episode = record.copy, record.episode
        if copy >= self.copies or episode % self.copies != copy:
            return self._refuse("off_scheme", f"{topic}: episode {episode} of copy {copy} with {self.copies} copies "
                                              "(copy k runs episodes k, k + K, ...)")
        run = self.resync_run.pop(copy, None) if type_name == STEP else None  # only a run's next step keeps it
        writer = self.writers.get(episode)
        if writer is None:
            if episode in self.closed_episodes:
                return self._refuse("closed", f"{topic} for episode {episode}, whose file is closed")
            unopened = self.unopened.get(copy)
            if unopened is not None and unopened[0] == episode:
                return self._refuse(unopened[1], f"{topic} for episode {episode}: {unopened[2]}")
            if type_name != STEP:
                if record.step == 0 and self._out_of_sequence(copy, episode, _OPENING) is None:
                    return self._hold_early(copy, (topic, episode, cdr, log_time_ns))
                return self._refuse("out_of_sequence", f"{topic} step {record.step} for episode {episode} of copy "
                                                       f"{copy}, which is not open (only its step 0 opens it)")
            why = self._out_of_sequence(copy, episode, record)
            if why is not None:
                return self._refuse("out_of_sequence", why + self._resync(copy, record, run))
            writer = self._open(copy, episode)
            if writer is None:
                return False
        refusal = self._follows(topic, type_name, record)
        if refusal is not None:
            return self._refuse(*refusal)
        try:
            writer.write_cdr(topic, cdr, log_time_ns)
        except Exception as error:  # noqa: BLE001 - a full disk or a bad value: counted, never a crash
            return self._refuse("write_error", f"episode {episode}: {type(error).__name__}: {error}")
        self.last_active[episode] = self.copy_active[copy] = log_time_ns
        if type_name == STEP:
            self.last_step[episode] = record.step
            if record.terminated or record.truncated:
                self.ending[episode] = log_time_ns
            self._stamp_stored(copy, episode, record.step, record.stamp_ns)
            if record.step == 0:
                self._release_early(copy, episode)
        else:
            self.topic_step[episode][topic] = record.step
        return True

    def _hold_early(self, copy: int, message: tuple) -> bool:
        """Keep a step-0 message that overtook the step record opening its episode (up to EARLY_WAITING
        per copy; beyond, it is refused ``out_of_sequence``); ``_release_early`` files it once that opens."""
        held = self.early.setdefault(copy, [])
        if len(held) >= EARLY_WAITING:
            return self._refuse("out_of_sequence", f"{message[0]} step 0 for episode {message[1]} of copy {copy}, "
                                                   f"which is not open, and {EARLY_WAITING} messages already wait")
        held.append(message)
        return True

    def _release_early(self, copy: int, episode: int) -> None:
        """File the held messages of ``episode`` (their own log times: readers order by them) and refuse
        the copy's others, whose episodes can no longer open."""
        for topic, held_episode, cdr, log_time_ns in self.early.pop(copy, []):
            if held_episode == episode:
                self.add(topic, copy, episode, 0, cdr, log_time_ns)
            else:
                self._refuse("out_of_sequence", f"{topic} step 0 for episode {held_episode} of copy {copy}: "
                                                f"episode {episode} opened instead")

    def _follows(self, topic: str, type_name: str, record) -> tuple[str, str] | None:
        """(cause, text) when the record does not follow what its open episode holds, else None."""
        episode, step = record.episode, record.step
        last = self.last_step[episode]
        if type_name == STEP:
            if step == last:
                return "replayed_step", f"{topic}: episode {episode} step {step} again"
            if episode in self.ending or step != last + 1:
                if step > last + 1 and episode not in self.ending and episode not in self.gapped:
                    self.gaps += 1  # once per episode: every later record skips ahead too
                    self.gapped.add(episode)
                    self.last_gap = f"episode {episode} (copy {record.copy}): step {step} after step {last}"
                return "out_of_order_step", (f"{topic}: episode {episode} step {step} after step {last}"
                                             f"{' (final)' if episode in self.ending else ''}")
            sizes = self.limits.feature_dim is None or self.limits.obs_dim is None
            shape = {"feature": record.feature.size, "observation": record.obs.size}
        else:
            if step > last + 1:
                return "out_of_order_step", (f"{topic}: episode {episode} step {step} is ahead of its step records "
                                             f"(latest {last})")
            previous = self.topic_step[episode].get(topic, -1)
            if step <= previous:
                return ("replayed_step" if step == previous else "out_of_order_step",
                        f"{topic}: episode {episode} step {step} after step {previous}")
            sizes = type_name == ACTION and self.limits.action_dim is None
            shape = {"action": record.action.size} if type_name == ACTION else {}
        if sizes:  # no task sizes: the episode's first records fix them
            fixed = self.sizes.setdefault(episode, {})
            for field, size in shape.items():
                if fixed.setdefault(field, size) != size:
                    return "wrong_size", (f"{topic}: episode {episode} step {step}: {field} has {size} values, its "
                                          f"episode's {fixed[field]}")
        return None

    # -- the scene -----------------------------------------------------------------------------------
    def add_scene(self, topic: str, cdr: bytes, log_time_ns: int) -> bool:
        """One copy's markers of one state (a MarkerArray's CDR whose markers are all in namespace ``copy<k>/``
        and stamped alike: scene_markers.scene_key walks it, else ``malformed``), filed in the episode whose
        step record has that stamp (scene_static: the step 0 of that stamp), once it is stored; up to
        SCENE_WAITING per copy wait for it, the oldest refused (``scene_unmatched``) beyond.
        A scene_static message for an episode that has one already is skipped (True: the sim repeats every
        drawn copy's static markers when any copy starts an episode)."""
        if self.topics.get(topic) not in SCENE_TYPES:
            return self._refuse("unknown_topic", f"{topic!r}")
        if len(cdr) > MAX_SCENE_BYTES:
            return self._refuse("malformed", f"{topic}: {len(cdr)} bytes (at most {MAX_SCENE_BYTES})")
        try:
            copy, stamp_ns = scene_key(cdr)
        except ValueError as error:
            return self._refuse("malformed", f"{topic}: {error}")
        if copy >= self.copies:
            return self._refuse("off_scheme", f"{topic}: markers of copy {copy} with {self.copies} copies")
        episode = self.step_stamps.get(copy, {}).get(stamp_ns)
        start = self.start_stamp.get(copy)
        if episode is None and start is not None and start[0] == stamp_ns:
            episode = start[1]
        if episode is None:
            waiting = self.scene_waiting.setdefault(copy, [])
            waiting.append((topic, stamp_ns, cdr, log_time_ns))
            if len(waiting) > SCENE_WAITING:
                old = waiting.pop(0)
                return self._refuse("scene_unmatched", f"{old[0]} of copy {copy} stamped {old[1]}: no step record "
                                                       "of that copy has that stamp")
            return True
        return self._store_scene(topic, copy, episode, cdr, log_time_ns)

    def _store_scene(self, topic: str, copy: int, episode: int, cdr: bytes, log_time_ns: int) -> bool:
        static = topic.rsplit("/", 1)[-1] == "scene_static"
        if static and episode in self.static_stored:
            return True
        writer = self.writers.get(episode)
        if writer is None:
            return self._refuse("closed", f"{topic} for episode {episode} of copy {copy}, whose file is closed")
        try:
            writer.write_cdr(topic, cdr, log_time_ns)
        except Exception as error:  # noqa: BLE001 - a full disk: counted, never a crash
            return self._refuse("write_error", f"episode {episode}: {type(error).__name__}: {error}")
        self.scene_stored += 1
        if static:
            self.static_stored.add(episode)
        return True

    def _stamp_stored(self, copy: int, episode: int, step: int, stamp_ns: int) -> None:
        if step == 0:
            self.start_stamp[copy] = (stamp_ns, episode)
        stamps = self.step_stamps.setdefault(copy, OrderedDict())
        stamps[stamp_ns] = episode
        while len(stamps) > SCENE_STAMPS:
            stamps.popitem(last=False)
        waiting = self.scene_waiting.get(copy)
        if waiting:
            for item in [w for w in waiting if w[1] == stamp_ns]:
                waiting.remove(item)
                self._store_scene(item[0], copy, episode, item[2], item[3])

    def add_record(self, topic: str, record, log_time_ns: int) -> bool:
        """A StepRecord / ActionData / InterventionData / PolicyInfoData, encoded here (tests and tools)."""
        final = isinstance(record, StepRecord) and (record.terminated or record.truncated)
        return self.add(topic, record.copy, record.episode, record.step, encode(record), log_time_ns, final)

    # -- closing ------------------------------------------------------------------------------------
    def close_ended(self, now_ns: int) -> list[Path]:
        """Close up to ``close_budget`` episodes whose final step came at least ``grace_ns`` before ``now_ns``."""
        done = sorted(episode for episode, stamp in self.ending.items() if now_ns - stamp >= self.grace_ns)
        for episode in done[:self.close_budget]:
            self._close(episode)
        return self.finished

    def _idle(self, episode: int, stamp: int, now_ns: int) -> bool:
        if episode in self.ending or now_ns - stamp < self.idle_timeout_ns:
            return False
        copy = self.copy_of[episode]
        return self.position.get(copy) != episode or now_ns - self.copy_active.get(copy, stamp) >= self.idle_timeout_ns

    def close_idle(self, now_ns: int) -> list[Path]:
        """Close as incomplete up to ``close_budget`` episodes without a final step that went
        ``idle_timeout_ns`` without a message (a copy's latest episode: and its copy too); returns the
        incomplete files."""
        if self.idle_timeout_ns > 0:
            idle = sorted(e for e, stamp in self.last_active.items() if self._idle(e, stamp, now_ns))
            for episode in idle[:self.close_budget]:
                copy = self.copy_of[episode]
                self._close(episode, f"no final step: idle for {self.idle_timeout_ns / 1e9:g} s")
                if not self.open_of.get(copy):  # the copy stalled or its sim restarted: take its next as a first
                    self.position.pop(copy, None)
        return self.incomplete

    def _close(self, episode: int, incomplete: str = "") -> None:
        if episode not in self.ending and not incomplete:
            incomplete = "no final step: the recorder stopped mid-episode"
        for state in (self.ending, self.last_step, self.topic_step, self.sizes, self.last_active):
            state.pop(episode, None)
        self.gapped.discard(episode)
        self.static_stored.discard(episode)
        self.open_of[self.copy_of.pop(episode)].discard(episode)
        writer = self.writers.pop(episode)
        self.closed_episodes.add(episode)
        try:
            path = writer.close(incomplete_path(self.folder, episode) if incomplete else None, incomplete)
        except Exception as error:  # noqa: BLE001 - the .tmp stays (recovered at the next start)
            self._refuse("write_error", f"closing episode {episode}: {type(error).__name__}: {error}")
            return
        self.finished.append(path)
        if incomplete:
            self.incomplete.append(path)

    def close_all(self) -> list[Path]:
        for copy, held in sorted(self.early.items()):
            for topic, episode, *_ in held:
                self._refuse("out_of_sequence", f"{topic} step 0 for episode {episode} of copy {copy}: its step "
                                                "record never came")
        self.early.clear()
        for episode in sorted(self.writers):
            self._close(episode)
        return self.finished

    def report(self) -> dict:
        """Counts for the node's shutdown summary and /diagnostics."""
        return {"open": len(self.writers), "files": len(self.finished), "incomplete": len(self.incomplete),
                "recovered": len(self.recovered), "gaps": self.gaps, "resyncs": self.resyncs, "refused": self.dropped,
                "scene_messages": self.scene_stored,
                **{f"refused_{cause}": n for cause, n in self.refused.items()}}
