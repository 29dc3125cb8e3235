"""The one ``main()`` every safeplan node shares (node glue: imports rclpy)."""
from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from .persistence import BufferFileError
from .ros_env import keep_dds_local


def run_node(make_node, name: str, args=None, on_shutdown=None) -> int:
    """Keep DDS local, build the node (a ValueError is one line on stderr, exit 2), spin until
    Ctrl-C or shutdown, then call ``on_shutdown(node)`` and clean up. Returns the exit code."""
    keep_dds_local()
    rclpy.init(args=args)
    try:
        node = make_node()
    except (ValueError, BufferFileError) as error:
        print(f"{name}: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if on_shutdown is not None:
            on_shutdown(node)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
