"""Progress bars for long jobs: tqdm when installed, a quiet pass-through otherwise."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import TypeVar

T = TypeVar("T")


def progress(iterable: Iterable[T], desc: str = "", total: int | None = None, disable: bool | None = None) -> Iterable[T]:
    """Wrap an iterable in a progress bar on stderr (disabled when stderr is not a terminal,
    unless ``disable=False`` is passed)."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # the robot's install has no tqdm
        return iterable
    if disable is None:
        disable = not sys.stderr.isatty()
    return tqdm(iterable, desc=desc, total=total, disable=disable, dynamic_ncols=True, mininterval=0.5)
