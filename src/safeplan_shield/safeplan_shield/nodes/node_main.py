"""The one ``main()`` every safeplan node shares (node glue: imports rclpy)."""
from __future__ import annotations

import signal
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from ..core.persistence import BufferFileError
from .ros_env import keep_dds_local


DRAIN_IDLE_S = 0.3  # a stopped node that takes nothing for this long has drained its queues
DRAIN_MAX_S = 10.0  # ... and drains at most this long (a writer that never stops cannot hold the stop)


def spin_until_idle(spin_once, taken, idle_s: float = DRAIN_IDLE_S, max_s: float = DRAIN_MAX_S,
                    clock=time.monotonic) -> bool:
    """Call ``spin_once()`` until ``taken()`` (a count of messages the node took) has not grown for ``idle_s``,
    at most ``max_s``; True when it went idle, False when it hit the cap."""
    started = last_change = clock()
    count = taken()
    while clock() - last_change < idle_s:
        if clock() - started >= max_s:
            return False
        spin_once()
        if taken() != count:
            count, last_change = taken(), clock()
    return True


def run_node(make_node, name: str, args=None, on_shutdown=None, drain=None) -> int:
    """Keep DDS local, build the node (a ValueError is one line on stderr, exit 2), spin until
    Ctrl-C, SIGTERM or shutdown, then call ``on_shutdown(node)`` and clean up. Returns the exit code.
    ``drain(node)``: a count of the messages the node took; after a stop signal the node keeps spinning
    until it stops growing (``spin_until_idle``), so a reader that fell behind takes what is queued.

    rclpy's own signal handlers are off, so the context is still valid in ``on_shutdown``
    (its log lines still reach /rosout); SIGINT and SIGTERM both end the spin, after the
    callback that is running (if any) returns."""
    keep_dds_local()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)
    _STOP.clear()
    node = executor = None
    code = 0
    stop_signals = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)  # a stop during start-up waits until the node exists
    try:
        node = make_node()
        executor = make_executor()
        executor.add_node(node)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, stop_signals)  # a pending stop is recorded here
        while node.context.ok() and not _STOP:  # a bounded wait, so a stop is seen within 0.1 s
            executor.spin_once(timeout_sec=0.1)
        if drain is not None and node.context.ok():
            spin_until_idle(lambda: executor.spin_once(timeout_sec=0.05), lambda: drain(node))
    except (ValueError, BufferFileError) as error:
        if node is not None:
            raise
        print(f"{name}: {error}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, stop_signals)
        if node is not None:
            if on_shutdown is not None:
                on_shutdown(node)
            if executor is not None:
                executor.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


_STOP = set()  # holds the stop signal once one arrived


def _interrupt(signum, frame):
    """Only record the stop. Raising here would throw out of whatever C++ the executor is in: a
    KeyboardInterrupt inside EventsExecutor's entity update leaves callbacks registered (abort at
    teardown: "Destroying callback manager with callbacks remaining"), and one inside its message
    conversion surfaces as pybind11's "Unable to convert call argument" RuntimeError."""
    _STOP.add(signum)


def make_executor():
    """rclpy's EventsExecutor (its callback dispatch runs in C++; several times the Python
    executor's message rate, see docs/benchmarks.md); SAFEPLAN_EXECUTOR=single picks the
    classic SingleThreadedExecutor."""
    import os
    if os.environ.get("SAFEPLAN_EXECUTOR", "events") == "single":
        return SingleThreadedExecutor()
    return EventsExecutor()
