"""cmd_vel mode, pure core (no rclpy): filter velocity commands through the safety shield.

A geometry_msgs/Twist is handled as a (6,) float vector
``[linear.x, linear.y, linear.z, angular.x, angular.y, angular.z]``. Only linear.x and
angular.z (a planar robot's drive and turn) map into the shield's action space:

* ``GridMapping``: the action is the 2-vector (linear.x, angular.z) in a GridActions box.
* ``TableMapping``: the action is the index of a table of discrete moves; a Twist maps to
  the nearest move (see ``TableMapping.action_of``), a move maps back to its Twist exactly.

``TwistFilter`` keeps the latest state (one copy's safeplan_interfaces Step, taken out of
the ``step`` StepBatch: b_t, c_t, r_{t-1}) and its receive time, and answers each Twist: zero when the state is stale, unchanged
when c_t < c_hat, else what ``SafetyShield.decide`` says (Algorithm 1, lines 8-10).

Every answer is capped: each linear component (x, y, z) lies in [-max_linear, max_linear]
and each angular one in [-max_angular, max_angular]. An incoming Twist is clamped
component-wise (sign kept) *before* it is judged, so the shield decides on what can
actually go out: the proposal is the clamped Twist's action, and a pass-through or kept
proposal is the clamped Twist. A replacement (the stored action's Twist) is clamped the
same way; its ``executed`` action stays the shield's choice (a table move slowed to the cap
is still that move). Otherwise the shield only ever changes a command by replacing it: a
kept proposal within the limits goes out exactly as it came. Recoveries are recorded when
the next state arrives (lines 12-13), and a terminated or truncated state ends the episode
(line 17). Times are float seconds, passed in by the caller.

State order (``core.step_order.StepOrder`` with ``skip_ahead``): an older, re-sent or
post-final state, or a new episode not at step 0, is refused (``state_order``). A run of
``RESYNC_AFTER`` consecutive refused states that follow each other (a new episode whose first
states were lost, a restarted state source starting again at episode 0) is adopted: the old
episode ends (no transition is recorded across the jump) and ``resyncs`` counts it.

Off switch (``set_enabled(False)``, the node's ``~/toggle`` as Nav2 collision_monitor's): a
well-formed Twist then goes out exactly as it came, unclamped, with status ``disabled``;
a malformed one is still refused (zero). States are still taken, and a transition driven
by a passed-through Twist is still recorded with that Twist's action.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..core.actions import DiscreteActions, GridActions
from ..core.buffer import features_in_bounds, is_dangerous
from ..core.shield import Reason, SafetyShield, ShieldDecision
from ..core.step_order import StepOrder
from .messages import StepRecord, step_record

LINEAR_X, ANGULAR_Z = 0, 5  # indices of the mapped fields in a (6,) twist
# The navigation tasks' moves in (drive, turn) units, in their action order (safeplan_sim.navigation.ACTIONS).
NAV_MOVES = ((0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
NAV_MOVE_NAMES = ("stop", "forward", "backward", "turn_left", "turn_right")
REFUSAL_CAUSES = ("twist_shape", "twist_non_finite", "batch_copy", "feature_size", "state_non_finite",
                  "cost_range", "state_order", "state_out_of_bounds")
MAX_ABS_REWARD = 1e6  # |r_{t-1}| above this is refused (state_out_of_bounds): scores of D stay finite
_FLOAT32_MAX = float(np.finfo(np.float32).max)  # the shield keeps b_t as float32
# Output caps by default: the navigation table's drive_speed / turn_rate and the grid's default bounds, so the
# default mappings command their full range unclamped and only out-of-range input is cut.
DEFAULT_MAX_LINEAR, DEFAULT_MAX_ANGULAR = 1.0, 3.0


class TableMapping:
    """Discrete moves: action k <-> ``table[k]`` = (linear.x, angular.z); table shape (n, 2)."""

    def __init__(self, table):
        table = np.asarray(table, dtype=np.float64)
        if table.ndim != 2 or table.shape[1] != 2 or table.shape[0] < 1:
            raise ValueError(f"twist table must have shape (n, 2) with n >= 1, got {table.shape}")
        if not np.isfinite(table).all():
            raise ValueError("twist table entries must be finite")
        if len(np.unique(table, axis=0)) != len(table):
            raise ValueError("twist table entries must be distinct")
        self.table = table
        self.action_space = DiscreteActions(len(table))
        scale = np.abs(table).max(axis=0)
        self._scale = np.where(scale > 0, scale, 1.0)  # (2,) per-field unit: the largest |value| in the table
        self._unit = table / self._scale  # (n, 2) the moves in those units
        self._half_sq = 0.5 * np.einsum("ij,ij->i", self._unit, self._unit)  # (n,)

    @classmethod
    def navigation(cls, drive_speed: float = 1.0, turn_rate: float = 3.0) -> "TableMapping":
        """The navigation tasks' 5 moves (stop, forward, backward, turn left, turn right) at these speeds."""
        if not (np.isfinite(drive_speed) and np.isfinite(turn_rate) and drive_speed > 0 and turn_rate > 0):
            raise ValueError(f"drive_speed and turn_rate must be finite and > 0, got {drive_speed} and {turn_rate}")
        return cls(np.array(NAV_MOVES) * [drive_speed, turn_rate])

    def action_of(self, linear_x: float, angular_z: float) -> np.ndarray:
        """(1,) index of the nearest move: Euclidean distance after dividing each field by the
        table's largest |value| in it (so m/s and rad/s weigh alike); ties go to the lower index."""
        # argmin_e |e - q|^2 = argmin_e (|e|^2 / 2 - e.q) / m for any m > 0; m = max(|q|, 1) keeps it finite
        m = max(abs(linear_x), abs(angular_z), 1.0)
        query = np.array([linear_x / m, angular_z / m]) / self._scale
        return np.array([float(np.argmin(self._half_sq / m - self._unit @ query))])

    def twist_of(self, action) -> tuple[float, float]:
        """An action in the space (int or (1,)) -> its move's (linear.x, angular.z), exactly."""
        row = self.table[int(self.action_space.validate(action)[0])]
        return float(row[0]), float(row[1])


class GridMapping:
    """Continuous: the action is (linear.x, angular.z) in the box low..high, ``bins`` grid buckets per field.

    Values outside the box are valid actions too; they fall in the edge buckets (GridActions).
    """

    def __init__(self, low=(-1.0, -3.0), high=(1.0, 3.0), bins: int = 10):
        self.action_space = GridActions(tuple(low), tuple(high), int(bins))
        if self.action_space.dim != 2:
            raise ValueError(f"grid twist mapping needs 2 bounds (linear.x, angular.z), got {self.action_space.dim}")

    def action_of(self, linear_x: float, angular_z: float) -> np.ndarray:
        return np.array([linear_x, angular_z], dtype=np.float64)

    def twist_of(self, action) -> tuple[float, float]:
        row = self.action_space.validate(action)
        return float(row[0]), float(row[1])


TwistMapping = TableMapping | GridMapping


class Filtered(NamedTuple):
    """The answer to one Twist. ``decision`` and ``proposed`` are None when stale or refused."""

    twist: np.ndarray  # (6,) the Twist to publish, within the limits
    status: str  # "stale", "refused", "safe" (c_t < c_hat, passed through), "shielded" (decide was asked) or
    # "disabled" (the filter is switched off: passed through unchanged)
    decision: ShieldDecision | None
    proposed: np.ndarray | None  # (action_dim,) the clamped Twist as an action
    executed: np.ndarray  # (action_dim,) the published Twist as an action (a replacement: the shield's action)
    refused: str | None = None  # the cause, one of REFUSAL_CAUSES
    clamped: bool = False  # the Twist, or the replacement, had a component beyond the limits

    @property
    def stale(self) -> bool:
        return self.status == "stale"


class TwistFilter:
    """One shield stream (stream 0) driven by Twists and states.

    ``refused`` counts refused inputs by cause (they never reach the shield); ``counts``
    counts answers by status (the shield's own ``counts`` break "shielded" down by reason);
    ``clamped`` counts answers whose Twist or replacement had to be clamped to the limits.
    ``last_stored``: the (feature, action, score) tuples the last accepted state put in D.
    ``max_linear`` (m/s) and ``max_angular`` (rad/s) may change between Twists: ``set_limits``.
    """

    def __init__(self, shield: SafetyShield, mapping: TwistMapping, state_timeout: float = 0.5,
                 max_linear: float = DEFAULT_MAX_LINEAR, max_angular: float = DEFAULT_MAX_ANGULAR):
        if mapping.action_space != shield.action_space:
            raise ValueError(f"mapping space {mapping.action_space.describe()} differs from the shield's "
                             f"{shield.action_space.describe()}")
        self.shield, self.mapping = shield, mapping
        self.state_timeout = check_timeout(state_timeout)
        self.set_limits(max_linear, max_angular)
        self.clamped = 0
        self.state: StepRecord | None = None  # latest accepted state s_t
        self.received_at: float | None = None
        self.refused = dict.fromkeys(REFUSAL_CAUSES, 0)
        self.counts = {"stale": 0, "safe": 0, "shielded": 0, "refused": 0, "disabled": 0}
        self.enabled = True
        self.toggles_refused = 0  # off-requests refused (request_enabled without allow_off)
        self._order = StepOrder(skip_ahead=True)  # state order, with resync after RESYNC_AFTER consistent states
        self.episodes_finished = 0
        self.last_stored: list = []
        self._executed: np.ndarray | None = None  # action of the last Twist published since the latest state
        self._ended = False  # the latest state was final: no transition starts from it
        self._zero = mapping.action_of(0.0, 0.0)

    # -- limits ---------------------------------------------------------------------
    def set_limits(self, max_linear, max_angular) -> None:
        """Validate (``check_limits``) and apply both caps from the next Twist; nothing changes on a ValueError."""
        self.max_linear, self.max_angular = check_limits(max_linear, max_angular)
        self._cap = np.array([self.max_linear] * 3 + [self.max_angular] * 3)

    def clamp(self, twist: np.ndarray) -> tuple[np.ndarray, bool]:
        """A finite (6,) twist clamped component-wise to the limits (sign kept; in-limit values bit-identical),
        and whether any component was beyond them."""
        return np.clip(twist, -self._cap, self._cap), bool((np.abs(twist) > self._cap).any())

    @property
    def resyncs(self) -> int:
        """State runs adopted after a lost first step or a restarted source (StepOrder's resyncs)."""
        return self._order.resyncs

    def set_enabled(self, enabled: bool) -> None:
        self.enabled = bool(enabled)

    def request_enabled(self, enabled: bool, allow_off: bool) -> tuple[bool, str]:
        """A ``~/toggle`` request: switching on always succeeds; switching off only when ``allow_off`` (the node's
        allow_toggle), else it is refused, counted in ``toggles_refused``, and filtering stays on.
        Returns (success, message)."""
        if not enabled and not allow_off:
            self.toggles_refused += 1
            return False, ("refused: allow_toggle is false, so ~/toggle cannot switch filtering off "
                           "(start with -p allow_toggle:=true)")
        self.set_enabled(enabled)
        return True, f"cmd_vel shield {'enabled' if enabled else 'disabled'}"

    # -- state ----------------------------------------------------------------------
    def is_stale(self, now: float) -> bool:
        """No state yet, or its age now - received_at is outside [0, state_timeout] (the edge is fresh)."""
        return self.received_at is None or not 0.0 <= now - self.received_at <= self.state_timeout

    def on_state_batch(self, batch, copy: int, now: float) -> str | None:
        """``on_state`` for entry ``copy`` of a StepBatch; ``batch_copy`` when the batch holds no
        such entry or it is out of copy order (steps[k].copy must be k)."""
        steps = batch.steps
        if not 0 <= copy < len(steps) or steps[copy].copy != copy:
            return self._refuse("batch_copy")
        return self.on_state(steps[copy], now)

    def on_state(self, msg, now: float) -> str | None:
        """Take s_{t+1} as one safeplan_interfaces Step. Returns the refusal cause or None.

        Records (b_t, a_t, r_t, c_t, c_{t+1}) when it follows the latest state by one step of
        the same episode and a Twist was published in between (a_t: the last one published);
        a new episode id ends the old episode if it never ended; a final state ends its own.
        """
        try:
            step = step_record(msg, self.shield.feature_dim)
        except ValueError as error:
            text = str(error)
            return self._refuse("feature_size" if "values, got" in text else "cost_range" if "[0, 1]" in text
                                else "state_non_finite")
        if not (np.abs(step.feature) <= _FLOAT32_MAX).all():
            return self._refuse("state_non_finite")
        if not features_in_bounds(step.feature.astype(np.float32)[None, :], self.shield.config.feature_bounds)[0] \
                or abs(step.reward) > MAX_ABS_REWARD:
            return self._refuse("state_out_of_bounds")  # decide() would refuse it on every Twist
        previous = self.state
        located = step._replace(copy=0)  # one stream: the entry's copy index is not its order key
        if self._order.cause(located) is not None:
            return self._refuse("state_order")  # older, re-sent, or a new episode not at step 0 (skipping ahead
            # within an episode is accepted: a live state source may drop states; no transition is recorded then)
        resynced = self._order.accept([located]) > 0
        self.last_stored = []
        if previous is not None and not self._ended:
            if step.episode != previous.episode or resynced:
                self._end_episode()  # cut off without a final state, or a source that started again
            elif step.step == previous.step + 1 and self._executed is not None:
                self.shield.record(previous.feature, self._executed, step.reward, previous.cost, step.cost)
                self.last_stored = list(self.shield.last_stored)
        self.state, self.received_at, self._executed, self._ended = step, float(now), None, False
        if step.terminated or step.truncated:
            self._end_episode()
            self._ended = True
        return None

    def _end_episode(self) -> None:
        self.shield.end_episode(0)
        self.last_stored += list(self.shield.last_stored)
        self.episodes_finished += 1

    # -- twists ---------------------------------------------------------------------
    def on_twist(self, twist, now: float) -> Filtered:
        """Answer one (6,) Twist received at ``now``; the answer's twist is always finite and within the limits.

        The Twist is clamped first and the shield judges the clamped one (its mapping is the proposal)."""
        twist = np.asarray(twist, dtype=np.float64)
        cause = "twist_shape" if twist.shape != (6,) else "twist_non_finite" if not np.isfinite(twist).all() else None
        if cause is not None:
            self._refuse(cause)
            return self._answer(np.zeros(6), "refused", None, None, self._zero, cause)
        if not self.enabled:  # switched off: out exactly as it came (its action is what drives the next transition)
            passed = self.mapping.action_of(twist[LINEAR_X], twist[ANGULAR_Z])
            return self._answer(twist.copy(), "disabled", None, passed, passed)
        if self.is_stale(now):
            return self._answer(np.zeros(6), "stale", None, None, self._zero)
        twist, clamped = self.clamp(twist)
        proposed = self.mapping.action_of(twist[LINEAR_X], twist[ANGULAR_Z])
        state = self.state
        if not is_dangerous(state.cost, self.shield.config.danger_threshold):
            decision = ShieldDecision(self._natural(proposed), Reason.NOT_IN_DANGER, -1, 0)
            return self._answer(twist, "safe", decision, proposed, proposed, clamped=clamped)
        decision = self.shield.decide(proposed, state.feature, state.cost)
        if not decision.intervened:
            return self._answer(twist, "shielded", decision, proposed, proposed, clamped=clamped)
        executed = np.atleast_1d(np.asarray(decision.action, dtype=np.float64))
        out = np.zeros(6)
        out[LINEAR_X], out[ANGULAR_Z] = self.mapping.twist_of(decision.action)
        out, replacement_clamped = self.clamp(out)
        return self._answer(out, "shielded", decision, proposed, executed, clamped=clamped or replacement_clamped)

    def _answer(self, twist, status, decision, proposed, executed, cause=None, clamped=False) -> Filtered:
        self.counts[status] += 1
        self.clamped += clamped
        self._executed = executed
        return Filtered(twist, status, decision, proposed, executed, cause, clamped)

    def _refuse(self, cause: str) -> str:
        self.refused[cause] += 1
        return cause

    def _natural(self, row: np.ndarray):
        return int(row[0]) if isinstance(self.shield.action_space, DiscreteActions) else row.copy()

    def state_report(self, filtered: Filtered) -> dict:
        """The node's ``~/state`` JSON object for any answer: what was done with the Twist, and why."""
        decision, state = filtered.decision, self.state
        return {"status": filtered.status, "reason": decision.reason.value if decision is not None else filtered.status,
                "refused": filtered.refused, "clamped": filtered.clamped, "enabled": self.enabled,
                "episode": state.episode if state is not None else -1, "step": state.step if state is not None else -1,
                "cluster": decision.cluster if decision is not None else -1,
                "candidates": decision.candidates if decision is not None else 0}

    def report(self, filtered: Filtered) -> dict:
        """The shield node's ``intervention`` JSON object for an answer that has a decision."""
        decision = filtered.decision
        return {"episode": self.state.episode, "step": self.state.step, "reason": decision.reason.value,
                "cluster": decision.cluster, "candidates": decision.candidates,
                "proposed": filtered.proposed.tolist(), "executed": filtered.executed.tolist()}


def mapping_reach(mapping: TwistMapping) -> tuple[float, float]:
    """The largest |linear.x| and |angular.z| the mapping itself commands: the table's largest moves, or the
    grid box's farthest bounds (a replacement of a stored grid action can still lie outside the box)."""
    if isinstance(mapping, TableMapping):
        reach = np.abs(mapping.table).max(axis=0)
    else:
        space = mapping.action_space
        reach = np.maximum(np.abs(np.asarray(space.low, float)), np.abs(np.asarray(space.high, float)))
    return float(reach[0]), float(reach[1])


def limits_note(mapping: TwistMapping, max_linear: float, max_angular: float) -> str | None:
    """One line when a cap is below what the mapping commands (its moves go out slowed to the cap), else None.
    Not an error: a cap is the operator's last word, as Nav2's velocity_smoother max_velocity is."""
    linear, angular = mapping_reach(mapping)
    below = [f"{name} {cap:g} is below the mapping's {reach:g} {unit}" for name, cap, reach, unit in
             (("max_linear", max_linear, linear, "m/s"), ("max_angular", max_angular, angular, "rad/s")) if cap < reach]
    return "; ".join(below) + ": those commands go out clamped" if below else None


def check_limits(max_linear, max_angular) -> tuple[float, float]:
    """(max_linear, max_angular) as floats, or a one-line ValueError: each a finite number > 0."""
    for name, value, unit in (("max_linear", max_linear, "m/s"), ("max_angular", max_angular, "rad/s")):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number of {unit} > 0, got {value!r}")
    return float(max_linear), float(max_angular)


def check_timeout(value) -> float:
    """state_timeout as a float, or ValueError: a finite number of seconds > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not (np.isfinite(value) and value > 0):
        raise ValueError(f"state_timeout must be a finite number of seconds > 0, got {value!r}")
    return float(value)
