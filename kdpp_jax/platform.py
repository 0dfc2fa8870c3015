"""Facts about the runtime that change how programs are laid out."""

from __future__ import annotations

import functools

import jax


@functools.lru_cache(maxsize=None)
def batched_lapack_can_deadlock() -> bool:
    """Whether vmapped linear algebra can hang on this backend.

    jaxlib's CPU LAPACK kernels before 0.11 split a batched call (a ``vmap`` of
    ``solve_triangular`` or ``cholesky``) over XLA's CPU thread pool and block a pool thread until
    the pieces are done; when two such calls run at once the pool can wait on itself. Seen here as
    a hang with zero CPU use, with every busy pool thread in ``ParallelBatchMap`` (jax 0.10.2, 2
    cores, the learner with 2 seeds vmapped). Seeds then run one after another (``lax.map``).
    """
    if jax.default_backend() != "cpu":
        return False
    import jaxlib

    version = tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    return version < (0, 11)
