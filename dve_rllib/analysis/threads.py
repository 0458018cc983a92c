"""One BLAS / OpenMP thread for the analyses' small numerics."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Runs the block with one BLAS and one OpenMP thread (torch's included), restored after.

    The analyses' numerics are small, so threads buy little while their
    synchronization spins on busy cores (figures: docs/analyses.md, Threads).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield
