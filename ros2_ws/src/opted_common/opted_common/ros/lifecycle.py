"""Running a node as a process: spin until Ctrl-C, SIGTERM or an external shutdown, then exit 0."""
from __future__ import annotations

from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from opted_common.ros import network


def run_node(make_node: Callable[[], Node], args=None) -> int:
    """Init rclpy, build the node, spin it; a signal or a shutdown of the context is a clean exit.

    rclpy's own handlers turn SIGINT and SIGTERM into a context shutdown, which `spin` reports as
    `ExternalShutdownException`; that is how `ros2 launch` and process managers stop a node, so it is
    not an error (exit status 0, no traceback).
    """
    network.init(args=args)          # local-host discovery unless the user exported otherwise
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A callback running when the signal shut the context down fails on its next call into
        # rcl (a publish): the same clean stop, not an error.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
