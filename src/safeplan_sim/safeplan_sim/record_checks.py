"""Per-message checks of what the recorder stores, with the task's sizes (no rclpy).

What the recorder stores must be what every reader accepts, so that one bad message is
refused on arrival instead of spoiling the file of the episode it lands in.
``check_message(type_name, cdr, limits)`` returns the decoded record (mcap_io's StepRecord,
ActionData, InterventionData or PolicyInfoData) or raises ``RecordRefused`` with a cause:

1. the CDR bytes are decoded by mcap_io's decoders, the readers' own (finite values, cost in
   [0, 1], flags 0 or 1, a known reason, cluster >= -1, plan_id / plan_step, every length
   inside the message);
2. the nodes' rules of safeplan_shield.messaging.messages that the bytes alone cannot tell: the task's
   sizes (``step_record``: feature and observation; ``action_record``: the action) and the
   reason codes (``messages.REASONS``), with the same texts. tests/test_record_trust.py
   checks that a message is refused here exactly when those decoders refuse it; they are
   not called per message, since they would repeat every finiteness check (2x the cost);
3. the learner's (recorded.episodes): |reward|, |observation| and |action| up to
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

from safeplan_shield.messaging import messages

from .mcap_io import ACTION, DECODERS, INTERVENTION, STEP, decode_intervention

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


def _cause(error: Exception) -> str:
    text = str(error)
    if "finite" in text:
        return "non_finite"
    if not isinstance(error, ValueError) or any(part in text for part in _STRUCTURE):
        return "malformed"
    return "out_of_range"


def _size(kind: str, field: str, values: np.ndarray, size: int | None) -> None:
    if size is not None and values.size != size:  # messages._vector's rule and text
        raise RecordRefused("wrong_size", f"{kind}: {field} must have {size} values, got {values.size}")


def _magnitude(values: np.ndarray) -> float:
    return float(np.abs(values).max()) if values.size else 0.0


def check_message(type_name: str, cdr: bytes, limits: MessageLimits = MessageLimits(), plan_fields: bool = True):
    """The decoded record of one serialised message, or RecordRefused (cause, one line naming the field)."""
    decoder = DECODERS.get(type_name)
    if decoder is None:
        raise RecordRefused("malformed", f"unsupported message type {str(type_name)[:80]!r}")
    try:
        record = decode_intervention(cdr, plan_fields) if type_name == INTERVENTION else decoder(cdr)
    except Exception as error:  # noqa: BLE001 - whatever the bytes make a decoder raise is a refusal
        text = str(error).strip()
        raise RecordRefused(_cause(error), text.splitlines()[0] if text else type(error).__name__) from None
    if type_name == STEP:
        _size("step", "feature", record.feature, limits.feature_dim)
        _size("step", "observation", record.obs, limits.obs_dim)
        if abs(record.reward) > MAX_MAGNITUDE or _magnitude(record.obs) > MAX_MAGNITUDE:
            raise RecordRefused("out_of_range", f"step: reward or observation magnitude above {MAX_MAGNITUDE:g}")
    elif type_name == ACTION:
        _size("action", "action", record.action, limits.action_dim)
        action = record.action
        if limits.n_actions is not None:
            if not (action.size == 1 and float(action[0]).is_integer() and 0 <= action[0] < limits.n_actions):
                raise RecordRefused("out_of_range", f"action: {action.tolist()[:4]} is not one of the "
                                                    f"{limits.n_actions} discrete actions")
        elif _magnitude(action) > MAX_MAGNITUDE:
            raise RecordRefused("out_of_range", f"action: magnitude above {MAX_MAGNITUDE:g}")
    elif type_name == INTERVENTION and record.reason not in messages.REASONS:
        raise RecordRefused("out_of_range", f"intervention: reason must be one of {sorted(messages.REASONS)}, "
                                            f"got {record.reason}")
    return record
