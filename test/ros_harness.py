"""Process harness for the rclpy tests: real node processes over real DDS, loopback only.

Every process that starts rclpy runs in a private network namespace with only loopback up.
``scripts/run_tests.sh`` runs pytest inside ``unshare -n``; then the test process hosts a
probe node (publishes inputs, collects outputs) and starts the node executables as its
children. When pytest runs outside such a namespace, :func:`ros_test` re-runs the test
inside ``unshare -n sh -c 'ip link set lo up; exec ...'``, or skips it with the reason when
``unshare -n`` is not permitted. Node logs are printed when a graph stops, so pytest shows
them for a failing test.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import functools
import hashlib
import importlib.util
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NoReturn

import pytest

REPO = Path(__file__).resolve().parent.parent
VENV = Path(os.environ.get('RF_ANNOTATE_VENV') or REPO / '.venv')
INSTALL = Path(os.environ.get('RF_ANNOTATE_INSTALL') or REPO / 'install')
PACKAGE = 'rf_annotate_ros'
PROFILE = REPO / 'rf_annotate_ros' / 'config' / 'fastdds_localhost.xml'
PYVER = f'python{sys.version_info.major}.{sys.version_info.minor}'
NODES = ('rfid_reader', 'camera_pose_bridge', 'instance_registrar', 'matcher')
_NESTED = 'RF_ANNOTATE_NETNS_CHILD'
MATCH_SETTLE_S = 0.5
"""Time for the far end to match an endpoint this process has discovered (s)."""


# --- network namespace ---------------------------------------------------------------------

def private_netns() -> bool:
    """True when this process sees no network interface but loopback."""
    try:
        lines = Path('/proc/self/net/dev').read_text().splitlines()[2:]
    except OSError:
        return False
    names = {line.split(':', 1)[0].strip() for line in lines if ':' in line}
    return names == {'lo'}


@functools.lru_cache(maxsize=1)
def unshare_problem() -> str | None:
    """Why ``unshare -n`` cannot be used here, or None when it can."""
    try:
        proc = subprocess.run(['unshare', '-n', 'sh', '-c', 'ip link set lo up'],
                              capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as err:
        return f'unshare -n is not available ({err}); ROS tests need a private network namespace'
    if proc.returncode != 0:
        return (f'unshare -n is not permitted here ({proc.stderr.strip() or proc.returncode}); '
                'ROS tests need a private network namespace (run as root or with CAP_SYS_ADMIN)')
    return None


def ros_test(func: Callable[..., Any]) -> Callable[..., Any]:
    """Mark a test ``ros`` and make sure its body runs inside a private network namespace."""
    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if importlib.util.find_spec('rclpy') is None:
            pytest.skip('rclpy is not installed (scripts/setup_env.sh installs ROS 2 Jazzy)')
        if private_netns():
            return func(*args, **kwargs)
        if os.environ.get(_NESTED):
            pytest.fail('re-run inside unshare -n still sees network interfaces other than lo')
        reason = unshare_problem()
        if reason:
            pytest.skip(reason)
        nodeid = os.environ['PYTEST_CURRENT_TEST'].rsplit(' ', 1)[0]
        return _rerun_in_netns(nodeid)
    return pytest.mark.ros(wrapper)


def _rerun_in_netns(nodeid: str) -> None:
    env = dict(os.environ, **{_NESTED: '1'})
    env.pop('PYTEST_CURRENT_TEST', None)
    inner = (f'ip link set lo up && exec {shlex.quote(sys.executable)} -m pytest -q '
             f'-p no:cacheprovider {shlex.quote(nodeid)}')
    proc = subprocess.run(['unshare', '-n', 'sh', '-c', inner], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)
    print(proc.stdout[-20000:])
    print(proc.stderr[-5000:], file=sys.stderr)
    last = (proc.stdout.strip().splitlines() or [''])[-1]
    if proc.returncode == 0 and 'skipped' in last and 'passed' not in last:
        pytest.skip(f'skipped inside unshare -n: {last}')
    if proc.returncode != 0:
        pytest.fail(f'{nodeid} failed inside unshare -n (status {proc.returncode}); output above')


# --- build and environment -----------------------------------------------------------------

def ensure_built() -> Path:
    """Run scripts/build_ros.sh (skips itself when nothing changed); return install/."""
    lock_path = REPO / 'build' / '.build_ros.lock'
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with lock_path.open('w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        proc = subprocess.run(['bash', str(REPO / 'scripts' / 'build_ros.sh')], cwd=REPO,
                              capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        pytest.fail(f'scripts/build_ros.sh failed:\n{proc.stdout}\n{proc.stderr}')
    return INSTALL


def executable(name: str) -> Path:
    """Installed node executable, as ``ros2 run rf_annotate_ros <name>`` finds it."""
    path = INSTALL / PACKAGE / 'lib' / PACKAGE / name
    if not path.exists():
        pytest.fail(f'{path} is missing; scripts/build_ros.sh should have installed it')
    return path


def _prefixes() -> list[Path]:
    return [p for p in sorted(INSTALL.glob('*')) if (p / 'share').is_dir()]


def ros_env(domain_id: int, log_dir: Path) -> dict[str, str]:
    """Environment of a process that starts rclpy: loopback profile, domain, prefixes."""
    env = dict(os.environ)
    prefixes = [str(p) for p in _prefixes()] + [str(VENV)]
    site = [str(p / 'lib' / PYVER / 'site-packages') for p in _prefixes()]
    libs = [str(p / 'lib') for p in _prefixes()]

    def join(new: list[str], old: str | None) -> str:
        return os.pathsep.join([*new, *([old] if old else [])])

    env.update({
        'AMENT_PREFIX_PATH': join(prefixes, None),
        'PYTHONPATH': join(site, env.get('PYTHONPATH')),
        'LD_LIBRARY_PATH': join(libs, env.get('LD_LIBRARY_PATH')),
        'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp',
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
        'FASTRTPS_DEFAULT_PROFILES_FILE': str(PROFILE),
        'ROS_DOMAIN_ID': str(domain_id),
        'ROS_LOG_DIR': str(log_dir),
        'RCUTILS_COLORIZED_OUTPUT': '0',
        'RCUTILS_LOGGING_BUFFERED_STREAM': '0',
        'RCUTILS_CONSOLE_OUTPUT_FORMAT': '[{severity}] [{name}]: {message}',
        'PYTHONUNBUFFERED': '1',
        'PYTHONWARNINGS': 'ignore',
    })
    return env


def domain_id_for(name: str) -> int:
    """A ROS_DOMAIN_ID in 10..99 that differs between tests and concurrent test runs."""
    digest = hashlib.sha256(f'{os.getpid()}:{name}'.encode()).digest()
    return 10 + digest[0] % 90


_CONFIGURED: list[int] = []


def configure_this_process(env: dict[str, str]) -> None:
    """Let this (test) process host a probe node: environment, sys.path, prefix libraries."""
    for key in ('RMW_IMPLEMENTATION', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                'FASTRTPS_DEFAULT_PROFILES_FILE', 'AMENT_PREFIX_PATH', 'ROS_LOG_DIR'):
        os.environ[key] = env[key]
    if _CONFIGURED:
        return
    for prefix in _prefixes():
        site = prefix / 'lib' / PYVER / 'site-packages'
        if site.is_dir() and str(site) not in sys.path:
            sys.path.insert(0, str(site))
        # ld.so reads LD_LIBRARY_PATH once at start: load the prefix's libraries by path so
        # that later dlopen() calls by name (type support look-up) find them.
        libs = sorted((prefix / 'lib').glob('lib*.so'), key=lambda p: ('generator_c' not in p.name,
                                                                          p.name))
        for lib in libs:
            with contextlib.suppress(OSError):
                ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    _CONFIGURED.append(1)


# --- processes -----------------------------------------------------------------------------

class Process:
    """A child process with its output in a log file."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], log_dir: Path) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_dir / f'{name}.log'
        self._log = self.log_path.open('w')
        self.popen = subprocess.Popen(argv, env=env, cwd=REPO, stdout=self._log,
                                      stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def alive(self) -> bool:
        """Whether the process is still running."""
        return self.popen.poll() is None

    def log(self) -> str:
        """Everything the process printed so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors='replace')

    def wait_for_log(self, text: str, timeout_s: float) -> bool:
        """Wait until ``text`` appears in the log; False on timeout or exit."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log():
                return True
            if not self.alive:
                return text in self.log()
            time.sleep(0.05)
        return False

    def wait(self, timeout_s: float) -> int | None:
        """Exit status, or None if still running after ``timeout_s``."""
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGINT, then SIGKILL after ``timeout_s``; returns the exit status."""
        if self.alive:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(signal.SIGINT)
            if self.wait(timeout_s) is None:
                with contextlib.suppress(ProcessLookupError):
                    self.popen.kill()
                self.popen.wait(timeout=10)
        self._log.close()
        return int(self.popen.returncode)


class Collector:
    """Messages received on one topic, thread-safe, with waiting."""

    def __init__(self) -> None:
        self.messages: list[Any] = []
        self.stamps: list[float] = []
        self._cond = threading.Condition()

    def __call__(self, msg: Any) -> None:
        with self._cond:
            self.messages.append(msg)
            self.stamps.append(time.monotonic())
            self._cond.notify_all()

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` messages arrived; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while len(self.messages) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def wait_quiet(self, quiet_s: float, timeout_s: float) -> None:
        """Wait until nothing arrived for ``quiet_s`` (or ``timeout_s`` passed)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._cond:
                last = self.stamps[-1] if self.stamps else 0.0
            if time.monotonic() - last >= quiet_s:
                return
            time.sleep(0.05)


class Graph:
    """Node processes plus an in-process probe node on one ROS domain; use ``with``.

    Args:
        tmp_path: Folder for logs and parameter files.
        name: Used for the domain id and log names.
        print_logs: Print every process log on closing (pytest shows it for failed tests).
    """

    def __init__(self, tmp_path: Path, name: str, print_logs: bool = True) -> None:
        if not private_netns():
            msg = 'Graph must run inside a private network namespace (use @ros_test)'
            raise RuntimeError(msg)
        ensure_built()
        self.tmp = tmp_path
        self.log_dir = tmp_path / 'logs'
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.domain_id = domain_id_for(name)
        self.env = ros_env(self.domain_id, self.log_dir)
        configure_this_process(self.env)
        self.processes: list[Process] = []
        self.print_logs = print_logs
        self._start_probe()

    def _start_probe(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self.node = rclpy.create_node('test_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self._spin_probe, daemon=True)
        self._spin.start()

    def _spin_probe(self) -> None:
        from rclpy.executors import ExternalShutdownException

        with contextlib.suppress(ExternalShutdownException, Exception):
            self.executor.spin()

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- processes ----------------------------------------------------------------------

    def start_node(self, exe: str, params: dict[str, Any] | None = None,
                   name: str | None = None) -> Process:
        """Start an installed node executable with parameters (as a params file)."""
        argv = [str(executable(exe))]
        if params:
            path = self.tmp / f'{name or exe}_params.yaml'
            path.write_text(params_yaml(params))
            argv += ['--ros-args', '--params-file', str(path)]
        proc = Process(name or exe, argv, self.env, self.log_dir)
        self.processes.append(proc)
        return proc

    def start_command(self, name: str, argv: list[str]) -> Process:
        """Start any command (e.g. ``rf-annotate play``) in this graph's environment."""
        proc = Process(name, argv, self.env, self.log_dir)
        self.processes.append(proc)
        return proc

    def stop(self, proc: Process, timeout_s: float = 10.0) -> str:
        """Stop one process; return its log."""
        proc.stop(timeout_s)
        return proc.log()

    def close(self) -> None:
        """Stop every process, print their logs, shut the probe down."""
        for proc in reversed(self.processes):
            proc.stop()
        for proc in self.processes if self.print_logs else ():
            print(f'----- {proc.name} (status {proc.popen.returncode}) -----\n{proc.log()}')
        with contextlib.suppress(Exception):
            self.executor.shutdown(timeout_sec=2.0)
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        self.context.try_shutdown()
        self._spin.join(timeout=5.0)

    # --- probe --------------------------------------------------------------------------

    def publisher(self, msg_type: Any, topic: str, qos: Any) -> Any:
        """A publisher of the probe node."""
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type: Any, topic: str, qos: Any) -> Collector:
        """Subscribe the probe node to ``topic``; messages gather in the returned collector."""
        collector = Collector()
        self.node.create_subscription(msg_type, topic, collector, qos)
        return collector

    def collect_stamps(self, msg_type: Any, topic: str, qos: Any) -> Collector:
        """Like :meth:`collect`, but keep only each message's header stamp (ns).

        The subscription takes the serialized bytes and reads the stamp from them, so that a
        probe of large images costs (almost) nothing to decode; ``msg_type`` must start with
        a ``std_msgs/Header``.
        """
        from rf_annotate_core.conversions import cdr_stamp_ns

        collector = Collector()
        self.node.create_subscription(msg_type, topic,
                                      lambda raw: collector(cdr_stamp_ns(raw, topic)), qos,
                                      raw=True)
        return collector

    def wait_for_subscribers(self, pub: Any, count: int = 1, timeout_s: float = 20.0) -> None:
        """Wait until ``pub`` has ``count`` matched subscriptions, else fail with the logs."""
        deadline = time.monotonic() + timeout_s
        while pub.get_subscription_count() < count:
            if time.monotonic() > deadline:
                self.fail(f'{pub.topic_name}: {pub.get_subscription_count()} of {count} '
                          f'subscribers after {timeout_s} s')
            time.sleep(0.02)
        time.sleep(MATCH_SETTLE_S)

    def wait_for_publishers(self, topic: str, count: int = 1, timeout_s: float = 20.0) -> None:
        """Wait until ``topic`` has ``count`` publishers, else fail with the logs."""
        deadline = time.monotonic() + timeout_s
        while self.node.count_publishers(topic) < count:
            if time.monotonic() > deadline:
                self.fail(f'{topic}: no publisher after {timeout_s} s')
            time.sleep(0.02)
        time.sleep(MATCH_SETTLE_S)

    def call(self, srv_type: Any, service: str, request: Any, timeout_s: float = 60.0,
             resend_after_s: float | None = None) -> Any:
        """Call ``service`` from the probe and return the response, else fail with the logs.

        ``wait_for_service`` can say yes before the server has matched the client's response
        reader; a request sent then is lost for good (a DDS discovery race). So the call
        waits :data:`MATCH_SETTLE_S` after discovery, and, for a request that may be sent
        twice (``resend_after_s``), sends it again from a new client when unanswered.
        """
        deadline = time.monotonic() + timeout_s
        tries = 0
        response = None
        while response is None and time.monotonic() < deadline:
            tries += 1
            response = self._call_once(srv_type, service, request, deadline, resend_after_s)
        if response is None:
            self.fail(f'{service} did not answer within {timeout_s:.0f} s ({tries} requests)')
        return response

    def _call_once(self, srv_type: Any, service: str, request: Any, deadline: float,
                   wait_s: float | None) -> Any:
        """One request from a new client; its response, or None when none came in time."""
        client = self.node.create_client(srv_type, service)
        try:
            if not client.wait_for_service(timeout_sec=max(0.1, deadline - time.monotonic())):
                self.fail(f'{service}: no server')
            time.sleep(MATCH_SETTLE_S)
            answered = threading.Event()
            future = client.call_async(request)
            future.add_done_callback(lambda _f: answered.set())
            left = max(0.1, deadline - time.monotonic())
            if answered.wait(left if wait_s is None else min(wait_s, left)):
                return future.result()
            client.remove_pending_request(future)
            return None
        finally:
            self.node.destroy_client(client)

    def fail(self, message: str) -> NoReturn:
        """Fail the test, with every process log."""
        logs = '\n'.join(f'----- {p.name} -----\n{p.log()}' for p in self.processes)
        pytest.fail(f'{message}\n{logs}')


def params_yaml(params: dict[str, Any]) -> str:
    """A ROS 2 parameters file giving ``params`` to every node."""
    import yaml

    return yaml.safe_dump({'/**': {'ros__parameters': params}}, sort_keys=True)


@contextlib.contextmanager
def graph(tmp_path: Path, name: str, print_logs: bool = True) -> Iterator[Graph]:
    """``with graph(tmp_path, 'name') as g:`` — a :class:`Graph` that always closes."""
    g = Graph(tmp_path, name, print_logs)
    try:
        yield g
    finally:
        g.close()


def drop_summary(log: str) -> str:
    """The 'dropped N: ...' part of a node's shutdown line ('' when missing)."""
    for line in reversed(log.splitlines()):
        if 'dropped ' in line and ('published' in line or 'received' in line):
            return line[line.index('dropped '):]
    return ''
