"""The core promises no clock and no I/O (docs/design.md): no module in it imports one."""

import ast
from pathlib import Path

import gcs_guidance.core

FORBIDDEN = {"time", "asyncio", "socket", "datetime", "threading", "select", "selectors"}


def test_core_imports_no_clock_and_no_io() -> None:
    root = Path(gcs_guidance.core.__file__).parent
    found = []
    for path in sorted(root.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert found == []
