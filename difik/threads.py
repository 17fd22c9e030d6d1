"""Running a block of torch work on a chosen number of intra-op threads."""

from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the block on ``n`` torch intra-op threads, then restore the previous setting.

    ``None`` leaves torch's setting alone. The setting is process-wide while the block runs.
    """
    before = torch.get_num_threads()
    if n is not None and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
