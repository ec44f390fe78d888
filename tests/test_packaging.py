"""The pip package: its dependencies install beside other torch code (a lower
bound, the exact build in constraints.txt), matplotlib is the ``plot`` extra,
the console scripts exist and name themselves, their help is written for
users, and the wheel's metadata says all of that."""

import argparse
import contextlib
import importlib
import io
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import hrudder_core

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
CLIS = {"hrudder-evaluate": "evaluate", "hrudder-train": "train", "hrudder-bag": "bag", "hrudder-plot": "plot"}


def test_torch_is_a_lower_bound_and_the_exact_build_is_a_constraint():
    deps = PYPROJECT["project"]["dependencies"]
    torch = [d for d in deps if d.startswith("torch")]
    assert torch == ["torch>=2.4"]
    assert not any(d.startswith("matplotlib") for d in deps)
    assert PYPROJECT["project"]["optional-dependencies"]["plot"] == ["matplotlib>=3.8"]
    assert not any(d.startswith("stable-baselines3") for d in deps)  # the bench's deep agent: the rl extra only
    assert PYPROJECT["project"]["optional-dependencies"]["rl"] == ["stable-baselines3>=2.3"]
    pins = [line for line in (REPO / "constraints.txt").read_text().splitlines() if line and not line.startswith("#")]
    assert "torch==2.13.0" in pins and all(re.fullmatch(r"[\w-]+==[\w.]+", pin) for pin in pins), pins
    assert "-c constraints.txt" in (REPO / "Makefile").read_text()


def test_the_versions_agree():
    package_xml = (REPO / "ros" / "hrudder_ros" / "package.xml").read_text()
    assert PYPROJECT["project"]["version"] == hrudder_core.__version__
    assert re.search(r"<version>(.+)</version>", package_xml).group(1) == hrudder_core.__version__


def help_text(module: str, argv0: str, args: list[str]) -> str:
    main = importlib.import_module(f"hrudder_core.{module}").main
    out = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        mp.setattr(sys, "argv", [argv0])
        main(args)
    return out.getvalue()


@pytest.mark.parametrize("script,module", CLIS.items())
def test_each_cli_names_itself_and_its_help_is_written_for_users(script, module):
    assert PYPROJECT["project"]["scripts"][script] == f"hrudder_core.{module}:main"
    as_script = help_text(module, f"/venv/bin/{script}", ["--help"])
    as_module = help_text(module, f"/src/hrudder_core/{module}.py", ["--help"])
    assert as_script.startswith(f"usage: {script} ") and as_module.startswith(f"usage: python -m hrudder_core.{module} ")
    build = getattr(importlib.import_module(f"hrudder_core.{module}"), "build_parser", None)  # train has no commands
    top = build() if build else None
    actions = top._actions if top else []
    commands = [name for a in actions if isinstance(a, argparse._SubParsersAction) for name in a.choices]
    for text in [as_script] + [help_text(module, script, [name, "--help"]) for name in commands]:
        assert "§" not in text and ":mod:" not in text and ":class:" not in text, text  # no internal citations
    parsers = [top] if top else []
    parsers += [sub for a in actions if isinstance(a, argparse._SubParsersAction) for sub in a.choices.values()]
    for parser in parsers:
        undocumented = [a.dest for a in parser._actions if not a.help and not isinstance(a, argparse._SubParsersAction)]
        assert not undocumented, f"{parser.prog}: options without help: {undocumented}"


@pytest.mark.parametrize("value", ["-0.1", "1.5", "nan"])
def test_the_demo_refuses_an_exploration_rate_that_is_no_probability_before_starting_anything(capsys, value):
    from hrudder_ros import demo

    with pytest.raises(SystemExit):
        demo.build_parser().parse_args(["--epsilon", value])
    assert f"argument --epsilon: must be a probability in [0, 1], got {float(value)}" in capsys.readouterr().err


def test_an_installed_console_script_runs():
    script = Path(sys.executable).with_name("hrudder-bag")
    if not script.exists():
        pytest.skip("the project is not installed in this interpreter's environment (pip install -e .)")
    out = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("usage: hrudder-bag "), out.stdout + out.stderr


#: ``hrudder-plot`` where matplotlib is not installed: an import finder that finds no ``matplotlib``.
WITHOUT_MATPLOTLIB = """
import sys
class NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "matplotlib":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, NotInstalled())
from hrudder_core.plot import main
main()
"""


def test_the_plot_cli_says_how_to_install_matplotlib_when_it_is_missing():
    out = subprocess.run([sys.executable, "-c", WITHOUT_MATPLOTLIB, "sizes"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and 'pip install "hrudder[plot]"' in out.stderr, out.stderr


def test_the_wheel_declares_the_bounds_the_extras_and_the_console_scripts(tmp_path):
    setuptools = pytest.importorskip("setuptools")
    if int(setuptools.__version__.split(".")[0]) < 77:
        pytest.skip(f"the pip build needs setuptools >= 77 (license = 'MIT'); here {setuptools.__version__}")
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path), str(REPO)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("hrudder-*.whl")
    with zipfile.ZipFile(wheel) as z:
        info = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA")).rsplit("/", 1)[0]
        metadata = z.read(f"{info}/METADATA").decode()
        entry_points = z.read(f"{info}/entry_points.txt").decode()
        names = z.namelist()
    requires = re.findall(r"^Requires-Dist: (.+)$", metadata, re.M)
    assert "torch>=2.4" in requires and 'matplotlib>=3.8; extra == "plot"' in requires
    assert not [r for r in requires if r.startswith("torch") and "==" in r]
    assert all(f"{script} = hrudder_core.{module}:main" in entry_points for script, module in CLIS.items())
    assert "hrudder_core/evaluation/paper_table1.csv" in names  # package data travels
