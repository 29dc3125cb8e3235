"""Pairs streams of step records with proposed actions and drives the shield (Algorithm 1).

This is the whole behaviour of the shield node, without rclpy: the node only turns
messages into StepRecord / ActionRecord and publishes what this returns.

One shield can serve K copies of a task (the sim node's ``copies``): a record belongs to
stream ``record.copy``, which is also the shield's stream (``decide``/``record``/
``end_stream``). Every stream pairs its own steps and actions; all streams share one
safety buffer D.

Batches (``on_step_batch`` / ``on_action_batch``): the K copies of one vectorised step
arrive as one StepBatch and are answered as one batch. Each copy is still paired and
decided per stream; the batch's answer (K ``Executed`` in copy order) is returned once
every copy of the current step batch is decided, exactly once. A final record (terminated
or truncated) takes no decision: its entry passes the proposal through unapplied
(``decision`` None), so the answer is complete for the sim, which ignores it. A proposal
batch may overtake its step batch on the way: its entries are held (``early``) and taken
when the step batch arrives. An action batch with any entry outside the action space is
refused whole (``malformed_action``, counted once), before any copy is decided.

Every input that is dropped is counted by cause (``dropped``, keys ``DROP_CAUSES``);
``report()`` sums up the counts the node publishes on /diagnostics.

Trust (issue: no single message may take the graph down, poison D, or be answered when
invalid). On the data entry points (``on_step_batch``, ``on_step_data``, ``on_fleet_data``):

* a step record must follow its copy's last one (``step_order.StepOrder`` with the sim's
  episode scheme, stride K): a re-sent step is ``replayed_step``, an older one or one that
  skips ahead ``out_of_order_step``; b_t outside the shield's [feature_low, feature_high]
  or |r_{t-1}| > ``max_abs_reward`` is ``step_out_of_bounds``. One bad entry refuses the
  whole batch, counted once, before any copy takes it; a refused batch is never answered.
* a fleet tuple: malformed (wrong sizes, non-finite) is ``rejected_fleet``; a source outside
  ``fleet_allowed_sources`` (when not empty) ``fleet_not_allowed``; more than
  ``fleet_burst`` tuples at once or ``fleet_rate_limit`` per second from one source
  (token bucket, times passed in) ``fleet_rate_limited``; b_t outside the feature bounds,
  an action outside the action space or |r| > ``max_abs_reward`` ``fleet_out_of_bounds``.
  None of them reaches D.
* a fleet plan (RecoveryPlan, plan_horizon > 1; ``on_fleet_plan_data``) goes through the same
  checks and is counted under the same causes: malformed (length 0, actions not length x
  action_dim values, non-finite) ``rejected_fleet``; ``fleet_not_allowed``; one token of its
  source's bucket (shared with its tuples) else ``fleet_rate_limited``; start feature outside
  the bounds, an action outside the action space, length > plan_horizon or |return| >
  ``max_abs_reward`` ``fleet_out_of_bounds``. None of them reaches the PlanBuffer.

Plans (plan_horizon > 1): ``report()`` counts PLAN_STEP decisions that executed something other
than the proposal (``plan_overrides``) as interventions too (``ShieldDecision.intervened``), and
adds ``plan_steps``, ``plans``, ``plans_stored``, ``fleet_plans_received`` and
``plan_abandoned_<cause>``. With plan_horizon 1 the report is exactly the paper's keys.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

import time

from ..core.buffer import finite_feature
from .messages import (ActionRecord, StepRecord, action_batch_records, action_record, recovery_plan_record,
                       recovery_record, step_batch_records, step_record)
from ..core.shield import SafetyShield, ShieldDecision
from ..core.step_order import StepOrder, TokenBucket

# Why an input was dropped: a step or action vector that does not unpack (or a NaN / out-of-space
# action), an action for an older or finished step (or pushed out of the early-action hold), a
# second action for one step, and a fleet recovery that does not fit this shield's D.
# Then the trust checks: a step re-sent or out of order, a step with b_t or r_{t-1} out of bounds, and a
# fleet tuple out of bounds, over its source's rate, or from a source not on the allowlist.
DROP_CAUSES = ("malformed_step", "malformed_action", "stale_action", "duplicate_action", "rejected_fleet",
               "replayed_step", "out_of_order_step", "step_out_of_bounds", "fleet_out_of_bounds",
               "fleet_rate_limited", "fleet_not_allowed", "action_out_of_box", "early_action_refused")
# How far ahead of its copy's current step a proposal may arrive and be held (it overtook its step
# record on the way: in practice the next step). Further ahead is ``early_action_refused``.
MAX_EARLY_AHEAD = 2
MAX_FLEET_SOURCES = 1024  # rate-limit buckets kept; the least recently seen source is forgotten beyond this


class DroppedInput(ValueError):
    """An input refused by a trust check; ``cause`` is its DROP_CAUSES entry."""

    def __init__(self, cause: str, message: str):
        super().__init__(f"{cause}: {message}")
        self.cause = cause



class Executed(NamedTuple):
    episode: int
    step: int
    action_row: np.ndarray  # (action_dim,) the executed action as a flat row
    decision: ShieldDecision | None  # None: a final record's pass-through (no decision, nothing applied)
    proposed: np.ndarray  # (action_dim,) the action the policy proposed
    copy: int = 0


class Recovery(NamedTuple):
    """A tuple just stored in D (Algorithm 1, line 13), for sharing with other shields."""

    feature: np.ndarray  # (feature_dim,) b_t
    action: np.ndarray  # (action_dim,) a_t
    reward: float  # its score: r_t, or r_t + ... + r_{t+H-1} with rank_horizon H


class _Stream:
    __slots__ = ("current", "executed")

    def __init__(self):
        self.current: StepRecord | None = None  # s_t awaiting its action
        self.executed: Executed | None = None  # a_t executed for ``current``


class ShieldSession:
    """K streams of steps. Counts every dropped input by cause in ``dropped``."""

    MAX_EARLY_PER_STREAM = 16

    def __init__(self, shield: SafetyShield, copies: int = 1, defer_rebuild: bool = False,
                 max_abs_reward: float = 1e3, fleet_rate_limit: float = 200.0, fleet_burst: int = 400,
                 fleet_allowed_sources=()):
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        self.configure_trust(max_abs_reward, fleet_rate_limit, fleet_burst, fleet_allowed_sources)
        self.order = StepOrder(episode_stride=int(copies))  # the sim's scheme: copy k runs k, k + K, ...
        self._buckets: dict[int, TokenBucket] = {}
        self.shield, self.copies = shield, int(copies)
        self.streams = [_Stream() for _ in range(self.copies)]
        self.episodes_finished = 0
        self.dropped = dict.fromkeys(DROP_CAUSES, 0)
        self.fleet_received = 0  # recoveries of other shields stored in D
        self.failures_remembered = 0  # failure_memory > 0: failed episodes whose last dangerous (b, a) entered F
        self.fleet_plans_received = 0  # plans of other shields stored in the PlanBuffer (plan_horizon > 1)
        self.plan_overrides = 0  # PLAN_STEP decisions whose executed action is not the proposal
        self.plans_stored = 0  # plans this shield's own recoveries stored (plan_horizon > 1)
        self.last_stored_plans: list[int] = []  # ids of the plans the last on_step (or flush) stored
        self._reported_drops = 0  # sum(dropped) at the last report()
        self.early: dict[tuple[int, int, int], ActionRecord] = {}  # (copy, episode, step): overtook its step record
        self.last_stored: list[Recovery] = []  # the tuples the last on_step (or flush) put in D
        self._last_stream = 0
        self._batch: list[tuple[int, int]] | None = None  # (episode, step) per copy of the current step batch
        self._answered = True  # the current step batch was answered (or there is none)
        self.batches_answered = 0
        # With K copies, episodes tend to end together; deferring lets the node rebuild once for
        # all of them (``rebuild_if_pending``) instead of K times back to back while actions wait.
        self.defer_rebuild, self.rebuild_pending, self.rebuilds = bool(defer_rebuild), False, 0

    def configure_trust(self, max_abs_reward: float, fleet_rate_limit: float, fleet_burst: int,
                        fleet_allowed_sources=()) -> None:
        """Validate and set the trust bounds (ValueError naming the bad one; nothing changes then)."""
        values = (float(max_abs_reward), float(fleet_rate_limit), float(fleet_burst))
        if not all(np.isfinite(values)) or min(values) <= 0 or values[2] < 1:
            raise ValueError("max_abs_reward and fleet_rate_limit must be finite and > 0 and fleet_burst >= 1, got "
                             f"{max_abs_reward!r}, {fleet_rate_limit!r}, {fleet_burst!r}")
        allowed = frozenset(s if isinstance(s, str) else int(s) for s in fleet_allowed_sources)
        if any(s == "" or not isinstance(s, str) and s < 0 for s in allowed):
            raise ValueError(f"fleet_allowed_sources must be ids >= 0 or node names, got {sorted(map(str, allowed))}")
        self.max_abs_reward, self.fleet_rate_limit, self.fleet_burst = values
        self.fleet_allowed_sources = allowed
        for bucket in getattr(self, "_buckets", {}).values():
            bucket.rate, bucket.burst = self.fleet_rate_limit, self.fleet_burst

    def _step_cause(self, records) -> tuple[str, str] | None:
        """(cause, reason) for the first record of a batch that fails a trust check, else None."""
        bounds = self.shield.config.feature_bounds
        for r in records:
            try:
                finite_feature(r.feature, self.shield.feature_dim, bounds)
            except ValueError as error:
                return "step_out_of_bounds", f"copy {r.copy}: {error}"
            if abs(r.reward) > self.max_abs_reward:
                return "step_out_of_bounds", f"copy {r.copy}: |reward| {abs(r.reward):g} > max_abs_reward {self.max_abs_reward:g}"
        cause = self.order.check(records)
        if cause is not None:
            last = {r.copy: self.order.last.get(int(r.copy)) for r in records}
            return cause, f"(copy, episode, step) {[(r.copy, r.episode, r.step) for r in records]} after {last}"
        return None

    def _admit_steps(self, records) -> None:
        """Count and raise DroppedInput when a trust check refuses the records; else note their position."""
        refused = self._step_cause(records)
        if refused is not None:
            self.dropped[refused[0]] += 1
            raise DroppedInput(*refused)
        self.order.accept(records)

    @property
    def MAX_EARLY(self) -> int:
        return self.MAX_EARLY_PER_STREAM * self.copies

    @property
    def last_recovery(self) -> Recovery | None:
        """The last of ``last_stored``, or None."""
        return self.last_stored[-1] if self.last_stored else None

    @property
    def current(self) -> StepRecord | None:
        """The latest step record of the stream that stepped last."""
        return self.streams[self._last_stream].current

    def on_step(self, step: StepRecord) -> bool:
        """Take s_{t+1}: store a recovery (lines 12-13), rebuild at episode end (line 17). A step
        ending its episode terminated with cost 1 is a failure: with failure_memory > 0 it moves the
        visit's last dangerous (b, a) into F first (beyond the paper, as the trainer does).

        Returns True when this step ended an episode.
        """
        self._last_stream = index = self._stream(step.copy)
        stream = self.streams[index]
        previous, executed = stream.current, stream.executed
        self.last_stored, self.last_stored_plans = [], []
        if previous is not None and executed is not None and step.episode == previous.episode and step.step == previous.step + 1:
            self.shield.record(previous.feature, executed.action_row, step.reward, previous.cost, step.cost, index)
            self._collect()
        elif previous is not None and step.episode != previous.episode and not (previous.terminated or previous.truncated):
            self._finish_episode(index)  # the old episode was cut off without a final step
        stream.current, stream.executed = step, None
        if step.failed and self.shield.record_failure(index):
            self.failures_remembered += 1  # a failure (docs/tasks.md): F takes its visit's last dangerous (b, a)
        if step.terminated or step.truncated:
            self._finish_episode(index)
            return True
        return False

    def _stream(self, copy: int) -> int:
        if not 0 <= int(copy) < self.copies:
            raise ValueError(f"copy must be in [0, {self.copies}), got {copy}")
        return int(copy)

    def on_step_data(self, msg) -> bool:
        """``on_step`` for one safeplan_interfaces Step. A malformed one (messages.step_record
        refuses it, or its copy is not one of ours) is counted as ``malformed_step`` and its
        ValueError raised again, for the caller to log."""
        try:
            record = step_record(msg, self.shield.feature_dim)
            self._stream(record.copy)
        except ValueError:
            self.dropped["malformed_step"] += 1
            raise
        self._admit_steps([record])
        return self.on_step(record)

    def on_action_data(self, msg) -> Executed | None:
        """``on_action`` for one Action message; a malformed one is counted and dropped."""
        try:
            record = action_record(msg, self.shield.action_space.dim)
            self._stream(record.copy)
            self.shield.action_space.validate(record.action)
        except ValueError:
            self.dropped["malformed_action"] += 1
            return None
        if not self.shield.action_space.contains(record.action):
            self.dropped["action_out_of_box"] += 1
            return None
        return self.on_action(record)

    def on_fleet_data(self, msg, own_source: int, now: float | None = None, source=None) -> bool:
        """Store another shield's Recovery message; False for one of ours (source ``own_source``,
        already in D). ``now``: seconds on a monotonic clock (default time.monotonic()), for the
        per-source rate limit. ``source``: the sender's identity as the transport knows it (the
        node name of the topic's bound writer, publisher_binding); the allowlist and the rate
        limit key on it, and the message's self-declared ``source`` field is then ignored. A
        refused one is counted by cause (``rejected_fleet`` when malformed, ``fleet_not_allowed``,
        ``fleet_rate_limited``, ``fleet_out_of_bounds``) and a ValueError raised."""
        stored, _ = self._store_fleet(msg, recovery_record, own_source, now, source,
                                      lambda r: self.add_shared(r.feature, r.action, r.reward))
        self.fleet_received += stored
        return stored

    def on_fleet_plan_data(self, msg, own_source: int, now: float | None = None, source=None) -> int | None:
        """Store another shield's RecoveryPlan message (plan_horizon > 1); returns its plan id, or
        None for one of ours (source ``own_source``). Trust as ``on_fleet_data``, with the same
        causes and the source's same token bucket (one token per plan); out of bounds also covers
        a length above plan_horizon, and a ValueError is raised for every refused plan."""
        stored, plan = self._store_fleet(msg, recovery_plan_record, own_source, now, source,
                                         lambda r: self.add_shared_plan(r.feature, r.actions, r.plan_return))
        self.fleet_plans_received += stored
        return plan

    def _store_fleet(self, msg, decode, own_source: int, now: float | None, source, store):
        """The skeleton both fleet messages share: ``decode(msg, d, action_dim)`` (malformed: ``rejected_fleet``),
        one of ours is not stored, the allowlist and rate limit (``_admit_fleet``), then ``store(record)``, whose
        ValueError counts as ``fleet_out_of_bounds``. Returns (stored, what ``store`` returned or None)."""
        try:
            record = decode(msg, self.shield.feature_dim, self.shield.action_space.dim)
        except ValueError:
            self.dropped["rejected_fleet"] += 1
            raise
        source = int(record.source) if source is None else source
        if source == own_source:
            return False, None
        self._admit_fleet(source, now)
        try:
            return True, store(record)
        except ValueError as error:
            self.dropped["fleet_out_of_bounds"] += 1
            raise DroppedInput("fleet_out_of_bounds", f"source {source}: {error}") from None

    def _admit_fleet(self, source, now: float | None) -> None:
        """The allowlist and the per-source rate limit; counts and raises DroppedInput on a refusal."""
        names = source if isinstance(source, tuple) else (source,)  # a Writer: its node name or its GID
        if self.fleet_allowed_sources and not self.fleet_allowed_sources.intersection(names):
            self.dropped["fleet_not_allowed"] += 1
            raise DroppedInput("fleet_not_allowed", f"source {source} is not in fleet_allowed_sources")
        if not self._bucket(source, time.monotonic() if now is None else float(now)):
            self.dropped["fleet_rate_limited"] += 1
            raise DroppedInput("fleet_rate_limited", f"source {source} is over {self.fleet_rate_limit:g} tuples/s "
                                                     f"(burst {self.fleet_burst:g})")

    def add_shared_plan(self, feature, actions, plan_return) -> int:
        """Store a plan another shield found; ValueError when malformed or out of bounds (the shield's
        ``add_plan`` checks, and |plan_return| <= max_abs_reward). Returns its plan id."""
        plan_return = float(np.asarray(plan_return, dtype=np.float64).reshape(()))
        if not abs(plan_return) <= self.max_abs_reward:  # NaN fails too
            raise ValueError(f"plan_return must be finite with |plan_return| <= {self.max_abs_reward:g}, got {plan_return}")
        return self.shield.add_plan(feature, actions, plan_return)

    def _bucket(self, source, now: float) -> bool:
        bucket = self._buckets.pop(source, None)  # re-inserted last: the dict is in order of last use
        if bucket is None:
            bucket = TokenBucket(self.fleet_rate_limit, self.fleet_burst, now)
            while len(self._buckets) >= MAX_FLEET_SOURCES:
                del self._buckets[next(iter(self._buckets))]
        self._buckets[source] = bucket
        return bucket.take(now)

    # -- batches ----------------------------------------------------------------------
    def on_step_batch(self, msg) -> tuple[bool, list[Executed] | None]:
        """Take a StepBatch (K copies in copy order): each copy's ``on_step`` and its held early
        action. Returns (whether an episode ended, the batch's answer if it is already complete).

        A malformed batch (wrong count or order, any entry refused) is counted once as
        ``malformed_step`` and its ValueError raised again; no copy takes it."""
        try:
            records = step_batch_records(msg, self.shield.feature_dim, self.copies)
        except ValueError:
            self.dropped["malformed_step"] += 1
            raise
        self._admit_steps(records)  # replayed, out of order or out of bounds: counted, DroppedInput raised
        self._batch, self._answered = [(r.episode, r.step) for r in records], False
        ended, stored, plans = False, [], []
        for record in records:
            ended |= self.on_step(record)
            stored += self.last_stored
            plans += self.last_stored_plans
            self.take_early_action()
        self.last_stored, self.last_stored_plans = stored, plans
        return ended, self._answer()

    def on_action_batch(self, msg) -> list[Executed] | None:
        """Take an ActionBatch: every entry is checked (count, order, size, finite, inside the
        action space) before any copy is decided, and a batch with one bad entry is refused
        whole (``malformed_action``, once). Then each entry goes to ``on_action`` (stale,
        duplicate and early entries are counted or held there, per copy). Returns the answer
        to the current step batch once all K copies are decided, else None."""
        try:
            records = action_batch_records(msg, self.shield.action_space.dim, self.copies)
            for record in records:
                self.shield.action_space.validate(record.action)
        except ValueError:
            self.dropped["malformed_action"] += 1
            return None
        if not all(self.shield.action_space.contains(record.action) for record in records):
            self.dropped["action_out_of_box"] += 1  # a continuous proposal outside [low, high]
            return None
        admitted = [self._admit(record) for record in records]
        waiting = [entry for entry in admitted if entry is not None and entry[2] is not None]
        try:  # the copies in danger or not, decided at once: what on_action's decides return, in order
            decisions = self.shield.decide_batch([e[0].action for e in waiting], [e[2].feature for e in waiting],
                                                 [e[2].cost for e in waiting], [e[1] for e in waiting])
        except ValueError:  # one bad entry: decide them one by one, so only it is dropped
            decisions = [None] * len(waiting)
        for (record, index, current), decision in zip(waiting, decisions):
            self._executed(record, index, current, decision)
        return self._answer()

    def _answer(self) -> list[Executed] | None:
        if self._answered or self._batch is None:
            return None
        answer = [stream.executed for stream in self.streams]
        if any(e is None or (e.episode, e.step) != key for e, key in zip(answer, self._batch)):
            return None
        self._answered = True
        self.batches_answered += 1
        return answer

    def on_action(self, record: ActionRecord) -> Executed | None:
        """Filter a_t for its stream's current step (lines 8-10). Returns None when dropped or held.

        An action for a step not seen yet (it overtook its step record on the way) is held,
        keyed by (copy, episode, step), and answered by ``take_early_action`` once that step
        arrives. Only a step at most MAX_EARLY_AHEAD ahead of the copy's current one (the same
        episode, or step < MAX_EARLY_AHEAD of the copy's next episode) is held; anything
        further is ``early_action_refused``. At most MAX_EARLY_PER_STREAM are held per copy
        (the one held longest counts as stale when more come), and a held entry expires
        (stale) once its copy's stream passes it.
        """
        entry = self._admit(record)
        if entry is None or entry[2] is None:
            return None if entry is None else self.streams[entry[1]].executed
        return self._executed(*entry, None)

    def _admit(self, record: ActionRecord) -> tuple[ActionRecord, int, StepRecord | None] | None:
        """on_action's checks: None when dropped or held; (record, stream, None) when a final
        record passed it through; (record, stream, current step) when it awaits a decision."""
        index = self._stream(record.copy)
        stream = self.streams[index]
        current = stream.current
        if current is None or (record.episode, record.step) > (current.episode, current.step):
            if not self._may_hold(current, record):
                self.dropped["early_action_refused"] += 1
                return None
            self.early[(index, record.episode, record.step)] = record
            held = [k for k in self.early if k[0] == index]
            for old in held[:max(0, len(held) - self.MAX_EARLY_PER_STREAM)]:
                del self.early[old]  # dicts keep insertion order: the first held go first
                self.dropped["stale_action"] += 1
            return None
        if (record.episode, record.step) != (current.episode, current.step):
            self.dropped["stale_action"] += 1
            return None
        if stream.executed is not None:
            self.dropped["duplicate_action"] += 1
            return None
        proposed = np.asarray(record.action, dtype=np.float64)
        if current.terminated or current.truncated:
            if self._batch is None:  # per-record use: a final record takes no action
                self.dropped["stale_action"] += 1
                return None
            stream.executed = Executed(record.episode, record.step, proposed.copy(), None, proposed, index)
            return record, index, None  # batch use: passed through so the answer is complete; the sim ignores it
        return record, index, current

    def _executed(self, record: ActionRecord, index: int, current: StepRecord, decision: ShieldDecision | None):
        """Decide (unless ``decision`` came from a batch) and set the stream's executed action."""
        stream = self.streams[index]
        proposed = np.asarray(record.action, dtype=np.float64)
        if decision is None:
            try:
                decision = self.shield.decide(record.action, current.feature, current.cost, index)
            except ValueError:
                self.dropped["malformed_action"] += 1
                return None
        if decision.overrides:
            self.plan_overrides += 1
        row = np.atleast_1d(np.asarray(decision.action, dtype=np.float64))
        stream.executed = Executed(record.episode, record.step, row, decision, proposed, index)
        return stream.executed

    def _may_hold(self, current: StepRecord | None, record: ActionRecord) -> bool:
        """Whether an early action is near enough to its copy's current step to be held."""
        if current is None:
            return record.step < MAX_EARLY_AHEAD  # no position yet: the first steps of an episode
        if record.episode == current.episode:
            return record.step - current.step <= MAX_EARLY_AHEAD
        return record.episode == current.episode + self.copies and record.step < MAX_EARLY_AHEAD

    def take_early_action(self) -> Executed | None:
        """After ``on_step``: answer a held action for that stream's new step, if one came early."""
        index = self._last_stream
        current = self.streams[index].current
        key = (index, current.episode, current.step)
        for old in [k for k in self.early if k[0] == index and k < key]:
            del self.early[old]
            self.dropped["stale_action"] += 1
        record = self.early.pop(key, None)
        return None if record is None else self.on_action(record)

    def add_shared(self, feature, action, reward) -> None:
        """Store a recovery another shield found (fleet memory); ValueError when malformed or out of
        bounds (b_t outside the shield's feature bounds, a_t outside the action space, |r| > max_abs_reward)."""
        feature = finite_feature(feature, self.shield.feature_dim, self.shield.config.feature_bounds)
        if not self.shield.action_space.contains(action):
            raise ValueError(f"action must lie in {self.shield.action_space.describe()}")
        reward = float(np.asarray(reward, dtype=np.float64).reshape(()))
        if not abs(reward) <= self.max_abs_reward:  # NaN fails too
            raise ValueError(f"reward must be finite with |reward| <= {self.max_abs_reward:g}, got {reward}")
        self.shield.buffer.add(feature, action, reward)

    def report(self) -> tuple[bool, str, dict[str, int]]:
        """(warn, message, counts) for a diagnostics report: warn when inputs were dropped since
        the previous report. Counts: decisions and their outcomes, D, episodes, held actions,
        fleet tuples received and ``dropped_<cause>`` for every cause. With plan_horizon > 1,
        ``interventions`` also counts the plan steps that overrode the proposal (``plan_overrides``),
        and the plan counts follow (module docstring)."""
        decisions = self.shield.counts
        counts = {"decisions": sum(decisions.values()), "interventions": decisions["replaced"] + self.plan_overrides,
                  "released": decisions["released"], "buffer_size": len(self.shield.buffer),
                  "episodes": self.episodes_finished, "held_actions": len(self.early),
                  "batches_answered": self.batches_answered, "stream_resyncs": self.order.resyncs,
                  "fleet_received": self.fleet_received, **{f"dropped_{c}": n for c, n in self.dropped.items()}}
        if self.shield.config.failure_memory:
            counts.update({"failures_remembered": self.failures_remembered, "failure_rows": len(self.shield.failures),
                           "failure_vetoes": self.shield.failure_vetoes})
        if self.shield.config.plan_horizon > 1:
            counts.update({"plan_steps": decisions["plan_step"], "plan_overrides": self.plan_overrides,
                           "plans": len(self.shield.plans), "plans_stored": self.plans_stored,
                           "fleet_plans_received": self.fleet_plans_received,
                           **{f"plan_abandoned_{c}": n for c, n in self.shield.plan_abandoned.items()}})
        new = sum(self.dropped.values()) - self._reported_drops
        self._reported_drops += new
        if not new:
            return False, "ok", counts
        causes = ", ".join(f"{c} {n}" for c, n in self.dropped.items() if n)
        return True, f"{new} input(s) dropped since the last report (in all: {causes})", counts

    def rebuild_if_pending(self) -> bool:
        """Line 17 for every episode that ended since the last call, in one rebuild."""
        if not self.rebuild_pending:
            return False
        self.rebuild_pending = False
        self.shield.end_episode()
        self.rebuilds += 1
        return True

    def flush(self) -> None:
        """End every stream's episode in the shield (shutdown: recoveries awaiting rewards enter D)."""
        self.last_stored, self.last_stored_plans = [], []
        for index in range(self.copies):
            self.shield.end_stream(index)
            self.rebuild_pending |= self._collect()

    def _collect(self) -> bool:
        """Append what the shield's last call put in D to ``last_stored``; whether there was any."""
        stored = [Recovery(np.asarray(f, dtype=np.float64), a, float(r)) for f, a, r in self.shield.last_stored]
        self.last_stored += stored
        self.last_stored_plans += self.shield.last_stored_plans
        self.plans_stored += len(self.shield.last_stored_plans)
        return bool(stored) or bool(self.shield.last_stored_plans)

    def _finish_episode(self, index: int) -> None:
        self.episodes_finished += 1
        self.shield.end_stream(index)
        self._collect()
        self.rebuild_pending = True
        if not self.defer_rebuild:
            self.rebuild_if_pending()
