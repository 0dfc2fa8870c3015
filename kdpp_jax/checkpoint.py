"""Atomic, verified checkpoints of a (batched) learner state.

A checkpoint ``ckpt-{t:05d}.npz`` (t = iterations completed) holds every leaf of the state pytree
as ``leaf_0000, leaf_0001, ...`` (in ``jax.tree_util.tree_flatten`` order) and a ``meta`` entry:
UTF-8 JSON bytes with the format version, the config dict, t, ``success_at``, the caller's
``extra`` dict and a sha256 over the leaves (dtype, shape and bytes of each) and the rest of the
metadata, so a damaged file is detected rather than resumed from.

Writes go to a temporary file in the same directory, are flushed and fsynced, then renamed onto
the final name with :func:`os.replace` (atomic on POSIX); the directory is fsynced too. Only the
newest :data:`KEEP` checkpoints are kept.

A large leaf is stored packed (format 2, :func:`leaf_layout`): only the smallest leading box
outside which it equals its padding (zeros, or the identity on its last two axes), and of a square
box that is lower triangular or symmetric only the lower triangle. The learner's arrays are padded
to static capacities, so this is most of their bytes: the state of ``configs/arm4.toml``'s ten
seeds after 23 iterations, 696 MB as it is, packs to about 210 MB (README, "Checkpoints").
Every test is on the bits, so a packed leaf reads back bit for bit (NaN, -0.0 included). The
packing streams into the file: a stored array of at most :data:`PACK_PIECE_BYTES` is copied out
whole, a larger one in tiles and rows, so no packed copy of a large leaf is made. Off a CPU a
large leaf is first cut past its padding on the device (:data:`DEVICE_TRIM`), so that only its
leading part is copied to the host; the file is the same.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from kdpp_jax.config import ConfigError

FORMAT_VERSION = 2
#: formats this code reads: 1 (every leaf as it is) and 2 (large leaves packed)
READABLE_FORMATS = (1, 2)
KEEP = 2
#: leaves of fewer bytes are stored as they are
PACK_MIN_BYTES = 1 << 16
#: elements of a leaf compared at a time while packing
PACK_TILE = 1 << 20
#: rows of a triangle written or read at a time, and the side of the tiles compared with their
#: mirrors, for a triangle larger than SMALL_TRIANGLE
PACK_ROWS = 256
#: a triangle of at most this side is gathered in one step (its indices are 16 k^2 / 2 bytes)
SMALL_TRIANGLE = 1024
#: a stored array of at most this many bytes is written as one copy; larger ones in pieces
PACK_PIECE_BYTES = 1 << 26
_NAME = re.compile(r"^ckpt-(\d{5,})\.npz$")


class Checkpoint(NamedTuple):
    state: Any  # the template's pytree type, leaves as jax arrays of the template's dtypes
    iteration: int  # iterations completed
    success_at: list
    extra: dict
    config: dict
    path: Path


def _normalize(config_dict) -> dict:
    """The JSON view of a config (tuples become lists), so stored and live configs compare."""
    return json.loads(json.dumps(config_dict))


#: the ``[algo]`` keys besides ``name`` that KDPP and KLSPI read; the others belong to the grid
#: baselines (DPP, LSPI) and cannot change these learners' results
ALGO_KEYS_READ = {"kdpp": ("num_block_sizes",),
                  "klspi": ("policy_iterations", "ridge", "num_block_sizes")}


def _read_keys(config: dict) -> dict:
    """``config`` without the ``[algo]`` keys its learner does not read (:data:`ALGO_KEYS_READ`),
    so that, e.g., the grid's ``algo.feature_scale`` set in a config file does not stop a KDPP
    run of that file from resuming; DPP and LSPI compare every key."""
    algo = config.get("algo") if isinstance(config, dict) else None
    if not isinstance(algo, dict):
        return config
    read = ALGO_KEYS_READ.get(algo.get("name", "kdpp"))
    if read is None:
        return config
    return {**config, "algo": {k: v for k, v in algo.items() if k == "name" or k in read}}


def _header_bytes(dtype, shape) -> bytes:
    """What the digest hashes before an array's bytes: its dtype and shape (a 0-d array's as one
    element's, as the first format hashed it)."""
    return f"{np.dtype(dtype).str}{tuple(shape) or (1,)};".encode()


def _meta_bytes(meta_without_digest: dict) -> bytes:
    """What the digest hashes after the arrays."""
    return json.dumps(meta_without_digest, sort_keys=True).encode()


def _digest(leaves, meta_without_digest: dict) -> str:
    h = hashlib.sha256()
    for leaf in leaves:
        a = np.ascontiguousarray(leaf)
        h.update(_header_bytes(a.dtype, a.shape))
        # the array's own buffer, not a.tobytes(): the same bytes without a copy (a 7.5 GB DPP
        # factor's copy took a resumed arm10 run from 18.3 to 23.5 GB resident)
        h.update(a.reshape(-1).view(np.uint8))
    h.update(_meta_bytes(meta_without_digest))
    return h.hexdigest()


def _bits(a: np.ndarray) -> np.ndarray:
    """``a``'s bits, as unsigned integers of its item size (C-contiguous, at least 1-D)."""
    a = np.ascontiguousarray(a)
    return a.view(np.dtype(f"u{a.dtype.itemsize}"))


def _as_matrices(a: np.ndarray) -> np.ndarray:
    """``a`` as ``(B, R, C)``: its last two axes (a 1-D leaf as one row), the rest flattened."""
    return a.reshape(1, 1, -1) if a.ndim == 1 else a.reshape(-1, a.shape[-2], a.shape[-1])


def _last_true(flags: np.ndarray) -> int:
    """One past the last True of a mask, read flat (0 if none)."""
    flags = np.asarray(flags).reshape(-1)
    return flags.size - int(np.argmax(flags[::-1])) if flags.any() else 0


def _tiles(nb: int, nr: int, nc: int):
    """``(b0, b1, r0, r1, c0, c1)``: blocks of a ``(B, R, C)`` array in C order, each of at most
    :data:`PACK_TILE` elements (whole matrices, else whole rows, else pieces of a row)."""
    per = max(nr * nc, 1)
    if per <= PACK_TILE:
        bs, rs, cs = PACK_TILE // per, max(nr, 1), max(nc, 1)
    elif nc <= PACK_TILE:
        bs, rs, cs = 1, PACK_TILE // nc, nc
    else:
        bs, rs, cs = 1, 1, PACK_TILE
    for b0 in range(0, nb, bs):
        for r0 in range(0, nr, rs):
            for c0 in range(0, nc, cs):
                yield b0, min(b0 + bs, nb), r0, min(r0 + rs, nr), c0, min(c0 + cs, nc)


def _is_lower(bits: np.ndarray, k: int) -> bool:
    """Every matrix of ``bits`` (B, C, C) zero above the diagonal in its leading k x k block."""
    for b0, b1, r0, r1, _, _ in _tiles(bits.shape[0], k, k):
        if np.triu(bits[b0:b1, r0:r1, :k], r0 + 1).any():
            return False
    return True


def _is_symmetric(bits: np.ndarray, k: int) -> bool:
    """Every matrix of ``bits`` (B, C, C) symmetric in its leading k x k block, bit for bit."""
    nb = bits.shape[0]
    if k * k <= PACK_TILE:
        step = PACK_TILE // (k * k)
        return all(np.array_equal(t, np.swapaxes(t, 1, 2))
                   for t in (bits[b0:b0 + step, :k, :k] for b0 in range(0, nb, step)))
    n = PACK_ROWS
    return all(np.array_equal(bits[b, r0:min(r0 + n, k), c0:min(c0 + n, k)],
                              bits[b, c0:min(c0 + n, k), r0:min(r0 + n, k)].T)
               for b in range(nb) for r0 in range(0, k, n) for c0 in range(0, r0 + 1, n))


def leaf_layout(a: np.ndarray, pad: str | None = None, shape=None) -> dict | None:
    """How :func:`save_checkpoint` stores the leaf ``a``: None for as it is (a small or exotic
    leaf, or one with nothing to trim), else ``{"shape", "pad", "box", "triangle"}``.

    With ``shape``, ``a`` is the leading part of a leaf of that shape that equals the padding
    ``pad`` everywhere else (a leaf :func:`_trimmed_on_device` trimmed), and the layout is the
    whole leaf's.

    ``pad`` is what ``a`` equals outside its leading box ``a[:box[0], :box[1], ...]``: ``"zeros"``,
    or ``"eye"`` (the identity on the last two axes, tried for a square leaf whose last element is
    1: the dictionary's factor is the identity on its padding). ``triangle`` is ``"lower"`` or
    ``"symmetric"`` where the box is square on the last two axes and every matrix in it is lower
    triangular (the factor, its inverse) or symmetric (``P P^T``); then only each lower triangle is
    stored. Every comparison is on the bits, a tile of at most :data:`PACK_TILE` elements at a
    time, so no mask of the leaf's size is made."""
    full = tuple(a.shape if shape is None else shape)
    if (a.ndim == 0 or int(np.prod(full)) * a.dtype.itemsize < PACK_MIN_BYTES
            or a.dtype.kind not in "biuf" or a.dtype.itemsize not in (1, 2, 4, 8)):
        return None
    bits = _as_matrices(_bits(a))
    nb, nr, nc = bits.shape
    square = a.ndim >= 2 and full[-2] == full[-1]
    one = _bits(np.ones(1, a.dtype))[0]
    if pad is None:
        pad = "eye" if square and bits[-1, -1, -1] == one else "zeros"
    rows_any = np.zeros((nb, nr), bool)
    cols_any = np.zeros(nc, bool)
    for b0, b1, r0, r1, c0, c1 in _tiles(nb, nr, nc):
        tile = bits[b0:b1, r0:r1, c0:c1]
        differ = tile != 0
        if pad == "eye":  # the tile's stretch of the diagonal
            d = np.arange(max(r0, c0), min(r1, c1))
            differ[:, d - r0, d - c0] = tile[:, d - r0, d - c0] != one
        rows_any[b0:b1, r0:r1] |= differ.any(axis=2)
        cols_any[c0:c1] |= differ.any(axis=(0, 1))
    if a.ndim == 1:
        box = [_last_true(cols_any)]
    else:
        lead = rows_any.any(axis=1).reshape(a.shape[:-2])
        box = [_last_true(lead.any(axis=tuple(j for j in range(lead.ndim) if j != i)))
               for i in range(lead.ndim)]
        box += [_last_true(rows_any.any(axis=0)), _last_true(cols_any)]
    triangle = None
    if square:  # (the padding is both lower triangular and symmetric)
        k = box[-1] = box[-2] = max(box[-2], box[-1])
        if k > 1:
            triangle = ("lower" if _is_lower(bits, k)
                        else "symmetric" if _is_symmetric(bits, k) else None)
    if box == list(full) and triangle is None:
        return None
    return {"shape": list(full), "pad": pad, "box": box, "triangle": triangle}


def _stored_shape(layout: dict) -> tuple:
    box = layout["box"]
    if layout["triangle"] is None:
        return tuple(box)
    return (*box[:-2], box[-1] * (box[-1] + 1) // 2)


def _packed_pieces(a: np.ndarray, layout: dict | None):
    """The stored array of leaf ``a`` under ``layout``, in C order, as contiguous pieces: the
    whole of it where it is at most :data:`PACK_PIECE_BYTES` (and a triangle's side at most
    :data:`SMALL_TRIANGLE`), else a tile, a row or a block of :data:`PACK_ROWS` triangle rows at
    a time; an unpacked leaf, and whole rows of a box, as slices of the leaf's own memory."""
    a = np.ascontiguousarray(a)  # (the host leaves are; a copy only for another order)
    box = None if layout is None else layout["box"]
    sub = a if layout is None else a[tuple(slice(0, n) for n in box)]
    if layout is None or a.ndim == 1:  # contiguous: slices of its own bytes
        flat = sub.reshape(-1).view(np.uint8)
        for i in range(0, flat.size, PACK_PIECE_BYTES):
            yield flat[i:i + PACK_PIECE_BYTES]
        return
    k = box[-1]
    if layout["triangle"] is None and sub.nbytes <= PACK_PIECE_BYTES:
        yield np.ascontiguousarray(sub)
    elif layout["triangle"] is not None and sub.nbytes <= PACK_PIECE_BYTES and k <= SMALL_TRIANGLE:
        rows, cols = np.tril_indices(k)
        yield sub[..., rows, cols]
    else:
        nr, nc = box[-2], box[-1]
        for idx in np.ndindex(*box[:-2]):
            m = a[idx]
            if layout["triangle"] is not None:
                for r0 in range(0, nr, PACK_ROWS):
                    yield np.concatenate([m[i, :i + 1] for i in range(r0, min(r0 + PACK_ROWS, nr))])
                continue
            for _, _, r0, r1, c0, c1 in _tiles(1, nr, nc):
                # a slice of the leaf's memory where the tile's rows are whole or one, else a copy
                yield np.ascontiguousarray(m[r0:r1, c0:c1])


def _unpack(stored: np.ndarray, layout: dict) -> np.ndarray:
    """The leaf :func:`_packed_pieces` stored as ``stored`` under ``layout``, bit for bit."""
    shape = tuple(layout["shape"])
    out = np.zeros(shape, stored.dtype)
    if layout["pad"] == "eye":
        diag = np.arange(shape[-1])
        out[..., diag, diag] = 1
    box = layout["box"]
    sub = out[tuple(slice(0, n) for n in box)]
    if layout["triangle"] is None:
        sub[...] = stored
        return out
    k = box[-1]
    if k <= SMALL_TRIANGLE:
        rows, cols = np.tril_indices(k)
        sub[..., rows, cols] = stored
        if layout["triangle"] == "symmetric":
            sub[..., cols, rows] = stored
        return out
    for idx in np.ndindex(*box[:-2]):
        m, packed, at = out[idx], stored[idx], 0
        for i in range(k):
            m[i, :i + 1] = packed[at:at + i + 1]
            at += i + 1
        if layout["triangle"] == "symmetric":
            for r0 in range(0, k, PACK_ROWS):
                rows = m[r0:r0 + PACK_ROWS, :k]
                upper = np.triu(np.ones(rows.shape, bool), r0 + 1)
                rows[upper] = m[:k, r0:r0 + PACK_ROWS].T[upper]
    return out


def _write_npz(f, leaves, layouts, meta: dict) -> None:
    """Writes the leaves (packed by ``layouts``) and then ``meta``, with its ``sha256`` over the
    stored arrays as :func:`_digest` computes it, as an uncompressed ``.npz`` (what
    :func:`numpy.savez` writes, read by :func:`numpy.load`)."""
    h = hashlib.sha256()
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for i, (a, layout) in enumerate(zip(leaves, layouts)):
            shape = a.shape if layout is None else _stored_shape(layout)
            with zf.open(f"leaf_{i:04d}.npy", "w", force_zip64=True) as fid:
                np.lib.format.write_array_header_2_0(fid, {
                    "descr": np.lib.format.dtype_to_descr(a.dtype), "fortran_order": False,
                    "shape": tuple(shape)})
                h.update(_header_bytes(a.dtype, shape))
                for piece in _packed_pieces(a, layout):
                    piece = piece.reshape(-1).view(np.uint8)
                    fid.write(piece)
                    h.update(piece)
        h.update(_meta_bytes(meta))
        meta["sha256"] = h.hexdigest()
        with zf.open("meta.npy", "w", force_zip64=True) as fid:
            np.lib.format.write_array(fid, np.frombuffer(json.dumps(meta).encode(), np.uint8))


def checkpoint_path(directory, iteration: int) -> Path:
    return Path(directory) / f"ckpt-{iteration:05d}.npz"


def list_checkpoints(directory) -> list[tuple[int, Path]]:
    """``(iteration, path)`` of every checkpoint in ``directory``, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for p in directory.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path, write) -> None:
    """Calls ``write(binary_file)`` on a temporary file beside ``path``, flushes and fsyncs it, then
    renames it onto ``path`` (atomic on POSIX) and fsyncs the directory. A failed write leaves
    ``path`` as it was."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


class Trimmed(NamedTuple):
    """A host leaf copied without its padding: ``box`` is the leaf's leading part, and the leaf
    (of ``shape``) equals its padding ``pad`` (``"zeros"`` or ``"eye"``) everywhere else."""
    box: np.ndarray
    shape: tuple
    pad: str


#: whether a checkpoint's large leaves lose their padding on the device before their copy to the
#: host, by JAX backend (others: True). Off a CPU the copy is the cost: ten hand seeds' state is
#: about 9 GB, mostly padding, and ``jax.device_get`` of it took about 4 s after each 5.2 s
#: iteration on an H200 (docs/performance.md, "Checkpoints"); on the CPU the host leaves are the
#: device buffers themselves, with nothing to copy, and the pass costs (ten arm4 seeds' synthetic
#: state written in 1.05 against 0.76 s on the 2-core AMD EPYC, `bench_checkpoint.py --device`)
DEVICE_TRIM = {"cpu": False}
#: leaves of fewer bytes are copied as they are
TRIM_MIN_BYTES = 1 << 22
#: a trimmed leaf keeps a multiple of this many rows and columns (few shapes, so few slicing
#: programs), the exact box is found on the host as for any leaf
TRIM_UNIT = 256
#: a leaf is cut where the part kept is at most this fraction of it (else copied whole: the cut
#: would save little). The cut leaves are copied one at a time, so the cut holds at most one
#: leaf's kept part beside the state on the device. 0.9, measured: ten arm4 seeds' synthetic
#: state at 1500 of 2048 points (every square leaf 0.56 of its size after the cut) copied in
#: 0.41 s (H100) and 0.44 s (H200) cut at 0.9 against 0.60-0.63 and 0.68-0.81 s whole, where 0.5
#: copied every leaf whole (`bench_checkpoint.py --device --trim-max-fraction`, docs/performance.md)
TRIM_MAX_FRACTION = 0.9


def _padding_extents(x):
    """``[rows, cols, eye]`` of the device array ``x`` (at least 1-D), as :func:`leaf_layout`
    sees it: ``x`` equals its padding (the identity on its last two axes where it is square and
    its last element is 1, else zeros) outside its first ``rows`` x ``cols`` on its last two axes
    (a 1-D ``x``: outside its first ``cols``); compared on the bits."""
    import jax.numpy as jnp
    from jax import lax

    u = jnp.dtype(f"uint{8 * x.dtype.itemsize}")
    bits = lax.bitcast_convert_type(x, u)
    bits = bits.reshape(1, 1, -1) if x.ndim == 1 else bits.reshape(-1, *x.shape[-2:])
    _, nr, nc = bits.shape
    one = lax.bitcast_convert_type(jnp.ones((), x.dtype), u)
    eye = jnp.bool_(False)
    pad = jnp.zeros((), u)
    if x.ndim >= 2 and nr == nc:
        eye = bits[-1, -1, -1] == one
        diagonal = lax.broadcasted_iota(jnp.int32, (nr, nc), 0) == lax.broadcasted_iota(
            jnp.int32, (nr, nc), 1)
        pad = jnp.where(eye & diagonal, one, pad)
    differ = bits != pad

    def extent(flags):
        return jnp.max(jnp.where(flags, jnp.arange(1, flags.size + 1), 0))

    return jnp.stack([extent(differ.any(axis=(0, 2))), extent(differ.any(axis=(0, 1))),
                      eye.astype(jnp.int32)])


@functools.cache
def _padding_extents_jit():
    import jax

    return jax.jit(_padding_extents)


def host_copies(leaves) -> list:
    """The leaves on the host, whole, as numpy arrays (one ``jax.device_get`` for all)."""
    import jax

    return [np.asarray(x) for x in jax.device_get(list(leaves))]


def _trimmed_on_device(leaves) -> list:
    """The host copies of ``leaves``: each large device leaf copied as its leading part past its
    padding on its last two axes (rounded up to :data:`TRIM_UNIT`), as a :class:`Trimmed`, where
    that part is at most :data:`TRIM_MAX_FRACTION` of it; the rest as they are. One pass over
    each leaf on the device, then the cut leaves copied one at a time (so that one cut part at a
    time is held there besides the state) and the rest in one copy."""
    import jax

    which = [i for i, x in enumerate(leaves)
             if isinstance(x, jax.Array) and x.ndim >= 1 and x.size > 0
             and x.dtype.kind in "iuf" and x.dtype.itemsize in (1, 2, 4, 8)
             and x.nbytes >= max(TRIM_MIN_BYTES, PACK_MIN_BYTES)]  # (smaller: stored whole)
    extents = jax.device_get([_padding_extents_jit()(leaves[i]) for i in which])

    def kept(n, size):
        return min(size, max(1, -(-int(n) // TRIM_UNIT)) * TRIM_UNIT)

    host = {}
    for i, (rows, cols, eye) in zip(which, extents):
        x = leaves[i]
        if x.ndim == 1:
            box = (kept(cols, x.shape[0]),)
        elif x.shape[-2] == x.shape[-1]:
            box = (kept(max(rows, cols), x.shape[-1]),) * 2
        else:
            box = (kept(rows, x.shape[-2]), kept(cols, x.shape[-1]))
        if np.prod(box) <= TRIM_MAX_FRACTION * np.prod(x.shape[-len(box):]):
            part = np.asarray(jax.device_get(x[(Ellipsis, *(slice(0, n) for n in box))]))
            host[i] = Trimmed(part, tuple(x.shape), "eye" if eye else "zeros")
    rest = [i for i in range(len(leaves)) if i not in host]
    host.update(zip(rest, host_copies(leaves[i] for i in rest)))
    return [host[i] for i in range(len(leaves))]


def _layout_of(leaf) -> dict | None:
    """:func:`leaf_layout` of a host leaf or a :class:`Trimmed` one (never None for those: they
    are large, of a packed kind and cut)."""
    if isinstance(leaf, Trimmed):
        return leaf_layout(leaf.box, leaf.pad, leaf.shape)
    return leaf_layout(leaf)


def _snapshot(state, iteration: int, success_at, extra: dict, config_dict) -> tuple:
    """``(leaves, meta)``: the state's leaves on the host (``jax.tree_util.tree_flatten`` order;
    a large one as a :class:`Trimmed` where :data:`DEVICE_TRIM` says so) and the checkpoint's
    metadata as JSON values, so later changes to the caller's lists are not in it."""
    import jax

    leaves = jax.tree_util.tree_flatten(state)[0]
    copy = _trimmed_on_device if DEVICE_TRIM.get(jax.default_backend(), True) else host_copies
    leaves = copy(leaves)
    return leaves, {
        "format_version": FORMAT_VERSION,
        "iteration": int(iteration),
        "success_at": [None if s is None else int(s) for s in success_at],
        "extra": _normalize(extra),
        "config": _normalize(config_dict),
        "num_leaves": len(leaves),
    }


def _write_checkpoint(directory, leaves: list, meta: dict) -> Path:
    """Packs and writes host ``leaves`` with ``meta`` atomically, then keeps the newest
    :data:`KEEP` checkpoints and removes temporaries of killed writes."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    layouts = [_layout_of(a) for a in leaves]
    leaves = [a.box if isinstance(a, Trimmed) else a for a in leaves]
    meta = dict(meta, layout=layouts)
    final = checkpoint_path(directory, meta["iteration"])
    write_atomic(final, lambda f: _write_npz(f, leaves, layouts, meta))
    for _, old in list_checkpoints(directory)[:-KEEP]:
        try:
            old.unlink()
        except OSError:
            pass
    for p in directory.glob(".ckpt-*.tmp"):  # left by a process killed mid-write
        try:
            p.unlink()
        except OSError:
            pass
    return final


def save_checkpoint(directory, state, iteration: int, success_at, extra: dict, config_dict) -> Path:
    """Writes ``state`` after ``iteration`` completed iterations; returns the checkpoint's path."""
    return _write_checkpoint(directory, *_snapshot(state, iteration, success_at, extra,
                                                   config_dict))


class CheckpointWriter:
    """:func:`save_checkpoint` that can write in the background.

    With ``background``, :meth:`save` takes the state's host copy and its metadata at once and
    packs, hashes and writes them on a thread while the caller goes on (the next iteration). Meant
    for a state that ``jax.device_get`` copies off a GPU: on the CPU the host leaves are the
    device buffers themselves, which would then stay referenced through the next iteration and
    cost it its donation (a second state in memory), so there it writes in the foreground
    (:data:`BACKGROUND`). One write at a time, in order, so at most one host copy is held: a
    :meth:`save` first waits for the one before, or with ``skip_if_busy`` returns False without
    taking a copy while it is still being written (the training loop's checkpoints due mid-run,
    so that iterations faster than a write, such as ten arm seeds' on a GPU, never wait for one;
    the last iteration's and a signal's are always written). :meth:`wait` returns once the last
    write is on disk and raises its error if it failed; ``on_saved(iteration)`` is called after
    each write."""

    def __init__(self, background: bool = False, on_saved=None):
        self.background = background
        self.on_saved = on_saved
        self._thread = None
        self._error = None

    @property
    def busy(self) -> bool:
        """A write is still in progress on the thread."""
        return self._thread is not None and self._thread.is_alive()

    def save(self, directory, state, iteration: int, success_at, extra: dict, config_dict,
             skip_if_busy: bool = False) -> bool:
        """Writes (or starts writing) ``state`` as :func:`save_checkpoint` does; False where it
        skipped it (``skip_if_busy`` while a write is in progress)."""
        import threading

        if skip_if_busy and self.busy:
            return False
        self.wait()
        job = (directory, *_snapshot(state, iteration, success_at, extra, config_dict))
        if not self.background:
            self._write(*job)
            return True
        self._thread = threading.Thread(target=self._write_noting_error, args=job,
                                        name="kdpp-checkpoint", daemon=True)
        self._thread.start()
        return True

    def _write(self, directory, leaves, meta):
        _write_checkpoint(directory, leaves, meta)
        if self.on_saved is not None:
            self.on_saved(meta["iteration"])

    def _write_noting_error(self, *job):
        try:
            self._write(*job)
        except BaseException as e:  # raised again by wait(), in the caller's thread
            self._error = e

    def wait(self, quiet: bool = False) -> None:
        """Returns once the write in progress, if any, is on disk; raises its error, or with
        ``quiet`` (while another error is on its way) prints it as a warning."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            error, self._error = self._error, None
            if not quiet:
                raise error
            print(f"kdpp-train: warning: a checkpoint could not be written "
                  f"({type(error).__name__}: {error})", file=sys.stderr, flush=True)

    def abandon(self) -> None:
        """Stops waiting for the write in progress (its thread ends with the process, leaving at
        most a temporary file; the newest whole checkpoint stays as it was)."""
        self._thread = None
        self._error = None


#: whether :class:`CheckpointWriter` writes in the background, by JAX backend (others: True)
BACKGROUND = {"cpu": False}


def _read(path: Path):
    """``(meta, leaves)`` of a checkpoint; raises ``ValueError`` when it is damaged."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            n = int(meta["num_leaves"])
            leaves = [z[f"leaf_{i:04d}"] for i in range(n)]
    except Exception as e:  # truncated zip, bad CRC, missing entry, bad JSON, ...
        raise ValueError(f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__)
    if meta.get("format_version") not in READABLE_FORMATS:
        raise ValueError(f"format version {meta.get('format_version')!r}, expected one of "
                         f"{READABLE_FORMATS}")
    stored = meta.pop("sha256", None)
    if stored != _digest(leaves, meta):
        raise ValueError("checksum mismatch")
    layouts = meta.get("layout") or [None] * n
    try:
        for i, layout in enumerate(layouts):  # one at a time: each packed array freed in turn
            if layout is not None:
                leaves[i] = _unpack(leaves[i], layout)
    except Exception as e:  # a layout that does not fit its array
        raise ValueError(f"unreadable packed leaf ({type(e).__name__}: {e})".splitlines()[0])
    return meta, leaves


def code_defaults() -> dict:
    """The JSON view of every config section's defaults in this code (all but ``env``)."""
    import dataclasses

    from kdpp_jax.config import AlgoConfig, RunConfig
    from kdpp_jax.learner import LearnerConfig

    return _normalize({"kdpp": dataclasses.asdict(LearnerConfig()),
                       "run": dataclasses.asdict(RunConfig()),
                       "algo": dataclasses.asdict(AlgoConfig())})


def _first_difference(a, b, prefix="", defaults=None):
    """The dotted key of the first difference between two JSON values, or None.

    A key that ``a`` (a checkpoint's config) lacks is no difference where ``b`` holds it at its
    value in ``defaults``: a key added to the code since the checkpoint was written, whose
    default gives the results of the code before it (the rule for new keys here)."""
    defaults = defaults if isinstance(defaults, dict) else {}
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            key = f"{prefix}.{k}" if prefix else str(k)
            if k not in a and k in defaults and defaults[k] == b[k]:
                continue
            if k not in a or k not in b:
                return key
            d = _first_difference(a[k], b[k], key, defaults.get(k))
            if d is not None:
                return d
        return None
    return None if a == b else (prefix or "<config>")


def config_difference(saved: dict, config_dict: dict) -> str | None:
    """The dotted key of the first difference between the config a run was written with and
    ``config_dict``, or None: a key added to the code since, left at its default, is none."""
    return _first_difference(_read_keys(_normalize(saved)), _read_keys(_normalize(config_dict)),
                             defaults=code_defaults())


def _lookup(config: dict, dotted: str):
    node = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return "<missing>"
        node = node[part]
    return node


def load_latest_checkpoint(directory, template_state, config_dict, force: bool = False,
                           stream=None) -> Checkpoint | None:
    """The newest checkpoint in ``directory`` that reads and verifies, restored into the treedef
    and dtypes of ``template_state``; None when there is none.

    A damaged checkpoint is skipped with a one-line warning on ``stream`` (stderr). A checkpoint
    written with a config other than ``config_dict`` raises :class:`ConfigError` naming the first
    differing key, unless ``force``; a checkpoint whose arrays do not fit the template (e.g. another
    number of seeds or another capacity) raises :class:`ConfigError` even with ``force``.
    """
    import jax
    import jax.numpy as jnp

    stream = sys.stderr if stream is None else stream
    want, defaults = _normalize(config_dict), code_defaults()
    for _, path in reversed(list_checkpoints(directory)):
        try:
            meta, leaves = _read(path)
        except ValueError as e:
            print(f"kdpp-train: warning: skipping damaged checkpoint {path} ({e})", file=stream,
                  flush=True)
            continue
        key = _first_difference(_read_keys(meta["config"]), _read_keys(want), defaults=defaults)
        if key is not None and not force:
            raise ConfigError(
                f"checkpoint {path} was written with another config: {key} is "
                f"{json.dumps(_lookup(meta['config'], key))} there and {json.dumps(_lookup(want, key))} "
                "here (pass --force to resume anyway)")
        t_leaves, treedef = jax.tree_util.tree_flatten(template_state)
        if len(t_leaves) != len(leaves):
            raise ConfigError(f"checkpoint {path} holds {len(leaves)} arrays, the learner state "
                              f"{len(t_leaves)}: it cannot be resumed with this code")
        restored = []
        for i, (t, a) in enumerate(zip(t_leaves, leaves)):
            if tuple(np.shape(t)) != a.shape:
                raise ConfigError(
                    f"checkpoint {path} does not fit this config: array {i} has shape {a.shape}, "
                    f"the learner state {tuple(np.shape(t))} (seeds or capacities differ)")
            restored.append(jnp.asarray(a.astype(np.dtype(t.dtype), copy=False)))
        return Checkpoint(
            state=jax.tree_util.tree_unflatten(treedef, restored),
            iteration=int(meta["iteration"]),
            success_at=list(meta["success_at"]),
            extra=meta["extra"],
            config=meta["config"],
            path=path,
        )
    return None
