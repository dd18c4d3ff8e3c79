"""A forward-mode Jacobian split into groups of tangents that run at the same time, one group per CPU.

On XLA's CPU backend one jitted computation runs its simulation loop on one core: the n tangents of a Jacobian
(`jax.vmap` of `jax.jvp`) ride along a single loop and cost 1.5-1.7 residual evaluations each. JAX releases the
GIL while a computation runs, so G groups of about n / G tangents, each its own forward pass from a worker
thread, use G cores; each group also computes the primal, one residual evaluation more per group (timings:
docs/performance.md, "Fitting and studies").

Every group has the same number of tangents (the last is padded with zero tangents, whose columns are dropped),
so one compiled program serves all groups. The first call of a structure runs its first group alone, so that it
compiles once instead of once per thread.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numpy as np

MIN_TANGENTS_PER_GROUP = 4  # fewer: the group's own primal pass costs more than the core saves

TangentBlock = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

_compiled: set[Hashable] = set()


def tangent_groups(n: int, cpus: int | None = None) -> int:
    """How many groups a Jacobian of `n` columns is split into on `cpus` CPUs (default: this process's)."""
    if cpus is None:
        cpus = len(os.sched_getaffinity(0))
    return max(1, min(cpus, n // MIN_TANGENTS_PER_GROUP))


@cache
def thread_pool(workers: int) -> ThreadPoolExecutor:
    """One pool of `workers` threads per size, shared by every Jacobian (and population) of this process."""
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="jacobian")


def grouped_jacobian(block: TangentBlock, n: int, key: Hashable) -> tuple[np.ndarray, np.ndarray]:
    """`(r (m,), J (m, n))` from `block(tangents (k, n)) -> (r (m,), J @ tangents.T (m, k))`, called once per
    tangent group, the groups concurrently. `key` names the compiled structure (its first call runs alone)."""
    groups = tangent_groups(n)
    size = -(-n // groups)
    seeds = np.eye(groups * size, n)  # rows: unit tangents, then zero rows that pad the last group
    blocks = [seeds[g * size : (g + 1) * size] for g in range(groups)]
    if groups == 1:
        results = [block(blocks[0])]
    else:
        first = key not in _compiled
        head = [block(blocks[0])] if first else []
        results = head + list(thread_pool(groups).map(block, blocks[len(head) :]))
    _compiled.add(key)
    r = np.asarray(results[0][0])
    jac = np.concatenate([np.asarray(j) for _, j in results], axis=1)[:, :n]
    return r, jac
