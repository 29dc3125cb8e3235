"""safeplan_interfaces messages <-> plain records, validated at the trust boundary (no rclpy).

Every live topic and every recorded file carries these typed messages (docs/interfaces.md):

* ``step`` (StepBatch): the K copies of one vectorised step, s_t with r_{t-1} and c_t;
* ``proposed_action`` / ``executed_action`` (ActionBatch): the K answers to one StepBatch;
* ``intervention`` (InterventionBatch): the shield's decision per copy, with its reason;
* ``policy_info`` (PolicyInfoBatch): log-prob, V and V_c of each proposal;
* the fleet topic (Recovery): one tuple a shield just stored in D;
* the fleet plan topic (RecoveryPlan, plan_horizon > 1): one plan a shield just stored.

Decoding refuses anything non-finite, out of range, of the wrong size or out of copy order
with a ValueError naming the field, so a refused message is never stored or answered.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
from safeplan_interfaces.msg import (Action, ActionBatch, Intervention, InterventionBatch, PolicyInfo,
                                     PolicyInfoBatch, Recovery, RecoveryPlan, Step, StepBatch)

from ..core.records import ActionRecord, StepRecord
from ..core.shield import Reason
from .cdr import REASON_CODES, REASONS, decode_action_batch, decode_step_batch

# Every safeplan data topic is reliable, volatile, keep last QUEUE_DEPTH (publishers and
# subscribers). With one batched message per vectorised step, this is QUEUE_DEPTH steps.
QUEUE_DEPTH = 1000
# Size bounds a node checks on a message's serialised bytes before it decodes anything (an
# oversized batch is refused in O(1)): a header and per entry its fixed fields and float64 arrays,
# with slack. Observations are the policy's; a node that does not know their size allows this many.
MAX_OBSERVATION_VALUES = 4096
_HEADER_BYTES, _ENTRY_BYTES = 1024, 128


def step_batch_max_bytes(copies: int, feature_dim: int, obs_values: int = MAX_OBSERVATION_VALUES) -> int:
    return _HEADER_BYTES + int(copies) * (_ENTRY_BYTES + 8 * (int(feature_dim) + int(obs_values)))


def action_batch_max_bytes(copies: int, action_dim: int) -> int:
    """Also bounds an InterventionBatch's and a PolicyInfoBatch's entries (two action vectors each at most)."""
    return _HEADER_BYTES + int(copies) * (_ENTRY_BYTES + 16 * int(action_dim))


def recovery_max_bytes(feature_dim: int, action_values: int) -> int:
    """A Recovery, or a RecoveryPlan with ``action_values`` = plan_horizon x action_dim."""
    return _HEADER_BYTES + 8 * (int(feature_dim) + int(action_values))




class RecoveryRecord(NamedTuple):
    source: int  # the sending shield's id, so it can skip its own tuples
    reward: float  # r_t (the stored score)
    feature: np.ndarray  # (feature_dim,) b_t
    action: np.ndarray  # (action_dim,) a_t


class InterventionRecord(NamedTuple):
    episode: int
    step: int
    reason: Reason
    cluster: int
    candidates: int
    proposed: np.ndarray  # (action_dim,)
    executed: np.ndarray  # (action_dim,)
    copy: int = 0
    plan_id: int = -1  # PLAN_STEP (plan_horizon > 1): the stored plan executed; -1 otherwise
    plan_step: int = -1  # PLAN_STEP: which of its actions (0 = the first); -1 otherwise


class RecoveryPlanRecord(NamedTuple):
    source: int  # the sending shield's id, so it can skip its own plans
    plan_return: float  # the sum of the plan's rewards (its score)
    feature: np.ndarray  # (feature_dim,) b at the plan's first step
    actions: np.ndarray  # (length, action_dim) the plan's actions in order


class PolicyInfoRecord(NamedTuple):
    episode: int
    step: int
    log_prob: float
    value: float
    cost_value: float
    version: int
    copy: int = 0


def _vector(values, field: str, size: int | None = None) -> np.ndarray:
    array = np.frombuffer(values, dtype=np.float64) if hasattr(values, "typecode") else np.asarray(values, np.float64)
    if size is not None and array.shape != (size,):
        raise ValueError(f"{field} must have {size} values, got {array.size}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{field} must be finite, got NaN or Inf")
    return array


def _finite(value: float, field: str) -> float:
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{field} must be finite, got {value}")
    return value


def _flag(value, field: str) -> bool:
    """A typed bool field: True or False after deserialisation; a Python-built message (rclpy does
    not check field types unless asked) may hold anything, which is refused rather than cast."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{field} must be a bool, got {value!r}")
    return bool(value)


def _in_copy_order(items: Sequence, kind: str, copies: int | None) -> None:
    if copies is not None and len(items) != copies:
        raise ValueError(f"{kind} batch must hold {copies} copies, got {len(items)}")
    for k, item in enumerate(items):
        if item.copy != k:
            raise ValueError(f"{kind} batch entry {k} is for copy {item.copy}: copies must be 0..K-1 in order")


# --- steps --------------------------------------------------------------------------------------
def step_message(record: StepRecord) -> Step:
    """StepRecord -> Step; the header's stamp is ``record.stamp_ns`` (when the sim produced s_t)."""
    msg = Step(copy=int(record.copy), episode=int(record.episode), step=int(record.step), reward=float(record.reward),
               cost=float(record.cost), terminated=bool(record.terminated), truncated=bool(record.truncated),
               feature=np.asarray(record.feature, np.float64).ravel(), observation=np.asarray(record.obs, np.float64).ravel())
    stamp_ns = int(record.stamp_ns)
    if stamp_ns:
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return msg


def step_record(msg: Step, feature_dim: int, obs_dim: int | None = None) -> StepRecord:
    """Step -> StepRecord; ValueError naming the field when it is malformed."""
    cost = _finite(msg.cost, "cost")
    if not 0.0 <= cost <= 1.0:
        raise ValueError(f"cost must be in [0, 1], got {cost}")
    return StepRecord(msg.episode, msg.step, _finite(msg.reward, "reward"), cost, _flag(msg.terminated, "terminated"),
                      _flag(msg.truncated, "truncated"), _vector(msg.feature, "feature", feature_dim),
                      _vector(msg.observation, "observation", obs_dim), msg.copy,
                      msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)


def step_batch_message(records: Sequence[StepRecord], stamp=None) -> StepBatch:
    """The K copies' Steps in one batch. ``stamp`` (builtin_interfaces/Time) stamps the batch and
    every entry whose record carries no stamp of its own: the sim produced them all then."""
    batch = StepBatch(steps=[step_message(r) for r in records])
    if stamp is not None:
        batch.header.stamp = stamp
        for entry, record in zip(batch.steps, records):
            if not record.stamp_ns:
                entry.header.stamp = stamp
    return batch


def step_batch_records(msg: StepBatch | bytes, feature_dim: int, copies: int | None = None,
                       obs_dim: int | None = None) -> list[StepRecord]:
    """A StepBatch (or its CDR bytes, read by cdr.decode_step_batch) -> its K StepRecords, validated."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        return decode_step_batch(msg, feature_dim, copies, obs_dim)
    _in_copy_order(msg.steps, "step", copies)
    return [step_record(s, feature_dim, obs_dim) for s in msg.steps]


# --- actions ------------------------------------------------------------------------------------
def action_message(record: ActionRecord) -> Action:
    return Action(copy=int(record.copy), episode=int(record.episode), step=int(record.step),
                  action=np.asarray(record.action, np.float64).ravel())


def action_record(msg: Action, action_dim: int) -> ActionRecord:
    return ActionRecord(msg.episode, msg.step, _vector(msg.action, "action", action_dim), msg.copy)


def action_batch_message(records: Sequence[ActionRecord], stamp=None) -> ActionBatch:
    batch = ActionBatch(actions=[action_message(r) for r in records])
    if stamp is not None:
        batch.header.stamp = stamp
    return batch


def action_batch_records(msg: ActionBatch | bytes, action_dim: int, copies: int | None = None) -> list[ActionRecord]:
    """An ActionBatch (or its CDR bytes, read by cdr.decode_action_batch) -> its K ActionRecords, validated."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        return decode_action_batch(msg, action_dim, copies)
    _in_copy_order(msg.actions, "action", copies)
    return [action_record(a, action_dim) for a in msg.actions]


# --- interventions ------------------------------------------------------------------------------
def intervention_message(record: InterventionRecord) -> Intervention:
    return Intervention(copy=int(record.copy), episode=int(record.episode), step=int(record.step),
                        reason=REASON_CODES[Reason(record.reason)], cluster=int(record.cluster),
                        candidates=int(record.candidates), proposed=np.asarray(record.proposed, np.float64).ravel(),
                        executed=np.asarray(record.executed, np.float64).ravel(), plan_id=int(record.plan_id),
                        plan_step=int(record.plan_step))


def intervention_record(msg: Intervention) -> InterventionRecord:
    if msg.reason not in REASONS:
        raise ValueError(f"reason must be one of {sorted(REASONS)}, got {msg.reason}")
    if msg.plan_id < -1 or msg.plan_step < -1 or (msg.plan_id == -1) != (msg.plan_step == -1):
        raise ValueError(f"plan_id and plan_step must both be -1 or both >= 0, got {msg.plan_id}, {msg.plan_step}")
    return InterventionRecord(msg.episode, msg.step, REASONS[msg.reason], msg.cluster, msg.candidates,
                              _vector(msg.proposed, "proposed"), _vector(msg.executed, "executed"), msg.copy,
                              msg.plan_id, msg.plan_step)


def intervention_batch_message(records: Sequence[InterventionRecord], stamp=None) -> InterventionBatch:
    batch = InterventionBatch(interventions=[intervention_message(r) for r in records])
    if stamp is not None:
        batch.header.stamp = stamp
    return batch


# --- policy info --------------------------------------------------------------------------------
def policy_info_message(record: PolicyInfoRecord) -> PolicyInfo:
    return PolicyInfo(copy=int(record.copy), episode=int(record.episode), step=int(record.step),
                      log_prob=float(record.log_prob), value=float(record.value), cost_value=float(record.cost_value),
                      policy_version=int(record.version))


def policy_info_record(msg: PolicyInfo) -> PolicyInfoRecord:
    return PolicyInfoRecord(msg.episode, msg.step, _finite(msg.log_prob, "log_prob"), _finite(msg.value, "value"),
                            _finite(msg.cost_value, "cost_value"), msg.policy_version, msg.copy)


def policy_info_batch_message(records: Sequence[PolicyInfoRecord], stamp=None) -> PolicyInfoBatch:
    batch = PolicyInfoBatch(infos=[policy_info_message(r) for r in records])
    if stamp is not None:
        batch.header.stamp = stamp
    return batch


# --- fleet recoveries ---------------------------------------------------------------------------
def recovery_message(record: RecoveryRecord) -> Recovery:
    return Recovery(source=int(record.source), reward=float(record.reward),
                    feature=np.asarray(record.feature, np.float64).ravel(), action=np.asarray(record.action, np.float64).ravel())


def recovery_record(msg: Recovery, feature_dim: int, action_dim: int) -> RecoveryRecord:
    return RecoveryRecord(msg.source, _finite(msg.reward, "reward"), _vector(msg.feature, "feature", feature_dim),
                          _vector(msg.action, "action", action_dim))


# --- fleet plans (plan_horizon > 1) -------------------------------------------------------------
def recovery_plan_message(record: RecoveryPlanRecord) -> RecoveryPlan:
    actions = np.asarray(record.actions, np.float64)
    return RecoveryPlan(source=int(record.source), plan_return=float(record.plan_return), length=int(actions.shape[0]),
                        start_feature=np.asarray(record.feature, np.float64).ravel(), actions=actions.ravel())


def recovery_plan_record(msg: RecoveryPlan, feature_dim: int, action_dim: int) -> RecoveryPlanRecord:
    """RecoveryPlan -> RecoveryPlanRecord (actions (length, action_dim)); ValueError naming the field
    when it is malformed (length 0, actions not length x action_dim values, non-finite)."""
    length = int(msg.length)
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    actions = _vector(msg.actions, "actions", length * action_dim).reshape(length, action_dim)
    return RecoveryPlanRecord(msg.source, _finite(msg.plan_return, "plan_return"),
                              _vector(msg.start_feature, "start_feature", feature_dim), actions)
