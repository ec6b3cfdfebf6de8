"""Compiled inner loops of the replay tables: a binary max-heap (rank table) and a
sum/max tree (proportional table).

These are loops over tens of items with O(log N) steps each, too slow as Python and not
expressible as whole-array numpy, so they are compiled with numba. `cache=True` keeps
the compiled code in __pycache__, so only the first import on a machine pays the JIT.
Every function mutates the arrays it is given and allocates nothing per item.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# ----------------------------------------------------------------------------- max-heap
# heap_pri[pos] (float32 >= 0), heap_slot[pos] (int32): priority and slot of the item at
# heap position pos; slot_pos[slot] (int32): where a slot sits in the heap (-1: empty).
# The heap array is the rank table's approximate ordering: position k is read as rank k+1.
#
# The full re-sort is a merge, not a sort: snap_pri/snap_slot hold the array as sorted
# last time, and every slot whose priority has changed since is flagged in `dirty` and
# listed in dirty_list. Clean items are still in sorted order relative to each other, so
# the new order is the snapshot without the dirty items merged with the dirty items
# sorted: one sequential pass plus a sort of the few changed items.


@njit(cache=True)
def _sift(heap_pri, heap_slot, slot_pos, pos, size):
    """Restore the heap property around `pos` after its priority changed."""
    pri = heap_pri[pos]
    slot = heap_slot[pos]
    moved_up = False
    # Up: ties climb, so an item set to the current maximum reaches the root (rank 1).
    while pos > 0:
        parent = (pos - 1) >> 1
        if heap_pri[parent] > pri:
            break
        heap_pri[pos] = heap_pri[parent]
        heap_slot[pos] = heap_slot[parent]
        slot_pos[heap_slot[pos]] = pos
        pos = parent
        moved_up = True
    if not moved_up:
        while True:
            child = 2 * pos + 1
            if child >= size:
                break
            if child + 1 < size and heap_pri[child + 1] > heap_pri[child]:
                child += 1
            if heap_pri[child] <= pri:
                break
            heap_pri[pos] = heap_pri[child]
            heap_slot[pos] = heap_slot[child]
            slot_pos[heap_slot[pos]] = pos
            pos = child
    heap_pri[pos] = pri
    heap_slot[pos] = slot
    slot_pos[slot] = pos


@njit(cache=True)
def heap_set(heap_pri, heap_slot, slot_pos, size, slots, priorities, dirty, dirty_list, n_dirty):
    """Set slots[i] to priorities[i], adding slots not yet in the heap, and flag them
    dirty. Returns (new size, new n_dirty)."""
    for i in range(slots.shape[0]):
        slot = slots[i]
        pos = slot_pos[slot]
        if pos < 0:
            pos = size
            size += 1
            heap_slot[pos] = slot
            slot_pos[slot] = pos
        heap_pri[pos] = priorities[i]
        _sift(heap_pri, heap_slot, slot_pos, pos, size)
        if not dirty[slot]:
            dirty[slot] = 1
            dirty_list[n_dirty] = slot
            n_dirty += 1
    return size, n_dirty


@njit(cache=True)
def _radix_sort_desc(pri, slots):
    """Stable sort of (pri, slots) by descending pri, in place.

    For non-negative float32 the bit patterns order like the values, so an LSD radix
    sort on them (two 16-bit passes) is exact and linear.
    """
    n = pri.shape[0]
    bits = pri.view(np.uint32)
    keys = np.empty(n, dtype=np.uint32)
    for i in range(n):
        keys[i] = np.uint32(0xFFFFFFFF) - bits[i]  # ascending key = descending priority
    src_keys, src_slots = keys, slots.copy()
    dst_keys, dst_slots = np.empty_like(keys), np.empty_like(slots)
    counts = np.zeros(65537, dtype=np.int64)
    for shift in (0, 16):
        counts[:] = 0
        for i in range(n):
            counts[((src_keys[i] >> shift) & 0xFFFF) + 1] += 1
        for b in range(65536):
            counts[b + 1] += counts[b]
        for i in range(n):
            b = (src_keys[i] >> shift) & 0xFFFF
            j = counts[b]
            counts[b] = j + 1
            dst_keys[j] = src_keys[i]
            dst_slots[j] = src_slots[i]
        src_keys, dst_keys = dst_keys, src_keys
        src_slots, dst_slots = dst_slots, src_slots
    for i in range(n):
        bits[i] = np.uint32(0xFFFFFFFF) - src_keys[i]
        slots[i] = src_slots[i]


@njit(cache=True)
def heap_resort(
    heap_pri, heap_slot, slot_pos, size, snap_pri, snap_slot, snap_size, dirty, dirty_list, n_dirty
):
    """Sort the heap array exactly by descending priority (a sorted array is a valid
    heap) and make it the new snapshot; clears the dirty set. Returns the snapshot size.

    Ties: a changed item goes before an unchanged one of equal priority; unchanged items
    keep their previous order; changed ones keep the order in which they first changed.
    """
    d_slot = dirty_list[:n_dirty].copy()
    d_pri = np.empty(n_dirty, dtype=heap_pri.dtype)
    for k in range(n_dirty):
        d_pri[k] = heap_pri[slot_pos[d_slot[k]]]
    _radix_sort_desc(d_pri, d_slot)
    i = 0  # into the snapshot
    j = 0  # into the sorted dirty items
    for out in range(size):
        while i < snap_size and dirty[snap_slot[i]]:
            i += 1
        if j < n_dirty and (i >= snap_size or d_pri[j] >= snap_pri[i]):
            pri, slot = d_pri[j], d_slot[j]
            j += 1
        else:
            pri, slot = snap_pri[i], snap_slot[i]
            i += 1
        heap_pri[out] = pri
        heap_slot[out] = slot
        slot_pos[slot] = out
    snap_pri[:size] = heap_pri[:size]
    snap_slot[:size] = heap_slot[:size]
    for k in range(n_dirty):
        dirty[d_slot[k]] = 0
    return size


# ----------------------------------------------------------------------------- sum/max tree
# Leaves at [leaf0, leaf0 + capacity); node j has children 2j and 2j+1; node 1 is the root.
# Internal nodes are recomputed from their children (never updated by deltas), so rounding
# errors do not accumulate over millions of updates.


@njit(cache=True)
def tree_set(tree_sum, tree_max, leaf0, slots, sum_values, max_values):
    """Set leaf slots[i] to sum_values[i] (sum tree) and max_values[i] (max tree)."""
    for i in range(slots.shape[0]):
        j = leaf0 + slots[i]
        tree_sum[j] = sum_values[i]
        tree_max[j] = max_values[i]
        j >>= 1
        while j >= 1:
            left = 2 * j
            tree_sum[j] = tree_sum[left] + tree_sum[left + 1]
            tree_max[j] = max(tree_max[left], tree_max[left + 1])
            j >>= 1


@njit(cache=True)
def tree_find(tree_sum, leaf0, targets, size, out):
    """For each prefix-sum target, the leaf (slot) whose cumulative range holds it.

    All targets descend in lockstep, one tree level at a time, so their cache misses
    overlap. A target rounding past the last filled leaf is clamped to slot size - 1.
    """
    batch = targets.shape[0]
    u = targets.copy()
    node = np.ones(batch, dtype=np.int64)
    width = leaf0
    while width > 1:
        for i in range(batch):
            left = 2 * node[i]
            if u[i] < tree_sum[left]:
                node[i] = left
            else:
                u[i] -= tree_sum[left]
                node[i] = left + 1
        width >>= 1
    for i in range(batch):
        out[i] = min(node[i] - leaf0, size - 1)


# ----------------------------------------------------------------------------- sampling


@njit(cache=True)
def _rank_of(cum_mass, size, u):
    """Binary search: the rank r in [1, size] with cum_mass[r-1] <= u < cum_mass[r]."""
    lo, hi = 1, size
    while lo < hi:
        mid = (lo + hi) >> 1
        if cum_mass[mid] > u:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True)
def rank_draw(cum_mass, size, alpha, u01, heap_slot, slots_out, probs_out):
    """Stratified draw of heap positions from P(rank) = rank^-α / cum_mass[size].

    cum_mass[k] = Σ_{r<=k} r^-α. Draw i takes the point (i + u01[i]) / B of the mass and
    inverts the CDF, so every draw has marginal probability P(rank). The inversion starts
    from the Euler-Maclaurin estimate Σ_{r<=k} r^-α ≈ c + k^(1-α)/(1-α), which lands
    within a rank or two of the answer, and walks to the exact rank; a binary search
    takes over where the estimate is poor (α near 1, or the walk runs long). One cache
    miss per draw instead of one per search level: this matters at 10^6 items.
    """
    batch = u01.shape[0]
    total = cum_mass[size]
    power = 1.0 - alpha
    use_estimate = abs(power) > 1e-3
    offset = total - size**power / power if use_estimate else 0.0
    for i in range(batch):
        u = (i + u01[i]) * (total / batch)
        rank = size
        found = False
        if use_estimate:
            x = (u - offset) * power
            estimate = x ** (1.0 / power) if x > 0.0 else 0.0
            if estimate < size:  # also False for nan
                rank = max(1, int(estimate) + 1)
            steps = 0
            while rank > 1 and cum_mass[rank - 1] > u and steps < 8:
                rank -= 1
                steps += 1
            while rank < size and cum_mass[rank] <= u and steps < 8:
                rank += 1
                steps += 1
            found = cum_mass[rank - 1] <= u and (rank == size or u < cum_mass[rank])
        if not found:
            rank = _rank_of(cum_mass, size, u)
        slots_out[i] = heap_slot[rank - 1]
        probs_out[i] = (cum_mass[rank] - cum_mass[rank - 1]) / total


@njit(cache=True)
def importance_weights(probs, size, beta, out):
    """out = (size·P)^-β divided by its largest element (float32)."""
    largest = 0.0
    for i in range(probs.shape[0]):
        w = (size * probs[i]) ** -beta
        largest = max(largest, w)
        out[i] = w
    for i in range(probs.shape[0]):
        out[i] = out[i] / largest


# ----------------------------------------------------------------------------- updates


@njit(cache=True)
def check_update(indices, keys, slot_keys, priorities, limit, live_out):
    """One pass over a priority update: -1 if an index is outside the table, -2 if a
    priority is NaN, negative or above `limit` (inf included); else the number of live
    entries (slot key still equal to the given key), flagged in live_out."""
    capacity = slot_keys.shape[0]
    applied = 0
    for i in range(indices.shape[0]):
        if indices[i] < 0 or indices[i] >= capacity:
            return -1
        if not (priorities[i] >= 0.0 and priorities[i] <= limit):
            return -2
        live = slot_keys[indices[i]] == keys[i]
        live_out[i] = live
        applied += live
    return applied
