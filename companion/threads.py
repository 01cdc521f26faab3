"""numpy's BLAS runs single-threaded in this project's processes.

OpenBLAS starts a thread per core for matrix products. On the EKF's 24×24 matrices that
costs more CPU than it saves (measured: 10 % more CPU than wall time in an in-process run,
7 % fewer Monte Carlo runs per minute on 2 cores), and in a 250 Hz loop the extra threads
add jitter. ``threadpoolctl`` (the well-kept library for this) sets the limit at run time,
for the numpy already loaded.
"""

from __future__ import annotations

_done = False


def single_threaded_blas() -> None:
    """Limit numpy's BLAS to one thread in this process (once; later calls do nothing)."""
    global _done
    if _done:
        return
    from threadpoolctl import threadpool_limits  # noqa: PLC0415 - only when a loop starts

    threadpool_limits(1, user_api="blas")
    _done = True
