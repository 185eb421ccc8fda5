"""A fitted sklearn random forest as flat, padded arrays, and a pure JAX function that evaluates it.

sklearn's `predict_proba` costs ~45 us per tree per call whatever the batch (docs/decisions.md 3), too slow to
call on every env step. After each fit the forest is exported once; the arrays are padded to a node
and depth capacity that only grows (nodes by doubling, depth by steps of 8), so the scripts' jitted
action selection, which takes them as an argument, recompiles only a handful of times in a run.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class ForestArrays(NamedTuple):
    """Trees flattened into one node table: node `t * capacity + i` is node i of tree t, in
    sklearn's depth-first order, so an internal node's left child is the next node.
    Leaves and padding have a NaN threshold (every comparison false) and `right` pointing to
    themselves, so a fixed number of steps walks every row to a leaf."""
    feature: jax.Array    # (T * C,) int32 split feature
    threshold: jax.Array  # (T * C,) float32: go left (to node + 1) iff x[feature] <= threshold
    right: jax.Array      # (T * C,) int32 absolute index of the right child (self at leaves)
    value: jax.Array      # (T * C, n_out) float32 leaf P(unsafe) per output column
    depth: jax.Array      # (depth_capacity,) zeros: its static length is the number of steps


def _pow2_at_least(n: int, minimum: int) -> int:
    c = minimum
    while c < n:
        c *= 2
    return c


def _threshold_f32(threshold: np.ndarray) -> np.ndarray:
    # sklearn compares float32 features with float64 thresholds. The largest float32 <= t gives the
    # same answer for every float32 input, so the jitted float32 comparison is exact.
    t32 = threshold.astype(np.float32)
    over = t32.astype(np.float64) > threshold
    t32[over] = np.nextafter(t32[over], np.float32(-np.inf))
    return t32


def export_forest(forest, label_columns: list[int], n_trees: int, node_capacity: int = 64,
                  depth_capacity: int = 8) -> ForestArrays:
    """Export `forest` (or None: everything safe) so that output column j is the forest's
    predict_proba column of label `label_columns[j]`, or 0 where that label was never seen.

    The capacities are lower bounds; they grow to fit the forest. Pass the previous arrays' sizes
    to keep shapes unchanged across refits."""
    n_out = len(label_columns)
    if forest is None:
        trees = []
    else:
        trees = [est.tree_ for est in forest.estimators_]
        assert len(trees) == n_trees, "n_trees must equal the forest's n_estimators"
        node_capacity = _pow2_at_least(max(t.node_count for t in trees), node_capacity)
        # Every traversal step costs the same for all rows and trees, so the depth grows in steps
        # of 8 rather than doubling: a few recompiles in a run, little wasted work.
        depth_capacity = max(depth_capacity, -(-max(t.max_depth for t in trees) // 8) * 8)
    total = n_trees * node_capacity
    base = np.arange(total, dtype=np.int32)
    feature = np.zeros(total, np.int32)
    threshold = np.full(total, np.nan, np.float32)
    right = base.copy()
    value = np.zeros((total, n_out), np.float32)
    if forest is not None:
        # Map label -> column of the forest's predict_proba (sklearn keeps only seen labels).
        col_of = {int(c): k for k, c in enumerate(forest.classes_)}
        for t, tree in enumerate(trees):
            off, n = t * node_capacity, tree.node_count
            internal = tree.children_left >= 0
            sl = slice(off, off + n)
            feature[sl] = np.where(internal, tree.feature, 0)
            # sklearn stores trees depth-first: the left child of internal node i is i + 1.
            assert (tree.children_left[internal] == np.flatnonzero(internal) + 1).all(), \
                "export_forest needs depth-first trees (no max_leaf_nodes)"
            threshold[sl] = np.where(internal, _threshold_f32(tree.threshold), np.nan)
            right[sl] = np.where(internal, tree.children_right + off, base[sl])
            v = tree.value[:, 0, :].astype(np.float64)
            v = v / np.maximum(v.sum(axis=1, keepdims=True), 1e-300)
            for j, label in enumerate(label_columns):
                if label in col_of:
                    value[sl, j] = v[:, col_of[label]]
    return ForestArrays(jnp.asarray(feature), jnp.asarray(threshold), jnp.asarray(right), jnp.asarray(value),
                        jnp.zeros(depth_capacity, jnp.int32))


def capacities(arrays: ForestArrays, n_trees: int) -> tuple[int, int]:
    return arrays.feature.shape[0] // n_trees, arrays.depth.shape[0]


# The walk, stage by stage. Most rows reach a leaf near depth 10 even in trees 24-40 deep (shields
# fitted on random-action data: 0.1-1.5% of the row x tree lanes are still inside a tree after 16
# steps, <0.2% after 20), so in deep forests the lanes still walking after 16 steps are gathered
# into an eighth-size array, and again every 8 steps. Gathering costs about as much as 5 steps
# over every lane, so it is done only where at least 16 steps remain after it, and only for
# batches of at least 2048 lanes (on an idle machine its extra kernels cost more than they save
# at the scripts' 16 rows x 50 trees). When more lanes are still walking than a stage keeps, the
# remaining steps walk them all: the answer is exact either way, only the cost changes.
_FIRST_STAGE = 16
_STAGE_STEPS = 8
_STAGE_KEEP = 8
_MIN_REMAINING = 16
_MIN_LANES = 8
_MIN_BATCH_LANES = 2048


def forest_predict(arrays: ForestArrays, x: jax.Array, n_trees: int, compact: bool = True) -> jax.Array:
    """Mean leaf value over the trees for each row of `x` (R, n_features) -> (R, n_out).
    Pure and jittable; `n_trees` and `compact` are static (`compact=False` walks every lane all the
    way: the same answer, for benchmarks). Not for use under vmap (its stages are lax.cond)."""
    x = jnp.asarray(x, jnp.float32)
    rows, n_features = x.shape
    capacity = arrays.feature.shape[0] // n_trees
    depth = arrays.depth.shape[0]
    x_flat = x.reshape(-1)
    # One lane per (row, tree): the node it is at, and where its row starts in x_flat.
    node = jnp.tile(jnp.arange(n_trees, dtype=jnp.int32) * capacity, rows)
    row_start = jnp.repeat(jnp.arange(rows, dtype=jnp.int32) * n_features, n_trees)
    gather_lanes = compact and rows * n_trees >= _MIN_BATCH_LANES

    def walk(node, row_start, steps):
        def descend(_, node):
            xf = x_flat[row_start + arrays.feature[node]]
            return jnp.where(xf <= arrays.threshold[node], node + 1, arrays.right[node])
        # Unrolled by 2: XLA then fuses two levels into one kernel (half the kernel launches).
        return jax.lax.fori_loop(0, steps, descend, node, unroll=2) if steps > 0 else node

    def staged(node, row_start, done, stop):
        keep = node.shape[0] // _STAGE_KEEP
        if not gather_lanes or depth - stop < _MIN_REMAINING or keep < _MIN_LANES:
            return walk(node, row_start, depth - done)
        node = walk(node, row_start, stop - done)
        walking = arrays.right[node] != node

        def compacted():
            # The lanes still walking, padded with a finished lane (it stays where it is).
            lanes = jnp.nonzero(walking, size=keep, fill_value=jnp.argmin(walking))[0]
            sub = staged(node[lanes], row_start[lanes], stop, stop + _STAGE_STEPS)
            return node.at[lanes].set(sub)

        return jax.lax.cond(walking.sum() <= keep, compacted,
                            lambda: walk(node, row_start, depth - stop))

    node = staged(node, row_start, 0, _FIRST_STAGE).reshape(rows, n_trees)
    return arrays.value[node].mean(axis=1)


def slot_sizes(n_rows: int) -> tuple[int, ...]:
    """The batch sizes `on_rows` compiles for `n_rows` rows: 2, 4, 8, ... below n_rows, then all of them."""
    sizes = [2]
    while sizes[-1] < n_rows:
        sizes.append(2 * sizes[-1])
    return tuple(sizes[:-1]) + (n_rows,)


def on_rows(mask: jax.Array, fn, default):
    """`fn` on just the rows where `mask` (E,) holds, its answers scattered into `default`, a pytree of
    (E, ...) arrays that the other rows keep. The rows are gathered into the smallest of `slot_sizes(E)`
    that holds them, so the work grows with the rows that need it; `fn(rows)` gets their indices (R,),
    padded with E (out of range: a gather there reads row E - 1, a scatter drops it), and returns (R, ...)
    arrays. Exact as long as `fn` treats each row on its own. No row: `default` itself, and `fn` does not run
    (lax.switch, the no-op branch first)."""
    E = mask.shape[0]
    sizes = slot_sizes(E)

    def gathered(size):
        def branch():
            rows = jnp.nonzero(mask, size=size, fill_value=E)[0]
            return jax.tree.map(lambda d, x: d.at[rows].set(x, mode="drop"), default, fn(rows))
        return branch

    n = mask.sum()
    which = jnp.where(n == 0, 0, 1 + jnp.searchsorted(jnp.asarray(sizes), n))
    return jax.lax.switch(which, [lambda: default] + [gathered(size) for size in sizes])
