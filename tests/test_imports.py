"""The import rule, enforced: no stage imports another stage or ``umi``; ``schemas`` imports neither.

``umi/`` is the only package where stages meet (README, "Layout"). The rule is checked on the
source with ``ast`` rather than by importing, so an import inside a function, one behind a flag
and ``importlib.import_module("pkg")`` with a literal name are all seen. Relative imports stay
inside their own package by construction and are not checked.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("umi_ingest", "umi_sim", "annotate", "shard", "tokenizer", "curate", "viewer")
# What no stage and not schemas may import, besides the other stages.
JOIN = "umi"


def imported_modules(tree: ast.AST) -> Iterator[tuple[int, str]]:
    """Every absolute module a tree imports, with its line: ``import``, ``from``, import_module."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                yield node.lineno, node.module
        elif isinstance(node, ast.Call) and _is_import_module(node.func):
            if node.args and isinstance(node.args[0], ast.Constant):
                name = node.args[0].value
                if isinstance(name, str) and not name.startswith("."):
                    yield node.lineno, name


def _is_import_module(func: ast.expr) -> bool:
    """``importlib.import_module(...)``, ``import_module(...)`` or ``__import__(...)``."""
    if isinstance(func, ast.Attribute):
        return func.attr == "import_module"
    return isinstance(func, ast.Name) and func.id in ("import_module", "__import__")


def forbidden_for(package: str) -> set[str]:
    """The top-level packages ``package`` must not import."""
    if package == "schemas":
        return {*STAGES, JOIN}
    return {*STAGES, JOIN} - {package}


def violations(source: str, filename: str, package: str) -> list[str]:
    """``file:line imports module`` for each forbidden import in one source file."""
    forbidden = forbidden_for(package)
    tree = ast.parse(source, filename=filename)
    return [
        f"{filename}:{line} imports {module} ({package} may not import {module.split('.')[0]})"
        for line, module in sorted(imported_modules(tree))
        if module.split(".")[0] in forbidden
    ]


def package_sources(package: str) -> list[Path]:
    return sorted(p for p in (ROOT / package).rglob("*.py") if not p.name.endswith("_pb2.py"))


@pytest.mark.parametrize("package", [*STAGES, "schemas"])
def test_package_imports_no_other_stage_and_not_umi(package):
    files = package_sources(package)
    assert files, f"no sources found for {package}"
    found = []
    for path in files:
        found += violations(path.read_text(), str(path.relative_to(ROOT)), package)
    assert not found, "import rule broken:\n" + "\n".join(found)


SYNTHETIC = """\
import numpy as np
from schemas.atomic import atomic_write
from . import run

def later():
    import tokenizer.encode
    from umi.wiring import wire
    import importlib
    return importlib.import_module("viewer.cli"), __import__("curate")

from shard import run as r2
"""


def test_rule_catches_every_kind_of_forbidden_import():
    found = violations(SYNTHETIC, "shard/fake.py", "shard")
    # import X.Y in a function, from umi import, import_module with a literal, __import__.
    assert [v.split(" ")[0] for v in found] == [
        "shard/fake.py:6",
        "shard/fake.py:7",
        "shard/fake.py:9",
        "shard/fake.py:9",
    ]
    assert "imports tokenizer.encode" in found[0] and "imports umi.wiring" in found[1]


def test_schemas_may_import_no_stage():
    found = violations("from shard.run import x\nimport umi\n", "schemas/fake.py", "schemas")
    assert [v.split(" ")[0] for v in found] == ["schemas/fake.py:1", "schemas/fake.py:2"]
    assert violations("import schemas.atomic\nimport numpy\n", "schemas/ok.py", "schemas") == []
