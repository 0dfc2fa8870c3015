"""Approximate action preferences Psi(s, a) = sum_m alpha_m k([s, a], x~_m) (Eq. 12).

Because the kernel is a product of a state and an action factor, the preferences of every action at
once factor exactly:

    Psi(s, .) = K_s(s, D_s) @ (alpha * K_a(A, D_a))^T          (N, M) @ (M, |A|) -> (N, |A|)

so the cost is one state Gram matrix and one matmul; the ``(N * |A|) x M`` kernel between every
(state, action) pair and the dictionary is never materialised. :func:`action_preferences_direct`
evaluates the kernel on concatenated [s, a] vectors and is kept only as a reference and benchmark
baseline.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from kdpp_jax.dictionary import Dictionary, run_concrete
from kdpp_jax.kernels import HIGHEST, KernelParams, action_gram, product_gram, state_gram


class ActionWeights(NamedTuple):
    """``alpha * K_a(A, D_a)``: the action factor folded into the dual weights, ``(|A|, C)``."""

    weights: jax.Array


def action_weights(d: Dictionary, alpha, action_codes, params: KernelParams, precision=HIGHEST):
    """Precomputes ``(alpha * mask) * K_a(A, D_a)`` once per policy, ``(|A|, C)``."""
    ka = action_gram(action_codes, d.actions, params, precision)  # (A, C)
    return ActionWeights(ka * jnp.where(d.mask, alpha, 0.0)[None, :])


def preferences_from_weights(states, d: Dictionary, w: ActionWeights, params, precision=HIGHEST):
    """All-action preferences of a batch of states, ``(N, ds) -> (N, |A|)``."""
    ks = state_gram(states, d.states, params, precision)  # (N, C)
    return jnp.matmul(ks, w.weights.T, precision=precision)


def action_preferences(states, d: Dictionary, alpha, action_codes, params, precision=HIGHEST):
    """Psi(s, a) for every state in ``states (N, ds)`` and every action, ``(N, |A|)`` (factored)."""
    w = action_weights(d, alpha, action_codes, params, precision)
    return preferences_from_weights(states, d, w, params, precision)


def action_preferences_direct(states, d: Dictionary, alpha, action_codes, params, precision=HIGHEST):
    """Reference: the kernel on every concatenated [s, a] point, ``(N, |A|)``. O(N |A| M) memory."""
    n, a = states.shape[0], action_codes.shape[0]
    s_rep = jnp.repeat(states, a, axis=0)  # (N*A, ds)
    a_rep = jnp.tile(action_codes, (n, 1))  # (N*A, da)
    k = product_gram(s_rep, a_rep, d.states, d.actions, params, precision)
    psi = jnp.matmul(k, jnp.where(d.mask, alpha, 0.0), precision=precision)
    return psi.reshape(n, a)


def action_preferences_streamed(states, d: Dictionary, alpha, action_codes, params, chunk: int,
                                precision=HIGHEST):
    """:func:`action_preferences` for a large batch, ``chunk`` states at a time (``lax.map``), so
    memory is O(chunk x C + C x |A|) rather than O(N x C). ``N`` is padded to whole chunks."""
    n = states.shape[0]
    pad = -n % chunk
    padded = jnp.concatenate([states, jnp.zeros((pad, states.shape[1]), states.dtype)])
    w = action_weights(d, alpha, action_codes, params, precision)
    out = jax.lax.map(lambda s: preferences_from_weights(s, d, w, params, precision),
                      padded.reshape(-1, chunk, states.shape[1]))
    return out.reshape(-1, out.shape[-1])[:n]


# ---------------------------------------------------------------------------------------------
# One GPU kernel for the factored form: the (N, C) state Gram never reaches memory.
#
# The streamed form writes each chunk's K_s (chunk x C) to memory and reads it back for the
# matmul with the weights. At N = 1e6, C = 2e4 that round trip is 160 GB, about 77 ms of an H100's
# copy bandwidth, as much again as the matmuls (50 ms at true float32) or the exps (53 ms). Here
# every program takes a block of states and one block of actions, loops over the dictionary in
# blocks, and for each forms the block of K_s from the dot product and the norms, exponentiates it
# in registers and accumulates its product with the block's weights, as attention kernels do.

FUSED_BLOCK_N, FUSED_BLOCK_M = 64, 64  # states per program, dictionary points per step
FUSED_MAX_BLOCK_A = 128  # actions per program: all of them up to 128 (power of two), else tiles
#: the TF32x3 form's states per program and Triton launch settings where the action tile is at
#: most 64 wide: a sweep of tiles (32-256 states x 32-128 points), warps (4, 8) and stages (1-4)
#: at N = 1e6, |A| = 41, M = 2e4 on an H200 (docs/performance.md, "Tuning the fused kernel")
#: gave 71.6 ms at 128 states x 64 points, 4 warps, 1 stage, against 91.9 ms at Triton's default
#: launch of 64 x 64; with 128-action tiles (the hand) the 128 x 128 accumulator would not fit
#: in registers beside the rest, so those keep 64 states and the defaults
FUSED_TF32X3_BLOCK_N, FUSED_TF32X3_LAUNCH = 128, (4, 1)


def fused_blocks(num_actions: int, precision: str = "highest") -> tuple[int, int, int]:
    """(states, dictionary points, actions) per program and step: an action tile of the smallest
    power of two >= |A| (>= 16) up to 128, so that arms (|A| <= 41) compute each exp once and the
    hand's 625 actions take 5 tiles of 128 (the accumulator stays 64 x 128 in registers); with
    ``precision="tf32x3"`` and a tile of at most 64 actions, :data:`FUSED_TF32X3_BLOCK_N`
    states."""
    ba = min(_next_pow2(num_actions, 16), FUSED_MAX_BLOCK_A)
    bn = FUSED_TF32X3_BLOCK_N if precision == "tf32x3" and ba <= 64 else FUSED_BLOCK_N
    return bn, FUSED_BLOCK_M, ba


def fused_launch(num_actions: int, precision: str = "highest") -> tuple[int | None, int | None]:
    """Triton's ``(num_warps, num_stages)`` for :func:`preferences_fused`'s default tiles (None:
    Triton's own): :data:`FUSED_TF32X3_LAUNCH` where :func:`fused_blocks` widens the tile."""
    if precision == "tf32x3" and fused_blocks(num_actions, precision)[0] == FUSED_TF32X3_BLOCK_N:
        return FUSED_TF32X3_LAUNCH
    return None, None


def _next_pow2(x: int, least: int) -> int:
    return max(least, 1 << (int(x) - 1).bit_length())


#: the matmul forms of :func:`preferences_fused`: true float32 (``IEEE`` in Triton: no tensor
#: cores, and on an H100 slower than the XLA form, docs/performance.md) or Triton's ``TF32x3``
#: (three TF32 tensor-core products of split operands, about float32's accuracy; float32 only)
FUSED_PRECISIONS = {"highest": HIGHEST, "tf32x3": jax.lax.DotAlgorithmPreset.TF32_TF32_F32_X3}


def _fused_kernel(xs_ref, sn_ref, xd_ref, dn_ref, wt_ref, o_ref, *, block_m: int, steps: int,
                  precision=HIGHEST):
    from jax.experimental import pallas as pl

    xs, sn = xs_ref[...], sn_ref[...]

    def step(k, acc):
        rows = pl.ds(k * block_m, block_m)
        xd, dn, wt = xd_ref[rows, :], dn_ref[rows], wt_ref[rows, :]
        cross = jax.lax.dot_general(xs, xd, (((1,), (1,)), ((), ())), precision=precision)
        ks = jnp.exp(-0.5 * jnp.maximum(sn[:, None] + dn[None, :] - 2.0 * cross, 0.0))
        return acc + jnp.dot(ks, wt, precision=precision)

    acc = jnp.zeros(o_ref.shape, xs.dtype)
    o_ref[...] = jax.lax.fori_loop(0, steps, step, acc)


def preferences_fused(states, d: Dictionary, w: ActionWeights, params, blocks=None,
                      interpret: bool | None = None, precision: str = "highest",
                      num_warps: int | None = None, num_stages: int | None = None):
    """:func:`preferences_from_weights` as one Pallas kernel, ``(N, ds) -> (N, |A|)``: its
    matmuls true float32 or float64 (``precision = "highest"``) or, in float32, Triton's
    ``TF32x3`` (``"tf32x3"``, :data:`FUSED_PRECISIONS`; interpreted, off a GPU, it runs as
    ``"highest"``: the CPU has no such matmul).

    States, dictionary rows and actions are padded to whole blocks (the state dimension to a power
    of two, at least 16, as the GPU's matmul tiles need); padded dictionary rows carry zero weight
    and padded states and actions are cut off, so padding never changes a result (tested against
    the XLA form in interpret mode). Memory: the inputs and the ``(N, |A|)`` output only.
    ``interpret=None`` runs the kernel compiled on a GPU and interpreted (slowly, for checking)
    elsewhere. ``blocks``: (states, dictionary points, actions) per program and step (None:
    :func:`fused_blocks`); ``num_warps``, ``num_stages``: Triton's launch settings (each None
    with ``blocks`` None: :func:`fused_launch`'s; None with ``blocks`` given: Triton's default; no
    effect when interpreted).
    """
    from jax.experimental import pallas as pl

    if precision not in FUSED_PRECISIONS:
        raise ValueError(f"precision must be one of {tuple(FUSED_PRECISIONS)}, got {precision!r}")
    if precision != "highest" and jnp.dtype(states.dtype) != jnp.float32:
        raise ValueError(f"precision {precision!r} is a float32 form; "
                         f"{jnp.dtype(states.dtype).name} uses 'highest'")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    dot_precision = HIGHEST if interpret else FUSED_PRECISIONS[precision]
    n, ds = states.shape
    c, a = w.weights.shape[1], w.weights.shape[0]
    if blocks is None:  # the default tiles, and each unset launch setting the one tuned for them
        blocks = fused_blocks(a, precision)
        tuned_warps, tuned_stages = fused_launch(a, precision)
        num_warps = tuned_warps if num_warps is None else num_warps
        num_stages = tuned_stages if num_stages is None else num_stages
    bn, bm, ba = blocks
    dsp = _next_pow2(ds, 16)
    npad, cpad, apad = -n % bn, -c % bm, -a % ba
    inv = 1.0 / params.state_length_scale
    xs = jnp.pad(states * inv, ((0, npad), (0, dsp - ds)))
    xd = jnp.pad(d.states * inv, ((0, cpad), (0, dsp - ds)))
    wt = jnp.pad(w.weights.T, ((0, cpad), (0, apad)))  # padded rows: zero weight
    sn, dn = jnp.sum(xs * xs, axis=1), jnp.sum(xd * xd, axis=1)
    n_all, c_all, a_all = n + npad, c + cpad, a + apad
    kernel = functools.partial(_fused_kernel, block_m=bm, steps=c_all // bm,
                               precision=dot_precision)
    out = pl.pallas_call(
        kernel,
        grid=(n_all // bn, a_all // ba),
        in_specs=[
            pl.BlockSpec((bn, dsp), lambda i, j: (i, 0)),
            pl.BlockSpec((bn,), lambda i, j: (i,)),
            pl.BlockSpec((c_all, dsp), lambda i, j: (0, 0)),
            pl.BlockSpec((c_all,), lambda i, j: (0,)),
            pl.BlockSpec((c_all, ba), lambda i, j: (0, j)),
        ],
        out_specs=pl.BlockSpec((bn, ba), lambda i, j: (i, j)),
        out_shape=jax.ShapeDtypeStruct((n_all, a_all), xs.dtype),
        interpret=interpret,
        **_launch_settings(interpret, num_warps, num_stages),
    )(xs, sn, xd, dn, wt)
    return out[:n, :a]


def _launch_settings(interpret: bool, num_warps, num_stages) -> dict:
    """``pallas_call``'s Triton compiler parameters, if any are set and the kernel is compiled."""
    if interpret or (num_warps is None and num_stages is None):
        return {}
    from jax.experimental.pallas import triton as plgpu

    return {"compiler_params": plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)}


def action_preferences_fused(states, d: Dictionary, alpha, action_codes, params, blocks=None,
                             interpret: bool | None = None, precision: str = "highest",
                             num_warps: int | None = None, num_stages: int | None = None):
    """:func:`action_preferences` through :func:`preferences_fused`."""
    w = action_weights(d, alpha, action_codes, params, HIGHEST)
    return preferences_fused(states, d, w, params, blocks, interpret, precision, num_warps,
                             num_stages)


@functools.lru_cache(maxsize=None)
def fused_agrees(dtype_name: str, interpret: bool = False, precision: str = "highest") -> bool:
    """Whether :func:`action_preferences_fused` compiles, runs and agrees with the XLA form here
    (once per dtype and precision, on 200 states x 21 actions x 100 points); warns and returns
    False if not. Answers the same inside a trace as outside
    (:func:`kdpp_jax.dictionary.run_concrete`)."""
    try:
        return _fused_probe(dtype_name, interpret, precision)
    except Exception as e:  # noqa: BLE001 - any lowering failure means: not available here
        warnings.warn(f"the fused preferences kernel does not run here ({type(e).__name__}: {e})",
                      RuntimeWarning, stacklevel=2)
        return False


def _fused_probe(dtype_name: str, interpret: bool, precision: str = "highest") -> bool:
    """The probe of :func:`fused_agrees`."""
    rng = np.random.default_rng(0)
    dt = np.dtype(jnp.dtype(dtype_name))
    s = rng.normal(size=(200, 5)).astype(dt)
    codes = rng.integers(-1, 2, size=(21, 3)).astype(dt)
    d = Dictionary(rng.normal(size=(128, 5)).astype(dt), codes[rng.integers(0, 21, 128)],
                   np.eye(1, dtype=dt), np.asarray(100, np.int32))
    alpha = rng.normal(size=128).astype(dt)
    args = (s, d, alpha, codes, KernelParams(dt.type(1.5), dt.type(2.0)))
    out = run_concrete(functools.partial(action_preferences_fused, interpret=interpret,
                                         precision=precision), *args)
    ref = run_concrete(action_preferences, *args)
    err = float(np.max(np.abs(out - ref)) / np.max(np.abs(ref)))
    agree = err < (1e-5 if dt.itemsize < 8 else 1e-12)
    if not agree:
        warnings.warn(f"the fused preferences kernel disagrees with the XLA form here "
                      f"(relative error {err:.1e})", RuntimeWarning, stacklevel=3)
    return agree
