"""What every benchmark shares: the checkout on ``sys.path``, the machine it ran on, and writing its results.

Benchmarks run as scripts (``python3 benchmarks/registration.py``); importing this module first puts the checkout
that holds it ahead of any installed ``ptl_core``, so a script measures the code beside it. Results go to
``benchmarks/results/<name>.json``, written atomically, with :func:`machine_info` under ``"machine"``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "benchmarks" / "results"
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def machine_info(**extra) -> dict:
    """Platform, CPUs, Python, the 1-minute load average (the machine is shared) and the UTC time, plus ``extra``."""
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "load_average": os.getloadavg()[0],
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}


def read_results(path: Path) -> dict:
    """The results already in ``path`` ({} when there are none or the file is not JSON)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def write_results(path: Path, result: dict, merge: bool = False) -> Path:
    """Write ``result`` as JSON to ``path`` atomically; ``merge`` keeps the file's other top-level keys."""
    from ptl_core.project import atomic_write_text

    if merge:
        result = {**read_results(path), **result}
    atomic_write_text(Path(path), json.dumps(result, indent=2, default=_plain) + "\n")
    print(f"wrote {path}")
    return Path(path)


def write_sized_entry(path: Path, result: dict, key: str, size: int, value: dict) -> Path:
    """Write ``result`` with ``result[key]`` the file's entries per size plus ``value`` under ``str(size)``
    (so runs at other sizes are kept), merged into the file's other top-level keys."""
    result[key] = {**read_results(path).get(key, {}), str(size): value}
    return write_results(path, result, merge=True)


def _plain(value):
    """numpy scalars and arrays as plain JSON values, anything else (timestamps, paths) as text."""
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) else str(value)
