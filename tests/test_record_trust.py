"""Records one message cannot spoil, and file readers that refuse bad files whole (issue 20, items 4 and 9).

The recorder validates every message with the nodes' and readers' rules and opens files only in the
sim's episode sequence; the readers check the layout (schema texts, encodings, exactly the episode
topics) and refuse a damaged finished file whole; the learner ingests each episode once, by content.
"""
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from episode_helpers import record_episodes
from safeplan_learner.algos.registry import resolve
from safeplan_learner.commands.replay import main as replay
from safeplan_learner.recorded.episodes import finished_episode_files, load_episode
from safeplan_learner.recorded.rollout_learner import RolloutLearner
from safeplan_sim import mcap_io
from safeplan_sim.mcap_io import (EPISODE_TOPICS, ActionData, InterventionData, PolicyInfoData, StepRecord, encode,
                                  read_episode)
from safeplan_sim.record_checks import MessageLimits, RecordRefused, check_message
from safeplan_sim.recorder import FIRST_AHEAD, REFUSALS, EpisodeRecorder
from safeplan_sim.replay import read_recording, validate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from file_fuzz import CRAFTED, craft_file, craft_files  # noqa: E402

NAN = float("nan")
TASK, FEATURE, OBS = "goal_nav", 66, 35


class Tapped(EpisodeRecorder):
    """The recorder core as the node drives it (close_ended / close_idle after every message, as its timer
    does), with ``inject(topic, copy, episode, step) -> [(topic, record)]`` sent just before each real message."""

    def __init__(self, folder, copies, inject=None, **options):
        options = {"grace_ns": 20_000_000, "idle_timeout_ns": 10**12, **options}  # 20 ticks
        super().__init__(folder, custom_data={"task": TASK, "seed": 3, "copies": copies}, **options)
        self.inject = inject or (lambda *ids: [])

    def add(self, topic, copy, episode, step, cdr, log_time_ns, final=False):
        for injected_topic, record in self.inject(topic, copy, episode, step):
            super().add(injected_topic, record.copy, record.episode, record.step, encode(record), log_time_ns)
        stored = super().add(topic, copy, episode, step, cdr, log_time_ns, final)
        self.close_ended(log_time_ns)
        self.close_idle(log_time_ns)
        return stored


def record(folder, copies=2, episodes=4, inject=None, steps=20, **options):
    recorder = Tapped(folder, copies, inject, **options)
    paths = record_episodes(folder, TASK, seed=3, episodes=episodes, max_episode_steps=steps, copies=copies,
                            recorder=recorder)
    return recorder, paths


def learner(tmp_path):
    return RolloutLearner(TASK, resolve("ppo_buffer", {"train.n_envs": 1}), 0, tmp_path / "learner")


def same_rollout(a, b) -> bool:
    return all(np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
               for field, x, y in zip(a._fields, a, b) if field != "path")


# --- the recorder: one bad message is dropped, its episode kept ---------------------------------------
def hostile_messages(copy, episode, step):
    """One message of each hostile kind, with the ids of the real message about to come."""
    good = StepRecord(episode, step, 0.5, 0.0, False, False, np.zeros(FEATURE), np.zeros(OBS), copy)
    return [("/step", good._replace(cost=NAN)),  # NaN cost
            ("/step", good._replace(feature=np.zeros(7))),  # a 7-value feature
            ("/executed_action", ActionData(copy, episode, step, np.array([NAN]))),  # NaN action
            ("/intervention", InterventionData(copy, episode, step, 99, 0, 2, np.array([1.0]), np.array([1.0]))),
            ("/policy_info", PolicyInfoData(copy, episode, step, NAN, 0.0, 0.0, 0))]  # NaN log-prob


def test_one_hostile_message_of_each_kind_inside_a_real_episode_leaves_it_recorded_complete_and_trainable(tmp_path):
    clean, clean_paths = record(tmp_path / "clean")
    hits = []

    def inject(topic, copy, episode, step):
        if topic == "/step" and (copy, step) == (0, 10) and not hits:  # inside copy 0's first episode
            hits.append(episode)
            return hostile_messages(copy, episode, step)
        return []
    recorder, paths = record(tmp_path / "hostile", inject=inject)
    assert hits == [0] and recorder.dropped == 5
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "non_finite": 3, "wrong_size": 1, "out_of_range": 1}
    assert recorder.last_refusal == "non_finite: /policy_info: policy_info: log_prob must be finite, got nan"
    assert [p.name for p in paths] == [p.name for p in clean_paths] == [
        "episode_000000.mcap", "episode_000001.mcap", "episode_000002.mcap", "episode_000003.mcap"]
    warnings = []
    episodes, skipped = learner(tmp_path).load_files(paths, warnings.append)  # the learner's reader
    assert len(episodes) == 4 and skipped == [] and warnings == []
    originals = [load_episode(p, FEATURE, np.zeros(1), OBS) for p in clean_paths]
    assert all(same_rollout(a, b) for a, b in zip(episodes, originals))  # exactly the episodes without the attack
    assert episodes[0].length == 20 and episodes[0].episode == 0
    assert validate(read_recording(paths[0])) == 21  # replay reads it whole too


def test_64_messages_with_future_episode_ids_create_no_file_and_the_real_episodes_after_them_are_all_recorded(tmp_path):
    clean, clean_paths = record(tmp_path / "clean", copies=4, episodes=24, steps=6)
    topics = list(EPISODE_TOPICS)

    def junk(j):  # copy j % 4's episodes 8 to 71 ahead in the scheme: never a copy's next one
        copy, episode = j % 4, j % 4 + 4 * (2 + j)
        step = StepRecord(episode, 0, 0.0, 0.0, j % 3 == 0, False, np.zeros(FEATURE), np.zeros(OBS), copy)
        other = {"/executed_action": ActionData(copy, episode, 0, np.array([1.0])),
                 "/proposed_action": ActionData(copy, episode, 0, np.array([2.0])),
                 "/intervention": InterventionData(copy, episode, 0, 0, -1, 0, np.array([1.0]), np.array([1.0])),
                 "/policy_info": PolicyInfoData(copy, episode, 0, -1.0, 0.0, 0.0, 0)}
        topic = topics[j % len(topics)]
        return topic, step if topic == "/step" else other[topic]

    def inject(topic, copy, episode, step):
        return [junk(j) for j in range(64)] if (topic, copy, episode, step) == ("/step", 0, 0, 3) else []
    recorder, paths = record(tmp_path / "hostile", copies=4, episodes=24, steps=6, inject=inject)
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 64}
    assert [p.name for p in paths] == [p.name for p in clean_paths]  # 0 junk files; every real episode recorded
    assert sorted(p.name for p in (tmp_path / "hostile").iterdir()) == [p.name for p in paths]
    complete = [p for p in paths if "incomplete" not in p.name]
    assert len(complete) == 24 and [int(p.stem[-6:]) for p in complete] == list(range(24))  # seed 3: in id order
    episodes, skipped = learner(tmp_path).load_files(complete)
    assert len(episodes) == 24 and skipped == []
    assert all(same_rollout(a, load_episode(b, FEATURE, np.zeros(1), OBS)) for a, b in zip(episodes, complete))


def test_a_forged_final_step_for_a_future_episode_claims_no_file(tmp_path):
    clean, clean_paths = record(tmp_path / "clean", episodes=4, steps=12)

    def inject(topic, copy, episode, step):
        if (topic, copy, episode, step) != ("/step", 0, 0, 4):
            return []
        forged = StepRecord(2, 0, 0.0, 1.0, True, False, np.zeros(FEATURE), np.zeros(OBS), 0)  # copy 0's next
        return [("/step", forged), ("/step", forged._replace(step=7)), ("/step", forged._replace(terminated=False,
                truncated=True, step=12)), ("/step", forged._replace(episode=4)), ("/step", forged._replace(episode=6))]
    recorder, paths = record(tmp_path / "hostile", episodes=4, steps=12, inject=inject)
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 5} and recorder.refused["closed"] == 0
    assert [p.name for p in paths] == [p.name for p in clean_paths]
    forged_for = read_episode(tmp_path / "hostile/episode_000002.mcap")[1]
    assert [m.data.step for m in forged_for if m.topic == "/step"] == list(range(13))  # the real episode 2, whole
    for path, original in zip(paths, clean_paths):
        assert same_rollout(load_episode(path, FEATURE, np.zeros(1), OBS), load_episode(original, FEATURE, np.zeros(1), OBS))


def test_a_forged_next_episode_disturbs_neither_the_running_one_nor_the_real_next_and_cannot_chain(tmp_path):
    """A valid forged step 0 for the copy's next episode opens that episode's file (the sim's ~/reset starts the
    next episode mid-episode, so it is in sequence), but the running episode goes on, no chain of files opens,
    and the real next episode fills the same file: nothing is refused as closed."""
    step = lambda e, t, final=False: StepRecord(e, t, 0.5, 0.0, final, False, np.zeros(FEATURE), np.zeros(OBS), 0)  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 1}, grace_ns=0, idle_timeout_ns=100)
    assert all(recorder.add_record("/step", step(0, t), t) for t in range(3))
    assert recorder.add_record("/step", step(1, 0), 3)  # forged: copy 0's next episode
    assert not recorder.add_record("/step", step(2, 0), 4)  # a chain: 2 episodes already open without a final step
    assert recorder.refused["out_of_sequence"] == 1 and sorted(recorder.writers) == [0, 1]
    assert all(recorder.add_record("/step", step(0, t, t == 5), 2 + t) for t in range(3, 6))  # the real one goes on
    assert recorder.close_idle(60) == [] and [p.name for p in recorder.close_ended(60)] == ["episode_000000.mcap"]
    assert not recorder.add_record("/step", step(1, 0), 61)  # the real step 0: the forged one came first
    assert recorder.add_record("/step", step(1, 1), 62) and recorder.add_record("/step", step(1, 2, True), 63)
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 1, "replayed_step": 1}
    recorder.close_all()
    assert load_episode(tmp_path / "episode_000001.mcap", FEATURE, np.zeros(1), OBS).length == 2


def test_the_sims_reset_mid_episode_is_recorded_and_the_abandoned_episode_closes_incomplete(tmp_path):
    step = lambda e, t, final=False, c=0: StepRecord(e, t, 0.5, 0.0, final, False, np.zeros(FEATURE), np.zeros(OBS), c)  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 2}, grace_ns=0, idle_timeout_ns=100)
    for t in range(4):
        assert recorder.add_record("/step", step(0, t), t) and recorder.add_record("/step", step(1, t, c=1), t)
    for t in range(3):  # ~/reset: both copies start their next episode
        assert recorder.add_record("/step", step(2, t), 10 + t) and recorder.add_record("/step", step(3, t, c=1), 10 + t)
    assert recorder.dropped == 0
    incomplete = recorder.close_idle(105)  # 0 and 1 were left 101 ns ago; 2 and 3 are their copies' latest
    assert [p.name for p in incomplete] == ["episode_000000_incomplete.mcap", "episode_000001_incomplete.mcap"]
    assert sorted(recorder.writers) == [2, 3]
    recorder.close_all()


def test_a_restarted_sim_is_recorded_from_where_its_ids_are_in_sequence(tmp_path):
    """Documented in recorder.py: ids this recorder closed stay closed; a copy whose last episode ended takes the
    restarted sim's episodes once they reach its next id; one that timed out mid-episode takes its next step 0."""
    step = lambda e, t, final=False: StepRecord(e, t, 0.5, 0.0, final, False, np.zeros(FEATURE), np.zeros(OBS), 0)  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 1}, grace_ns=0, idle_timeout_ns=100)
    clock = iter(range(10**6))
    for episode in range(3):  # the first run: episodes 0, 1, 2
        assert all(recorder.add_record("/step", step(episode, t, t == 2), next(clock)) for t in range(3))
        recorder.close_ended(next(clock))
    for episode in range(4):  # the restarted sim: 0, 1, 2 again (closed), then 3, its next
        stored = [recorder.add_record("/step", step(episode, t, t == 2), next(clock)) for t in range(3)]
        assert stored == ([False] * 3 if episode < 3 else [True] * 3)
        recorder.close_ended(next(clock))
    assert recorder.refused["closed"] == 9 and recorder.dropped == 9
    assert recorder.add_record("/step", step(4, 0), next(clock))  # killed mid-episode 4 ...
    now = next(clock) + 200
    assert [p.name for p in recorder.close_idle(now)] == ["episode_000004_incomplete.mcap"]
    stored = [recorder.add_record("/step", step(e, t, t == 1), now + 3 * e + t) for e in (1, 5) for t in range(2)]
    assert stored == [False, False, True, True]  # ... restarted: 1 is closed, 5 (no file yet) is a first again
    recorder.close_all()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["episode_000000.mcap", "episode_000001.mcap", "episode_000002.mcap", "episode_000003.mcap",
                     "episode_000004_incomplete.mcap", "episode_000005.mcap"]


def test_a_lost_step_0_does_not_lock_the_copy_out(tmp_path):
    step = lambda e, t, final=False: StepRecord(e, t, 0.5, 0.0, final, False, np.zeros(FEATURE), np.zeros(OBS), 0)  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 2}, grace_ns=10)
    assert recorder.add_record("/step", step(0, 0), 0) and recorder.add_record("/step", step(0, 1, True), 1)
    assert [recorder.add_record("/step", step(2, t, t == 2), 2 + t) for t in (1, 2)] == [False, False]  # 2's step 0 lost
    assert not recorder.add_record("/step", step(4, 0), 5)  # episode 0 is still in its grace period: 2 is the next one
    assert recorder.refused["out_of_sequence"] == 3 and 4 not in recorder.writers
    recorder.close_ended(20)  # ... and closed: every episode of copy 0 is closed
    assert recorder.add_record("/step", step(4, 0), 21) and recorder.add_record("/step", step(4, 1, True), 22)
    assert not recorder.add_record("/step", step(20, 0), 23)  # more than 4 strides ahead: still refused
    assert [p.name for p in recorder.close_all()] == ["episode_000000.mcap", "episode_000004.mcap"]


def test_a_copys_first_episode_is_bounded_once_anything_was_opened(tmp_path):
    step = lambda e, c: StepRecord(e, 0, 0.0, 0.0, False, False, np.zeros(FEATURE), np.zeros(OBS), c)  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 4}, grace_ns=0)
    assert recorder.add_record("/step", step(0, 0), 1)
    assert recorder.add_record("/step", step(FIRST_AHEAD * 4 - 3, 1), 2)  # 13: within the highest opened (0) + 4 x 4
    assert not recorder.add_record("/step", step(13 + FIRST_AHEAD * 4 + 5, 2), 3)  # 34: beyond 13 + 16
    assert recorder.refused["out_of_sequence"] == 1 and "past the highest episode opened" in recorder.last_refusal
    recorder.close_all()


def test_messages_on_other_topics_follow_the_episodes_step_records(tmp_path):
    step = lambda t, final=False: StepRecord(0, t, 0.5, 0.0, final, False, np.zeros(FEATURE), np.zeros(OBS), 0)  # noqa: E731
    action = lambda t, a=1.0: ActionData(0, 0, t, np.array([a]))  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 1}, grace_ns=0)
    assert not recorder.add_record("/executed_action", action(1), 1)  # no step record yet: no file opens
    assert recorder.add_record("/executed_action", action(0), 2)  # step 0 overtook its step record: it waits
    assert recorder.writers == {} and not list(tmp_path.glob("*.mcap*"))
    assert recorder.add_record("/step", step(0), 3)  # opens the file and files the waiting action
    assert not recorder.add_record("/executed_action", action(0, 2.0), 4)  # the same step again
    assert not recorder.add_record("/executed_action", action(5), 5)  # ahead of the step records
    assert recorder.add_record("/executed_action", action(1), 6)  # one ahead: handled before its step record
    assert not recorder.add_record("/executed_action", action(1, 3.0), 7)
    assert not recorder.add_record("/proposed_action", action(0, 7.0), 8)  # not one of goal_nav's 5 actions
    assert recorder.refused == {**dict.fromkeys(REFUSALS, 0), "out_of_sequence": 1, "replayed_step": 2,
                                "out_of_order_step": 1, "out_of_range": 1}
    assert recorder.add_record("/step", step(1, True), 9)
    [path] = recorder.close_all()
    episode = load_episode(path, FEATURE, np.zeros(1), OBS)
    assert episode.actions[:, 0].tolist() == [1.0] and episode.defaults == 0


def test_step_0_messages_wait_for_their_step_record_within_bounds(tmp_path):
    """Issue 24: under load a first action can overtake the step 0 that opens its file. It waits
    (EARLY_WAITING per copy), is filed at its own log time once that step opens the episode, and is
    refused when another episode opens instead or the recorder stops first."""
    from safeplan_sim.recorder import EARLY_WAITING
    step = lambda e, t, final=False: StepRecord(e, t, 0.5, 0.0, final, False, np.zeros(FEATURE), np.zeros(OBS), 0)  # noqa: E731
    action = lambda e, t, a=1.0: ActionData(0, e, t, np.array([a]))  # noqa: E731
    recorder = EpisodeRecorder(tmp_path, custom_data={"task": TASK, "copies": 1}, grace_ns=0)
    assert recorder.add_record("/proposed_action", action(0, 0, 2.0), 1)
    assert recorder.add_record("/executed_action", action(0, 0, 3.0), 2)
    assert recorder.add_record("/proposed_action", action(9, 0), 3)  # an id a step 0 could open: waits too
    assert recorder.add_record("/step", step(0, 0), 4)
    assert recorder.refused["out_of_sequence"] == 1 and "episode 0 opened instead" in recorder.last_refusal
    assert recorder.add_record("/step", step(0, 1, True), 5)
    [path] = recorder.close_ended(10)
    episode = load_episode(path, FEATURE, np.zeros(1), OBS)
    assert episode.actions[:, 0].tolist() == [3.0] and episode.defaults == 0
    for k in range(EARLY_WAITING):  # episode 1 never starts: the waiting list is bounded, then emptied
        assert recorder.add_record("/proposed_action" if k % 2 else "/executed_action", action(1, 0, float(k % 5)), 20 + k)
    assert not recorder.add_record("/intervention", InterventionData(0, 1, 0, 0, -1, 0, np.array([1.0]), np.array([1.0])), 40)
    assert recorder.refused["out_of_sequence"] == 2 and f"{EARLY_WAITING} messages already wait" in recorder.last_refusal
    assert recorder.close_all() == [path] and recorder.refused["out_of_sequence"] == 2 + EARLY_WAITING
    assert "its step record never came" in recorder.last_refusal and recorder.early == {}


def test_the_recorder_refuses_exactly_what_the_nodes_decoders_refuse():
    """check_message applies safeplan_shield.messaging.messages' rules (sizes, reason codes, finite values) to the bytes."""
    serialize = pytest.importorskip("rclpy.serialization").serialize_message
    from safeplan_interfaces.msg import Action, Intervention, PolicyInfo, Step
    from safeplan_shield.messaging import messages
    limits = MessageLimits.of_task(TASK)
    assert limits == MessageLimits(FEATURE, OBS, 1, 5)
    steps = [Step(cost=0.5, feature=np.zeros(FEATURE), observation=np.zeros(OBS))]
    steps += [Step(cost=c, feature=np.zeros(FEATURE), observation=np.zeros(OBS)) for c in (NAN, -0.1, 1.5, math.inf)]
    steps += [Step(reward=NAN, feature=np.zeros(FEATURE), observation=np.zeros(OBS)),
              Step(feature=np.zeros(7), observation=np.zeros(OBS)), Step(feature=np.zeros(FEATURE), observation=np.zeros(3)),
              Step(feature=np.full(FEATURE, NAN), observation=np.zeros(OBS)),
              Step(feature=np.zeros(FEATURE), observation=np.full(OBS, -math.inf))]
    actions = [Action(action=[a]) for a in (0.0, 4.0, NAN, math.inf)] + [Action(action=[]), Action(action=[1.0, 2.0])]
    interventions = [Intervention(reason=r, proposed=[1.0], executed=[1.0]) for r in (0, 5, 6, 99, 255)]
    interventions += [Intervention(reason=2, proposed=[NAN], executed=[1.0]), Intervention(reason=5, plan_id=3, plan_step=-1),
                      Intervention(reason=5, plan_id=3, plan_step=0)]
    infos = [PolicyInfo(log_prob=v) for v in (-1.0, NAN, math.inf)] + [PolicyInfo(value=NAN), PolicyInfo(cost_value=-math.inf)]
    cases = ([(mcap_io.STEP, m, lambda m: messages.step_record(m, FEATURE, OBS)) for m in steps]
             + [(mcap_io.ACTION, m, lambda m: messages.action_record(m, 1)) for m in actions]
             + [(mcap_io.INTERVENTION, m, messages.intervention_record) for m in interventions]
             + [(mcap_io.POLICY_INFO, m, messages.policy_info_record) for m in infos])
    outcomes = []
    for type_name, message, node_rule in cases:
        try:
            node_rule(message)
            node = True
        except ValueError:
            node = False
        try:
            check_message(type_name, serialize(message), limits)
            ours = True
        except RecordRefused as error:
            ours = False
            assert error.cause in ("non_finite", "wrong_size", "out_of_range") and "\n" not in str(error)
        outcomes.append((node, ours))
    assert [n for n, _ in outcomes] == [o for _, o in outcomes]
    assert [n for n, _ in outcomes] == ([True] + [False] * 9 + [True, True] + [False] * 4
                                        + [True, True] + [False] * 5 + [True] + [True] + [False] * 4)
    for action in ([7.0], [2.5], [-1.0]):  # the sim's rule on top (LockstepSim.check_batch): one of the 5 actions
        with pytest.raises(RecordRefused, match="is not one of the 5 discrete actions"):
            check_message(mcap_io.ACTION, serialize(Action(action=action)), limits)


# --- the readers: a bad file is refused whole --------------------------------------------------------
@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return record_episodes(tmp_path_factory.mktemp("good"), episodes=2, max_episode_steps=30, copies=2, seed=4)


@pytest.mark.parametrize("kind", CRAFTED)
def test_wrong_schema_text_a_renamed_topic_an_extra_channel_and_a_damaged_footer_length_are_refused_whole(
        good, tmp_path, capsys, kind):
    rng = np.random.default_rng(5)
    causes = {"schema_text": "wrong layout: schema safeplan_interfaces/msg/", "renamed_topic": "wrong layout: ",
              "extra_channel": "wrong layout: ", "footer_length": "corrupt: ValueError: footer record opcode 0x02 length "}
    for i in range(6):
        path, text = craft_file(good[i % 2], rng, kind, tmp_path / f"episode_{i:06d}.mcap")
        for read in (read_recording, read_episode, lambda p: load_episode(p, FEATURE, np.zeros(1), OBS)):
            with pytest.raises(ValueError) as error:
                read(path)
            line = str(error.value)
            assert line.startswith(f"{path}: not a readable MCAP episode ({causes[kind]}") and "\n" not in line, text
        assert replay([str(path), "--fast"]) == 2  # never republished in part
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"safeplan replay: {path}: not a readable MCAP episode (") and "\n" not in err
        episodes, skipped = learner(tmp_path).load_files([path])
        assert episodes == [] and skipped == [path]


def test_the_layout_causes_name_what_differs(good, tmp_path):
    from file_fuzz import _rewrite
    cases = {"renamed": ({"/step": "/steps"}, "channel '/steps' is not an episode topic"),
             "extra": ({"/robot0/policy_info": mcap_io.POLICY_INFO}, "two policy_info channels, '/policy_info' and '/robot0/policy_info'"),
             "typed": ({"/intervention": "/x/intervention", "/executed_action": "/intervention"},
                       "channel '/intervention' has type safeplan_interfaces/msg/Action, expected safeplan_interfaces/msg/Intervention")}
    for name, (topics, cause) in cases.items():
        path = _rewrite(good[0], tmp_path / f"{name}.mcap", topics=topics)
        with pytest.raises(ValueError, match=f"^{path}: not a readable MCAP episode \\(wrong layout: {cause}"):
            read_recording(path)
    step = mcap_io.message_definition(mcap_io.STEP)
    path = _rewrite(good[0], tmp_path / "header.mcap", definition=lambda t, text: text.split("\n" + "=" * 80)[0]
                    if t == mcap_io.STEP else text)  # the Step text without its Header and Time dependencies
    assert "MSG: std_msgs/Header" in step
    with pytest.raises(ValueError, match="wrong layout: schema safeplan_interfaces/msg/Step: its definition text"):
        read_recording(path)
    assert len(read_recording(_rewrite(good[0], tmp_path / "same.mcap")).messages) == len(read_recording(good[0]).messages)


def test_a_finished_file_whose_end_is_damaged_is_never_read_in_part(good, tmp_path):
    data = good[0].read_bytes()
    for name, change in (("magic", lambda d: d[:-1] + b"\0"), ("footer", lambda d: d[:-8 - 29] + b"\0" * 29 + d[-8:]),
                         ("tail", lambda d: d[:-20])):
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(change(data))
        with pytest.raises(ValueError, match=f"^{path}: not a readable MCAP episode \\(corrupt: "):
            read_recording(path)
    [long] = record_episodes(tmp_path / "long", max_episode_steps=400)  # several 64 KiB chunks
    cut = tmp_path / "killed.mcap"  # a killed recording (no DataEnd) is still read up to where it breaks
    cut.write_bytes(long.read_bytes()[:len(long.read_bytes()) * 2 // 3])
    assert read_recording(cut).problem.startswith(f"{cut}: breaks at byte ")


def test_the_same_episode_under_another_name_and_in_a_second_folder_is_ingested_once(good, tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir(), second.mkdir()
    for i, path in enumerate(good):
        for target in (first / path.name, first / f"episode_{700 + i:06d}.mcap", second / path.name):
            target.write_bytes(path.read_bytes())
    reader, warnings = learner(tmp_path), []
    episodes, skipped = reader.load_files(finished_episode_files([first, second]), warnings.append)
    assert sorted(e.path for e in episodes) == sorted(first / p.name for p in good)
    assert len(skipped) == 4 and reader.ingested.duplicates == 4 and len(warnings) == 4
    assert all("the same episode as " in w and "already ingested" in w and "\n" not in w for w in warnings)
    again, skipped = reader.load_files([first / good[0].name])  # a later poll: still once
    assert again == [] and skipped == [first / good[0].name] and reader.ingested.duplicates == 5
    table = craft_files(good, 2, tmp_path / "bench", per_file=1)  # the bench's duplicate case agrees
    assert table["learner"]["duplicate"] == {"sent": 4, "rejected": 4, "identical": 0, "partial": 0, "applied": 0}
    for kind in CRAFTED:
        for reader_name in ("replay", "learner"):
            assert table[reader_name][kind] == {"sent": 2, "rejected": 2, "identical": 0, "partial": 0, "applied": 0}


# --- the node: counts by cause on /diagnostics ----------------------------------------------------------
def test_recorder_node_reports_every_refusal_by_cause_on_diagnostics_and_keeps_the_episode(tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from safeplan_interfaces.msg import ActionBatch, InterventionBatch, PolicyInfoBatch, StepBatch
    from safeplan_shield.messaging import messages as m
    from safeplan_sim.recorder_node import RecorderNode
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        node = RecorderNode(context=context, parameter_overrides=[
            Parameter("folder", value=str(tmp_path)), Parameter("task", value=TASK), Parameter("copies", value=1),
            Parameter("diagnostics_period", value=0.05)])
        peer = rclpy.create_node("attacker", context=context)
        for n in (node, peer):
            executor.add_node(n)
        publishers = {name: peer.create_publisher(kind, name, m.QUEUE_DEPTH) for name, kind in (
            ("step", StepBatch), ("executed_action", ActionBatch), ("intervention", InterventionBatch),
            ("policy_info", PolicyInfoBatch))}
        reports = []
        peer.create_subscription(DiagnosticArray, "/diagnostics", reports.append, 10)

        def spin_until(condition, timeout=20.0):
            deadline = time.monotonic() + timeout
            while not condition():
                assert time.monotonic() < deadline, "timed out waiting on the ROS graph"
                executor.spin_once(timeout_sec=0.02)
        spin_until(lambda: all(p.get_subscription_count() for p in publishers.values()))
        step = lambda t, **change: m.StepRecord(0, t, 0.5, 0.0, t == 3, False, np.zeros(FEATURE), np.zeros(OBS))._replace(**change)  # noqa: E731
        sent = [("step", m.step_batch_message([step(0)])), ("step", m.step_batch_message([step(1, cost=NAN)])),
                ("step", m.step_batch_message([step(1, feature=np.zeros(7))])),
                ("executed_action", m.action_batch_message([m.ActionRecord(0, 0, np.array([NAN]))])),
                ("intervention", m.InterventionBatch(interventions=[m.Intervention(episode=0, step=0, reason=99)])),
                ("policy_info", m.PolicyInfoBatch(infos=[m.PolicyInfo(episode=0, step=0, log_prob=NAN)]))]
        sent += [("step", m.step_batch_message([step(t)])) for t in (1, 2, 3)]
        for topic, message in sent:
            publishers[topic].publish(message)
            executor.spin_once(timeout_sec=0.01)
        spin_until(lambda: node.recorder.finished or (node.recorder.last_step.get(0) == 3 and node.recorder.dropped == 5))
        spin_until(lambda: reports and {kv.key: kv.value for kv in reports[-1].status[0].values}.get("refused") == "5")
        status = reports[-1].status[0]
        values = {kv.key: kv.value for kv in status.values}
        assert status.level == status.WARN and status.name == "/recorder_node: recorder"
        assert {k: v for k, v in values.items() if k.startswith("refused_") and v != "0"} == {
            "refused_non_finite": "3", "refused_wrong_size": "1", "refused_out_of_range": "1"}
        spin_until(lambda: node.recorder.finished)
        [path] = node.recorder.finished
        episode = load_episode(path, FEATURE, np.zeros(1), OBS)
        assert path.name == "episode_000000.mcap" and episode.length == 3 and episode.terminated
        rogue = rclpy.create_node("rogue", context=context)  # a second step writer: refused on its identity
        executor.add_node(rogue)
        rogue_steps = rogue.create_publisher(StepBatch, "step", m.QUEUE_DEPTH)
        spin_until(lambda: rogue_steps.get_subscription_count())
        rogue_steps.publish(m.step_batch_message([step(0)._replace(episode=1)]))
        spin_until(lambda: node.bound["step"].refused["foreign_publisher"] == 1)
        assert node.summary()["refused_transport_foreign_publisher"] == 1 and len(node.recorder.finished) == 1
        assert node.bound["step"].binding.bound.node == "/attacker"
        node.destroy_node()
        peer.destroy_node()
        rogue.destroy_node()
    finally:
        executor.shutdown()
        rclpy.try_shutdown(context=context)
