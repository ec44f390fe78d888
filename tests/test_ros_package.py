"""The ROS 2 package ``ros/hrudder_ros``: colcon (from PyPI) builds it into a
temporary workspace; the installed ``redistributor``, found through the ament
index as ``ros2 run`` finds it, starts from the shipped parameter file; two
namespaced instances publish distinct diagnostics; the parameter services
answer and refuse changes.  Also the shipped YAML against the parameter
tables, and the launch file against the package."""

import ast
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import spin_until

pytest.importorskip("rclpy")

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from hrudder_core import topics  # noqa: E402
from hrudder_core.online.config import online_parameters  # noqa: E402
from hrudder_ros import node as node_module  # noqa: E402
from hrudder_ros import params_file, qos  # noqa: E402
from hrudder_ros.node import HrudderNode  # noqa: E402
from hrudder_ros.processes import ros_env, stop  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ros" / "hrudder_ros"
EXECUTABLES = ("redistributor", "keychest_sim", "recorder", "replay", "demo")


def colcon() -> str:
    found = Path(sys.executable).with_name("colcon")
    path = str(found) if found.exists() else shutil.which("colcon")
    if path is None:
        pytest.skip("colcon is not installed here (pip install colcon-core colcon-ros; both are in the test extra)")
    return path


@pytest.fixture(scope="module")
def install(tmp_path_factory) -> Path:
    """``colcon build`` of a workspace holding the repository's package (as a clone in ``src/`` would)."""
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "hrudder"
    for part in ("ros", "hrudder_core", "hrudder_ros"):
        shutil.copytree(REPO / part, src / part, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", src)  # the pip build beside it must not be taken for a package
    out = subprocess.run([colcon(), "build"], cwd=ws, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Finished <<< hrudder_ros" in out.stdout, out.stdout
    assert sorted(p.name for p in (ws / "install").iterdir() if p.is_dir()) == ["hrudder_ros"]  # and nothing else
    return ws / "install"


def sourced_env(install: Path, env: dict[str, str]) -> dict[str, str]:
    """``env`` after ``. install/setup.sh`` (what a user's shell does before ``ros2 run``)."""
    out = subprocess.run(["sh", "-c", f'. "{install}/setup.sh" && env -0'], env=env, capture_output=True, check=True)
    return dict(line.split("=", 1) for line in out.stdout.decode().split("\0") if "=" in line)


def ros2_run(env: dict[str, str], package: str, executable: str, *args: str, **popen) -> subprocess.Popen:
    """``ros2 run PACKAGE EXECUTABLE ARGS`` without ros2cli: the executable under the package's ament prefix."""
    where = "from ament_index_python.packages import get_package_prefix as p; print(p(%r))" % package
    prefix = subprocess.run([sys.executable, "-c", where], env=env, capture_output=True, text=True, check=True)
    return subprocess.Popen([str(Path(prefix.stdout.strip()) / "lib" / package / executable), *args], env=env, **popen)


def test_the_package_installs_its_executables_launch_and_config(install):
    prefix = install / "hrudder_ros"
    assert all(os.access(prefix / "lib" / "hrudder_ros" / exe, os.X_OK) for exe in EXECUTABLES)
    share = prefix / "share" / "hrudder_ros"
    for name in ("package.xml", "launch/hrudder.launch.py", "config/hrudder.yaml"):
        assert (share / name).read_bytes() == (PACKAGE / name).read_bytes(), name
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "hrudder_ros").exists()


def call(executor, client, request, what: str):
    spin_until(executor, lambda: client.service_is_ready(), what=f"the service of {what}")
    future = client.call_async(request)
    spin_until(executor, future.done, what=f"the answer of {what}")
    return future.result()


def test_two_installed_instances_from_the_params_file_have_their_own_diagnostics_and_parameters(
    install, ros_domain, ros_context, tmp_path
):
    """robot1: the shipped file as it is; robot2: a copy with capacity and hardware_id changed."""
    env = sourced_env(install, ros_env(ros_domain, tmp_path / "log"))
    shipped = install / "hrudder_ros" / "share" / "hrudder_ros" / "config" / "hrudder.yaml"
    changed = yaml.safe_load(shipped.read_text())
    changed["/**/hrudder"]["ros__parameters"].update(capacity=4096, hardware_id="arm2")
    (tmp_path / "robot2.yaml").write_text(yaml.safe_dump(changed))
    procs = []
    probe = rclpy.create_node("package_probe", context=ros_context)
    try:
        for ns, params in (("robot1", shipped), ("robot2", tmp_path / "robot2.yaml")):
            args = ("--ros-args", "--params-file", str(params), "-r", f"__ns:=/{ns}")
            procs.append(ros2_run(env, "hrudder_ros", "redistributor", *args))
        statuses = {}

        def on_diagnostics(msg):
            statuses.update({s.name: s.hardware_id for s in msg.status})

        probe.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, qos.DIAGNOSTICS)
        executor = SingleThreadedExecutor(context=ros_context)
        executor.add_node(probe)
        names = {topics.redistributor_status(f"/{ns}/hrudder") for ns in ("robot1", "robot2")}
        spin_until(executor, lambda: names <= set(statuses), what=f"diagnostics named {names} (have {statuses})")
        assert statuses[topics.redistributor_status("/robot1/hrudder")] == "/robot1/hrudder"  # '' = the node's name
        assert statuses[topics.redistributor_status("/robot2/hrudder")] == "arm2"

        wanted = ["capacity", "hardware_id", "parameter_services", "method"]
        got = {}
        for ns in ("robot1", "robot2"):
            client = probe.create_client(GetParameters, f"/{ns}/hrudder/get_parameters")
            answer = call(executor, client, GetParameters.Request(names=wanted), f"/{ns}/hrudder/get_parameters")
            got[ns] = [Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value
                       for n, v in zip(wanted, answer.values)]  # fmt: skip
        assert got == {"robot1": [100_000, "", True, "hopfield:reset-max:linear"],
                       "robot2": [4096, "arm2", True, "hopfield:reset-max:linear"]}  # fmt: skip

        client = probe.create_client(SetParameters, "/robot2/hrudder/set_parameters")
        change = SetParameters.Request(parameters=[Parameter("capacity", value=10).to_parameter_msg()])
        result = call(executor, client, change, "/robot2/hrudder/set_parameters").results[0]
        assert not result.successful and "read-only" in result.reason
        assert all(proc.poll() is None for proc in procs)
    finally:
        probe.destroy_node()
        codes = [stop(proc) for proc in procs]
    assert codes == [0, 0]


def test_parameter_services_are_on_by_default_and_a_parameter_turns_them_off(ros_context):
    def service_names(**params) -> set[str]:
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        node = HrudderNode(context=ros_context, parameter_overrides=overrides)
        try:
            return {s.srv_name for s in node.services if s.srv_name.endswith("_parameters")}
        finally:
            node.destroy_node()

    assert {"hrudder/get_parameters", "hrudder/list_parameters", "hrudder/describe_parameters"} <= service_names()
    # (rclpy's own get_type_description service stays: start_type_description_service turns it off)
    assert service_names(parameter_services=False) == set()


def test_the_shipped_params_file_holds_every_parameter_with_its_default():
    text = (PACKAGE / "config" / "hrudder.yaml").read_text()
    assert text == params_file.shipped(), (
        "config/hrudder.yaml is out of date: python -m hrudder_ros.params_file > ros/hrudder_ros/config/hrudder.yaml")
    sections = yaml.safe_load(text)
    node = sections["/**/hrudder"]["ros__parameters"]
    defaults = {p.name: p.default for p in node_module.PARAMS}
    assert node == {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in defaults.items()}
    assert {p.name for p in online_parameters()} <= set(node)  # the core's one declaration, all of it


def test_the_launch_file_starts_the_packages_executables_with_the_namespace_and_params_file(request, monkeypatch):
    path = PACKAGE / "launch" / "hrudder.launch.py"
    tree = ast.parse(path.read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    arguments = {c.args[0].value for c in calls if c.func.id == "DeclareLaunchArgument"}
    nodes = [{k.arg: getattr(k.value, "value", None) for k in c.keywords} for c in calls if c.func.id == "Node"]
    assert {"namespace", "params_file"} <= arguments
    assert {(n["package"], n["executable"]) for n in nodes} == {("hrudder_ros", "redistributor"), ("hrudder_ros", "keychest_sim")}
    setup = (PACKAGE / "setup.py").read_text()
    assert all(f'"{n["executable"]} = ' in setup for n in nodes)
    if importlib.util.find_spec("launch") is None or importlib.util.find_spec("launch_ros") is None:
        return  # not on PyPI: the file is for full ROS installs, checked above without its API
    install = request.getfixturevalue("install")  # the launch file finds its default params file in the index
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(install / "hrudder_ros"))
    spec = importlib.util.spec_from_file_location("hrudder_launch", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert {a.name for a in module.generate_launch_description().get_launch_arguments()} == arguments
