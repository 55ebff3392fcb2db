"""The ``main()`` of every node of this package, in the ros2/demos shape, written once."""

from __future__ import annotations

from collections.abc import Callable

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.logging import get_logger
from rclpy.node import Node

#: Exit code of a node whose parameters are refused at start-up (unknown name, invalid value).
EXIT_INVALID_PARAMETERS = 2


def run_node(make_node: Callable[[], Node], name: str, args: list[str] | None = None,
             before_destroy: Callable[[Node], tuple[bool, str]] | None = None) -> int:
    """Init, build the node, spin until SIGINT, (``before_destroy``), destroy, shut down.

    Returns 0 on a normal shutdown, :data:`EXIT_INVALID_PARAMETERS` (2) when the parameters are
    invalid (one FATAL line: unknown names with the nearest known one, or the value refused),
    1 when ``before_destroy`` reports a failure (reason logged).

    SIGINT: rclpy's handler shuts the context down and raises ``KeyboardInterrupt``. When the
    signal lands while Python runs a ``__del__`` (the executor wraps every callback in a task,
    collected all the time) the interpreter swallows that exception, and the spin loop fails on
    the next wait set of the shut-down context instead: an exception with the context no
    longer ok is that same shutdown, not a fault.
    """
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        try:
            node = make_node()
        except (ValueError, ParameterException) as exc:
            get_logger(name).fatal(f'invalid parameters: {exc}')
            code = EXIT_INVALID_PARAMETERS
        else:
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            if before_destroy is not None:
                ok, what = before_destroy(node)
                if not ok:
                    get_logger(name).error(what)
                    code = 1
                elif what:
                    get_logger(name).info(what)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
