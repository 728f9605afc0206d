"""The layout rules of docs/architecture.md, read from the source (``ast``, nothing imported
from the packages but the model names)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from pcc_envs.models import MODEL_NAMES

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pcc_envs", "safety_filter", "agents", "train", "experiments", "benchmarks", "pcc")
MAX_FUNCTION_LINES = 80
MODEL_MODULE = Path("pcc_envs", "models.py")


def _modules() -> list[Path]:
    return sorted(path.relative_to(ROOT) for package in PACKAGES
                  for path in (ROOT / package).rglob("*.py"))


def _tree(module: Path) -> ast.AST:
    return ast.parse((ROOT / module).read_text(), filename=str(module))


def _names_a_model(node: ast.AST) -> bool:
    """A string constant that is a model name, or a tuple/list/set literal holding one."""
    if isinstance(node, ast.Constant):
        return node.value in MODEL_NAMES
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return any(_names_a_model(element) for element in node.elts)
    return False


def test_the_packages_are_found():
    assert len(_modules()) > 50 and MODEL_MODULE in _modules()


@pytest.mark.parametrize("module", _modules(), ids=str)
def test_no_function_is_longer_than_80_lines(module):
    long = [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines, from line {node.lineno})"
        for node in ast.walk(_tree(module))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, f"{module}: split {', '.join(long)}"


@pytest.mark.parametrize("module", [m for m in _modules() if m != MODEL_MODULE], ids=str)
def test_no_branch_on_a_model_name_outside_the_models_module(module):
    # model behaviour lives on RobotModel and its Kinematics (pcc_envs/models.py,
    # pcc_envs/kinematics.py); comparing a model's name elsewhere re-implements it
    found = [
        f"line {node.lineno}" for node in ast.walk(_tree(module))
        if isinstance(node, ast.Compare)
        and any(_names_a_model(operand) for operand in (node.left, *node.comparators))
    ]
    assert not found, f"{module} compares a model name at {', '.join(found)}"
