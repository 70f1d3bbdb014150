"""Where a native crash happened: breadcrumbs that ``faulthandler`` prints.

When a native library (COLMAP, OpenCV, libheif, torch, pyarrow) aborts or crashes, Python's ``faulthandler``
(turned on by the ``ptl`` command line) dumps the Python stack of every thread, and can print nothing but
frames: file, line, function. :func:`at` calls a function from a frame whose "file" names what is going on, so
the dump says, e.g.::

    Fatal Python error: Aborted
    ...
      File "<ptl ingest: reading 'IMG 0001 (1).jpg'>", line 3 in crumb
      File ".../ptl_core/catalog.py", line 212 in read_metadata

It costs one code-object copy per call (about a microsecond), so it wraps whole steps and single files alike.
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


def _crumb(fn, args, kwargs):
    # the frame faulthandler prints as File "<ptl ...>": its code object carries the breadcrumb as file name
    return fn(*args, **kwargs)


def at(what: str, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
    """``fn(*args, **kwargs)``, called from a frame that a native crash's stack dump shows as ``<ptl {what}>``."""
    label = str(what).encode("utf-8", "backslashreplace").decode("utf-8")  # no lone surrogates in a file name
    code = _crumb.__code__.replace(co_filename=f"<ptl {label}>", co_name="crumb")
    return types.FunctionType(code, globals())(fn, args, kwargs)
