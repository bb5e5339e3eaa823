"""One timing rule for the benchmark scripts: the best of ``repeats`` calls after a warm-up."""

import time

import jax


def best_time(fn, *args, repeats: int = 1) -> float:
    """Best wall seconds over ``repeats`` calls of the jitted ``fn`` after a compile-and-run
    warm-up (the best, not the mean: on a shared machine other loads only ever add time)."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best
