"""Starting and stopping the nodes as separate processes on a private
domain (``launch`` is not installable from PyPI, see shared/spec/ros.md).

Used by the demo, the end-to-end tests and the latency benchmark.  Every
process is ended by its pid: SIGINT (the node saves its state), then SIGKILL
after a timeout.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def ros_env(domain: int, log_dir: str) -> dict[str, str]:
    """The environment for a node on ``ROS_DOMAIN_ID = domain``, logging under ``log_dir``."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(log_dir), PYTHONUNBUFFERED="1")
    return env


def ros_args(params: dict[str, Any]) -> list[str]:
    """``--ros-args -p name:=value …`` (lists as YAML ``[a, b]``, booleans lower case)."""
    args = ["--ros-args"]
    for name, value in params.items():
        if isinstance(value, bool):
            text = str(value).lower()
        elif isinstance(value, (list, tuple)):
            text = "[" + ",".join(str(v) for v in value) + "]"
        else:
            text = str(value)
        args += ["-p", f"{name}:={text}"]
    return args


def start(module: str, params: dict[str, Any], env: dict[str, str], namespace: str = "", **popen: Any) -> subprocess.Popen:
    """``python -m module --ros-args …`` as a child process (in ``namespace``, e.g. ``/robot1``, if given)."""
    remap = ["-r", f"__ns:={namespace}"] if namespace else []
    return subprocess.Popen([sys.executable, "-m", module, *ros_args(params), *remap], env=env, **popen)


def stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """End ``proc`` by its pid: SIGINT, then SIGKILL after ``timeout`` s; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def wait_for_lines(log: Path, lines: list[str], proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """Wait until the output ``proc`` writes to ``log`` holds every one of ``lines``
    (e.g. the recorder's ``matched TOPIC`` lines); raises ``TimeoutError`` or
    ``RuntimeError`` (the process ended) with what is missing."""
    deadline = time.monotonic() + timeout
    while True:
        text = log.read_text() if log.exists() else ""
        missing = [line for line in lines if line not in text]
        if not missing:
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[2]} exited ({proc.returncode}) before printing {missing}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{proc.args[2]} did not print {missing} within {timeout} s")
        time.sleep(0.05)
