"""Checking the options dataclasses: a bad value fails when the options are made, naming the option.

Every step's options object (``FeatureOptions``, ``RefineOptions``, ...) checks its values in ``__post_init__``
through :func:`require`, and the step checks them again before it starts (fields can be set after the object
was made), so a typo fails at once, not after minutes of feature extraction.
"""

from __future__ import annotations


def require(ok: bool, owner: object, option: str, expected: str) -> None:
    """Raise ``ValueError("RefineOptions.model='x': expected ...")`` unless ``ok``."""
    if not ok:
        value = getattr(owner, option)
        raise ValueError(f"{type(owner).__name__}.{option}={value!r}: expected {expected}")
