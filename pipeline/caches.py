"""Values derived from a model's tensors, built on first use and again only once those change:
a render's summed density volume and baked features, the padded masks of the march.

Several rendering threads (:func:`pipeline.render.render_rays`) may ask for one at once: one
builds it while the others wait, so nothing is built twice or seen half-built. A key is the
tensors' storage, version counter and shape: an in-place edit bumps the version, a new tensor
has a new storage (an edit through ``.data`` bumps nothing: do not edit these tensors that way).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

import torch

__all__ = ["cached", "tensor_key"]

T = TypeVar("T")
# One build at a time, re-entrant: a build may ask for another cache (the baked features, for
# the density volume).
_BUILDING = threading.RLock()


def tensor_key(*tensors: torch.Tensor) -> tuple:
    """What identifies the contents of ``tensors`` for :func:`cached`."""
    return tuple((t.data_ptr(), t._version, tuple(t.shape)) for t in tensors)


def cached(owner: object, name: str, key, build: Callable[[], T]) -> T:
    """``build()``'s result, kept on ``owner`` as the attribute ``name`` (a (key, value) pair)
    and returned again while ``key`` is the same."""
    entry = getattr(owner, name, None)
    if entry is not None and entry[0] == key:
        return entry[1]
    with _BUILDING:
        entry = getattr(owner, name, None)  # another thread may have built it meanwhile
        if entry is None or entry[0] != key:
            entry = (key, build())
            setattr(owner, name, entry)
    return entry[1]
