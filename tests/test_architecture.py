"""The worked examples of docs/architecture.md, read from the page and run:
a new MuJoCo task is one task file, a new policy and a new algorithm each
their own module with one registry line."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import memgps
from memgps.algorithms import registry as methods
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve
from memgps.policies import files as policy_files

DOC = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


def example(name: str) -> str:
    """The fenced block after ``<!-- example: NAME -->`` in docs/architecture.md."""
    match = re.search(rf"<!-- example: {name} -->\n```\w*\n(.*?)```", DOC.read_text(), re.S)
    assert match, f"docs/architecture.md has no example {name!r}"
    return match.group(1)


@pytest.fixture
def example_module(tmp_path, monkeypatch):
    """``load(name)`` imports an example as a module of its own; the methods
    and policy kinds it registers are removed afterwards."""
    tables = {id(t): (t, dict(t)) for t in (methods.METHODS, policy_files.POLICY_KINDS)}
    monkeypatch.syspath_prepend(str(tmp_path))
    loaded = []

    def load(name: str):
        module = f"architecture_example_{name}"
        (tmp_path / f"{module}.py").write_text(example(name))
        loaded.append(module)
        return importlib.import_module(module)

    yield load
    for module in loaded:
        sys.modules.pop(module, None)
    for table, saved in tables.values():
        table.clear()
        table.update(saved)


def test_a_task_is_one_file(tmp_path, capsys):
    from memgps.tasks.task_file import TaskFileOptions, build

    path = tmp_path / "puck_cue.toml"
    path.write_text(example("task-file"))
    task = build(TaskFileOptions(file=str(path)))
    assert (task.state_dim, task.obs_dim, task.action_dim, task.num_conditions) == (10, 6, 2, 2)
    out = tmp_path / "run"
    assert cli_main(["train", "--task-file", str(path), "--method", "trajopt", "--iterations", "6", "--out", str(out),
                     "--no-progress", "--no-plots"]) == 0, capsys.readouterr().err
    results = runner.load_results(out)
    first, last = results["iterations"][0]["distance"], results["final"]["distance"]
    assert all(b < a for a, b in zip(first, last)), (first, last)  # the teachers head for both goals
    assert cli_main(["train", "--task-file", str(path), "--method", "memory", "--iterations", "1", "--out",
                     str(tmp_path / "memory"), "--no-progress", "--no-plots"]) == 0


def test_a_policy_is_its_module_and_one_line(tmp_path, example_module):
    module = example_module("policy")
    config = resolve({"task": "nav2d", "method": "wide_memory", "iterations": 1, "policy": {"train_iterations": 10}})
    runner.train(config, tmp_path / "run", progress=False, plots=False)
    policy = memgps.load_policy(tmp_path / "run").network
    assert isinstance(policy, module.WideMLPPolicy) and policy.memory_dim == config.memory.dim
    assert policy.net.params[0].shape[1] == 2 * config.policy.hidden_sizes[0]


def test_an_algorithm_is_its_module_and_one_line(tmp_path, example_module):
    example_module("algorithm")
    config = resolve({"task": "nav2d", "method": "clone", "iterations": 3, "policy": {"train_iterations": 20}})
    results = runner.train(config, tmp_path / "run", progress=False, plots=False)
    rows = results["iterations"]
    assert len(rows) == 3 and all(np.isfinite(r["policy_loss"]) for r in rows)
    assert "diagnostics" in rows[-1]  # teachers and a policy: the runner's diagnostics apply
    assert memgps.load_policy(tmp_path / "run").memory_dim == config.memory.dim
    # the same seed repeats its numbers (a longer run shares the first iterations)
    again = runner.train(resolve({"task": "nav2d", "method": "clone", "iterations": 4,
                                  "policy": {"train_iterations": 20}}), tmp_path / "long", progress=False, plots=False)
    assert again["iterations"][:3] == [{**r, "iteration_s": again["iterations"][i]["iteration_s"]}
                                       for i, r in enumerate(rows)]
