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
# heap_pri[pos], heap_slot[pos]: priority and slot of the item at heap position pos;
# slot_pos[slot]: where a slot sits in the heap (-1: empty). The heap array is the rank
# table's approximate ordering: position k is read as rank k + 1.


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
def heap_set(heap_pri, heap_slot, slot_pos, size, slots, priorities):
    """Set slots[i] to priorities[i], adding slots not yet in the heap. Returns the new size."""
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
    return size


@njit(cache=True)
def heap_resort(heap_pri, heap_slot, slot_pos, size, scratch_key, scratch_slot):
    """Sort the heap array by descending priority (a sorted array is a valid heap).

    A stable LSD radix sort on the float32 bit pattern of the priority (for non-negative
    floats the bits order like the values): two 16-bit passes, linear in `size`, several
    times faster than a comparison sort at 10^6 items. Ties, and priorities equal after
    rounding to float32, keep their current heap order. `scratch_*` hold `size` items.
    """
    keys = scratch_key[:size]
    slots = scratch_slot[:size]
    pri32 = heap_pri[:size].astype(np.float32)
    bits = pri32.view(np.uint32)
    for i in range(size):
        keys[i] = np.uint32(0xFFFFFFFF) - bits[i]  # ascending key = descending priority
        slots[i] = heap_slot[i]
    tmp_keys = np.empty_like(keys)
    tmp_slots = np.empty_like(slots)
    counts = np.zeros(65537, dtype=np.int64)
    for shift in (0, 16):
        counts[:] = 0
        for i in range(size):
            counts[((keys[i] >> shift) & 0xFFFF) + 1] += 1
        for b in range(65536):
            counts[b + 1] += counts[b]
        for i in range(size):
            b = (keys[i] >> shift) & 0xFFFF
            j = counts[b]
            counts[b] = j + 1
            tmp_keys[j] = keys[i]
            tmp_slots[j] = slots[i]
        keys, tmp_keys = tmp_keys, keys
        slots, tmp_slots = tmp_slots, slots
    # Priorities are re-read per slot so the float64 values are kept exactly.
    old_pri = heap_pri[:size].copy()
    old_pos = np.empty(size, dtype=np.int64)
    for i in range(size):
        old_pos[i] = slot_pos[slots[i]]
    for i in range(size):
        heap_pri[i] = old_pri[old_pos[i]]
        heap_slot[i] = slots[i]
        slot_pos[slots[i]] = i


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

    A target rounding past the last filled leaf is clamped to slot size - 1.
    """
    for i in range(targets.shape[0]):
        u = targets[i]
        j = 1
        while j < leaf0:
            left = 2 * j
            if u < tree_sum[left]:
                j = left
            else:
                u -= tree_sum[left]
                j = left + 1
        out[i] = min(j - leaf0, size - 1)
