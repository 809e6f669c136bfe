"""Row gathers with a fill value for misses: the padded and gather layouts' one data movement.

``gather_rows(src, index, fill)`` is ``[src; fill row][index]``: row r of the result is
``src[index[r]]``, or a row of ``fill`` where ``index[r] == len(src)`` (a kernel map's miss). With
``source(src, fill, warp=True)`` one Warp kernel copies the rows in 64-bit words (32-bit where a
row is not a whole number of those), a word per thread of a 1D launch, and writes the fill
itself; else ``index_select`` reads src with a fill row appended, which costs a copy of src (a
launch and its bytes) per source. The Warp kernel needs rows of whole 32-bit words of 16- or
32-bit values (every fp32 or int32 row; fp16 / bf16 rows of an even channel count) and a source
whose gradient autograd does not record (a conv's gathers run inside its autograd Function; a max
pool's in training do not); other gathers (fp64 among them) take the other way. Which layouts ask
for the kernel is ``functional.WARP_GATHER_LAYOUTS``.

``select_rows(src, index)`` is ``index_select`` without misses, on that kernel on CUDA where it
takes src's rows (coordinates, whose 16-byte rows ATen's gather copies slowly).

``add_rows(out, src, index, n_kept)`` adds each row of src into row ``index[j]`` of out in one Warp
kernel, without atomics (the indices are distinct): a union-add's second operand.
"""
# (no ``from __future__ import annotations``: Warp evaluates the kernels' annotations, which name
# a variable of the enclosing factory)
import functools

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import launch
from .tile_conv import WARP_FLOAT_TYPES

wp.set_module_options({"enable_backward": False})  # copies: no adjoints to compile

# word types a row may be copied in, widest first: one word per thread
_WORDS = ((torch.int64, wp.int64), (torch.int32, wp.int32))


@functools.cache
def _gather_kernel(word, row_words: int):
    """The row gather copying rows of ``row_words`` ``word``s (a Warp int type), one word per
    thread: thread t writes word ``t % row_words`` of row ``t // row_words``. A 1D launch with the
    row length a constant: Warp unravels a 2D launch's thread index with 64-bit divisions, whose
    arithmetic bounded the copy."""
    @wp.kernel(module="unique")
    def gather_words(src: wp.array2d(dtype=word), index: wp.array(dtype=wp.int32), fill: word,
                     out: wp.array2d(dtype=word)):
        t = wp.tid()
        r = t // row_words
        w = t - r * row_words
        i = index[r]
        value = fill
        if i < src.shape[0]:
            value = src[i, w]
        out[r, w] = value
    return gather_words


# threads per launch at most: the thread index wp.tid() gives is a 32-bit int
_MAX_LAUNCH_THREADS = 1 << 30


def _word(row_bytes: int, *addresses: int) -> tuple:
    """The widest of :data:`_WORDS` that divides a row and aligns with every address."""
    for word in _WORDS:
        if all(v % word[0].itemsize == 0 for v in (row_bytes, *addresses)):
            return word
    raise ValueError(f"rows of {row_bytes} bytes at addresses {addresses} are not 32-bit aligned")


@functools.lru_cache(maxsize=64)
def _fill_row(channels: int, dtype: torch.dtype, device: torch.device, value: float) -> torch.Tensor:
    """A [1, channels] row of ``value``, made once (read only)."""
    return torch.full((1, channels), value, dtype=dtype, device=device)


@functools.lru_cache(maxsize=64)
def _fill_word(dtype: torch.dtype, value: float, word: torch.dtype) -> int:
    """The bit pattern (a ``word`` int) of one word of ``value``s in ``dtype``."""
    per_word = word.itemsize // dtype.itemsize
    return int(torch.full((per_word,), value, dtype=dtype).view(word).item())


def _warp_takes(src: torch.Tensor) -> bool:
    """Whether the Warp kernel can gather rows of ``src`` [n, C]: 16- or 32-bit values in non-empty
    rows of whole 32-bit words, contiguous, and no gradient for autograd to record (the kernel
    has none)."""
    return (not (src.requires_grad and torch.is_grad_enabled()) and src.is_contiguous()
            and src.element_size() <= 4 and src.shape[1] > 0
            and src.shape[1] * src.element_size() % 4 == 0 and src.data_ptr() % 4 == 0)


def source(src: torch.Tensor, fill: float = 0.0, warp: bool = False) -> torch.Tensor:
    """What :func:`gather_rows` reads for ``src`` [n, C]: src itself where the Warp kernel gathers
    (``warp`` asked for it and :func:`_warp_takes`), else src with a row of ``fill`` appended
    (the row misses index). Made once, it serves every gather from src (e.g. one per block of
    output rows)."""
    if warp and _warp_takes(src):
        return src
    return torch.cat([src, _fill_row(src.shape[1], src.dtype, src.device, fill)])


def select_rows(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``src.index_select(0, index)`` (src [n, C], index int [R] in [0, n)), on CUDA in the Warp
    kernel where it takes src's rows: for rows of 16 or 32 bytes (coordinates) ATen's gather gives
    each row a CUDA block of its own. H200, 2026-12-24: the voxelization's 1.57M coordinate rows of
    a 16-scene batch took 0.95 ms that way, the union of the neck's 450k new rows 0.27 ms; a
    training prepare of that batch (collate + kernel maps) had 1.97-2.20 ms of device time with
    the Warp kernel against 2.90-3.07 without."""
    if src.device.type != "cuda" or not _warp_takes(src):
        return src.index_select(0, index)
    return gather_rows(src, src.shape[0], index.to(torch.int32))


def gather_rows(src_source: torch.Tensor, n_src: int, index: torch.Tensor, fill: float = 0.0,
                out: torch.Tensor | None = None) -> torch.Tensor:
    """Rows ``index`` (int32 [R], ``n_src`` for a miss) of ``src_source`` (:func:`source` of an
    [n_src, C] tensor, made with the same ``fill``) -> [R, C] (into ``out``, 32-bit aligned like
    every tensor torch allocates, if given)."""
    if src_source.shape[0] != n_src:  # the fill row is appended: torch gathers
        return torch.index_select(src_source, 0, index, out=out)
    if out is None:
        out = src_source.new_empty(index.shape[0], src_source.shape[1])
    word, wp_word = _word(src_source.shape[1] * src_source.element_size(), src_source.data_ptr(),
                          out.data_ptr())
    words_in, words_out = src_source.view(word), out.view(word)
    row_words = words_in.shape[1]
    kernel, fill_word = _gather_kernel(wp_word, row_words), _fill_word(src_source.dtype, fill, word)
    step = max(1, _MAX_LAUNCH_THREADS // row_words)
    for a in range(0, index.shape[0], step):
        b = min(index.shape[0], a + step)
        launch(kernel, (b - a) * row_words, [words_in, index[a:b], fill_word, words_out[a:b]],
               src_source.device)
    return out


@functools.cache
def _add_rows_kernel(dtype: torch.dtype):
    t = WARP_FLOAT_TYPES[dtype]

    @wp.kernel(module="unique")
    def add_rows_kernel(src: wp.array2d(dtype=t), index: wp.array(dtype=wp.int32), n_kept: int,
                        out: wp.array2d(dtype=t)):
        j, c = wp.tid()
        o = index[j]
        value = src[j, c]
        if o < n_kept:
            value = out[o, c] + value
        out[o, c] = value
    return add_rows_kernel


def every_kernel() -> list:
    """The :func:`add_rows` kernels (each dtype): CUDA's union-adds (a CPU run does not define
    them); ``python -m tun3d.precompile`` compiles them ahead of time."""
    return [_add_rows_kernel(dtype) for dtype in WARP_FLOAT_TYPES]


def supports_add(out: torch.Tensor, src: torch.Tensor) -> bool:
    """Whether :func:`add_rows` takes these tensors: one float dtype of
    :data:`~kernels.sparse.tile_conv.WARP_FLOAT_TYPES`, one device, 2D with the same channels."""
    return (out.dtype == src.dtype and out.dtype in WARP_FLOAT_TYPES and out.device == src.device
            and out.dim() == src.dim() == 2 and out.shape[1] == src.shape[1])


def add_rows(out: torch.Tensor, src: torch.Tensor, index: torch.Tensor, n_kept: int) -> torch.Tensor:
    """In place, returns ``out`` [M, C] (contiguous): for each row j of ``src`` [R, C],
    ``out[index[j]] = out[index[j]] + src[j]`` where ``index[j] < n_kept``, else ``= src[j]``
    (the row's old value, e.g. uninitialised memory, is not read). ``index`` int32 [R] holds
    distinct rows of out (no two src rows meet: no atomics, each sum rounded once)."""
    if src.shape[0]:
        launch(_add_rows_kernel(src.dtype), tuple(src.shape), [src.contiguous(), index, int(n_kept), out],
               src.device)
    return out
