"""SIGTERM ends the node the way Ctrl-C does, so ``kill``, systemd and container stops get
the same clean shutdown (executor, node and context torn down, exit code 0).

Python raises KeyboardInterrupt on SIGINT and nothing on SIGTERM, whose default action
ends the process at once (exit code 143). The handler here turns SIGTERM into that same
KeyboardInterrupt. It is installed before ``rclpy.init``, which keeps the handler it
finds and calls it from its own (as it does with Python's SIGINT handler), so both
signals also wake the executor and shut the context down. A second SIGTERM while the
shutdown runs is ignored rather than interrupting the cleanup. No ROS import: the piece
is tested without ROS.
"""
from __future__ import annotations

import signal
from types import FrameType


class TerminateAsInterrupt:
    """A signal handler raising KeyboardInterrupt once; later signals are ignored."""

    def __init__(self) -> None:
        self.received = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        if self.received:
            return  # the shutdown is already under way
        self.received = True
        raise KeyboardInterrupt(f"{signal.Signals(signum).name} received")


def terminate_as_interrupt() -> TerminateAsInterrupt:
    """Install the SIGTERM handler (main thread only, as for any Python handler)."""
    handler = TerminateAsInterrupt()
    signal.signal(signal.SIGTERM, handler)
    return handler
