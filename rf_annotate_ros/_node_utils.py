"""Helpers shared by the RF-Annotate nodes, so that each node stays thin.

- :func:`declare_config`: ROS parameters declared from a frozen config dataclass (defaults,
  descriptions from its docstring) and read back into an instance of it.
- :class:`DropCounter`: counts what a node dropped and warns, throttled per topic and reason.
- :func:`run_node`: ``main()`` of every node (quiet on Ctrl-C and external shutdown).
- :class:`BackgroundWorker`: one slow job at a time (a live solve, the tracks) in a thread
  or a low-priority child process, away from the callbacks on the latency path.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from rf_annotate_core.errors import ConfigError, RFAnnotateError, WorkerError
from rf_annotate_core.settings import like_default

C = TypeVar('C')

_SCALARS = (bool, int, float, str)
SPIN_TIMEOUT_S = 0.1
"""Longest time a signal waits to be noticed by :func:`run_node` (s)."""


# --- parameters --------------------------------------------------------------------------

def attribute_docs(cls: type) -> dict[str, str]:
    """Field name -> description, from the ``Attributes:`` section of a class docstring."""
    doc = cls.__doc__ or ''
    if 'Attributes:' not in doc:
        return {}
    out: dict[str, str] = {}
    current = ''
    for line in doc.split('Attributes:', 1)[1].splitlines():
        m = re.match(r'^\s{4,8}(\w+):\s*(.*)$', line)
        if m:
            current = m.group(1)
            out[current] = m.group(2).strip()
        elif current and line.strip():
            out[current] += ' ' + line.strip()
        elif not line.strip() and out:
            current = ''
    return out


def _default_of(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    msg = f'Config field {f.name!r} has no default; give every config field a default'
    raise ConfigError(msg)


def _declare(node: Any, name: str, default: Any, description: str) -> Any:
    from rcl_interfaces.msg import ParameterDescriptor

    descriptor = ParameterDescriptor(description=description, dynamic_typing=True)
    return node.declare_parameter(name, default, descriptor).value


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Value of parameter ``name`` in the type of its default, or ConfigError."""
    try:
        return like_default(value, default)
    except TypeError:
        msg = (f'Parameter {name!r} = {value!r} has the wrong type; give a '
               f'{type(default).__name__} like its default {default!r}')
        raise ConfigError(msg) from None


def declare_config(node: Any, cls: type[C], prefix: str = '') -> C:
    """Declare one ROS parameter per field of the frozen dataclass ``cls`` and build it.

    Nested dataclass fields become dotted parameters (``registration.voxel_size``), mapping
    fields a JSON string and empty sequences a JSON list; everything else keeps its type.

    Args:
        node: The rclpy node.
        cls: Frozen dataclass whose fields all have defaults.
        prefix: Parameter name prefix, ending in '.' when given.

    Returns:
        An instance of ``cls`` holding the parameter values.

    Raises:
        ConfigError: A value has the wrong type or the config rejects it.
    """
    docs = attribute_docs(cls)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        default = _default_of(f)
        name = f'{prefix}{f.name}'
        if dataclasses.is_dataclass(default) and not isinstance(default, type):
            values[f.name] = declare_config(node, type(default), f'{name}.')
        elif isinstance(default, Mapping) or (isinstance(default, tuple | list) and not default):
            text = _declare(node, name, json.dumps(default if isinstance(default, Mapping)
                                                   else list(default)), docs.get(f.name, ''))
            values[f.name] = _json_value(name, text, default)
        elif isinstance(default, (*_SCALARS, tuple, list)):
            raw = _declare(node, name, list(default) if isinstance(default, tuple) else default,
                           docs.get(f.name, ''))
            values[f.name] = _coerce(name, raw, default)
        else:
            msg = f'Config field {name!r} of type {type(default).__name__} cannot be a parameter'
            raise ConfigError(msg)
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:
        msg = f'Parameters {prefix or cls.__name__}: {err}'
        raise ConfigError(msg) from None


def _json_value(name: str, text: Any, default: Any) -> Any:
    try:
        value = json.loads(text) if isinstance(text, str) else text
    except json.JSONDecodeError as err:
        msg = f'Parameter {name!r} = {text!r} is not JSON ({err}); give e.g. {json.dumps(default)}'
        raise ConfigError(msg) from None
    if isinstance(default, Mapping) and isinstance(value, dict):
        return value
    if isinstance(default, tuple | list) and isinstance(value, list):
        return type(default)(value)
    msg = f'Parameter {name!r} = {text!r} must be a JSON {type(default).__name__}'
    raise ConfigError(msg)


# --- dropped input -----------------------------------------------------------------------

class DropCounter:
    """Counts dropped input per (topic, reason) and warns at most once per period and key.

    Args:
        logger: An rclpy logger (anything with ``warning`` and ``info``).
        period_s: Least time between two warnings of the same topic and reason (s).
    """

    def __init__(self, logger: Any, period_s: float = 5.0) -> None:
        self.logger = logger
        self.period_s = period_s
        self.counts: Counter[tuple[str, str]] = Counter()
        self._last: dict[tuple[str, str], float] = {}

    def drop(self, topic: str, stamp_ns: int | None, reason: str) -> None:
        """Count one dropped message of ``topic`` (header stamp in ns, if known)."""
        key = (topic, reason)
        self.counts[key] += 1
        now = time.monotonic()
        if now - self._last.get(key, -1e18) >= self.period_s:
            self._last[key] = now
            at = f' at {stamp_ns / 1e9:.6f} s' if stamp_ns is not None else ''
            self.logger.warning(f'dropped {topic}{at}: {reason} '
                                f'({self.counts[key]} dropped for this reason so far)')

    @property
    def total(self) -> int:
        """Messages dropped so far."""
        return sum(self.counts.values())

    def summary(self) -> str:
        """One line: 'dropped N: topic: reason xK, ...' or 'dropped 0'."""
        if not self.counts:
            return 'dropped 0'
        parts = [f'{t}: {r} x{n}' for (t, r), n in sorted(self.counts.items())]
        return f'dropped {self.total}: ' + '; '.join(parts)


# --- main --------------------------------------------------------------------------------

EXECUTOR_ENV = 'RF_ANNOTATE_EXECUTOR'
"""Environment variable choosing the executor: ``events`` (default) or ``single``."""


def make_executor(choice: str | None = None) -> Any:
    """The executor of a node process: rclpy's EventsExecutor where there is one, else the
    SingleThreadedExecutor.

    The EventsExecutor dispatches callbacks in C++; with 200 Hz poses and three image topics
    it took the camera/pose bridge from about 15 to 10 ms of CPU per frame (paired runs, see
    docs/ros.md). rclpy ships it as experimental, so ``RF_ANNOTATE_EXECUTOR=single`` (or an
    rclpy without it) gives the classic one.
    """
    import os

    from rclpy.executors import SingleThreadedExecutor

    choice = choice if choice is not None else os.environ.get(EXECUTOR_ENV, 'events')
    if choice not in ('events', 'single'):
        msg = f'{EXECUTOR_ENV}={choice!r}: use events or single'
        raise ConfigError(msg)
    if choice == 'events':
        try:
            from rclpy.experimental.events_executor import EventsExecutor
        except ImportError:
            pass  # an rclpy from before it
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


WORKER_MODES = ('process', 'thread')
WORKER_START_TIMEOUT_S = 60.0
"""Longest wait for a worker process to start (s)."""


def _quiet_low_priority(nice: int) -> None:
    """Initializer of a worker process: lower its priority; leave Ctrl-C to the node, which
    shuts the worker down itself."""
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(nice)


class BackgroundWorker:
    """One job at a time off the executor's thread; the node polls for its result.

    ``mode='thread'`` (the nodes' default) runs the job in a thread: it shares the interpreter
    lock with the callbacks, so a long live solve holds a frame's callback up for a few
    milliseconds at a time, but it can never use more than the node's own core.
    ``mode='process'`` runs it in a child process started once (spawned, so that it shares
    nothing with the DDS threads) at ``nice`` priority, whose function and arguments must be
    picklable (plain core functions on plain data): the callbacks run free of it, which pays
    where a core is to spare; on cores that the frame path already fills it competes with
    the frames unless niced to the bottom (measured in docs/ros.md).
    """

    def __init__(self, name: str, mode: str = 'thread', nice: int = 19) -> None:
        if mode not in WORKER_MODES:
            msg = f'{name}: worker mode {mode!r}: use {" or ".join(WORKER_MODES)}'
            raise ConfigError(msg)
        self.name, self.mode, self.nice = name, mode, nice
        self._pool: Any = None
        self._job: tuple[Any, Any] | None = None  # (future, tag)
        self._start()

    def _start(self) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

        if self._pool is not None:  # a broken one
            self._pool.shutdown(wait=False, cancel_futures=True)
        if self.mode == 'thread':
            self._pool = ThreadPoolExecutor(1, thread_name_prefix=self.name)
            return
        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn'),
                                         initializer=_quiet_low_priority, initargs=(self.nice,))
        # start the child now and wait for its imports (about a second of CPU): done before
        # the node takes data, not while the first frames want the cores
        try:
            self._pool.submit(int).result(timeout=WORKER_START_TIMEOUT_S)
        except Exception as err:
            msg = (f'{self.name}: the worker process did not start within '
                   f'{WORKER_START_TIMEOUT_S:g} s ({type(err).__name__}: {err}); '
                   f"set the node's worker parameter to thread to run without it")
            raise WorkerError(msg) from err

    @property
    def busy(self) -> bool:
        """A job is running or its result has not been taken yet."""
        return self._job is not None

    def submit(self, tag: Any, fn: Callable[..., Any], *args: Any) -> bool:
        """Run ``fn(*args)``; ``tag`` comes back with its result. False (and nothing done)
        while busy."""
        from concurrent.futures.process import BrokenProcessPool

        if self._job is not None:
            return False
        try:
            future = self._pool.submit(fn, *args)
        except BrokenProcessPool:  # the child died between two jobs
            self._start()
            future = self._pool.submit(fn, *args)
        self._job = (future, tag)
        return True

    def take(self, *, wait: bool = False) -> tuple[Any, Any] | None:
        """``(tag, result)`` of the finished job, else None (``wait``: wait for it first).

        Raises:
            WorkerError: The job failed (its exception chained, with the worker's name), or
                the worker process ended (a new one is started for the next job).
        """
        from concurrent.futures.process import BrokenProcessPool

        if self._job is None or not (wait or self._job[0].done()):
            return None
        (future, tag), self._job = self._job, None
        try:
            return tag, future.result()
        except BrokenProcessPool as err:
            self._start()  # the child died (killed, out of memory): a new one for next time
            msg = f'{self.name}: the worker process ended: {err}'
            raise WorkerError(msg) from err
        except Exception as err:
            msg = f'{self.name}: {type(err).__name__}: {err}'
            raise WorkerError(msg) from err

    def discard(self) -> None:
        """Wait for the running job, if any, and drop its result or its error (its scene is
        over)."""
        with contextlib.suppress(WorkerError):
            self.take(wait=True)

    def close(self) -> None:
        """Stop the worker (a running job is abandoned)."""
        self._job = None
        self._pool.shutdown(wait=False, cancel_futures=True)


def run_node(factory: Callable[[], Any], args: list[str] | None = None) -> None:
    """Init rclpy, build the node with ``factory``, spin until shut down, clean up.

    SIGINT (Ctrl-C) and SIGTERM end the spin quietly; the node's ``close()`` (if it has one)
    is then called once while the context is still valid, so that its drop counters reach
    the log and /rosout. A configuration error is logged and ends the process with status 2.
    """
    import signal

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    node = executor = None
    status = 0
    try:
        executor = make_executor()
        node = factory()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RFAnnotateError as err:
        print(f'ERROR: {err}', file=sys.stderr)
        status = 2
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            if executor is not None:
                executor.remove_node(node)
            node.destroy_node()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    if status:
        raise SystemExit(status)
