"""Trace-time helpers and the XLA:CPU workarounds of the fitness, each explained once.

* :func:`is_concrete` / :func:`static_value`: whether a value is known while tracing (a hand
  or box bound into the fitness is; one passed as a ``jit`` argument is not), so that shapes
  of work (pairs to check, faces to skip) can be decided in Python.
* :func:`store_once`: values computed once and stored instead of recomputed in every fusion.
* :func:`barrier`: an optimization barrier around per-finger operands.

The fitness is vmapped over a population on XLA:CPU, where a fusion re-runs every cheap
elementwise producer it contains; the last two hints keep shared producers stored.  Their
effect on the generation time is measured by ``benchmarks/throughput.py``
(``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["is_concrete", "static_value", "store_once", "barrier"]


def is_concrete(x) -> bool:
    """True unless ``x`` is a tracer (its value is then unknown while tracing)."""
    return not isinstance(x, jax.core.Tracer)


def static_value(x) -> np.ndarray | None:
    """``x`` as a NumPy array when its value is known at trace time, else ``None``."""
    if not is_concrete(x):
        return None
    try:
        return np.asarray(x)
    except (TypeError, jax.errors.TracerArrayConversionError,
            jax.errors.ConcretizationTypeError):
        return None


def store_once(values, ref):
    """``values`` (a sequence of arrays), each computed once and stored, as a tuple.

    Divides by a 1 that XLA cannot see (``1 + 0 * min(|ref|, 1)``, ``ref`` any scalar of the
    computation): XLA duplicates cheap elementwise producers (sin and cos included) into every
    consumer fusion, but not a division, so the values are computed once.  On a GPU each
    store is a kernel of its own.
    """
    one = 1.0 + 0.0 * jnp.minimum(jnp.abs(ref), 1.0)
    return tuple(v / one for v in values)


def barrier(x):
    """``jax.lax.optimization_barrier(x)``: the operands are stored once, as a ``lax.cond``
    branch would get them, instead of being recomputed inside every consumer fusion."""
    return jax.lax.optimization_barrier(x)
