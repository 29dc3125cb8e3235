"""The one ``main()`` every safeplan node shares (node glue: imports rclpy)."""
from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from .persistence import BufferFileError
from .ros_env import keep_dds_local


def run_node(make_node, name: str, args=None, on_shutdown=None) -> int:
    """Keep DDS local, build the node (a ValueError is one line on stderr, exit 2), spin until
    Ctrl-C, SIGTERM or shutdown, then call ``on_shutdown(node)`` and clean up. Returns the exit code.

    rclpy's own signal handlers are off, so the context is still valid in ``on_shutdown``
    (its log lines still reach /rosout); SIGINT and SIGTERM both end the spin."""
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
        signal.pthread_sigmask(signal.SIG_UNBLOCK, stop_signals)  # a pending stop is raised here
        while node.context.ok():  # a bounded wait, so Python's signal handlers get to run
            executor.spin_once(timeout_sec=0.1)
    except (ValueError, BufferFileError) as error:
        if node is not None:
            raise
        print(f"{name}: {error}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # A stop signal landing while the EventsExecutor converts a message for a callback surfaces as
        # pybind11's "Unable to convert call argument" RuntimeError instead of KeyboardInterrupt.
        if not _STOP:
            raise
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
    _STOP.add(signum)
    raise KeyboardInterrupt


def make_executor():
    """rclpy's EventsExecutor (its callback dispatch runs in C++; several times the Python
    executor's message rate, see docs/benchmarks.md); SAFEPLAN_EXECUTOR=single picks the
    classic SingleThreadedExecutor."""
    import os
    if os.environ.get("SAFEPLAN_EXECUTOR", "events") == "single":
        return SingleThreadedExecutor()
    return EventsExecutor()
