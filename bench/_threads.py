"""Pin the thread pools before numpy and torch load (they read these variables once)."""

import os

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def pin_threads(n: int) -> None:
    for var in THREAD_VARIABLES:
        os.environ[var] = str(n)
