"""SparseTensor and its coordinate manager (MinkowskiEngine semantics).

Coordinates are int32 rows ``(batch, x, y, z)`` (or ``(batch, x, y)`` for a 2D/BEV tensor) in
units of the finest voxel; the tensor stride says what one step means at a level (coordinates are
multiples of it). Every tensor derived from one input shares one :class:`CoordinateManager`, which
holds each distinct coordinate set once (keyed by an int) with its hash table, and caches every
kernel map, downsampled set, union and BEV projection built on those sets: all convs of a level
reuse one map, and a second forward over the same tensors builds nothing. A network's structures
depend on coordinates only, so a manager can build them all before the first conv runs from the
list another manager of the same network recorded (:meth:`CoordinateManager.build_plan`): on
CUDA the host then waits for the device (data-dependent sizes) only while maps are built, and the
convs queue back to back.
"""
from __future__ import annotations

import functools
import numbers
import weakref

import torch

from ..runtime import check_same_device, check_tensor
from . import kmap as _kmap
from . import rows
from .hashing import BATCH_MAX, HashTable, coordinate_bounds, pack, unpack

# per device type, whether a union-add of one float dtype runs on the Warp kernel of
# :func:`kernels.sparse.rows.add_rows` (a copy and one kernel forward, a row gather backward)
# rather than a concatenation with zeros and an ``index_add_`` (atomic adds; on an H200 the neck's
# largest in a batch-16 fp16 step, 541,548 x 128, took 0.59 ms forward and 0.33 backward). Off
# on CPU (Warp runs one thread there).
WARP_UNION_ADD = {"cuda": True, "cpu": False}


class _CoordSet:
    """One coordinate set. ``bounds``: (lo, hi) python ints with every spatial coordinate of the
    set in [lo, hi] (not necessarily tight: derived sets widen their source's), or None if
    unknown; lets a derived set skip the device read of its coordinate range."""
    __slots__ = ("coords", "stride", "bounds", "table", "batch_size", "batch_counts")

    def __init__(self, coords: torch.Tensor, stride: int, bounds: tuple[int, int] | None,
                 table: HashTable | None):
        self.coords = coords
        self.stride = stride
        self.bounds = bounds
        self.table = table
        self.batch_size = None
        self.batch_counts = None


# per kind of cache name: the manager method that builds it, and how many of its arguments
# (the first ones) are coordinate-set keys
_BUILDERS = {"sub": ("submanifold_map", 1), "down": ("downsample", 1),
             "strided": ("strided_map", 2), "transposed": ("transposed_map", 2),
             "generative": ("generative", 1), "union": ("union", 2), "bev": ("bev", 1)}


def _record_derivation(plan: list, map_name: tuple, layout: str) -> None:
    """A plan's entry for ``layout`` derived from the map cached under ``map_name``: replayed
    by :meth:`CoordinateManager.build_plan` (the plan, not the manager, is kept by the map: no
    reference cycle)."""
    plan.append((("derive", layout, *map_name), ()))


class CoordinateManager:
    """Coordinate sets and the kernel maps between them, for all tensors derived from one input.

    ``hits`` / ``misses`` count cache look-ups of derived structures (kernel maps, downsampled
    sets, unions, BEV projections); a miss builds and stores the structure and appends it to
    ``plan`` (see :meth:`build_plan`).
    """

    def __init__(self):
        self._sets: list[_CoordSet] = []
        self._default: dict[tuple[int, int], int] = {}
        self._cache: dict[tuple, object] = {}
        self._parents: dict[tuple[int, int], torch.Tensor] = {}  # (set, its downsampling) -> rows
        self.hits = 0
        self.misses = 0
        # (cache name, (stride, dimension) of its sets), for a layout derived from a map
        # (("derive", layout, the map's cache name), ()), for a set's rows per batch item
        # (("batch_counts", set key), ((stride, dimension),))
        self.plan: list[tuple[tuple, tuple]] = []
        self._maps = weakref.WeakSet()  # every kernel map built: one group for their counts

    # ---- coordinate sets
    def register(self, coords: torch.Tensor, stride: int, bounds: tuple[int, int] | None = None,
                 table: HashTable | None = None) -> int:
        """Add a coordinate set (int32 [N, 1+D], unique rows; ``bounds``: see :class:`_CoordSet`;
        ``table``: its hash table if built already); returns its key. The first set registered
        at a (dimension, stride) is that stride's default (see :meth:`default_key`)."""
        key = self.find(coords, stride)
        if key is not None:
            return key
        key = len(self._sets)
        self._sets.append(_CoordSet(coords, stride, bounds, table))
        self._default.setdefault((coords.shape[1] - 1, stride), key)
        return key

    def find(self, coords: torch.Tensor, stride: int) -> int | None:
        """Key of this very coords tensor at this stride, if registered."""
        for key, s in enumerate(self._sets):
            if s.coords is coords and s.stride == stride:
                return key
        return None

    def coords(self, key: int) -> torch.Tensor:
        return self._sets[key].coords

    def stride(self, key: int) -> int:
        return self._sets[key].stride

    def table(self, key: int) -> HashTable:
        """Hash table of a set's coordinates (built on first use)."""
        s = self._sets[key]
        if s.table is None:
            s.table = HashTable(s.coords, count_duplicates=False)  # sets from outside come with theirs
        return s.table

    def batch_size(self, key: int) -> int:
        s = self._sets[key]
        if s.batch_size is None:
            s.batch_size = int(s.coords[:, 0].max().item()) + 1 if s.coords.shape[0] else 0
        return s.batch_size

    def batch_counts(self, key: int, batch_size: int) -> tuple[int, ...]:
        """Rows of a set per batch item ``0..batch_size-1`` (python ints). The set's counts are
        read back once (a wait for the device) and recorded in the plan, so that
        ``build_plan(plan, derive=True)`` reads them where waiting costs nothing."""
        counts = self._read_batch_counts(key)
        return counts[:batch_size] + (0,) * (batch_size - len(counts))

    def _read_batch_counts(self, key: int) -> tuple[int, ...]:
        """A set's rows per batch item up to its last item with rows, read back on first use."""
        s = self._sets[key]
        if s.batch_counts is None:
            item = s.coords[:, 0].long()
            counts = torch.zeros(BATCH_MAX + 1, dtype=torch.int64, device=item.device).index_add_(
                0, item, torch.ones_like(item)).tolist()
            while counts and not counts[-1]:
                counts.pop()
            s.batch_counts = tuple(counts)
            self.plan.append((("batch_counts", key), (self._signature(key),)))
        return s.batch_counts

    def default_key(self, dimension: int, stride: int) -> int:
        """The first coordinate set registered at this stride (the input's own downsampling
        chain), the target of a non-generative transposed conv."""
        key = self._default.get((dimension, stride))
        if key is None:
            raise ValueError(f"no coordinate set at tensor stride {stride} is known to this "
                             "manager; use generative=True or pass the target tensor")
        return key

    def _cached(self, name: tuple, build):
        value = self._cache.get(name)
        if value is None:
            self.misses += 1
            sets = tuple(self._signature(key) for key in name[1:1 + _BUILDERS[name[0]][1]])
            value = build()
            self._cache[name] = value
            for part in value if isinstance(value, tuple) else (value,):
                if isinstance(part, _kmap.KernelMap):
                    part.group = self._maps
                    self._maps.add(part)
                    part.on_derive = functools.partial(_record_derivation, self.plan, name)
            self.plan.append((name, sets))
        else:
            self.hits += 1
        return value

    def _signature(self, key: int) -> tuple[int, int]:
        s = self._sets[key]
        return s.stride, s.coords.shape[1] - 1

    def build_plan(self, plan, derive: bool = False) -> int:
        """Build, in order, the structures another manager built (its ``plan``): those of one
        forward of a network, which a later forward of it over new coordinates asks for in the
        same order; with ``derive``, also the layouts its convs derived from the maps in the
        forward and the backward (pair counts, row orders, inverted tables:
        :meth:`KernelMap.derive`) and the sets' rows per batch item it read
        (:meth:`batch_counts`), else the forward derives and reads them on first use. Stops at
        the first entry whose sets this manager lacks or holds at another stride or dimension (a
        different network or input); the forward builds the rest on demand, as without a plan.
        Returns how many entries were built, found or passed over."""
        for done, (name, sets) in enumerate(plan):
            if name[0] == "derive":
                kernel_map = self._kernel_map(name[2:])
                if kernel_map is None:
                    return done
                if derive:
                    kernel_map.derive(name[1])
                continue
            if name[0] == "batch_counts":
                if name[1] >= len(self._sets) or self._signature(name[1]) != sets[0]:
                    return done
                if derive:
                    self._read_batch_counts(name[1])
                continue
            method, n_sets = _BUILDERS[name[0]]
            if any(key >= len(self._sets) or self._signature(key) != sig
                   for key, sig in zip(name[1:1 + n_sets], sets)):
                return done
            getattr(self, method)(*name[1:])
        return len(plan)

    def _kernel_map(self, name: tuple):
        """The kernel map cached under ``name`` (alone or with its output set), or None."""
        value = self._cache.get(name)
        return next((part for part in (value if isinstance(value, tuple) else (value,))
                     if isinstance(part, _kmap.KernelMap)), None)

    def kernel_maps(self) -> dict:
        """The kernel maps built so far, by cache key: ``(kind, input set key, ...)`` with kind
        "sub", "strided", "transposed" or "generative"."""
        return {name: value for name, value in self._cache.items()
                if isinstance(value, _kmap.KernelMap)}

    # ---- derived structures (all cached)
    def submanifold_map(self, key: int, kernel_size: int) -> _kmap.KernelMap:
        s = self._sets[key]
        return self._cached(("sub", key, kernel_size), lambda: _kmap.submanifold_map(
            s.coords, self.table(key) if kernel_size > 1 else None, kernel_size, s.stride))

    def downsample(self, key: int, stride: int) -> int:
        """Key of ``floor(c / (stride * ts)) * (stride * ts)`` of a set (unique, sorted)."""
        s = self._sets[key]
        step = s.stride * stride

        def build():  # the parents serve strided_map's builder from the inputs only
            from_inputs = _kmap.STRIDED_FROM_INPUTS.get(s.coords.device.type, False)
            coords, parent = _kmap.downsample_coords(s.coords, step, with_parent=from_inputs)
            bounds = None if s.bounds is None else (s.bounds[0] // step * step, s.bounds[1])
            out_key = self.register(coords, step, bounds)
            if from_inputs:
                self._parents[(key, out_key)] = parent
            return out_key
        return self._cached(("down", key, stride), build)

    def strided_map(self, key: int, out_key: int, kernel_size: int) -> _kmap.KernelMap:
        s, out = self._sets[key], self._sets[out_key]
        parent = self._parents.get((key, out_key))

        def build():
            # onto the set's own downsampling where kmap.STRIDED_FROM_INPUTS (the only case with
            # recorded parents): built from the input side (a few hash look-ups per input instead
            # of k^D per output); else the one-launch look-up of every (offset, output) pair
            if parent is not None:
                return _kmap.strided_map_from_inputs(
                    s.coords, parent, out.coords, lambda: self.table(out_key), kernel_size,
                    s.stride, out.stride)
            return _kmap.strided_map(self.table(key), s.coords.shape[0], out.coords, kernel_size,
                                     s.stride)
        return self._cached(("strided", key, out_key, kernel_size), build)

    def transposed_map(self, key: int, out_key: int, kernel_size: int) -> _kmap.KernelMap:
        out = self._sets[out_key]
        return self._cached(("transposed", key, out_key, kernel_size), lambda: _kmap.transposed_map(
            self.coords(key), self.table(out_key), out.coords.shape[0], kernel_size, out.stride,
            key == out_key))

    def generative(self, key: int, kernel_size: int, stride: int) -> tuple[int, _kmap.KernelMap]:
        s = self._sets[key]
        out_stride = s.stride // stride

        def build():
            coords, kernel_map, bounds = _kmap.generative_map(s.coords, kernel_size, out_stride,
                                                              s.bounds)
            return self.register(coords, out_stride, bounds), kernel_map
        return self._cached(("generative", key, kernel_size, stride), build)

    def union(self, a_key: int, b_key: int) -> tuple[int, torch.Tensor]:
        """Key of the union of two sets (A's rows first, then B's new rows) and B's row indices
        in it (int32 [N_B])."""
        def build():
            a, b = self._sets[a_key], self._sets[b_key]
            new_rows, b_to_out = _kmap.union_index(self.table(a_key), a.coords.shape[0], b.coords)
            coords = torch.cat([a.coords, rows.select_rows(b.coords, new_rows)])
            bounds = (None if a.bounds is None or b.bounds is None else
                      (min(a.bounds[0], b.bounds[0]), max(a.bounds[1], b.bounds[1])))
            return self.register(coords, a.stride, bounds), b_to_out.int()
        return self._cached(("union", a_key, b_key), build)

    def bev(self, key: int) -> tuple[int, torch.Tensor, torch.Tensor]:
        """BEV columns of a 3D set: (2D key, inverse int64 [N], voxels per column int64 [M])."""
        def build():
            s = self._sets[key]
            keys, inverse, counts = torch.unique(pack(s.coords[:, :3]), return_inverse=True,
                                                 return_counts=True)
            return self.register(unpack(keys, 3), s.stride, s.bounds), inverse, counts
        return self._cached(("bev", key), build)


def _check_feats_and_coords(feats: torch.Tensor, coords: torch.Tensor) -> None:
    """The shapes, dtypes and device a SparseTensor's feats [N, C] and coords int32 [N, 1+D] need."""
    check_tensor("feats", feats, ndim=2, floating=True)
    check_tensor("coords", coords, ndim=2, dtypes=(torch.int32,))
    if coords.shape[1] not in (3, 4):
        raise ValueError(f"coords must have 4 columns (batch, x, y, z) or 3 (batch, x, y), "
                         f"got shape {tuple(coords.shape)}")
    if feats.shape[0] != coords.shape[0]:
        raise ValueError(f"feats has {feats.shape[0]} rows but coords has {coords.shape[0]}")
    check_same_device(feats=feats, coords=coords)


def _checked_bounds(coords: torch.Tensor, stride: int, table: HashTable) -> tuple[int, int]:
    """Check coordinates from outside in one read-back: in the key range, multiples of
    ``stride``, unique (``table`` holds them). Returns their spatial bounds (see :class:`_CoordSet`)."""
    if coords.shape[0] == 0:
        return 0, 0
    stats = [coords.amin(0), coords.amax(0), table.duplicates]
    if stride > 1:
        stats.append((coords[:, 1:] % stride != 0).any().view(1).to(torch.int32))
    values = torch.cat(stats).tolist()
    ncols = coords.shape[1]
    bounds = coordinate_bounds(values[:ncols], values[ncols:2 * ncols])
    if stride > 1 and values[-1]:
        raise ValueError(f"coords must be multiples of the tensor stride {stride}")
    table.check_unique(values[2 * ncols])
    return bounds


class SparseTensor:
    """Features on sparse voxels.

    feats: float [N, C]; coords: int32 [N, 4] ``(batch, x, y, z)`` or [N, 3] ``(batch, x, y)``,
    unique rows, spatial coordinates multiples of ``stride`` in [-65536, 65535], batch in
    [0, 4095]; stride: tensor stride in finest-voxel units; manager: the coordinate manager to
    join (a new one when None). A tensor made by :meth:`to_bev` also has ``inverse`` (int64 [N]
    of the 3D tensor: the column of each voxel); otherwise ``inverse`` is None.
    """

    def __init__(self, feats: torch.Tensor, coords: torch.Tensor, stride: int = 1,
                 manager: CoordinateManager | None = None):
        _check_feats_and_coords(feats, coords)
        if isinstance(stride, bool) or not isinstance(stride, numbers.Integral) or stride < 1:
            raise ValueError(f"stride must be a positive int, got {stride!r}")
        stride = int(stride)
        if manager is not None and not isinstance(manager, CoordinateManager):
            raise TypeError(f"manager must be a CoordinateManager, got {type(manager).__name__}")
        manager = manager if manager is not None else CoordinateManager()
        key = manager.find(coords, stride)
        if key is None:
            coords = coords.contiguous()
            table = HashTable(coords)  # reused by the first conv
            key = manager.register(coords, stride, _checked_bounds(coords, stride, table), table)
        self._set(feats, manager, key)

    @classmethod
    def from_unique(cls, feats: torch.Tensor, coords: torch.Tensor, lo, hi) -> "SparseTensor":
        """A tensor (stride 1, new manager) of coordinates known to be unique rows, with ``lo`` /
        ``hi`` the smallest / largest value of each coords column (python ints, batch column
        first: what ``kernels.voxelize(..., return_bounds=True)`` returns). They are checked
        against the key range on the host; nothing is read back from the device."""
        _check_feats_and_coords(feats, coords)
        if len(lo) != coords.shape[1] or len(hi) != coords.shape[1]:
            raise ValueError(f"lo / hi need one value per coords column ({coords.shape[1]}), got "
                             f"{len(lo)} / {len(hi)}")
        manager = CoordinateManager()
        coords = coords.contiguous()
        bounds = coordinate_bounds(list(lo), list(hi)) if coords.shape[0] else (0, 0)
        return cls._derived(feats, manager, manager.register(coords, 1, bounds))

    def _set(self, feats, manager, key, inverse=None):
        self.feats = feats
        self.manager = manager
        self.coord_key = key
        self.inverse = inverse

    @classmethod
    def _derived(cls, feats: torch.Tensor, manager: CoordinateManager, key: int,
                 inverse: torch.Tensor | None = None) -> "SparseTensor":
        out = cls.__new__(cls)
        out._set(feats, manager, key, inverse)
        return out

    # ---- attributes
    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coords(self.coord_key)

    @property
    def stride(self) -> int:
        return self.manager.stride(self.coord_key)

    @property
    def dimension(self) -> int:
        """Number of spatial dimensions (3, or 2 for a BEV tensor)."""
        return self.coords.shape[1] - 1

    @property
    def device(self) -> torch.device:
        return self.feats.device

    @property
    def dtype(self) -> torch.dtype:
        return self.feats.dtype

    @property
    def batch_size(self) -> int:
        return self.manager.batch_size(self.coord_key)

    def batch_counts(self, batch_size: int) -> tuple[int, ...]:
        """Rows per batch item ``0..batch_size-1`` (python ints; read once per coordinate set:
        :meth:`CoordinateManager.batch_counts`)."""
        return self.manager.batch_counts(self.coord_key, batch_size)

    def __len__(self) -> int:
        return self.feats.shape[0]

    def __repr__(self) -> str:
        return (f"SparseTensor(n={self.feats.shape[0]}, channels={self.feats.shape[1]}, "
                f"dimension={self.dimension}, stride={self.stride}, dtype={self.dtype}, "
                f"device={self.device})")

    # ---- derivation
    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same coordinates and manager, new feats [N, C']."""
        check_tensor("feats", feats, ndim=2, floating=True)
        if feats.shape[0] != self.feats.shape[0]:
            raise ValueError(f"feats must have {self.feats.shape[0]} rows, got {feats.shape[0]}")
        check_same_device(feats=feats, coords=self.coords)
        return self._with_feats(feats)

    def _with_feats(self, feats: torch.Tensor) -> "SparseTensor":
        """:meth:`replace` without its checks, for feats computed row by row from self's (the
        modules' BatchNorm and ReLU, a same-set add), where they are host time on the inference
        path (``bench.host_overhead``)."""
        return SparseTensor._derived(feats, self.manager, self.coord_key, self.inverse)

    def to(self, device) -> "SparseTensor":
        """Feats and coords on ``device`` (a fresh manager there); ``self`` if already there."""
        device = torch.device(device)
        if device == self.device or (device.index is None and device.type == self.device.type):
            return self
        return SparseTensor(self.feats.to(device), self.coords.to(device), self.stride)

    def __add__(self, other: "SparseTensor") -> "SparseTensor":
        """Same coordinates: feats added. Different coordinates at one stride: union-add (the
        union holds self's voxels first, then other's new ones; absent feats count as 0)."""
        if not isinstance(other, SparseTensor):
            return NotImplemented
        if other.manager is self.manager and other.coord_key == self.coord_key:
            return self._with_feats(self.feats + other.feats)
        if other.stride != self.stride or other.dimension != self.dimension:
            raise ValueError(f"cannot add sparse tensors of strides {self.stride} / {other.stride} "
                             f"and dimensions {self.dimension} / {other.dimension}")
        if other.feats.shape[1] != self.feats.shape[1]:
            raise ValueError(f"cannot add {self.feats.shape[1]} and {other.feats.shape[1]} channels")
        check_same_device(self=self.feats, other=other.feats)
        other_key = self.manager.register(other.coords, other.stride)
        key, b_to_out = self.manager.union(self.coord_key, other_key)
        n_out = self.manager.coords(key).shape[0]
        if WARP_UNION_ADD.get(self.device.type, False) and rows.supports_add(self.feats, other.feats):
            return SparseTensor._derived(_UnionAdd.apply(self.feats, other.feats, b_to_out, n_out),
                                         self.manager, key)
        dtype = torch.promote_types(self.feats.dtype, other.feats.dtype)
        feats = torch.cat([self.feats.to(dtype), self.feats.new_zeros(
            n_out - self.feats.shape[0], self.feats.shape[1], dtype=dtype)])
        # in place: the cat is a fresh tensor, and no backward reads it
        return SparseTensor._derived(feats.index_add_(0, b_to_out, other.feats.to(dtype)),
                                     self.manager, key)

    def to_bev(self) -> "SparseTensor":
        """Project a 3D tensor onto (batch, x, y) columns: a 2D SparseTensor (same stride and
        manager) whose feats are the mean over z of each column (summed in :func:`sum_dtype`),
        with ``inverse`` (int64 [N]: the column of each voxel). Differentiable in feats; columns
        sorted by (batch, x, y)."""
        if self.dimension != 3:
            raise ValueError(f"to_bev needs a 3D tensor, got dimension {self.dimension}")
        key, inverse, counts = self.manager.bev(self.coord_key)
        acc = sum_dtype(self.feats.dtype)
        sums = self.feats.new_zeros(counts.shape[0], self.feats.shape[1], dtype=acc).index_add(
            0, inverse, self.feats.to(acc))
        means = (sums / counts.unsqueeze(1).to(acc)).to(self.feats.dtype)
        return SparseTensor._derived(means, self.manager, key, inverse)


class _UnionAdd(torch.autograd.Function):
    """a [N_a, C], b [N_b, C] (one dtype), b_to_out int32 [N_b] (b's distinct rows in the union,
    a's rows first) -> [n_out, C]: a's rows, b's added at b_to_out (:func:`rows.add_rows`; the
    union's rows past a's are all b's). Backward: a's gradient is the output gradient's first
    N_a rows, b's its rows b_to_out."""

    @staticmethod
    def forward(ctx, a, b, b_to_out, n_out):
        out = a.new_empty(n_out, a.shape[1])
        out[:a.shape[0]].copy_(a)
        ctx.save_for_backward(b_to_out)
        ctx.n_a = a.shape[0]
        return rows.add_rows(out, b, b_to_out, a.shape[0])

    @staticmethod
    def backward(ctx, grad):
        (b_to_out,) = ctx.saved_tensors
        grad_a = grad[:ctx.n_a] if ctx.needs_input_grad[0] else None
        grad_b = None
        if ctx.needs_input_grad[1]:
            grad = grad.contiguous()
            grad_b = rows.gather_rows(rows.source(grad, warp=True), grad.shape[0], b_to_out)
        return grad_a, grad_b, None, None


def sum_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype sums of ``dtype`` feats accumulate in: fp32 for 16-bit floats, whose 8- or
    10-bit mantissa would round every partial sum (in an order CUDA's atomics vary), else
    ``dtype`` itself."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def cat(tensors) -> SparseTensor:
    """Channel concatenation of sparse tensors that share coordinates (same manager and set)."""
    tensors = list(tensors)
    if not tensors or not all(isinstance(t, SparseTensor) for t in tensors):
        raise TypeError("cat expects a non-empty sequence of SparseTensor")
    first = tensors[0]
    for t in tensors[1:]:
        if t.manager is not first.manager or t.coord_key != first.coord_key:
            raise ValueError("cat needs tensors with the same coordinates (same manager and "
                             "coordinate set); use a + b for a union")
    return first.replace(torch.cat([t.feats for t in tensors], dim=1))
