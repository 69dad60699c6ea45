"""How the closed loop is laid out in compiled loops: equal chunks of episodes under vmap,
equal blocks of decisions in an early-exit loop, and a loop carry batched from the start.

Both split ``n`` items into equal parts and pad the last with copies of the final item, so
one body is compiled rather than a second one for a remainder.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def equal_parts(n: int, most: int, setting: str, zero: str) -> tuple[int, int]:
    """(parts, size) for ``n`` items in equal parts of at most ``most``; ``parts * size >= n``.

    The few padding items (fewer than ``parts``) are computed and dropped, so one body is
    compiled rather than a second one for a remainder. ``most`` = 0 is one part; a negative
    value is an error naming ``setting`` (``zero`` says what 0 means there).
    """
    if most < 0:
        raise ValueError(f"{setting} must be >= 0 ({zero}), got {most}")
    if most == 0 or n <= most:
        return 1, n
    parts = -(-n // most)
    return parts, -(-n // parts)


def tie_to(tree: Any, *anchors: Any) -> Any:
    """``tree`` with the same values, each array leaf made to depend on every anchor's data.

    Under vmap, ``lax.scan`` and ``lax.while_loop`` find which carry leaves are batched by a
    fixpoint: they batch the whole loop body, and batch it again while a leaf that entered
    unbatched (zeros, counters, fresh physics state) leaves it batched. Tied to what the
    vmap runs over (the episode's key, a stacked checkpoint's params), every leaf is batched
    on entry and the body is batched once: the closed loop's trace took 6.3 s of batching
    instead of 11.3 s (tiny model, 2-core box). ``jnp.where(flag, x, x)`` is ``x`` exactly.
    """
    firsts = [jnp.ravel(leaf)[0] for a in anchors for leaf in jax.tree_util.tree_leaves(a)[:1]]
    if not firsts:
        return tree
    flag = jnp.all(jnp.stack([f == 0 for f in firsts]))

    def tie(x):
        if not isinstance(x, jax.Array) or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return x
        return jnp.where(flag, x, x)

    return jax.tree_util.tree_map(tie, tree)


def pad_to(x: jax.Array, length: int) -> jax.Array:
    """``x`` grown along axis 0 to ``length`` items by repeating its last one."""
    pad = length - x.shape[0]
    return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x


def block_layout(decisions: int, block: int) -> tuple[int, int]:
    """(blocks, size) of the early-exit loop: ``blocks * size >= decisions``, equal blocks."""
    return equal_parts(decisions, block, "evaluate.decision_block", "0 = one scan")


def decision_loop(
    decide: Callable, carry0: Any, xs: Any, total: int, block: int, is_done: Callable
) -> tuple[Any, Any]:
    """``lax.scan(decide, carry0, xs)`` over ``total`` decisions, stopping early once done.

    The decisions run in equal blocks of at most ``block`` (evaluate.decision_block), a
    scan each, inside a ``lax.while_loop`` that ends when ``is_done(carry)`` or at the time
    limit; under vmap it ends when every episode of the batch is done. Decisions that never
    ran keep the last record that did, with ``active`` and ``newly`` false: the world is
    frozen after the goal, so poses and collision counts equal the full scan's, and the
    metrics (which read active decisions and the final counts) are the same.
    """
    blocks, size = block_layout(total, block)
    if blocks == 1:
        return jax.lax.scan(decide, carry0, xs)
    padded = blocks * size
    # The last block may reach past the time limit: those decisions leave the carry as it
    # is and their records are dropped.
    valid = jnp.arange(padded) < total
    xs = jax.tree_util.tree_map(lambda x: pad_to(x, padded), xs)

    def guarded(carry, vx):
        ok, x = vx
        new, out = decide(carry, x)
        return jax.tree_util.tree_map(lambda n, o: jnp.where(ok, n, o), new, carry), out

    first = jax.tree_util.tree_map(lambda x: x[0], xs)
    record = jax.eval_shape(lambda c, x: decide(c, x)[1], carry0, first)
    buf0 = jax.tree_util.tree_map(lambda r: jnp.zeros((padded,) + r.shape, r.dtype), record)

    def cond(loop):
        b, carry, _ = loop
        return (b < blocks) & ~is_done(carry)

    def body(loop):
        b, carry, buf = loop
        start = b * size
        part = jax.tree_util.tree_map(
            lambda x: jax.lax.dynamic_slice_in_dim(x, start, size), (valid, xs)
        )
        carry, out = jax.lax.scan(guarded, carry, part)
        buf = jax.tree_util.tree_map(
            lambda a, o: jax.lax.dynamic_update_slice_in_dim(a, o, start, axis=0), buf, out
        )
        return b + 1, carry, buf

    ran, carry, buf = jax.lax.while_loop(cond, body, (jnp.int32(0), carry0, buf0))
    last = jnp.minimum(ran * size, total) - 1
    ran_t = jnp.arange(padded) <= last

    def fill(name, a):
        if name in ("active", "newly"):
            return a & ran_t
        held = jax.lax.dynamic_index_in_dim(a, last, axis=0, keepdims=True)
        return jnp.where(ran_t.reshape((padded,) + (1,) * (a.ndim - 1)), a, held)

    return carry, {k: fill(k, v)[:total] for k, v in buf.items()}


def chunk_layout(n: int, chunk: int) -> tuple[int, int]:
    """(chunks, size) for ``n`` items in chunks of at most ``chunk``, as equal as possible.

    ``chunks * size >= n``; the few padding items (fewer than ``chunks``) are computed and
    dropped, so one vmapped body is compiled rather than a second one for a remainder.
    """
    return equal_parts(n, chunk, "evaluate.episode_chunk", "0 = all at once")


def chunked_vmap(fn: Callable, xs: Any, chunk: int) -> Any:
    """``jax.vmap(fn)(xs)`` computed ``chunk`` items at a time (a ``lax.map`` over chunks)."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    chunks, size = chunk_layout(n, chunk)
    if chunks == 1:
        return jax.vmap(fn)(xs)

    def split(x):
        return pad_to(x, chunks * size).reshape((chunks, size) + x.shape[1:])

    out = jax.lax.map(jax.vmap(fn), jax.tree_util.tree_map(split, xs))
    return jax.tree_util.tree_map(lambda y: y.reshape((chunks * size,) + y.shape[2:])[:n], out)
