"""Sequential quasi-Monte Carlo (SQMC; Gerber & Chopin 2015, JRSS-B 77(3)).

A particle filter spends its randomness in two places each step: the resampling
uniforms (which ancestor) and the move noise (where the offspring lands). SQMC
draws both from one randomised quasi-Monte Carlo point set ``U`` of dimension
``1 + D`` per stream, so that (ancestor, noise) pairs cover their joint space far
more evenly than independent draws:

1. the particles are put in a 1-d order that keeps nearby states together
   (discrete labels first, then the Hilbert index of their real state);
2. ``U`` is sorted by its first coordinate, and offspring ``n`` takes the ancestor
   at ``U[n, 0]`` of the weights' CDF in that order;
3. offspring ``n`` moves with the noise ``Phi^-1(U[n, 1:])``.

``U`` is a Sobol set under a random digital shift (drawn from the filter's
generator, one per stream and coordinate). Every point is uniform on
``[0, 1)^(1+D)``; the sort by the first coordinate depends on its shift alone,
so each offspring's move noise is exactly standard normal and independent of
the ancestor it took, and an offspring picked at random has an ancestor
distributed as the weights -- what ordinary resampling and moving give. Only the
joint spread changes: the error falls faster than ``1/sqrt(P)`` on smooth,
low-dimensional models. In the
reaching model the optimal proposal's TV error at 500 particles drops 2.5-fold
(``BENCHMARKS.md``). Estimates are consistent; unlike i.i.d. SMC, unbiasedness of
the evidence estimate is not claimed.

Shapes: ``labels`` ``(B, P)`` int64, ``coords`` ``(B, P, d)``, points ``(B, P, 1 + D)``.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch

SOBOL_BITS = 30   # torch's SobolEngine works with 30-bit integers (its MAXBIT)


@functools.lru_cache(maxsize=32)
def _sobol_integers(num: int, dim: int) -> torch.Tensor:
    """The first ``num`` points of the unscrambled ``dim``-d Sobol sequence as 30-bit integers ``(num, dim)``."""
    points = torch.quasirandom.SobolEngine(dim, scramble=False).draw(num, dtype=torch.float64)
    return torch.round(points * 2.0 ** SOBOL_BITS).long()


def rqmc_uniforms(streams: int, num: int, dim: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``(streams, num, dim)`` points in ``(0, 1)``: a Sobol set under an independent random digital shift per stream.

    The shift XORs every point with one uniform 30-bit integer per (stream, coordinate):
    each point is then uniform on the grid ``(k + 1/2) / 2^30`` and the set keeps the
    Sobol net structure (a digital shift maps nets onto nets).
    """
    base = _sobol_integers(num, dim)
    shift = torch.randint(0, 2 ** SOBOL_BITS, (streams, 1, dim), generator=generator, dtype=torch.int64)
    return (base ^ shift).double().add_(0.5).div_(2.0 ** SOBOL_BITS)   # in place: the same bits, fewer buffers


def hilbert_index(coords: torch.Tensor, bits: int | None = None, finite: bool = False) -> torch.Tensor:
    """Position along the Hilbert curve of each point, ``(B, P, d) -> (B, P)`` int64.

    Coordinates are scaled per stream onto a ``2^bits`` grid (min to max over the
    particles); Skilling's transpose algorithm ("Programming the Hilbert curve",
    AIP Conf. Proc. 707, 2004) then maps grid cells to curve positions, so cells
    next to each other on the curve are neighbours on the grid. ``bits`` defaults to
    four more than ``log2(P) / d`` (about 16^d grid cells per particle, so ties are
    rare), within the 62 bits of an int64 index. ``finite=True`` promises finite coordinates (no check).
    """
    dim, num = coords.shape[-1], coords.shape[-2]
    bits = bits or _default_bits(num, dim)
    coords = coords.double()
    low, high = torch.aminmax(coords, dim=-2, keepdim=True)
    # For finite doubles high - low > 0 exactly when high > low: one comparison fewer, the same span.
    span = torch.sub(high, low)
    span = torch.where(span > 0, span, 1.0)
    # (x - low) / span * (2^bits - 1), rounded: the same operations in place (the same bits).
    scaled = torch.sub(coords, low).div_(span).mul_((1 << bits) - 1).round_().long()
    if not finite:
        scaled = torch.where(torch.isfinite(coords), scaled, torch.zeros_like(scaled))
    if dim * bits <= TABLE_BITS:   # small grids: one lookup in the whole curve, computed once
        if dim == 2:   # the table as a (2^bits, 2^bits) grid: one two-index lookup
            return _hilbert_table(dim, bits).view(1 << bits, 1 << bits)[scaled[..., 0], scaled[..., 1]]
        cell = scaled[..., 0]
        for i in range(1, dim):
            cell = (cell << bits) | scaled[..., i]
        return _hilbert_table(dim, bits)[cell]
    return _hilbert_from_grid(scaled, bits)


TABLE_BITS = 20   # grids of up to 2^20 cells (8 MiB of int64) are tabulated


@functools.lru_cache(maxsize=8)
def _hilbert_table(dim: int, bits: int) -> torch.Tensor:
    """Curve position of every cell of the ``(2^bits)^dim`` grid, indexed by the cell's row-major number."""
    side = torch.arange(1 << bits)
    cells = torch.stack(torch.meshgrid(*([side] * dim), indexing="ij"), -1).reshape(-1, dim)
    return _hilbert_from_grid(cells, bits)


def _hilbert_from_grid(cells: torch.Tensor, bits: int) -> torch.Tensor:
    """Curve positions of integer grid cells ``(..., d)`` in ``[0, 2^bits)``; see ``hilbert_index``."""
    x = list(cells.unbind(-1))
    dim = len(x)
    q = 1 << (bits - 1)
    while q > 1:                      # inverse undo excess work
        p = q - 1
        x[0] = torch.where((x[0] & q) != 0, x[0] ^ p, x[0])
        for i in range(1, dim):
            high = (x[i] & q) != 0
            swap = torch.where(high, torch.zeros_like(x[i]), (x[0] ^ x[i]) & p)
            x[0], x[i] = torch.where(high, x[0] ^ p, x[0] ^ swap), x[i] ^ swap
        q >>= 1
    for i in range(1, dim):           # Gray encode
        x[i] = x[i] ^ x[i - 1]
    flips = torch.zeros_like(x[0])
    q = 1 << (bits - 1)
    while q > 1:
        flips = torch.where((x[dim - 1] & q) != 0, flips ^ (q - 1), flips)
        q >>= 1
    x = [xi ^ flips for xi in x]
    index = torch.zeros_like(x[0])
    for bit in range(bits - 1, -1, -1):   # interleave: the transpose form's bits, most significant first
        for i in range(dim):
            index = (index << 1) | ((x[i] >> bit) & 1)
    return index


def hilbert_order(labels: torch.Tensor | None, coords: torch.Tensor | None, streams: int, num: int,
                  finite: bool = False, label_bound: int | None = None) -> torch.Tensor:
    """A permutation ``(B, P)`` that sorts particles by label, then along the Hilbert curve of ``coords``.

    With neither, the particles keep their order; with a 1-d state the Hilbert
    index is the state's own order. ``label_bound``: a number the labels are known to stay below (the
    product of their cardinalities), which spares reading their maximum.
    """
    order = torch.arange(num, device=coords.device if coords is not None else None).expand(streams, num)
    if coords is not None and coords.shape[-1] > 1 and labels is not None:
        # Label and curve position in one int64 key: one stable sort gives the same permutation as the
        # two below (by label, then curve position, then index) when both fit in 62 bits.
        dim = coords.shape[-1]
        bits = _default_bits(num, dim)
        largest = label_bound - 1 if label_bound is not None else int(labels.max())
        if largest < 1 << (62 - dim * bits):
            key = (labels.long() << (dim * bits)) | hilbert_index(coords, bits, finite)
            return torch.argsort(key, dim=-1, stable=True)
    if coords is not None and coords.shape[-1] > 0:
        key = coords[..., 0].double() if coords.shape[-1] == 1 else hilbert_index(coords)
        order = torch.argsort(key, dim=-1, stable=True)
    if labels is not None:
        by_label = torch.argsort(torch.gather(labels, 1, order), dim=-1, stable=True)
        order = torch.gather(order, 1, by_label)
    return order


def sorted_points(streams: int, num: int, dim: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``rqmc_uniforms`` with each stream's points sorted by their first coordinate (SQMC's step 2)."""
    points = rqmc_uniforms(streams, num, dim, generator)
    rank = torch.argsort(points[..., 0], dim=-1)
    return torch.gather(points, 1, rank.unsqueeze(-1).expand_as(points))


@functools.lru_cache(maxsize=32)
def _sobol_columns(num: int, dim: int) -> np.ndarray:
    """``_sobol_integers`` coordinate-major, ``(dim, 1, num)`` int64 (NumPy, read-only by convention)."""
    return np.ascontiguousarray(_sobol_integers(num, dim).numpy().T)[:, None, :]


def coordinate_points(streams: int, num: int, dim: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``rqmc_uniforms`` coordinate-major, ``(dim, B, P)``, unsorted: the same draw from ``generator``, the same values.

    ``coordinate_points(...)[j]`` equals ``rqmc_uniforms(...)[..., j]`` for the same generator state. The
    planned engine takes its points this way: row 0 (the resampling coordinate) and rows ``1:`` (the move)
    are then contiguous ``(B, P)`` and ``(D, B, P)`` blocks, and it skips ``sorted_points``' sort, since
    offspring ``n`` takes the pair (ancestor at ``U[n, 0]``, noise ``U[n, 1:]``) in any order: the sort only
    numbers the same offspring differently. On the CPU the shift and scaling run in NumPy (a few
    microseconds less per call than torch's dispatch at these sizes; the same IEEE operations, the same bits).
    """
    return shifted_points(digital_shift(streams, dim, generator), num)


def digital_shift(streams: int, dim: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``(dim, B, 1)`` int64: one uniform 30-bit integer per coordinate and stream (``coordinate_points``' draw).

    The bootstrap and Rao-Blackwellised SQMC carry it from a frame's resampling (coordinate 0) to the next
    frame's move (coordinates ``1:``), so a pickled state holds ``dim x B`` integers, not the points.
    """
    device = generator.device if generator is not None else torch.device("cpu")
    return torch.randint(0, 2 ** SOBOL_BITS, (streams, 1, dim), generator=generator, dtype=torch.int64,
                         device=device).permute(2, 0, 1)


def shifted_points(shift: torch.Tensor, num: int, start: int = 0, stop: int | None = None) -> torch.Tensor:
    """Coordinates ``start:stop`` of the ``num`` Sobol points under ``shift`` (``digital_shift``):
    ``(stop - start, B, P)`` float64 in ``(0, 1)``, the values ``coordinate_points`` gives for the same shift."""
    dim = shift.shape[0]
    shift = shift[start:stop]
    base = _sobol_columns(num, dim)[start:stop]
    if shift.device.type != "cpu":
        return (torch.from_numpy(base).to(shift.device) ^ shift).double().add_(0.5).div_(2.0 ** SOBOL_BITS)
    # (k + 1/2) / 2^30 as k 2^-30 + 2^-31: both exact in float64 (k < 2^30), so the same bits in one pass fewer.
    points = np.multiply(np.bitwise_xor(base, shift.numpy()), 2.0 ** -SOBOL_BITS, order="C")
    points += 2.0 ** -(SOBOL_BITS + 1)
    return torch.from_numpy(points)


def hilbert_order_array(labels: np.ndarray | None, coords: np.ndarray | None, label_bound: int | None = None
                        ) -> np.ndarray:
    """``hilbert_order`` in NumPy, of finite coordinates laid out ``(d, B, P)`` (the planned engine's rows).

    The same permutation as ``hilbert_order(labels, coords.transpose(1, 2, 0), B, P, finite=True,
    label_bound=label_bound)`` on the same values: the same scaling, table and stable sorts. A single
    stream's order is a dozen small array operations, which cost torch's dispatch (~3 us each) but
    about 1 us in NumPy; the planned engine runs it on views of its buffers.

    Shapes: ``labels`` ``(B, P)`` int64, ``coords`` ``(d, B, P)``, order ``(B, P)`` int64.
    """
    if coords is None or coords.shape[0] == 0:
        if labels is None:
            raise ValueError("hilbert_order_array needs labels or coordinates to sort")
        return np.argsort(labels, axis=-1, kind="stable")
    dim, num = coords.shape[0], coords.shape[-1]
    if dim == 1:   # the state's own order, then the label: hilbert_order's two stable sorts in one
        return np.lexsort((coords[0],) if labels is None else (coords[0], labels), axis=-1)
    largest = 0 if labels is None else label_bound - 1 if label_bound is not None else int(labels.max())
    plan = _packed_order(num, dim, max(int(largest), 1).bit_length())
    if plan is not None:
        return plan(labels, coords)
    bits = _default_bits(num, dim)
    curve = _grid_index(coords, bits)
    key_bits = dim * bits
    if labels is not None:
        if largest >= 1 << (62 - dim * bits):   # label and curve position do not fit one int64 key
            return np.lexsort((curve, labels), axis=-1)
        curve |= np.left_shift(labels, dim * bits, dtype=np.int64)
        key_bits += max(int(largest), 1).bit_length()
    return stable_argsort(curve, key_bits)


def stable_argsort(keys: np.ndarray, key_bits: int) -> np.ndarray:
    """``np.argsort(keys, axis=-1, kind="stable")`` of non-negative int64 keys below ``2^key_bits``, ``(B, P)``.

    Where the key and the particle's index fit one int64 (``key_bits + log2 P <= 62``), ``(key << b) | index``
    is unique, so an unstable sort of it orders as the stable argsort does, ties by index: one vectorised
    ``np.sort`` (3-5x faster than the merge sort a stable ``argsort`` of int64 runs, on fresh keys) and a mask.
    """
    num = keys.shape[-1]
    index_bits = max(num - 1, 1).bit_length()
    if key_bits + index_bits > 62:
        return np.argsort(keys, axis=-1, kind="stable")
    packed = np.left_shift(keys, index_bits)
    packed |= np.arange(num, dtype=np.int64)
    packed.sort(axis=-1)
    return np.bitwise_and(packed, (1 << index_bits) - 1, out=packed)


@functools.lru_cache(maxsize=64)
def _default_bits(num: int, dim: int) -> int:
    """``hilbert_index``'s grid resolution: four bits more than ``log2(P) / d``, within an int64 index."""
    return max(1, min(62 // dim, math.ceil(math.log2(max(num, 2)) / dim) + 4))


@functools.lru_cache(maxsize=8)
def _hilbert_table_array(dim: int, bits: int) -> np.ndarray:
    """``_hilbert_table`` as a NumPy view (made once: a tensor's ``numpy()`` is a call per frame otherwise)."""
    return _hilbert_table(dim, bits).numpy()


def _grid_index(values: np.ndarray, bits: int) -> np.ndarray:
    """``hilbert_index`` in NumPy on finite ``(d, B, P)`` values: ``(B, P)`` int64, the same bits."""
    dim = values.shape[0]
    if dim * bits > TABLE_BITS:
        scaled = _grid_coordinates(values, bits).astype(np.int64)
        return _hilbert_from_grid(torch.from_numpy(np.moveaxis(scaled, 0, -1)), bits).numpy()
    return _hilbert_table_array(dim, bits).take(_grid_cells(values, bits))


# The smallest positive double: a span of 0 (a stream with no spread) becomes it, so (x - low) / span is 0 / tiny = 0,
# where ``hilbert_index`` divides 0 by 1 (the same 0); a positive span is left as it is.
_TINY = np.nextafter(0.0, 1.0)


def _grid_coordinates(values: np.ndarray, bits: int) -> np.ndarray:
    """``hilbert_index``'s grid coordinates of finite ``(d, B, P)`` values: a float64 copy ``(d, B, P)``, each
    coordinate scaled to its stream's range and rounded to an integer in ``[0, 2^bits)``.

    One float64 copy first (the engine's rows are often float32, and a ufunc that casts as it goes runs NumPy's
    buffered loop, ~4 us on these sizes instead of ~1), then everything in place on it.
    """
    scaled = values.astype(np.float64)
    low = np.minimum.reduce(scaled, axis=-1, keepdims=True)
    span = np.maximum.reduce(scaled, axis=-1, keepdims=True)
    span -= low
    np.maximum(span, _TINY, out=span)
    scaled -= low
    scaled /= span
    scaled *= (1 << bits) - 1
    return np.rint(scaled, out=scaled)   # half to even, as torch.round


def _grid_cells(values: np.ndarray, bits: int) -> np.ndarray:
    """The row-major grid cell ``(B, P)`` int64 of finite ``(d, B, P)`` values on ``hilbert_index``'s grid
    (``_grid_coordinates``), combined in place by Horner's rule (integers below ``2^TABLE_BITS``: exact in
    float64) and cast at the end. ``d * bits <= TABLE_BITS``."""
    scaled = _grid_coordinates(values, bits)
    for i in range(values.shape[0] - 1):   # (s_0 2^b + s_1) 2^b + ...
        row = scaled[i]
        np.multiply(row, float(1 << bits), out=row)   # (a float: an int scalar takes a slower conversion)
        np.add(scaled[i + 1], row, out=scaled[i + 1])
    return scaled[-1].astype(np.int64)


class PackedOrder:
    """``hilbert_order_array`` on a tabulated grid whose key fits one int64: ``(label, curve, index)`` packed.

    The key ``label << (d b + n) | curve << n | index`` (``n`` bits of particle index) is unique, so NumPy's
    unstable vectorised sort orders it as the stable sorts do, ties by index (``stable_argsort``'s trick),
    and the order is its low bits. The table holds the curve positions already shifted past the index bits,
    and the constants are made once: a frame's order is the grid cells (``_grid_cells``) and five operations.
    """

    def __init__(self, num: int, dim: int):
        bits = _default_bits(num, dim)
        self.bits, self.index_bits = bits, max(num - 1, 1).bit_length()
        self.label_shift = dim * bits + self.index_bits
        self.table = np.left_shift(_hilbert_table_array(dim, bits), self.index_bits)
        self.numbers = np.arange(num, dtype=np.int64)

    def __call__(self, labels: np.ndarray | None, coords: np.ndarray) -> np.ndarray:
        key = self.table.take(_grid_cells(coords, self.bits))
        key |= self.numbers if labels is None else np.left_shift(labels, self.label_shift, dtype=np.int64) | \
            self.numbers
        key.sort(axis=-1)
        return np.bitwise_and(key, (1 << self.index_bits) - 1, out=key)


@functools.lru_cache(maxsize=32)
def _packed_order(num: int, dim: int, label_bits: int) -> PackedOrder | None:
    """The ``PackedOrder`` of ``P`` particles, ``d`` coordinates, labels of ``label_bits``; None if it does not fit."""
    bits = _default_bits(num, dim)
    if dim * bits > TABLE_BITS or dim * bits + max(num - 1, 1).bit_length() + label_bits > 62:
        return None
    return PackedOrder(num, dim)


@functools.lru_cache(maxsize=32)
def _first_coordinate_cells(num: int, dim: int) -> tuple[int, np.ndarray]:
    """``(m, inverse)``: the first ``P`` Sobol points' first coordinates hold only their top ``m = ceil(log2 P)``
    bits, each a different ``m``-bit cell (the first ``2^m`` points are a net); ``inverse[c]`` is the point in
    cell ``c``, -1 for the ``2^m - P`` empty cells."""
    base = _sobol_columns(num, dim)[0, 0]
    m = max(num - 1, 1).bit_length()
    cells = base >> (SOBOL_BITS - m)
    if base[0] != 0 or np.any(base & ((1 << (SOBOL_BITS - m)) - 1)) or np.unique(cells).size != num:
        raise ValueError(f"the first {num} Sobol points are not a net in their first coordinate")   # (never)
    inverse = np.full(1 << m, -1, dtype=np.int64)
    inverse[cells] = np.arange(num)
    return m, inverse


def first_coordinate_order(shifts: np.ndarray, num: int, dim: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The ``P`` points of ``shifted_points`` row 0 under each 30-bit shift of coordinate 0 ``(K,)`` int64, in
    rising order, without a sort.

    Point ``k``'s first coordinate is ``((c_k XOR s_hi) 2^(30 - m) + s_lo + 1/2) / 2^30``: its Sobol cell ``c_k``
    (``_first_coordinate_cells``) under the high ``m`` bits of the shift, then the low bits, the same for every
    point. So the points rise with ``c' = c_k XOR s_hi``: walking ``c' = 0, 1, ...`` and reading which point sits
    in cell ``c' XOR s_hi`` lists them in order (O(P), no comparisons).

    Returns ``(rank, scaled, m)``, ``(K, P)`` each: ``rank`` the points in rising order (the argsort of the row;
    its values are distinct) and ``scaled = c' + (s_lo + 1/2) 2^-(30 - m)``, the rising values times ``2^m``
    (exact in float64: 31 significant bits, so ``row[rank] = scaled 2^-m`` exactly).
    """
    m, inverse = _first_coordinate_cells(num, dim)
    low_bits = SOBOL_BITS - m
    cells = _cell_numbers(m)
    points = inverse.take(np.bitwise_xor(cells, (shifts >> low_bits)[:, None]))     # (K, 2^m)
    fraction = np.bitwise_and(shifts, (1 << low_bits) - 1) + 0.5
    fraction *= 2.0 ** -low_bits
    if points.shape[1] == num:   # P a power of two: every cell holds a point
        return points, np.add(cells, fraction[:, None]), m
    present = points >= 0   # (the occupied c' in rising order by a mask, not np.nonzero: 6x faster on (32, 512))
    rising = np.broadcast_to(cells, present.shape)[present].reshape(-1, num)
    return points[present].reshape(-1, num), np.add(rising, fraction[:, None]), m


def row_shift(first: np.ndarray) -> np.ndarray:
    """The 30-bit shift ``(1,)`` of a ``shifted_points`` row 0 ``(P,)``: point 0 of the Sobol sequence is the
    origin, so ``first[0] = (s + 1/2) 2^-30``, and ``first[0] 2^30 = s + 1/2`` exactly (the cast drops the half)."""
    return np.array([first[0] * 2.0 ** SOBOL_BITS], dtype=np.int64)


AHEAD_MAX = 32   # frames of points a one-stream run draws at once (2 x 32 x 500 normals: 256 KiB)


class StreamPoints:
    """One CPU stream's point sets of dimension ``1 + D``: ``coordinate_points``' draw, for up to ``AHEAD_MAX``
    frames at a time.

    ``draw(generator, ahead)`` gives the next frame's points: the normals ``Phi^-1(U[1:])`` (``normal_rows``
    ``(D, P)``) and coordinate 0 in rising order (``rank``, ``scaled``: ``first_coordinate_order``). Where the
    caller knows that the next ``ahead`` frames draw nothing else from the generator (``FusedEngine.run``), it
    draws their shifts in one ``randint`` -- the numbers as many one-frame draws give, in the same order (the CPU
    generator fills a tensor element by element) -- and turns them into points in one pass each: the bits of
    one ``coordinate_points`` per frame, with a few array operations per ``ahead`` frames instead of per frame.
    """

    def __init__(self, num: int, dim: int):
        self.num, self.dim = num, dim
        self.base = _sobol_columns(num, dim)[1:, 0]                          # (D, P)
        self.next = self.frames = 0

    def discard(self) -> None:
        """Forget the frames drawn ahead (a new run draws its own)."""
        self.next = self.frames = 0

    def draw(self, generator: torch.Generator, ahead: int = 1) -> None:
        if self.next == self.frames:
            self.fill(generator, max(1, min(ahead, AHEAD_MAX)))
        k, self.next = self.next, self.next + 1
        self.normal_rows, self.rank, self.scaled = self.all_normals[k], self.ranks[k], self.all_scaled[k]

    def fill(self, generator: torch.Generator, frames: int) -> None:
        shifts = torch.randint(0, 2 ** SOBOL_BITS, (frames, 1, self.dim), generator=generator,
                               dtype=torch.int64).numpy()[:, 0]               # (K, 1 + D): digital_shift's draws
        uniforms = np.bitwise_xor(self.base, shifts[:, 1:, None])            # (K, D, P), as shifted_points
        uniforms = np.multiply(uniforms, 2.0 ** -SOBOL_BITS)
        uniforms += 2.0 ** -(SOBOL_BITS + 1)
        self.all_normals = torch.special.ndtri(torch.from_numpy(uniforms)).numpy()
        self.ranks, self.all_scaled, self.bits = first_coordinate_order(shifts[:, 0], self.num, self.dim)
        self.next, self.frames = 0, frames

    def normals(self) -> torch.Tensor:
        """This frame's normals as a tensor ``(D, 1, P)`` (the tensor move's)."""
        return torch.from_numpy(self.normal_rows).unsqueeze(1)


@functools.lru_cache(maxsize=32)
def _cell_numbers(m: int) -> np.ndarray:
    numbers = np.arange(1 << m, dtype=np.int64)
    numbers.flags.writeable = False
    return numbers


__all__ = ["coordinate_points", "digital_shift", "hilbert_index", "hilbert_order", "hilbert_order_array",
           "first_coordinate_order", "row_shift", "rqmc_uniforms", "shifted_points", "sorted_points",
           "stable_argsort", "StreamPoints"]
