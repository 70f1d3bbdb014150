"""Optional dependencies: which extra of ``pocket-timelapse`` brings which module, and one clear error when
one is missing.

The core install (ingest, labels, registration, stitching, the time-lapse and every widget, the scrubber
included when it shows an exported model) needs none of them. Time splatting needs PyTorch (``[splat]``);
opening the notebooks in JupyterLab and serving the App need JupyterLab and Voila (``[lab]``); several worker
processes need Dask (``[distributed]``).

Examples
--------
>>> from ptl_core.extras import available, require
>>> available("numpy")
True
>>> torch = require("torch", "ptl splat train")                          # doctest: +SKIP
ModuleNotFoundError: ptl splat train needs PyTorch, which is not installed: pip install 'pocket-timelapse[splat]'
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

DIST = "pocket-timelapse"

# importable module -> (what it is called, the extra that installs it)
EXTRAS: dict[str, tuple[str, str]] = {
    "torch": ("PyTorch", "splat"),
    "jupyterlab": ("JupyterLab", "lab"),
    "voila": ("Voila", "lab"),
    "dask": ("Dask", "distributed"),
    "distributed": ("Dask distributed", "distributed"),
}


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency is missing (or does not import); the message names the extra to install."""


def install_hint(module: str) -> str:
    """``pip install 'pocket-timelapse[EXTRA]'`` for ``module`` (a module name of ``EXTRAS``)."""
    _, extra = EXTRAS[module]
    return f"pip install '{DIST}[{extra}]'"


def available(module: str) -> bool:
    """Whether ``module`` can be found, without importing it (cheap: for checks before long work)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a module whose __spec__ is unset
        return False


def missing(module: str, what: str) -> MissingExtraError:
    """The error for ``what`` needing ``module``, which is not installed."""
    name, _ = EXTRAS[module]
    return MissingExtraError(f"{what} needs {name}, which is not installed: {install_hint(module)}", name=module)


def ensure(module: str, what: str) -> None:
    """Raise :func:`missing`'s error unless ``module`` is installed, without importing it (checks made before
    long work: ``ptl run --lab`` fails at once, not after the pipeline)."""
    if not available(module):
        raise missing(module, what)


def require(module: str, what: str) -> ModuleType:
    """Import ``module`` for ``what`` (e.g. ``"ptl splat train"``), or raise :class:`MissingExtraError` naming
    the extra.

    An installed module that fails to import (a CUDA build of torch without its NVIDIA libraries raises
    ``OSError``) is reported the same way, with the import's own error appended.
    """
    name, _ = EXTRAS[module]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and exc.name != module and not exc.name.startswith(module + "."):
            raise  # one of the module's own dependencies: not ours to explain
        raise missing(module, what) from exc
    except (ImportError, OSError) as exc:
        raise MissingExtraError(f"{what} needs {name}, which is installed but does not import ({exc}); "
                                f"reinstall it: {install_hint(module)}", name=module) from exc
