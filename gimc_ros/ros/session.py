"""Client side of the service: an rclpy session for the CLI and the tests, node processes.

:class:`RosSession` owns an rclpy context, one node and an executor thread, with blocking
helpers for the standard parameter services and for subscriptions. :func:`ros_env` gives every
process this project starts LOCALHOST discovery (the network rule) and a domain.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .qos import qos_for, topic_type


def ros_env(domain: int | None = None, base: dict | None = None) -> dict:
    """The environment for a ROS process: LOCALHOST discovery unless set, the domain if given."""
    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def apply_env(domain: int | None) -> None:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain is not None:
        os.environ["ROS_DOMAIN_ID"] = str(domain)


class RosSession:
    """An rclpy context of its own, one node, a SingleThreadedExecutor spinning in a thread
    (``spin=False``: none; the service helpers spin in the caller, subscriptions get nothing);
    blocking helpers for the parameter services and for subscriptions. Usable by tests too."""

    def __init__(self, name: str = "gimc_cli", domain: int | None = None, spin: bool = True,
                 call_timeout_s: float = 5.0):
        import rclpy
        from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters  # noqa: F401
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter import Parameter, parameter_value_to_python  # noqa: F401
        from rclpy.type_support import check_is_valid_srv_type

        # everything imported before the DDS participant exists: a process busy just after it
        # joins makes the nodes' publish calls block (docs/reliability.md, "short-lived rclpy processes")
        for t in (DescribeParameters, GetParameters, SetParameters):
            check_is_valid_srv_type(t)

        apply_env(domain)
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain)
        self.node = Node(f"{name}_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._closing = False
        # spin False (a short-lived command): no spinning thread, :meth:`call` spins in the caller.
        # Beside the nodes, 30 short-lived GetParameters clients in 45 s: spun from a thread, the
        # nodes' publish calls blocked ~333 ms (3 plant stalls, controller holes up to 140 ms);
        # spun in the caller, none (docs/reliability.md, "short-lived rclpy processes")
        self._thread = threading.Thread(target=self._spin, daemon=True) if spin else None
        if spin:
            self._thread.start()
        self._clients = {}
        self.call_timeout_s = call_timeout_s  #: a service call's bound when the caller gives none

    def _spin(self):
        from rclpy.executors import ExternalShutdownException

        try:
            while self.context.ok() and not self._closing:
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, Exception):  # noqa: BLE001 - shutting down
            pass

    def close(self) -> None:
        """Leave cleanly: stop spinning, destroy the clients and the node (DDS unregisters their
        endpoints), then shut the context down (before 2026-12-17 the context went first)."""
        self._closing = True
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            for cli in self._clients.values():
                self.node.destroy_client(cli)
            self._clients = {}
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        except Exception:  # noqa: BLE001 - leaving anyway
            pass
        try:
            self.context.try_shutdown()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- services
    def _client(self, srv_type, name: str):
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def call(self, srv_type, name: str, request, timeout: float | None = None):
        timeout = self.call_timeout_s if timeout is None else timeout
        cli = self._client(srv_type, name)
        if not cli.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} not available after {timeout} s")
        # Just after discovery Fast DDS may drop the response ("failed to send response"): the
        # server has not matched our reply reader yet. Re-send (all our requests are idempotent).
        end = time.monotonic() + timeout
        attempt = 0.5
        while True:
            done = threading.Event()
            fut = cli.call_async(request)
            fut.add_done_callback(lambda f, done=done: done.set())
            wait_s = max(0.05, min(attempt, end - time.monotonic()))
            if self._thread is None:  # spun here (the done callback would run only on a later spin)
                self.executor.spin_until_future_complete(fut, timeout_sec=wait_s)
                if fut.done():
                    return fut.result()
            elif done.wait(wait_s):
                return fut.result()
            cli.remove_pending_request(fut)
            attempt = min(attempt * 2, 2.0)
            if time.monotonic() >= end:
                raise TimeoutError(f"service {name} did not answer within {timeout} s")

    @staticmethod
    def _target(node: str) -> str:
        return node if node.startswith("/") else "/" + node

    def get_params(self, node: str, names: list[str], timeout: float | None = None) -> dict:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        req = GetParameters.Request(names=list(names))
        res = self.call(GetParameters, self._target(node) + "/get_parameters", req, timeout)
        if len(res.values) != len(names):
            raise KeyError(f"{node}: parameters {names} not all declared")
        out = {}
        for n, v in zip(names, res.values):
            if v.type == 0:
                raise KeyError(f"{node} has no parameter {n!r}")
            out[n] = parameter_value_to_python(v)
        return out

    def describe(self, node: str, name: str, timeout: float | None = None):
        from rcl_interfaces.srv import DescribeParameters

        res = self.call(DescribeParameters, self._target(node) + "/describe_parameters",
                        DescribeParameters.Request(names=[name]), timeout)
        return res.descriptors[0] if res.descriptors else None

    def set_param(self, node: str, name: str, value, timeout: float | None = None) -> tuple[bool, str]:
        """Set one parameter with its Python value (float/int/str/bool) -> (accepted, reason)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        p = Parameter(name, value=value).to_parameter_msg()
        res = self.call(SetParameters, self._target(node) + "/set_parameters",
                        SetParameters.Request(parameters=[p]), timeout)
        r = res.results[0]
        return bool(r.successful), r.reason

    # ---------------------------------------------------------------- topics
    def subscribe(self, topic: str, callback, raw: bool = False):
        key, mtype, qos = topic_type(topic)
        return self.node.create_subscription(mtype, key, callback, qos_for(qos), raw=raw)

    def wait_for(self, predicate, timeout: float, period: float = 0.02) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(period)
        return bool(predicate())


def parse_value(text: str, ptype: int | None = None):
    """Turn the command-line ``text`` into a Python value of parameter type ``ptype``
    (rcl_interfaces ParameterType), or guess (bool, int, float, str) when unknown."""
    low = text.strip().lower()
    if ptype == 1:  # BOOL
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        return text
    if ptype == 2:  # INTEGER
        try:
            return int(text)
        except ValueError:
            return text
    if ptype == 3:  # DOUBLE
        try:
            return float(text)
        except ValueError:
            return text
    if ptype == 4:  # STRING
        return text
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def diag_values(status) -> dict:
    """A DiagnosticStatus's key/values as numbers or bools where they parse."""
    out = {}
    for kv in status.values:
        v = kv.value
        try:
            out[kv.key] = float(v) if v not in ("True", "False") else v == "True"
        except ValueError:
            out[kv.key] = v
    return out


def start_node(module: str, env: dict, log_path: Path | None, args: list[str] = ()) -> subprocess.Popen:
    """``python -m module args`` in its own process group, output to ``log_path``."""
    out = open(log_path, "w") if log_path else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", module, *args], env=env, stdout=out,
                            stderr=subprocess.STDOUT, start_new_session=True)


def stop_node(p: subprocess.Popen, timeout: float = 5.0) -> int | None:
    """SIGINT to the group; SIGTERM after ``timeout`` / 2 (a SIGINT that came while the node was
    still importing, with SIGINT ignored as in a script's ``cmd &``, is lost; SIGTERM is not);
    SIGKILL after ``timeout``. The exit code."""
    for sig, wait_s in ((signal.SIGINT, timeout / 2), (signal.SIGTERM, timeout / 2), (signal.SIGKILL, timeout)):
        if p.poll() is not None:
            break
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass
        try:
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            continue
    return p.returncode
