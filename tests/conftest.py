"""Shared fixtures of the ROS tests: one ROS domain reserved per test process
(``domain_coordinator``, as ament does: same-host processes on one domain
hear each other whatever the discovery range says), ``ROS_LOG_DIR`` in a
temporary folder, and a private rclpy ``Context`` per test."""

import os
import time

import pytest


@pytest.fixture(scope="session")
def ros_domain(tmp_path_factory):
    from domain_coordinator import domain_id

    with domain_id() as domain:
        old = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_LOG_DIR")}
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        os.environ["ROS_LOG_DIR"] = str(tmp_path_factory.mktemp("ros_log"))
        yield domain
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def ros_context(ros_domain):
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


@pytest.fixture
def procs():
    """Every child process a test starts (append it here) is ended by its pid in the finaliser."""
    from hrudder_ros.processes import stop

    started: list = []
    yield started
    for proc in started:
        stop(proc, timeout=20)


def spin_until(executor, condition, timeout: float = 120.0, what: str = "condition") -> None:
    """Spin ``executor`` until ``condition()`` holds; generous timeouts (2 shared cores)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        executor.spin_once(timeout_sec=0.05)
