"""The ``main()`` of all four executables, written once: init, spin, stop on a signal, tear down.

Why the signals are ours. With rclpy's default set-up (``rclpy.init()`` installs its handlers)
a SIGINT does two things at once: Python's handler raises ``KeyboardInterrupt`` at whatever
bytecode the main thread runs -- inside rclpy's conversion of an incoming message (surfacing as
pybind11's "Unable to convert call argument" ``RuntimeError``), inside a state save's fsync, a
log call or ``destroy_node`` in a ``finally`` -- and rclpy's own handler shuts the context down
from another thread a moment later, so a shutdown save or log may find the context gone. Under
``ros2 launch`` the terminal's SIGINT and the one launch forwards arrive close together, and the
second one lands in the teardown of the first.

So here, by construction:

1. SIGINT and SIGTERM handlers that only note the signal (:class:`StopRequest`) are installed
   before ``rclpy.init``, which is told to install none of its own
   (``SignalHandlerOptions.NO``): a signal never raises, and never shuts the context down.
2. The executor is spun one callback at a time with a timeout (:data:`SPIN_TIMEOUT_S`), and the
   loop ends between two callbacks once a signal was noted (or the node says it is finished,
   or the context was shut down by someone else: ``ExternalShutdownException``). A Python
   signal handler runs in the main thread between bytecodes, so a signal that arrives while the
   executor waits in C is noted when the wait returns: the shutdown starts at most
   ``SPIN_TIMEOUT_S`` (+ the running callback) after the signal.
3. Teardown runs with SIGINT and SIGTERM ignored (``SIG_IGN``, left in place until the process
   exits: a signal during interpreter finalisation cannot kill it either): the node's
   ``finish`` hook (the alignment node's final state save, the recorder closing its bag), then
   the executor and the node are destroyed once each, the final line is logged (after
   ``destroy_node``, so it never goes to ``/rosout``), and the context is shut down
   (``try_shutdown``) last.

A second SIGINT, a SIGTERM after a SIGINT or a SIGINT during a periodic save therefore change
nothing: exit code 0. A node that does not stop is ended by SIGKILL (what ``ros2 launch`` sends
after its SIGTERM timeout). A signal that arrives before :func:`run_node` starts (while Python
imports the modules) still meets Python's default handler.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
import signal
from types import FrameType
from typing import TypeVar

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger, LoggingSeverity
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

#: The signals that stop an executable (``ros2 launch`` sends SIGINT, then SIGTERM, then SIGKILL).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: Longest wait of one ``spin_once``: bounds the time from a signal to the start of shutdown, s.
SPIN_TIMEOUT_S = 0.1

N = TypeVar('N', bound=Node)

#: Exit code of a node whose parameters are refused at start-up (unknown name, invalid value).
EXIT_INVALID_PARAMETERS = 2


class StopRequest:
    """SIGINT / SIGTERM noted as a request to stop, nothing else (see the module docstring)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @property
    def requested(self) -> bool:
        """``True`` once a stop signal arrived."""
        return self.signum is not None

    def install(self) -> None:
        """Replace the handlers of :data:`STOP_SIGNALS` (main thread only, as any handler)."""
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._note)

    def _note(self, signum: int, frame: FrameType | None) -> None:
        # Runs between two bytecodes of the main thread, wherever it is: it must not raise.
        if self.signum is None:
            self.signum = signum

    @staticmethod
    def ignore_further() -> None:
        """Ignore :data:`STOP_SIGNALS` from now on, until the process exits."""
        for signum in STOP_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)


@dataclass(frozen=True)
class Failure:
    """An exception an executable reports in one FATAL line (no traceback) and exits ``code``."""

    error: type[Exception]
    code: int
    what: str


#: Refusals of the parameter checks while the node is built (an unknown name with the nearest
#: known one, a value out of range or of the wrong type): one FATAL line, exit
#: :data:`EXIT_INVALID_PARAMETERS`.
PARAMETER_FAILURES = (Failure(ParameterException, EXIT_INVALID_PARAMETERS, 'invalid parameters'),
                      Failure(ValueError, EXIT_INVALID_PARAMETERS, 'invalid parameters'))


def _known_failure(exc: Exception, failures: Sequence[Failure]) -> Failure | None:
    return next((f for f in failures if isinstance(exc, f.error)), None)


def make_executor(events: bool) -> Executor:
    """The executor of one node process: rclpy's ``EventsExecutor`` when ``events`` (and this
    rclpy has it), else ``SingleThreadedExecutor``.

    Why the events executor for the alignment node: ``SingleThreadedExecutor`` rebuilds its
    wait set in Python on every wake-up -- every subscription, service, timer and the two QoS
    event handlers of every publisher and subscription (26 waitables for two trackers) -- which
    measured 1.0-1.3 ms of CPU per wake-up on the development machine, four or more wake-ups
    per exposure: most of the node's CPU. ``EventsExecutor`` (C++, rmw listener callbacks, no
    wait set) measured 0.17 ms a wake-up on the same node. It runs callbacks one at a time in
    the calling thread as ``SingleThreadedExecutor`` does, ``spin_once(timeout_sec)`` returns
    after at most one callback or the timeout, a callback's exception propagates out of
    ``spin_once`` and a context shut down by someone else raises
    ``ExternalShutdownException``: the contract of :func:`spin_until_stopped` holds unchanged.
    """
    if events:
        try:
            from rclpy.experimental.events_executor import EventsExecutor
        except ImportError:  # an rclpy without it (before 7.1.x): the wait-set executor
            pass
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def spin_until_stopped(executor: Executor, stop: StopRequest,
                       finished: Callable[[], int | None]) -> int:
    """Run callbacks until a stop signal, ``finished()`` returning an exit code, or an external
    shutdown of the context. Returns the exit code (0 for a signal or an external shutdown)."""
    try:
        while not stop.requested:
            code = finished()
            if code is not None:
                return code
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    except ExternalShutdownException:
        pass
    return 0


def run_node(make_node: Callable[[], N], name: str, args: list[str] | None = None, *,
             finish: Callable[[N], tuple[bool, str]] | None = None,
             finished: Callable[[N], int | None] | None = None,
             failures: Sequence[Failure] = PARAMETER_FAILURES,
             events_executor: bool = False) -> int:
    """Init, build the node, spin until SIGINT/SIGTERM, ``finish``, destroy, shut down.

    Args:
        make_node: builds the node (after ``rclpy.init``).
        name: logger name of the lines logged outside the node (the node's name).
        args: command line (``None``: ``sys.argv``), ROS arguments included.
        finish: called once after spinning, before the node is destroyed, with signals ignored:
            ``(ok, line)``; the line is logged (INFO, or ERROR and exit 1 when not ok).
        finished: called between callbacks; an exit code ends the run as a signal would
            (``bag_replay``: playback over, or its error reported), ``None`` goes on.
        failures: exceptions of ``make_node`` reported in one FATAL line with their exit
            code (a refused parameter, a bag that cannot be opened). Any other exception, and
            any exception raised by a callback or ``finished``, is a bug: it propagates
            (traceback) after the teardown.
        events_executor: spin with rclpy's ``EventsExecutor`` (:func:`make_executor`).

    Returns:
        0 after a stop signal or ``finished`` returning 0; otherwise the code of the failure.
    """
    stop = StopRequest()
    stop.install()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    executor: Executor | None = None
    node: N | None = None
    code = 0
    lines: list[tuple[LoggingSeverity, str]] = []
    try:
        try:
            node = make_node()
        except Exception as exc:
            failure = _known_failure(exc, failures)
            if failure is None:
                raise
            lines.append((LoggingSeverity.FATAL, f'{failure.what}: {exc}'))
            code = failure.code
        else:
            executor = make_executor(events_executor)
            executor.add_node(node)
            built = node
            code = spin_until_stopped(executor, stop,
                                      (lambda: finished(built)) if finished else (lambda: None))
    finally:
        StopRequest.ignore_further()
        if node is not None and finish is not None:
            ok, line = finish(node)
            if line:
                lines.append((LoggingSeverity.INFO if ok else LoggingSeverity.ERROR, line))
            if not ok and code == 0:
                code = 1
        if executor is not None:
            executor.shutdown(timeout_sec=0)
        if node is not None:
            node.destroy_node()
        for severity, line in lines:
            get_logger(name).log(line, severity)
        rclpy.try_shutdown()
    return code
