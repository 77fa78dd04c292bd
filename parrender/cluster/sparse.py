"""Sparse images as IceT keeps them: run-length encoding of background pixels, composited without decompressing.

A :class:`SparseImage` covers the pixel range ``[start, end)`` of a frame flattened row-major (top-down
rows, so a range may start and end mid-row: binary-swap and radix-k halve images by pixel count, as
IceT does). It is a sequence of runs, each ``(inactive, active)``: that many background pixels, then
that many pixels with geometry, whose colour and depth follow in ``color`` and ``depth`` (active
pixels only). A pixel is active when its depth is below the far value (1.0 for float32, 65535 for
unorm16), the same rule that makes the serial kernel take the background there.

Kernels (numba, ``cache=True``, one specialisation per depth dtype):

* :func:`encode` from a dense frame, visiting only the ROI's pixels (everything outside is background);
* :func:`split` into contiguous sub-ranges (the pieces a rank sends);
* :func:`merge` of two sparse images of the same range straight from their runs (depth-min; the
  *front* image wins ties, so merging in ascending rank order gives the serial kernel's result);
* :func:`decode_into` a dense frame, where inactive pixels become the background.

``to_bytes``/``from_bytes`` give the one wire format (a 48-byte header, runs, colours, depths; the
views into a received buffer are zero-copy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from parrender.parallel.pixels import UNORM16_FAR

_MAGIC = 0x50525345  # "ESRP": catches a message of the wrong kind before any kernel reads it
_HEADER = 6  # int64 words: magic, start, end, runs, active pixels, depth itemsize
DEPTH_FAR = {np.dtype(np.float32): np.float32(1.0), np.dtype(np.uint16): np.uint16(UNORM16_FAR)}
"""The background depth of each depth dtype."""


def far_value(dtype) -> np.generic:
    """The background depth of ``dtype`` (float32: 1.0, uint16: 65535); ValueError for others."""
    try:
        return DEPTH_FAR[np.dtype(dtype)]
    except KeyError:
        raise ValueError(f"depth dtype must be float32 or uint16, got {np.dtype(dtype)}") from None


@dataclass(frozen=True)
class SparseImage:
    """Run-length-encoded pixels ``[start, end)`` of a flattened frame (see the module docstring).

    ``runs`` (R, 2) int32 ``(inactive, active)`` pairs summing to ``end - start``; ``color`` (A,)
    uint32 and ``depth`` (A,) float32/uint16 hold the A active pixels in order.
    """

    start: int
    end: int
    runs: np.ndarray
    color: np.ndarray
    depth: np.ndarray

    @property
    def pixels(self) -> int:
        """How many pixels the image covers."""
        return self.end - self.start

    @property
    def active(self) -> int:
        """How many of them are active (not background)."""
        return int(self.color.shape[0])

    @property
    def nbytes(self) -> int:
        """Its size on the wire (:meth:`to_bytes`)."""
        return 8 * _HEADER + self.runs.nbytes + self.color.nbytes + self.depth.nbytes

    def to_bytes(self) -> np.ndarray:
        """The wire format as one uint8 array: header, runs, colours, depths (4-byte aligned in that order)."""
        out = np.empty(self.nbytes, np.uint8)
        header = out[: 8 * _HEADER].view(np.int64)
        header[:] = (_MAGIC, self.start, self.end, self.runs.shape[0], self.active, self.depth.dtype.itemsize)
        at = 8 * _HEADER
        for part in (self.runs, self.color, self.depth):
            n = part.nbytes
            out[at : at + n] = part.reshape(-1).view(np.uint8)
            at += n
        return out

    @classmethod
    def from_bytes(cls, data) -> SparseImage:
        """The image in a buffer written by :meth:`to_bytes` (views into it; ValueError if it is not one)."""
        buf = np.frombuffer(data, np.uint8)
        if buf.size < 8 * _HEADER:
            raise ValueError(f"sparse image message of {buf.size} bytes is shorter than its header")
        magic, start, end, n_runs, n_active, itemsize = (int(v) for v in buf[: 8 * _HEADER].view(np.int64))
        dtype = {4: np.float32, 2: np.uint16}.get(itemsize)
        expected = 8 * _HEADER + 8 * n_runs + 4 * n_active + itemsize * n_active if dtype else -1
        if (
            magic != _MAGIC
            or dtype is None
            or n_runs < 0
            or n_active < 0
            or end < start
            or buf.size != expected
        ):
            raise ValueError("message is not a sparse image (bad header or size)")
        at = 8 * _HEADER
        runs = buf[at : at + 8 * n_runs].view(np.int32).reshape(n_runs, 2)
        at += 8 * n_runs
        color = buf[at : at + 4 * n_active].view(np.uint32)
        at += 4 * n_active
        depth = buf[at : at + itemsize * n_active].view(dtype)
        return cls(start, end, runs, color, depth)

    def check(self) -> None:
        """ValueError unless the runs are non-negative, sum to the range and match the active pixels."""
        runs = self.runs.astype(np.int64)
        if runs.size and runs.min() < 0:
            raise ValueError("sparse image has a negative run")
        if int(runs.sum()) != self.pixels or int(runs[:, 1].sum() if runs.size else 0) != self.active:
            raise ValueError("sparse image runs do not add up to its range and active pixels")
        if self.depth.shape[0] != self.active:
            raise ValueError("sparse image has different numbers of colours and depths")


def empty(start: int, end: int, depth_dtype) -> SparseImage:
    """A sparse image of ``[start, end)`` with nothing but background."""
    runs = np.array([[end - start, 0]], np.int32) if end > start else np.zeros((0, 2), np.int32)
    return SparseImage(start, end, runs, np.zeros(0, np.uint32), np.zeros(0, np.dtype(depth_dtype)))


# ----------------------------------------------------------------------------------------------
# kernels
# ----------------------------------------------------------------------------------------------


@nb.njit(cache=True, nogil=True)
def _encode_kernel(color, depth, width, start, end, rx, ry, rw, rh, far, order, runs, out_c, out_d):
    # Row by row; only ROI columns are read, everything else extends the current inactive run. Inside
    # the ROI two tight scans find the next active span and its end, and the span's colour and depth
    # are copied in one contiguous loop each (no per-pixel branch around the stores). Pixel p of the
    # range lies in row p // width of the *encoded* order; order[row] is the frame row it is read from.
    n_runs = 0
    n_act = 0
    inactive = 0
    active = 0
    p = start
    while p < end:
        y = p // width
        row_end = min(end, (y + 1) * width)
        src = order[y]
        off = (src - y) * width  # encoded index + off = frame index
        if src < ry or src >= ry + rh or rw <= 0:
            seg_a = row_end
            seg_b = row_end
        else:
            seg_a = min(max(y * width + rx, p), row_end)
            seg_b = min(max(y * width + rx + rw, p), row_end)
        q = p
        while True:
            # background up to the next active pixel (or the row's end)
            z = q
            if q < seg_a:
                z = seg_a
            while z < seg_b and depth[z + off] >= far:
                z += 1
            if z >= seg_b:
                z = row_end
            if z > q:
                if active > 0:
                    runs[n_runs, 0] = inactive
                    runs[n_runs, 1] = active
                    n_runs += 1
                    inactive = 0
                    active = 0
                inactive += z - q
            if z >= row_end:
                break
            e = z
            while e < seg_b and depth[e + off] < far:
                e += 1
            m = e - z
            dc = out_c[n_act : n_act + m]
            dd = out_d[n_act : n_act + m]
            sc = color[z + off : e + off]
            sd = depth[z + off : e + off]
            for j in range(m):
                dc[j] = sc[j]
            for j in range(m):
                dd[j] = sd[j]
            n_act += m
            active += m
            q = e
        p = row_end
    if inactive > 0 or active > 0:
        runs[n_runs, 0] = inactive
        runs[n_runs, 1] = active
        n_runs += 1
    return n_runs, n_act


def encode(
    color: np.ndarray,
    depth: np.ndarray,
    roi: tuple[int, int, int, int],
    start: int = 0,
    end: int | None = None,
    row_order: np.ndarray | None = None,
) -> SparseImage:
    """Run-length encode pixels ``[start, end)`` of a dense (H, W) frame, reading only inside ``roi``.

    ``color`` uint32 and ``depth`` float32/uint16 of the same shape; ``roi = (x, y, w, h)`` must hold
    every active pixel (pixels outside it are taken as background unread). ``row_order`` (H,) int64, a
    permutation of the rows: the image is encoded as if row i of the frame were ``row_order[i]``
    (:func:`interlace_order`); decoding then gives the rows in that order.
    """
    h, w = depth.shape
    end = h * w if end is None else end
    if not 0 <= start <= end <= h * w:
        raise ValueError(f"pixel range [{start}, {end}) outside a {w}x{h} frame")
    far = far_value(depth.dtype)
    x, y, rw, rh = (int(v) for v in roi)
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + rw, w), min(y + rh, h)
    rw, rh = max(x1 - x0, 0), max(y1 - y0, 0)
    n = end - start
    # worst case: every pixel of the ROI active, alternating runs; np.empty leaves untouched pages unmapped
    cap_px = min(n, rw * rh)
    runs = np.empty((min(n, cap_px + rh + 2) + 1, 2), np.int32)
    out_c = np.empty(cap_px, np.uint32)
    out_d = np.empty(cap_px, depth.dtype)
    order = _order_or_identity(row_order, h)
    n_runs, n_act = _encode_kernel(
        color.reshape(-1), depth.reshape(-1), w, start, end, x0, y0, rw, rh, far, order, runs, out_c, out_d
    )
    # views, not copies: the untouched tail of the worst-case buffers was never faulted in
    return SparseImage(start, end, runs[:n_runs], out_c[:n_act], out_d[:n_act])


@nb.njit(cache=True, nogil=True)
def _split_kernel(runs, bounds, start, run_ptr, px_ptr, out_runs):
    # For each piece [bounds[i], bounds[i+1]): its runs into out_runs[run_ptr[i]:...], the index of its
    # first active pixel in px_ptr[i]; returns the run count of every piece in run_ptr[i+1] - run_ptr[i].
    k = bounds.shape[0] - 1
    r = 0
    pos = start  # frame pixel where run r (its inactive part) begins
    off = 0  # pixels of run r already handed to earlier pieces
    act = 0  # active pixels before run r's active part, plus those of it already handed out
    n_out = 0
    for i in range(k):
        lo = bounds[i]
        hi = bounds[i + 1]
        run_ptr[i] = n_out
        px_ptr[i] = act
        p = lo
        while p < hi:
            ina = runs[r, 0]
            ac = runs[r, 1]
            total = ina + ac
            remain = total - off
            take = min(remain, hi - p)
            # split `take` pixels starting at offset `off` of run r into inactive/active parts
            a_ina = max(0, min(ina - off, take))
            a_act = take - a_ina
            out_runs[n_out, 0] = a_ina
            out_runs[n_out, 1] = a_act
            n_out += 1
            act += a_act
            off += take
            p += take
            if off == total:
                r += 1
                pos += total
                off = 0
    run_ptr[k] = n_out
    px_ptr[k] = act
    return n_out


def split(image: SparseImage, bounds) -> list[SparseImage]:
    """The image cut at pixel ``bounds`` (ascending, ``bounds[0] == start``, ``bounds[-1] == end``).

    Piece i covers ``[bounds[i], bounds[i + 1])``; its colours and depths are views into the image's.
    """
    b = np.asarray(bounds, np.int64)
    if b[0] != image.start or b[-1] != image.end or np.any(np.diff(b) < 0):
        raise ValueError(f"split bounds {list(b)} do not partition [{image.start}, {image.end})")
    k = b.shape[0] - 1
    out_runs = np.empty((image.runs.shape[0] + k, 2), np.int32)
    run_ptr = np.empty(k + 1, np.int64)
    px_ptr = np.empty(k + 1, np.int64)
    _split_kernel(image.runs, b, image.start, run_ptr, px_ptr, out_runs)
    return [
        SparseImage(
            int(b[i]),
            int(b[i + 1]),
            out_runs[run_ptr[i] : run_ptr[i + 1]],
            image.color[px_ptr[i] : px_ptr[i + 1]],
            image.depth[px_ptr[i] : px_ptr[i + 1]],
        )
        for i in range(k)
    ]


@nb.njit(cache=True, nogil=True)
def _emit_inactive(out_runs, n_out, cur_active, length):
    # Appends `length` background pixels: a new run when the current one already has active pixels.
    if n_out == 0 or cur_active[0] > 0:
        out_runs[n_out, 0] = length
        out_runs[n_out, 1] = 0
        cur_active[0] = 0
        return n_out + 1
    out_runs[n_out - 1, 0] += length
    return n_out


@nb.njit(cache=True, nogil=True)
def _copy_pixels(oc, od, sc, sd):
    n = oc.shape[0]
    for j in range(n):
        oc[j] = sc[j]
    for j in range(n):
        od[j] = sd[j]


@nb.njit(cache=True, nogil=True)
def _merge_kernel(ra, ca, da, rb, cb, db, out_runs, out_c, out_d):
    na = ra.shape[0]
    nb_ = rb.shape[0]
    ia = 0
    ib = 0
    # state of each input: pixels left in the current part and whether that part is active
    a_left = 0
    a_act = False
    a_phase = 1  # 0: inactive part of run ia, 1: active part (start "after" a run to advance into run 0)
    ia = -1
    b_left = 0
    b_act = False
    b_phase = 1
    ib = -1
    pa = 0
    pb = 0
    n_out = 0
    n_px = 0
    cur_active = np.zeros(1, np.int64)
    while True:
        while a_left == 0:
            if a_phase == 0:
                a_phase = 1
                a_left = ra[ia, 1]
                a_act = True
            else:
                ia += 1
                if ia >= na:
                    break
                a_phase = 0
                a_left = ra[ia, 0]
                a_act = False
        while b_left == 0:
            if b_phase == 0:
                b_phase = 1
                b_left = rb[ib, 1]
                b_act = True
            else:
                ib += 1
                if ib >= nb_:
                    break
                b_phase = 0
                b_left = rb[ib, 0]
                b_act = False
        if ia >= na or ib >= nb_:
            break
        n = min(a_left, b_left)
        if not a_act and not b_act:
            n_out = _emit_inactive(out_runs, n_out, cur_active, n)
        else:
            if n_out == 0:
                out_runs[0, 0] = 0
                out_runs[0, 1] = 0
                n_out = 1
            oc = out_c[n_px : n_px + n]
            od = out_d[n_px : n_px + n]
            if a_act and b_act:
                sca = ca[pa : pa + n]
                sda = da[pa : pa + n]
                scb = cb[pb : pb + n]
                sdb = db[pb : pb + n]
                for j in range(n):
                    dA = sda[j]
                    dB = sdb[j]
                    cA = sca[j]
                    cB = scb[j]
                    take = dB < dA  # strictly nearer: on a tie the front (lower-rank) image stays
                    cA = cB if take else cA
                    dA = dB if take else dA
                    oc[j] = cA
                    od[j] = dA
            elif a_act:
                _copy_pixels(oc, od, ca[pa : pa + n], da[pa : pa + n])
            else:
                _copy_pixels(oc, od, cb[pb : pb + n], db[pb : pb + n])
            out_runs[n_out - 1, 1] += n
            cur_active[0] += n
            n_px += n
        if a_act:
            pa += n
        if b_act:
            pb += n
        a_left -= n
        b_left -= n
    return n_out, n_px


def merge(front: SparseImage, back: SparseImage) -> SparseImage:
    """Depth-min of two sparse images of the same range, run by run (``front`` wins equal depths)."""
    if (front.start, front.end) != (back.start, back.end):
        raise ValueError(f"cannot merge pixels [{front.start}, {front.end}) with [{back.start}, {back.end})")
    if front.depth.dtype != back.depth.dtype:
        raise ValueError(f"cannot merge {front.depth.dtype} depth with {back.depth.dtype}")
    if back.active == 0:
        return front
    if front.active == 0:
        return back
    out_runs = np.empty((front.runs.shape[0] + back.runs.shape[0] + 1, 2), np.int32)
    cap = min(front.active + back.active, front.pixels)
    out_c = np.empty(cap, np.uint32)
    out_d = np.empty(cap, front.depth.dtype)
    n_runs, n_px = _merge_kernel(
        front.runs, front.color, front.depth, back.runs, back.color, back.depth, out_runs, out_c, out_d
    )
    return SparseImage(front.start, front.end, out_runs[:n_runs], out_c[:n_px], out_d[:n_px])


@nb.njit(cache=True, nogil=True)
def _decode_kernel(runs, color, out, start, background):
    # sliced views indexed from 0 only: numba then drops its wraparound code and vectorises the loops
    p = start
    a = 0
    for r in range(runs.shape[0]):
        ina = runs[r, 0]
        dst = out[p : p + ina]
        for j in range(ina):
            dst[j] = background
        p += ina
        ac = runs[r, 1]
        dst = out[p : p + ac]
        src = color[a : a + ac]
        for j in range(ac):
            dst[j] = src[j]
        p += ac
        a += ac


def decode_into(image: SparseImage, out: np.ndarray, background: int) -> None:
    """Write the image's pixels into the flattened frame ``out`` (uint32), background where inactive
    (an image encoded with a ``row_order`` lands in that order: the caller puts the rows back)."""
    flat = out.reshape(-1)
    if image.end > flat.shape[0]:
        raise ValueError(f"pixel range ends at {image.end}, frame holds {flat.shape[0]}")
    _decode_kernel(image.runs, image.color, flat, image.start, np.uint32(background))


def interlace_order(height: int) -> np.ndarray:
    """IceT's image interlacing, by rows: the frame rows in bit-reversed order.

    Any contiguous block of 2^j encoded rows then samples the whole frame evenly, so the pieces that
    binary-swap and radix-k cut by pixel count carry about the same share of the geometry, wherever it
    sits on screen (without it the ranks owning the rows through the model do most of the work).
    """
    if height <= 0:
        return np.zeros(0, np.int64)
    bits = max(1, (height - 1).bit_length())
    i = np.arange(1 << bits, dtype=np.int64)
    rev = np.zeros_like(i)
    for b in range(bits):
        rev |= ((i >> b) & 1) << (bits - 1 - b)
    return rev[rev < height]


def _order_or_identity(row_order, h: int) -> np.ndarray:
    if row_order is None:
        return np.arange(h, dtype=np.int64)
    order = np.ascontiguousarray(row_order, np.int64)
    # the kernel reads rows through it unchecked: it must be a permutation
    if order.shape != (h,) or not np.array_equal(np.sort(order), np.arange(h)):
        raise ValueError(f"row_order must be a permutation of the {h} rows")
    return order


def dense(image: SparseImage, background: int) -> tuple[np.ndarray, np.ndarray]:
    """The image's colour and depth as dense 1-D arrays of its range (tests and the lossy path)."""
    color = np.empty(image.pixels, np.uint32)
    shifted = SparseImage(0, image.pixels, image.runs, image.color, image.depth)
    decode_into(shifted, color, background)
    active = np.zeros(image.pixels, bool)
    lengths = image.runs.astype(np.int64).reshape(-1)
    states = np.tile([False, True], image.runs.shape[0])
    active[:] = np.repeat(states, lengths)
    depth = np.full(image.pixels, far_value(image.depth.dtype), image.depth.dtype)
    depth[active] = image.depth
    return color, depth
