"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

Offsets follow MinkowskiEngine: per axis ``-(k-1)/2 .. (k-1)/2`` for an odd kernel size and
``0 .. k-1`` for an even one, times the offset scale (the input tensor stride for a conv, the output
tensor stride for a transposed conv); offset ``j`` enumerates the kernel with x fastest
(``j = ix + k*iy + k*k*iz``). A conv computes ``out[o] += in[i] @ W[j]`` for every pair
``(i, o)`` of offset ``j``: for a conv ``coord_in = coord_out + offset_j`` (cross-correlation), for a
transposed conv ``coord_out = coord_in + offset_j``.
"""
from __future__ import annotations

import functools
import weakref

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import launch
from .hashing import COORD_MAX, COORD_MIN, HashTable, check_coordinate_range, pack, unpack
from .tile_conv import TILE_ROWS, TileTable

wp.set_module_options({"enable_backward": False})  # integer kernels: no adjoints to compile

# Map builders per device type. Warp's CPU look-ups run on one thread, so on CPU a submanifold map
# of an odd kernel looks up only the offsets before the centre (:func:`submanifold_map`) and a
# strided map onto a set's own downsampling is built from the input side
# (:func:`strided_map_from_inputs`); CUDA looks up every (offset, centre) pair in one launch.
HALF_LOOKUP = {"cpu": True, "cuda": False}
STRIDED_FROM_INPUTS = {"cpu": True, "cuda": False}

# torch's nonzero_static, which takes the count instead of reading it back, runs on CUDA from 2.6
_NONZERO_STATIC_ON_CUDA = tuple(int(v) for v in torch.__version__.split(".")[:2]) >= (2, 6)

# what the convs derive from a map on first use (:meth:`KernelMap.derive`): its pair counts, pair
# lists, inverted table (``partners``: the output table of a transposed map, the input table of
# a conv's), row orders and the tile layout's tables
DERIVED_LAYOUTS = ("counts", "pairs", "partners", "out_order", "in_order", "nbr", "tile", "tile_fill")


class KernelMap:
    """The voxel pairs of one sparse conv, from a table of partners.

    ``padded`` (int32 [M, K], or None for the 1x1 identity map): for each centre ``m`` and kernel
    offset ``k`` the partner voxel, or :attr:`n_partner` (the index of a padding row appended to
    the partner side) where there is none. The centres are the output voxels when
    ``centre_is_out`` (convs, pooling: ``coord_in = coord_out + offset``), else the input voxels
    (transposed convs: ``coord_out = coord_in + offset``). ``identity``: the offset whose pairs are
    ``(i, i)`` for every voxel (input set = output set), run as a plain GEMM, or None.
    Layouts derived on first use and kept: :attr:`counts`, :attr:`pairs`, :attr:`out_table`,
    :attr:`in_table`, :attr:`nbr`, :attr:`tile`, :attr:`out_order` and :attr:`in_order`; each
    first derivation is reported to ``on_derive`` (a callable taking the layout's name, see
    :meth:`derive`; a coordinate manager's plan records them), if set. ``group``: the maps (this
    one among them) whose :attr:`counts` are read back from the device together, or None for this
    one alone (a coordinate manager groups its maps; a ``weakref.WeakSet``, so that a map and its
    group make no reference cycle, which would keep the map's tables on the device until Python's
    cycle collector ran).
    """

    def __init__(self, padded: torch.Tensor | None, centre_is_out: bool, identity: int | None,
                 n_in: int, n_out: int, device):
        self.padded = padded
        self.centre_is_out = centre_is_out
        self.identity = identity
        self.n_in, self.n_out = n_in, n_out
        self.volume = 1 if padded is None else padded.shape[1]
        self.device = torch.device(device)
        self._pairs = None
        self._nbr = None
        self._partner_table = None
        self._tile = None
        self._tile_fill = None
        self._out_order = None
        self._in_order = None
        self._counts = None
        self.group: weakref.WeakSet | None = None
        self.on_derive = None

    def _deriving(self, layout: str) -> None:
        if self.on_derive is not None:
            self.on_derive(layout)

    def derive(self, layout: str) -> None:
        """Derive ``layout`` (one of :data:`DERIVED_LAYOUTS`) now if it is not yet: where a
        plan replays what the convs of an earlier forward and backward derived from its maps
        (``CoordinateManager.build_plan``), before the first conv runs."""
        if layout not in DERIVED_LAYOUTS:
            raise ValueError(f"unknown derived layout {layout!r}; expected one of {DERIVED_LAYOUTS}")
        if layout == "partners":
            self._partners_table()
        else:
            getattr(self, layout)

    @property
    def n_centres(self) -> int:
        return self.n_out if self.centre_is_out else self.n_in

    @property
    def n_partner(self) -> int:
        """Voxels on the partner side (inputs for a conv, outputs for a transposed conv): the
        index :attr:`padded` holds for a miss."""
        return self.n_in if self.centre_is_out else self.n_out

    @property
    def mirrored(self) -> bool:
        """Whether offset ``K-1-k`` is offset k negated with the identity in the middle (a
        submanifold map of an odd kernel): then the map is its own transpose, k <-> K-1-k."""
        return (self.padded is not None and self.centre_is_out and self.n_in == self.n_out
                and self.volume % 2 == 1 and self.identity == self.volume // 2)

    @property
    def counts(self) -> tuple:
        """Pairs per kernel offset (python ints, length K; the identity offset's included). The
        first call reads back those of every map of :attr:`group` that lacks them, in one copy:
        one wait for the device for all of a network's maps where they are built before its
        first conv."""
        if self._counts is None:
            self._deriving("counts")
            read_counts(list(self.group) if self.group is not None else [self])
        return self._counts

    @property
    def n_pairs(self) -> int:
        """Number of (input, output, offset) pairs, the identity offset's included."""
        return sum(self.counts)

    @property
    def pairs(self) -> tuple[torch.Tensor, torch.Tensor, tuple]:
        """``(in_idx, out_idx, counts)``: int64 [P] pairs grouped by offset (offset 0's, then 1's,
        ...; the identity offset's left out) and the pairs per offset (python ints, length K)."""
        if self._pairs is None:
            self._deriving("pairs")
            if self.padded is None:
                empty = torch.empty(0, dtype=torch.int64, device=self.device)
                self._pairs = (empty, empty, (0,))
            else:
                valid = self.padded.t() < self.n_partner  # [K, M]
                counts = list(self.counts)
                if self.identity is not None:
                    valid[self.identity] = False
                    counts[self.identity] = 0
                k, m = _nonzero(valid, sum(counts))  # sorted by offset, then centre
                m = m.contiguous()  # (a column of nonzero's [P, 2]: each use would copy it)
                partner = self.padded[m, k].long()
                counts = tuple(counts)
                self._pairs = (partner, m, counts) if self.centre_is_out else (m, partner, counts)
        return self._pairs

    @property
    def nbr(self) -> torch.Tensor:
        """int32 [K, M]: :attr:`padded` transposed, misses as -1 (the tile layout's table)."""
        if self._nbr is None:
            self._deriving("nbr")
            self._nbr = torch.where(self.padded < self.n_partner, self.padded, -1).t().contiguous()
        return self._nbr

    @property
    def out_table(self) -> torch.Tensor:
        """int32 [n_out, K]: for each output ``o`` and offset k the input ``i`` with ``(i, o)`` a
        pair of offset k, or ``n_in`` where there is none (a translation gives each output at
        most one partner per offset). For a conv it is :attr:`padded`; for a transposed conv
        (centres = inputs) its inversion, built on first use."""
        return self.padded if self.centre_is_out else self._partners_table()

    @property
    def in_table(self) -> torch.Tensor:
        """int32 [n_in, K]: for each input ``i`` and offset k the output ``o`` with ``(i, o)`` a
        pair of offset k, or ``n_out`` where there is none: :attr:`out_table` seen from the
        inputs (for a transposed conv :attr:`padded`, for a conv its inversion, built on first
        use)."""
        return self._partners_table() if self.centre_is_out else self.padded

    def _partners_table(self) -> torch.Tensor:
        """int32 [n_partner, K]: :attr:`padded` inverted, for each partner and offset k the centre
        it pairs with, or ``n_centres`` where none does."""
        if self._partner_table is None:
            self._deriving("partners")
            table = torch.full((self.n_partner, self.volume), self.n_centres, dtype=torch.int32,
                               device=self.device)
            launch(_invert_table, tuple(self.padded.shape), [self.padded, self.n_partner, table],
                   self.device)
            self._partner_table = table
        return self._partner_table

    @property
    def out_order(self) -> torch.Tensor:
        """int32 [n_out]: the outputs sorted by which offsets have a partner (:attr:`out_table`),
        so that runs of outputs share their offsets: the mma kernels (:mod:`kernels.sparse.mma_conv`)
        skip the offsets none of a block of them has."""
        if self._out_order is None:
            self._deriving("out_order")
            self._out_order = _sorted_by_offsets(self.out_table, self.n_in)
        return self._out_order

    @property
    def in_order(self) -> torch.Tensor:
        """int32 [n_in]: the inputs sorted by which offsets have a partner (:attr:`in_table`), as
        :attr:`out_order` sorts the outputs."""
        if self._in_order is None:
            self._deriving("in_order")
            self._in_order = _sorted_by_offsets(self.in_table, self.n_out)
        return self._in_order

    @property
    def tile(self) -> TileTable:
        """The tile kernels' table (:mod:`kernels.sparse.tile_conv`): the centres sorted by which
        offsets have a partner, so most blocks of ``TILE_ROWS`` share a few offsets and skip the
        rest, padded with -1 to whole blocks."""
        if self._tile is None:
            self._deriving("tile")
            order = _sorted_by_offsets(self.padded, self.n_partner)
            pad = -self.nbr.shape[1] % TILE_ROWS
            nbr = self.nbr.index_select(1, order)
            nbr = torch.cat([nbr, nbr.new_full((self.volume, pad), -1)], 1)
            active = (nbr.view(self.volume, -1, TILE_ROWS) >= 0).any(2).int()
            self._tile = TileTable(torch.cat([order, order.new_full((pad,), -1)]), nbr, active)
        return self._tile

    @property
    def tile_fill(self) -> float:
        """The fraction of the rows the tile kernels multiply (``TILE_ROWS`` per active (offset,
        block)) that are pairs, the identity offset's included; waits for the device once."""
        if self._tile_fill is None:
            self._deriving("tile_fill")
            slots = int(self.tile.active.sum()) * TILE_ROWS
            self._tile_fill = self.n_pairs / slots if slots else 0.0
        return self._tile_fill

    def all_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every pair including the identity offset's: (in_idx, out_idx) int64."""
        in_idx, out_idx, _ = self.pairs
        if self.identity is None:
            return in_idx, out_idx
        eye = torch.arange(self.n_in, device=self.device)
        return torch.cat([in_idx, eye]), torch.cat([out_idx, eye])


@wp.kernel
def _invert_table(padded: wp.array2d(dtype=wp.int32), n_partner: wp.int32,
                  out: wp.array2d(dtype=wp.int32)):
    """``out[padded[m, k], k] = m`` wherever ``padded[m, k] < n_partner`` (a translation gives
    each partner at most one centre per offset: no two threads write one entry)."""
    m, k = wp.tid()
    p = padded[m, k]
    if p < n_partner:
        out[p, k] = m


# offsets a row order's key holds: a bit each in an int32 key (a sort of 32-bit keys takes half the
# radix passes of 64-bit ones: 0.9 ms of a batch-16 training step's 55 ms of device time on an
# H200); kernels of more offsets sort by their first 31
ORDER_KEY_OFFSETS = 31


@wp.kernel
def _offset_keys(table: wp.array2d(dtype=wp.int32), miss: wp.int32, keys: wp.array(dtype=wp.int32)):
    """``keys[m]``: bit k set where row m has a partner at offset k (``table[m, k] < miss``), for
    the first :data:`ORDER_KEY_OFFSETS` offsets."""
    m = wp.tid()
    key = wp.int32(0)
    for k in range(wp.min(table.shape[1], ORDER_KEY_OFFSETS)):
        if table[m, k] < miss:
            key = key | (wp.int32(1) << wp.int32(k))
    keys[m] = key


def _sorted_by_offsets(table: torch.Tensor, miss: int) -> torch.Tensor:
    """int32 [M]: the rows of ``table`` (int32 [M, K], ``miss`` where a row has no partner) in the
    order of their offsets with a partner, read as a binary number (the first
    :data:`ORDER_KEY_OFFSETS` offsets sort; stable: rows keep their order within a set of
    offsets)."""
    keys = torch.empty(table.shape[0], dtype=torch.int32, device=table.device)
    launch(_offset_keys, table.shape[0], [table, int(miss), keys], table.device)
    return torch.argsort(keys, stable=True).int()


def read_counts(maps: list[KernelMap]) -> None:
    """Set :attr:`KernelMap.counts` of each of ``maps`` (on one device) that lacks them: the
    pairs per offset of all of them in one device-to-host copy."""
    todo = [m for m in maps if m._counts is None]
    for m in todo:
        if m.padded is None:
            m._counts = (m.n_in,)
    tables = [m for m in todo if m.padded is not None]
    if not tables:
        return
    # summed as float64 (exact to 2^53): on CPU twice as fast as the default int64 sum of bools
    # (a [98k, 27] table: 6.9 against 13.7 ms on the 2-core box); on CUDA one reduction either way
    flat = torch.cat([(m.padded < m.n_partner).sum(0, dtype=torch.float64) for m in tables]).tolist()
    start = 0
    for m in tables:
        m._counts = tuple(int(c) for c in flat[start:start + m.volume])
        start += m.volume


def _nonzero(mask: torch.Tensor, count: int) -> tuple[torch.Tensor, ...]:
    """``mask.nonzero(as_tuple=True)`` of a mask with ``count`` True entries (known on the host):
    on CUDA without a wait for the device where torch has nonzero_static (on CPU, where there is
    no wait to save, nonzero_static took twice nonzero's time: a CPU predict's 16, 12.1 vs 5.2 ms)."""
    if count == 0:
        return tuple(mask.new_empty(0, dtype=torch.int64) for _ in range(mask.dim()))
    if mask.is_cuda and _NONZERO_STATIC_ON_CUDA:
        return torch.nonzero_static(mask, size=count).unbind(1)
    return mask.nonzero(as_tuple=True)


def kernel_offsets(kernel_size: int, dim: int, scale: int, device) -> torch.Tensor:
    """int32 [k^dim, dim] offsets (x fastest), in finest-voxel units (times ``scale``).

    One shared tensor per (kernel_size, dim, scale, device): read it, do not modify it. Made on
    the host and copied once, since each copy to a GPU waits for the device."""
    return _kernel_offsets(int(kernel_size), int(dim), int(scale), torch.device(device))


@functools.lru_cache(maxsize=256)
def _kernel_offsets(kernel_size: int, dim: int, scale: int, device: torch.device) -> torch.Tensor:
    if kernel_size % 2:
        r = torch.arange(-(kernel_size // 2), kernel_size // 2 + 1, dtype=torch.int32)
    else:
        r = torch.arange(0, kernel_size, dtype=torch.int32)
    grids = torch.meshgrid(*([r] * dim), indexing="ij")  # grids[0] varies slowest
    offsets = torch.stack([g.reshape(-1) for g in reversed(grids)], dim=1)
    return (offsets * scale).to(device)


def _zero_offset(kernel_size: int, dim: int) -> int:
    """Index of the zero offset in :func:`kernel_offsets` order."""
    c = kernel_size // 2 if kernel_size % 2 else 0
    return sum(c * kernel_size ** a for a in range(dim))


def identity_map(n: int, device) -> KernelMap:
    """Kernel size 1, stride 1: every voxel to itself."""
    return KernelMap(None, True, 0, n, n, device)


def submanifold_map(coords: torch.Tensor, table: HashTable, kernel_size: int,
                    scale: int) -> KernelMap:
    """Stride-1 conv on one coordinate set (output coords = input coords).

    With :data:`HALF_LOOKUP` (CPU), odd kernels: only the offsets before the centre are looked
    up. Offset ``K-1-j`` is offset ``j`` negated, so its row is the inverse of row j (``m`` is
    ``j``'s partner of ``p`` iff ``p`` is ``K-1-j``'s partner of ``m``) and the centre row is the
    identity: half the hash look-ups. Else every offset is looked up in one launch."""
    dim = coords.shape[1] - 1
    n = coords.shape[0]
    if kernel_size == 1:
        return identity_map(n, coords.device)
    offsets = kernel_offsets(kernel_size, dim, scale, coords.device)
    centre = _zero_offset(kernel_size, dim)
    if not HALF_LOOKUP.get(coords.device.type, False) or kernel_size % 2 == 0:
        return KernelMap(table.lookup(coords, offsets, miss=n), True, centre, n, n, coords.device)
    volume = offsets.shape[0]
    padded = torch.empty(n, volume, dtype=torch.int32, device=coords.device)
    padded[:, :centre] = table.lookup(coords, offsets[:centre], miss=n)
    padded[:, centre] = torch.arange(n, dtype=torch.int32, device=coords.device)
    padded[:, centre + 1:] = n
    m, j = (padded[:, :centre] < n).nonzero(as_tuple=True)
    padded[padded[m, j].long(), volume - 1 - j] = m.to(torch.int32)
    return KernelMap(padded, True, centre, n, n, coords.device)


def strided_map(in_table: HashTable, n_in: int, out_coords: torch.Tensor, kernel_size: int,
                scale: int) -> KernelMap:
    """Conv onto ``out_coords`` reading ``in[out + offset * scale]`` (strided conv, max pool)."""
    dim = out_coords.shape[1] - 1
    padded = in_table.lookup(out_coords, kernel_offsets(kernel_size, dim, scale, out_coords.device),
                             miss=n_in)
    return KernelMap(padded, True, None, n_in, out_coords.shape[0], out_coords.device)


def strided_map_from_inputs(in_coords: torch.Tensor, parent: torch.Tensor,
                            out_coords: torch.Tensor, out_table, kernel_size: int,
                            scale: int, step: int) -> KernelMap:
    """The map of :func:`strided_map` onto the downsampled set ``out_coords`` =
    ``floor(in / step) * step`` (``parent`` int64 [N_in]: each input's row there), built from
    the input side: input c pairs with ``o = c - offset * scale`` only if o is a multiple of
    ``step``, i.e. ``o = parent(c) + delta * step`` with ``delta = (r - offset) / (step / scale)``
    per axis (``r = (c - parent(c)) / scale``). ``delta = 0`` is the parent itself; only the
    other candidates are looked up in ``out_table()`` (a callable returning the output set's
    :class:`HashTable`, called only if some candidate needs it): about ``(k * scale / step)^D``
    look-ups per input instead of ``k^D`` per output (the 3x3x3 stride-2 stem: 0.24M, not 2.4M).
    """
    dim = in_coords.shape[1] - 1
    device = in_coords.device
    stride = step // scale
    parent_coords = out_coords.index_select(0, parent)
    # the offsets that fit an input depend only on its residue r (offset_j mod stride = r on
    # every axis): bucket the inputs by residue (code = sum r_a * stride^a), then each bucket's
    # other candidates are looked up together, its delta-0 offset (the parent) written directly
    residue = torch.div(in_coords[:, 1:] - parent_coords[:, 1:], scale, rounding_mode="floor")
    weights = torch.tensor([stride ** a for a in range(dim)], dtype=torch.int32, device=device)
    code = (residue * weights).sum(dim=1)
    by_code = torch.argsort(code, stable=True)
    ends = torch.cumsum(torch.bincount(code, minlength=stride ** dim), 0).tolist()
    n_in = in_coords.shape[0]
    padded = torch.full((out_coords.shape[0], kernel_size ** dim), n_in, dtype=torch.int32,
                        device=device)
    for c, (parent_offset, columns, deltas) in enumerate(_offsets_by_residue(kernel_size, dim, stride)):
        rows = by_code[(ends[c - 1] if c else 0):ends[c]]
        if rows.numel() == 0:
            continue
        if parent_offset is not None:
            padded[parent.index_select(0, rows), parent_offset] = rows.to(torch.int32)
        if columns.numel():
            out = out_table().lookup(parent_coords.index_select(0, rows),
                                     deltas.to(device) * step)  # [n_c, len(columns)], -1: absent
            found_row, found_k = (out >= 0).nonzero(as_tuple=True)
            padded[out[found_row, found_k].long(), columns.to(device)[found_k]] = (
                rows[found_row].to(torch.int32))
    return KernelMap(padded, True, None, n_in, out_coords.shape[0], device)


@functools.lru_cache(maxsize=64)
def _offsets_by_residue(kernel_size: int, dim: int, stride: int) -> tuple:
    """Per residue code (``sum r_a * stride^a``, r in [0, stride)^dim) the offsets of
    :func:`kernel_offsets` order that an input of that residue pairs with: (the index of the one
    whose output is the input's parent, or None; the indices of the others, int64 [n]; their
    output's step from the parent, int32 [n, dim] in units of the output stride), on the CPU."""
    offsets = _kernel_offsets(kernel_size, dim, 1, torch.device("cpu")).tolist()
    table = []
    for c in range(stride ** dim):
        r = [(c // stride ** a) % stride for a in range(dim)]
        parent_offset, others, deltas = None, [], []
        for j, off in enumerate(offsets):
            if any((o - v) % stride for o, v in zip(off, r)):
                continue
            delta = [(v - o) // stride for v, o in zip(r, off)]
            if any(delta):
                others.append(j)
                deltas.append(delta)
            else:
                parent_offset = j
        table.append((parent_offset, torch.tensor(others, dtype=torch.int64),
                      torch.tensor(deltas, dtype=torch.int32).reshape(len(others), dim)))
    return tuple(table)


def transposed_map(in_coords: torch.Tensor, out_table: HashTable, n_out: int, kernel_size: int,
                   scale: int, same_set: bool) -> KernelMap:
    """Transposed conv onto a known set: ``out[in + offset * scale] += in @ W``."""
    dim = in_coords.shape[1] - 1
    padded = out_table.lookup(in_coords, kernel_offsets(kernel_size, dim, scale, in_coords.device),
                              miss=n_out)
    identity = _zero_offset(kernel_size, dim) if same_set else None
    return KernelMap(padded, False, identity, in_coords.shape[0], n_out, in_coords.device)


def downsample_coords(coords: torch.Tensor, step: int,
                      with_parent: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Unique ``floor(c / step) * step`` of the spatial columns, sorted by (batch, x, y, z), and
    (``with_parent``) each input row's row among them (int64 [N]), else None."""
    keys = torch.unique(pack(coords, step), return_inverse=with_parent)
    keys, parent = keys if with_parent else (keys, None)
    # flooring by a non-power of two can leave the key range (packed as -2, the smallest key)
    if step & (step - 1) and keys.numel() and int(keys[0]) < 0:
        raise ValueError(f"coords floored to multiples of {step} leave the spatial range "
                         f"[{COORD_MIN}, {COORD_MAX}]")
    return unpack(keys, coords.shape[1]), parent


def generative_map(in_coords: torch.Tensor, kernel_size: int, scale: int,
                   bounds: tuple[int, int] | None = None
                   ) -> tuple[torch.Tensor, KernelMap, tuple[int, int]]:
    """Generative transposed conv: every ``in + offset * scale`` becomes an output voxel.

    ``bounds``: (lo, hi) with the input's spatial coordinates in [lo, hi] if known on the host;
    then the range check reads nothing from the device unless the outputs may leave the key range.
    Returns the output coords (int32, sorted by (batch, x, y, z)), the map and the outputs' bounds.
    """
    n, ncols = in_coords.shape
    offsets = kernel_offsets(kernel_size, ncols - 1, scale, in_coords.device)
    margin = (kernel_size - 1) * scale
    if bounds is None or bounds[0] - margin < COORD_MIN or bounds[1] + margin > COORD_MAX:
        bounds = check_coordinate_range(in_coords, margin=margin)
    k = offsets.shape[0]
    cand = in_coords.unsqueeze(0).repeat(k, 1, 1)  # [K, N, 1+D], offset-major
    cand[:, :, 1:] += offsets.unsqueeze(1)
    keys, inverse = torch.unique(pack(cand.reshape(-1, ncols)), return_inverse=True)
    out_coords = unpack(keys, ncols)
    padded = inverse.view(k, n).to(torch.int32).t().contiguous()
    return (out_coords, KernelMap(padded, False, None, n, out_coords.shape[0], in_coords.device),
            (bounds[0] - margin, bounds[1] + margin))


def union_index(a_table: HashTable, n_a: int, b_coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Union of coordinate sets A and B (A's rows first, then B's new rows in B's order).

    Returns ``(new_rows int64 [B_new] (indices into B), b_to_out int64 [B])``.
    """
    zero = torch.zeros(1, b_coords.shape[1] - 1, dtype=torch.int32, device=b_coords.device)
    hit = a_table.lookup(b_coords, zero)[:, 0].long()
    missing = hit < 0
    new_rows = missing.nonzero(as_tuple=True)[0]
    b_to_out = torch.where(missing, n_a + torch.cumsum(missing, 0) - 1, hit)
    return new_rows, b_to_out
