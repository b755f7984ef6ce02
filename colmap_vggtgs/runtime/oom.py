"""GPU out-of-memory: recognise it, shrink the work and try again."""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Callable, TypeVar

import torch

from ..config import BASettings

log = logging.getLogger(__name__)

T = TypeVar("T")


def is_oom(e: BaseException) -> bool:
    """Whether ``e`` is a GPU (or allocator) out-of-memory error."""
    return isinstance(e, torch.cuda.OutOfMemoryError) or "out of memory" in str(e).lower()


def retry_on_oom(fn: Callable[[], T], shrink: Callable[[], bool], what: str, attempts: int = 3) -> T:
    """Run ``fn``; on GPU out-of-memory free the cache, call ``shrink()`` (False: nothing
    left to shrink) and try again, logging each retry."""
    for attempt in range(attempts + 1):
        try:
            return fn()
        except (RuntimeError, MemoryError) as e:
            if not is_oom(e) or attempt == attempts:
                raise
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            if not shrink():
                raise
            log.warning("%s ran out of GPU memory; retrying with smaller chunks (attempt %d)", what, attempt + 2)
    raise AssertionError("unreachable")


def shrink_ba(holder: list[BASettings]) -> Callable[[], bool]:
    """A ``shrink`` for :func:`retry_on_oom` that replaces ``holder[0]``: it halves the views
    rendered per iteration, then the Gaussian budget."""

    def shrink() -> bool:
        st = holder[0]
        if st.views_per_iter == 0 or st.views_per_iter > 2:
            holder[0] = replace(st, views_per_iter=max(2, (st.views_per_iter or 8) // 2))
        elif st.max_gaussians > 50_000:
            holder[0] = replace(st, max_gaussians=st.max_gaussians // 2)
        else:
            return False
        return True

    return shrink
