"""Where ArduPlane is: ``--arduplane PATH``, else ``$GCS_ARDUPLANE``, else the binary the
project's machines share next to the repository (``../shared/ardupilot/arduplane``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

#: Relative to the repository root; only this test configuration knows the shared folder.
DEFAULT_ARDUPLANE = Path("..") / "shared" / "ardupilot" / "arduplane"


@pytest.fixture(scope="session")
def arduplane_binary(pytestconfig: pytest.Config) -> Path:
    given = pytestconfig.getoption("--arduplane") or os.environ.get("GCS_ARDUPLANE")
    if given:
        path, source = Path(given), "--arduplane / GCS_ARDUPLANE"
    else:
        path, source = pytestconfig.rootpath / DEFAULT_ARDUPLANE, "the default"
    path = path.expanduser().resolve()
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.skip(
            f"no ArduPlane SITL binary at {path} ({source}): build one with"
            " `./waf configure --board sitl && ./waf plane` in an ArduPilot checkout and pass"
            " --arduplane PATH or set GCS_ARDUPLANE"
        )
    if not (path.parent / "plane.parm").is_file():
        pytest.skip(f"no plane.parm (Tools/autotest/models/plane.parm) beside {path}")
    return path
