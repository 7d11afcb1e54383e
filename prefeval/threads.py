"""How many threads torch uses for a problem of a given size.

Below about 2^18 elements per backup, a parallel region costs more to synchronise than it
saves; on a machine whose other cores are busy (a second worker, a database) every parallel op
can even wait a whole scheduler quantum. Small problems therefore run on one thread; large
ones on torch's setting (``torch.set_num_threads``, or ``OMP_NUM_THREADS``).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

SINGLE_THREAD_BELOW = 1 << 18


@contextmanager
def threads_for(work: int) -> Iterator[None]:
    """Use one thread inside the block when ``work`` (elements per backup) is small."""
    previous = torch.get_num_threads()
    wanted = 1 if work < SINGLE_THREAD_BELOW else previous
    if wanted != previous:
        torch.set_num_threads(wanted)
    try:
        yield
    finally:
        if wanted != previous:
            torch.set_num_threads(previous)
