"""Publisher identity from the transport: each stream trusts the first writer it sees (no rclpy).

DDS on these wheels has no authentication (docs/security.md), and rclpy 7.1.6's message info
carries no publisher GID: a callback learns ``publication_sequence_number`` (per writer,
1, 2, 3, ...) but not which writer sent the message. The graph lists every writer of a topic
(``get_publishers_info_by_topic``: endpoint GID, node name, namespace). A ``StreamBinding``
combines the two, per topic:

* trust on first use: the first message binds the stream to the topic's one writer. With two
  or more writers and no binding, no message can be told apart: ``ambiguous_publisher``;
* a writer outside ``allowed`` (node names or GIDs; empty = any) is never bound:
  ``publisher_not_allowed``;
* while only the bound writer is on the topic, a message is accepted when its sequence number
  is above the last accepted one (gaps are lost messages). A number at or below it cannot be
  the bound writer's (DDS never re-delivers): ``sequence_regressed``;
* while another writer is on the topic too (contested), every message is ``foreign_publisher``:
  nothing tells the writers' messages apart. Accepting the bound writer's next number (last + 1)
  would keep the real stream going, but a second writer that watches the topic can bring its
  own counter to that number first (it did, in the node tests, within five messages), so a
  contested stream fails closed: it stalls, it is never taken over (docs/security.md);
* when the bound writer leaves the graph, the binding resets (a restarted sim is a new
  writer), and so does ``reset()`` (the operator's service). ``rebinds`` counts new bindings;
  ``just_bound`` tells the caller that this message starts a new binding (the step order may
  then adopt the new writer's position).

``admit`` takes the writers as the caller's graph view gives them at message time.
"""
from __future__ import annotations

from typing import Iterable, NamedTuple

BINDING_CAUSES = ("ambiguous_publisher", "publisher_not_allowed", "sequence_regressed", "foreign_publisher")


class Writer(NamedTuple):
    """One DDS writer of a topic, as the graph lists it."""

    gid: str  # the endpoint GID, hex
    node: str  # fully qualified node name, "/robot0/sim_node"


def fully_qualified(namespace: str, name: str) -> str:
    """('/robot0', 'sim_node') -> '/robot0/sim_node'; ('/', 'x') -> '/x'."""
    return f"{namespace.rstrip('/')}/{name}"


class StreamBinding:
    """The trust-on-first-use binding of one topic. ``refused`` counts refusals by cause."""

    def __init__(self, topic: str, allowed: Iterable[str] = ()):
        self.topic = topic
        self.allowed = frozenset(str(a) for a in allowed)
        self.bound: Writer | None = None
        self.last_sequence: int | None = None
        self.rebinds = 0
        self.just_bound = False
        self.refused = dict.fromkeys(BINDING_CAUSES, 0)

    def is_allowed(self, writer: Writer) -> bool:
        return not self.allowed or writer.node in self.allowed or writer.gid in self.allowed

    def reset(self) -> None:
        """Forget the binding: the next message binds again (the operator's reset)."""
        self.bound, self.last_sequence = None, None

    def admit(self, writers: Iterable[Writer], sequence: int | None) -> str | None:
        """The refusal cause of one message with publication sequence number ``sequence`` (None
        when the middleware gives none) while ``writers`` are on the topic, else None (accepted)."""
        writers = tuple(writers)
        self.just_bound = False
        if self.bound is not None and self.bound not in writers:
            self.reset()  # the bound writer left the graph
        if self.bound is None:
            if len(writers) != 1:
                return self._refuse("ambiguous_publisher")
            if not self.is_allowed(writers[0]):
                return self._refuse("publisher_not_allowed")
            self.bound, self.last_sequence, self.just_bound = writers[0], None, True
            self.rebinds += 1
        elif len(writers) > 1:
            return self._refuse("foreign_publisher")
        elif sequence is not None and self.last_sequence is not None and sequence <= self.last_sequence:
            return self._refuse("sequence_regressed")
        if sequence is not None:
            self.last_sequence = int(sequence)
        return None

    def _refuse(self, cause: str) -> str:
        self.refused[cause] += 1
        return cause

    def describe(self) -> str:
        """'/robot0/sim_node (gid 01ab...)' or 'unbound', for logs and diagnostics."""
        return "unbound" if self.bound is None else f"{self.bound.node} (gid {self.bound.gid[:16]})"
