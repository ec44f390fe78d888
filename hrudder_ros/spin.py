"""Executor helpers: the ``main()`` of every node, written once (ros2/examples
conventions: init, build the node, spin a ``SingleThreadedExecutor``, end on
Ctrl-C or SIGTERM — both arrive as ``ExternalShutdownException`` in Jazzy, or as
the ``RCLError`` of a callback that publishes after they landed —, destroy the
node, ``rclpy.try_shutdown()``), and taking queued messages."""

from __future__ import annotations

import gc
import os
import sys
from typing import Callable, TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

N = TypeVar("N", bound=Node)


def run_node(
    make: Callable[[], N],
    name: str,
    args: list[str] | None = None,
    done: Callable[[N], bool] = lambda node: False,
    before_destroy: Callable[[N], None] = lambda node: None,
    wait_s: Callable[[N], float] = lambda node: 0.1,
) -> tuple[int, N | None]:
    """Spin ``make()`` until shutdown or ``done(node)`` (asked after every
    executor wait of at most ``wait_s(node)`` seconds); the exit code (2 for a
    refused parameter, reported on stderr) and the node."""
    missing = missing_params_files(sys.argv if args is None else args)
    if missing:
        print(f"{name}: --params-file {missing[0]!r} cannot be read", file=sys.stderr)
        return 2, None
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = make()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # What start-up built (torch, rclpy, the model) lives as long as the process: frozen, the
        # collector no longer walks it, and a full collection no longer stalls a message for
        # tens of milliseconds (measured at 1 kHz: 4 in 10 s, up to 80 ms).
        gc.collect()
        gc.freeze()
        while rclpy.ok() and not done(node):
            executor.spin_once(timeout_sec=wait_s(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        # Ctrl-C or SIGTERM shuts the context down at once, also while a callback is still
        # running; its next publish then fails ("publisher's context is invalid"). That is the
        # shutdown arriving, not a fault: end as on any other shutdown, state saved.
        if rclpy.ok():
            raise
    except ValueError as err:  # a parameter refused, an unreadable state file
        print(f"{name}: {err}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            before_destroy(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return code, node


def missing_params_files(argv: list[str]) -> list[str]:
    """The ``--params-file`` arguments of ``argv`` that are no readable file (rcl would fail
    with an ``RCLError`` traceback and a second log line)."""
    named = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--params-file"]
    return [f for f in named if not (os.path.isfile(f) and os.access(f, os.R_OK))]


def take_queued(sub):
    """The next message already queued on ``sub``, or None.

    rclpy's executor rebuilds its whole wait set to deliver each message;
    taking the steps that queued up meanwhile in the same callback (exactly
    as the executor's own ``_take_subscription`` does) keeps their order and
    lets a lagging node catch up instead of paying that cost per message.
    """
    with sub.handle:
        taken = sub.handle.take_message(sub.msg_type, sub.raw)
    return None if taken is None else taken[0]
