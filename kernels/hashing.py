"""The hash function of every Warp hash table in ``kernels`` (voxelize, sparse maps, TSDF blocks).

Tables are open addressing with linear probing over a power-of-two capacity; slots are claimed
with ``atomic_cas`` on int64 keys and empty slots hold -1.
"""
import warp as wp  # only defines a function; kernels.runtime initialises Warp on first launch


@wp.func
def hash_slot(key: wp.int64, mask: wp.int64) -> wp.int64:
    """Slot of an int64 key in a table of ``mask + 1`` (a power of two) slots: murmur3's 64-bit
    finaliser, so that neighbouring voxel keys spread over the table."""
    h = wp.uint64(key)
    h = h ^ (h >> wp.uint64(33))
    h = h * wp.uint64(0xFF51AFD7ED558CCD)
    h = h ^ (h >> wp.uint64(33))
    h = h * wp.uint64(0xC4CEB9FE1A85EC53)
    h = h ^ (h >> wp.uint64(33))
    return wp.int64(h & wp.uint64(mask))
