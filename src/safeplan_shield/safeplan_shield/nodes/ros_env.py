"""DDS stays on this machine unless the user opts in (no rclpy import here).

Every safeplan node calls ``keep_dds_local()`` before ``rclpy.init``: when
ROS_AUTOMATIC_DISCOVERY_RANGE is unset it becomes LOCALHOST, so Fast DDS never
multicasts to the subnet by default. Setting it yourself (e.g. SUBNET) is the
explicit multi-host opt-in documented in the README.
"""
import os


def keep_dds_local(environ=os.environ) -> str:
    """Default ROS_AUTOMATIC_DISCOVERY_RANGE to LOCALHOST; return the range in force."""
    return environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
