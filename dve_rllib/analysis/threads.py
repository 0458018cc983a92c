"""One BLAS / OpenMP thread for the analyses' small numerics."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Runs the block with one BLAS and one OpenMP thread (torch's included), restored after.

    The analyses' numerics are small (GMMs on [levels x states], a linear
    head on one level's steps, t-SNE of a few thousand points), so threads
    buy little, while their synchronization spins when the cores are busy
    with other work. Measured on 2 shared cores, 2 threads vs 1: a 1-D GMM
    scan over C = 1..6 3.9 s vs 0.13 s, 300 Adam steps of a linear head
    3.2 s vs 0.29 s, t-SNE of 50 points 23 s vs 0.2 s (3000 points 48 vs 16 s).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield
