"""Subscriptions bound to their publisher (node glue: imports rclpy; the rules are publisher_binding's).

``BoundSubscription`` subscribes in raw mode, so a message's size is checked before anything
decodes it (``oversized``: a batch over ``max_bytes`` costs O(1)), takes the publication
sequence number from rclpy's message info, lists the topic's writers from the graph, and
hands the message to ``callback`` only when its ``StreamBinding`` admits it. Refusals are
counted in ``refused`` (causes ``BOUND_CAUSES``) and never reach the callback.

Cost per message: one ``count_publishers`` (~14 us); the full writer list
(``get_publishers_info_by_topic``, ~150 us) is fetched only when the count changes, when a
message is refused, and at most every ``REFRESH_S`` otherwise.

rclpy 7.1.6's EventsExecutor passes ``(msg, info)`` as one tuple to a callback marked
``WithMessageInfo`` (a two-parameter callback then fails with "SystemError: null argument");
the SingleThreadedExecutor passes them as two arguments. ``_on_message`` takes both forms.
"""
from __future__ import annotations

import time

from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription

from ..core.publisher_binding import BINDING_CAUSES, StreamBinding, Writer, fully_qualified

BOUND_CAUSES = (*BINDING_CAUSES, "oversized", "undecodable")
REFRESH_S = 1.0  # the writer list is refetched at least this often while messages flow
MIN_REFRESH_S = 0.05  # ... and at most this often on refusals (a flood cannot buy 150 us each time)


class BoundSubscription:
    """A raw subscription of ``msg_type`` on ``topic`` whose ``callback(msg)`` only sees messages
    from the topic's bound writer. ``on_rebind(writer)`` is called before the first message of a
    new binding (a restarted publisher). ``allowed``: node names or GIDs that may be bound.
    ``decode`` False: ``callback`` gets the serialised bytes (a caller that checks them itself)."""

    def __init__(self, node, msg_type, topic: str, callback, qos, max_bytes: int, allowed=(), on_rebind=None,
                 decode: bool = True):
        self.node, self.msg_type, self.callback, self.on_rebind = node, msg_type, callback, on_rebind
        self.decode = decode
        self.max_bytes = int(max_bytes)
        self.subscription = node.create_subscription(msg_type, topic, self._on_message, qos, raw=True)
        self.subscription._callback_type = Subscription.CallbackType.WithMessageInfo
        self.topic = self.subscription.topic_name  # fully resolved (namespace, remaps)
        self.binding = StreamBinding(self.topic, allowed)
        self.refused = dict.fromkeys(BOUND_CAUSES, 0)
        self._writers: tuple[Writer, ...] = ()
        self._fetched_at = -1e9

    def writers(self, force: bool = False) -> tuple[Writer, ...]:
        """The topic's writers now (cached; refetched as the module docstring says)."""
        now = time.monotonic()
        count = self.node.count_publishers(self.topic)
        stale = now - self._fetched_at > (MIN_REFRESH_S if force else REFRESH_S)
        if count != len(self._writers) or stale:
            self._writers = tuple(Writer(bytes(i.endpoint_gid).hex(), fully_qualified(i.node_namespace, i.node_name))
                                  for i in self.node.get_publishers_info_by_topic(self.topic))
            self._fetched_at = now
        return self._writers

    def _on_message(self, *args) -> None:
        data, info = args[0] if len(args) == 1 else args
        if len(data) > self.max_bytes:
            return self.refuse("oversized")
        sequence = info.get("publication_sequence_number") if isinstance(info, dict) else None
        writers = self.writers()
        if len(writers) != 1 or writers[0] != self.binding.bound:  # the graph may lag the message: look again
            writers = self.writers(force=True)
        cause = self.binding.admit(writers, sequence)
        if cause is not None:
            self.refused[cause] += 1
            self.node.get_logger().warning(f"{self.topic}: refused a message ({cause}; bound to "
                                           f"{self.binding.describe()})", throttle_duration_sec=5.0)
            return None
        try:
            msg = deserialize_message(data, self.msg_type) if self.decode else bytes(data)
        except Exception:  # noqa: BLE001 - bytes that do not decode are refused, whatever rclpy raises
            return self.refuse("undecodable")
        if self.binding.just_bound:
            self.node.get_logger().info(f"{self.topic}: bound to {self.binding.describe()}")
            if self.on_rebind is not None:
                self.on_rebind(self.binding.bound)
        self.callback(msg)
        return None

    def refuse(self, cause: str) -> None:
        """Count and log a refusal (also the callback's, e.g. ``undecodable`` bytes it reads itself)."""
        self.refused[cause] += 1
        self.node.get_logger().warning(f"{self.topic}: refused a message ({cause})", throttle_duration_sec=5.0)

    def reset(self) -> None:
        """The operator's reset: the next message binds again."""
        self.binding.reset()
