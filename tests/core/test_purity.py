"""The core promises no clock and no I/O (docs/design.md): no module in it imports one."""

import ast
from pathlib import Path

import gcs_guidance.core
import gcs_guidance.shell

FORBIDDEN = {"time", "asyncio", "socket", "datetime", "threading", "select", "selectors"}


def _forbidden_imports(paths: list[Path]) -> list[str]:
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    return found


def test_core_imports_no_clock_and_no_io() -> None:
    root = Path(gcs_guidance.core.__file__).parent
    assert _forbidden_imports(sorted(root.glob("*.py"))) == []


def test_the_guidance_session_imports_no_clock_and_no_io() -> None:
    """The sans-I/O session (issue 11) and what it is built of, in the shell's folder: the
    time comes in as ``now_s``, and what it sends goes out through its outbox."""
    root = Path(gcs_guidance.shell.__file__).parent
    paths = [root / f"{name}.py" for name in ("guidance_session", "session", "stats")]
    assert _forbidden_imports(paths) == []


def _modules_after_import(code: str) -> list[str]:
    """The top-level packages of this project loaded after running ``code`` in a fresh
    interpreter (a subprocess: this one has imported everything already)."""
    import json
    import subprocess
    import sys

    probe = (
        f"{code}\nimport json, sys\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], check=True, capture_output=True, text=True, timeout=120
    ).stdout
    mine = {"gcs_guidance", "sitl", "virtual_obstacles", "mavsign", "mavcommon"}
    return [m for m in json.loads(out) if m in mine]


def test_sitl_never_imports_gcs_guidance() -> None:
    """The vehicle knows nothing of its ground station, not even through virtual_obstacles
    (docs/design.md)."""
    loaded = _modules_after_import(
        "import sitl.cli, sitl.bench, sitl.shell.endpoint, sitl.protocol.vehicle"
    )
    assert "gcs_guidance" not in loaded, loaded


def test_neutral_packages_import_neither_side() -> None:
    """mavcommon and mavsign serve both ends, like h11: they import neither."""
    for package in ("mavcommon", "mavsign"):
        module_file = __import__(package).__file__
        assert module_file is not None
        root = Path(module_file).parent
        code = "\n".join(f"import {package}.{p.stem}" for p in sorted(root.glob("*.py")))
        assert set(_modules_after_import(code)) <= {"mavcommon", "mavsign"}, package
