"""A native crash (abort, segfault) under `ptl` still says which step and which file it was on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import pytest

from .test_catalog import _jpeg

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(os.name != "posix", reason="SIGABRT as on POSIX")
def test_a_native_abort_names_the_step_and_the_file(tmp_path):
    photos = tmp_path / "photos"
    _jpeg(photos / "IMG 0001 (1).jpg", datetime(2024, 1, 1, 12), "+00:00")
    # a library aborting inside the photo reader, as a broken native build would
    code = ("import faulthandler, sys\n"
            "import ptl_core.catalog as catalog\n"
            "catalog.read_metadata = lambda *a, **k: faulthandler._sigabrt()\n"
            "from ptl_core.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    r = subprocess.run([sys.executable, "-c", code, "ingest", str(photos), str(tmp_path / "p"), "--workers", "1",
                        "--quiet"], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
                       timeout=120)
    assert r.returncode == -signal.SIGABRT
    assert "Fatal Python error: Aborted" in r.stderr
    assert "<ptl ingest>" in r.stderr  # the step
    assert "<ptl ingest: reading 'IMG 0001 (1).jpg'>" in r.stderr  # and the file


def test_breadcrumbs_cost_nothing_visible(tmp_path):
    from ptl_core.crashinfo import at

    assert at("step: file", lambda a, b=0: a + b, 2, b=3) == 5
    with pytest.raises(ZeroDivisionError):
        at("step", lambda: 1 / 0)
    assert at("caf\udce9", str, 7) == "7"  # a name that is not UTF-8 is still a valid label
