"""The docstrings' examples run: every doctest of every module of
``hrudder_core`` (and of ``hrudder_ros`` where rclpy imports) passes, and the
entry points a user calls carry an ``Example:`` with at least one doctest."""

import doctest
import importlib
import importlib.util
import pkgutil

import pytest

import hrudder_core

PACKAGES = ["hrudder_core"] + (["hrudder_ros"] if importlib.util.find_spec("rclpy") else [])

#: The user entry points of issue 9, by module and name.
ENTRY_POINTS = [
    ("hrudder_core.online", "OnlineRedistributor"),
    ("hrudder_core.envs", "KeyChestEnv"),
    ("hrudder_core.scoring", "rr_score"),
    ("hrudder_core.bags.mcap", "BagWriter"),
    ("hrudder_core.bags.mcap", "read_messages"),
    ("hrudder_core.envs.crafting", "CraftingEnv"),
    ("hrudder_core.envs.crafting_demos", "sample_balanced_demonstrations"),
    ("hrudder_core.evaluation.crafting_figure", "figure_of_seed"),
    ("hrudder_core.wrappers", "RewardRedistribution"),
    ("hrudder_core.wrappers", "VectorRewardRedistribution"),
    ("hrudder_core.models.uniform", "UniformCredit"),
]


def modules() -> list[str]:
    names = []
    for package in PACKAGES:
        root = importlib.import_module(package)
        names.append(package)
        names += [m.name for m in pkgutil.walk_packages(root.__path__, f"{package}.")]
    return sorted(names)


@pytest.mark.parametrize("name", modules())
def test_the_doctests_of_each_module_pass(name):
    module = importlib.import_module(name)
    runner = doctest.DocTestRunner()
    for test in doctest.DocTestFinder().find(module, name):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} doctest examples failed (output above)"


@pytest.mark.parametrize("module,name", ENTRY_POINTS, ids=[name for _, name in ENTRY_POINTS])
def test_user_entry_points_carry_a_runnable_example(module, name):
    doc = getattr(importlib.import_module(module), name).__doc__ or ""
    assert "Example:" in doc, f"{module}.{name} has no Example: section"
    examples = doctest.DocTestParser().get_examples(doc.split("Example:", 1)[1])
    assert examples, f"{module}.{name}: its Example: holds no doctest (>>> lines)"


def test_the_walk_finds_the_package():
    assert hrudder_core.__name__ in modules() and "hrudder_core.scoring" in modules()
