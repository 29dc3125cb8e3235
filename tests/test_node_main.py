"""run_node: a stop signal ends a node cleanly (exit 0, on_shutdown called) wherever it lands, C++ dispatch included."""
import os
import signal
import time

import pytest
import rclpy.node

from safeplan_shield.nodes import node_main


class ConversionFailingExecutor:
    """Stands in for EventsExecutor: an exception raised into its dispatch comes out as pybind11's RuntimeError."""

    def __init__(self, send_signal: bool):
        self.send_signal = send_signal

    def add_node(self, node):
        pass

    def spin_once(self, timeout_sec=None):
        if not self.send_signal:  # a genuine failure inside dispatch
            raise RuntimeError("Unable to convert call argument '0' to Python object")
        try:  # a stop signal while "C++" runs a callback: a handler that raises breaks it
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler runs here
        except KeyboardInterrupt:
            raise RuntimeError("Unable to convert call argument '0' to Python object") from None

    def shutdown(self):
        pass


@pytest.fixture
def restored_signal_handlers():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


def test_a_stop_signal_inside_dispatch_is_a_clean_exit(monkeypatch, restored_signal_handlers):
    monkeypatch.setattr(node_main, "make_executor", lambda: ConversionFailingExecutor(send_signal=True))
    closed = []
    code = node_main.run_node(lambda: rclpy.node.Node("stop_inside_dispatch"), "test_node",
                              on_shutdown=lambda node: closed.append(node.get_name()))
    assert code == 0 and closed == ["stop_inside_dispatch"]


def test_the_same_error_without_a_stop_signal_is_raised(monkeypatch, restored_signal_handlers):
    monkeypatch.setattr(node_main, "make_executor", lambda: ConversionFailingExecutor(send_signal=False))
    with pytest.raises(RuntimeError, match="Unable to convert call argument"):
        node_main.run_node(lambda: rclpy.node.Node("error_without_stop"), "test_node")


def test_the_stop_handler_records_and_never_raises_into_running_code():
    node_main._STOP.clear()
    assert node_main._interrupt(signal.SIGTERM, None) is None
    assert node_main._STOP == {signal.SIGTERM}
    node_main._STOP.clear()


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_a_stopped_node_drains_until_nothing_arrives_for_the_idle_time():
    clock, taken = FakeClock(), [0]
    arrivals = [3, 1, 2, 0, 0, 0, 0, 0, 0, 0, 0]  # messages taken per spin of 1 s

    def spin_once():
        clock.now += 1
        taken[0] += arrivals.pop(0)

    assert node_main.spin_until_idle(spin_once, lambda: taken[0], idle_s=3, max_s=100, clock=clock)
    assert taken[0] == 6 and len(arrivals) == 11 - 6 and clock.now == 6  # 3 busy spins, then 3 idle: 3 s without one


def test_a_writer_that_never_stops_cannot_hold_the_drain_past_its_cap():
    clock, taken = FakeClock(), [0]

    def spin_once():
        clock.now += 1
        taken[0] += 1

    assert not node_main.spin_until_idle(spin_once, lambda: taken[0], idle_s=3, max_s=20, clock=clock)
    assert taken[0] == 20 and clock.now == 20


def test_the_recorder_node_drains_what_it_was_sent_before_it_finishes(monkeypatch):
    """recorder_node.main wires run_node's drain to the messages it took, and finishes episodes after it."""
    from safeplan_sim import recorder_node
    seen = {}
    monkeypatch.setattr(recorder_node, "run_node", lambda make, name, args=None, **kwargs: seen.update(
        kwargs, make=make, name=name) or 0)
    assert recorder_node.main([]) == 0
    assert seen["make"] is recorder_node.RecorderNode and seen["name"] == "recorder_node"
    assert seen["on_shutdown"] is recorder_node._finish

    class Taken:
        messages_taken = 7
    assert seen["drain"](Taken()) == 7
