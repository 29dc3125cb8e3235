"""Per-message checks of what the recorder stores, with the task's sizes (no rclpy).

What the recorder stores must be what every reader accepts, so that one bad message is
refused on arrival instead of spoiling the file of the episode it lands in.
``check_message(type_name, cdr, limits)`` returns the decoded record (mcap_io's StepData,
ActionData, InterventionData or PolicyInfoData) or raises ``RecordRefused`` with a cause:

1. the CDR bytes are decoded by mcap_io's decoders, the readers' own (finite values, cost in
   [0, 1], flags 0 or 1, a known reason, cluster >= -1, plan_id / plan_step, every length
   inside the message);
2. the decoded record goes through the nodes' decoders, safeplan_shield.messages
   (``step_record`` with the task's feature and observation sizes, ``action_record`` with its
   action size, ``intervention_record``, ``policy_info_record``): the same rules the shield,
   policy and sim nodes apply to the live messages;
3. then the learner's (recorded.episodes): |reward|, |observation| and |action| up to
   MAX_MAGNITUDE, and an action inside the task's action space (discrete: one integer index
   below n), for proposed and executed actions alike (the sim refuses any other).

Causes (``RECORD_CAUSES``): ``malformed`` (bytes that are not this message: not little-endian
CDR, ends early, a length past the end), ``non_finite`` (NaN or Inf in any field),
``wrong_size`` (feature, observation or action of another size than the task's) and
``out_of_range`` (any other value no node accepts: cost outside [0, 1], reason 99, a
discrete action 7 or 2.5, a magnitude above 1e6, ...). The error text names the field.

``MessageLimits`` holds the sizes; ``MessageLimits.of_task(task)`` reads them from the task
(what the sim publishes), and a field left None is not checked.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from safeplan_shield import messages

from .mcap_io import ACTION, DECODERS, INTERVENTION, POLICY_INFO, STEP, decode_intervention

MAX_MAGNITUDE = 1e6  # |observation|, |reward| and |action| above this are refused (finite, but no task makes them)
RECORD_CAUSES = ("malformed", "non_finite", "wrong_size", "out_of_range")
_STRUCTURE = ("not little-endian CDR", "ends early", "past the end")


class RecordRefused(ValueError):
    """A message that no reader or node would accept; ``cause`` is one of RECORD_CAUSES."""

    def __init__(self, cause: str, text: str):
        super().__init__(text)
        self.cause = cause


class MessageLimits(NamedTuple):
    feature_dim: int | None = None  # values of Step.feature (b_t)
    obs_dim: int | None = None  # values of Step.observation
    action_dim: int | None = None  # values of Action.action (1 for a discrete task: the index)
    n_actions: int | None = None  # discrete tasks: an action is an integer index below this

    @classmethod
    def of_task(cls, task: str) -> "MessageLimits":
        """The sizes the sim publishes for ``task`` (a short name or id; ValueError when unknown)."""
        from .registry import make_task
        env = make_task(task).unwrapped
        try:
            space, n = env.action_space, getattr(env.action_space, "n", None)
            return cls(int(env.feature_size), int(env.observation_space.shape[0]),
                       1 if n is not None else int(np.prod(space.shape)), None if n is None else int(n))
        finally:
            env.close()


class _StepView(NamedTuple):  # a decoded Step with the message's field names, for messages.step_record
    copy: int
    episode: int
    step: int
    reward: float
    cost: float
    terminated: bool
    truncated: bool
    feature: np.ndarray
    observation: np.ndarray


class _PolicyInfoView(NamedTuple):  # ... and for messages.policy_info_record
    copy: int
    episode: int
    step: int
    log_prob: float
    value: float
    cost_value: float
    policy_version: int


def _cause(error: Exception, decoding: bool) -> str:
    text = str(error)
    if "finite" in text:
        return "non_finite"
    if decoding and (not isinstance(error, ValueError) or any(part in text for part in _STRUCTURE)):
        return "malformed"
    if not decoding and "values, got" in text:
        return "wrong_size"
    return "out_of_range"


def _check_action(kind: str, action: np.ndarray, limits: MessageLimits) -> None:
    if limits.n_actions is not None:
        if not (action.size == 1 and float(action[0]).is_integer() and 0 <= action[0] < limits.n_actions):
            raise RecordRefused("out_of_range", f"{kind}: {action.tolist()[:4]} is not one of the "
                                                f"{limits.n_actions} discrete actions")
    elif np.max(np.abs(action), initial=0.0) > MAX_MAGNITUDE:
        raise RecordRefused("out_of_range", f"{kind}: action magnitude above {MAX_MAGNITUDE:g}")


def check_message(type_name: str, cdr: bytes, limits: MessageLimits = MessageLimits(), plan_fields: bool = True):
    """The decoded record of one serialised message, or RecordRefused (cause, one line naming the field)."""
    kind = type_name.rsplit("/", 1)[-1]
    try:
        record = decode_intervention(cdr, plan_fields) if type_name == INTERVENTION else DECODERS[type_name](cdr)
    except KeyError:
        raise RecordRefused("malformed", f"unsupported message type {type_name!r}") from None
    except Exception as error:  # noqa: BLE001 - whatever the bytes make a decoder raise is a refusal
        raise RecordRefused(_cause(error, True), str(error).splitlines()[0] if str(error) else type(error).__name__) from None
    try:
        if type_name == STEP:
            messages.step_record(_StepView(record.copy, record.episode, record.step, record.reward, record.cost,
                                           record.terminated, record.truncated, record.feature, record.obs),
                                 limits.feature_dim, limits.obs_dim)
        elif type_name == ACTION:
            messages.action_record(record, limits.action_dim)
        elif type_name == INTERVENTION:
            messages.intervention_record(record)
        elif type_name == POLICY_INFO:
            messages.policy_info_record(_PolicyInfoView(*record))
    except ValueError as error:
        raise RecordRefused(_cause(error, False), f"{kind}: {error}".splitlines()[0]) from None
    if type_name == STEP:
        if abs(record.reward) > MAX_MAGNITUDE or np.max(np.abs(record.obs), initial=0.0) > MAX_MAGNITUDE:
            raise RecordRefused("out_of_range", f"step: reward or observation magnitude above {MAX_MAGNITUDE:g}")
    elif type_name == ACTION:
        _check_action("action", record.action, limits)
    return record
