"""Atomic, verified checkpoints of a (batched) learner state.

A checkpoint ``ckpt-{t:05d}.npz`` (t = iterations completed) holds every leaf of the state pytree
as ``leaf_0000, leaf_0001, ...`` (in ``jax.tree_util.tree_flatten`` order) and a ``meta`` entry:
UTF-8 JSON bytes with the format version, the config dict, t, ``success_at``, the caller's
``extra`` dict and a sha256 over the leaves (dtype, shape and bytes of each) and the rest of the
metadata, so a damaged file is detected rather than resumed from.

Writes go to a temporary file in the same directory, are flushed and fsynced, then renamed onto
the final name with :func:`os.replace` (atomic on POSIX); the directory is fsynced too. Only the
newest :data:`KEEP` checkpoints are kept.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from kdpp_jax.config import ConfigError

FORMAT_VERSION = 1
KEEP = 2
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


def _digest(leaves, meta_without_digest: dict) -> str:
    h = hashlib.sha256()
    for leaf in leaves:
        a = np.ascontiguousarray(leaf)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        # the array's own buffer, not a.tobytes(): the same bytes without a copy (a 7.5 GB DPP
        # factor's copy took a resumed arm10 run from 18.3 to 23.5 GB resident)
        h.update(a.reshape(-1).view(np.uint8))
    h.update(json.dumps(meta_without_digest, sort_keys=True).encode())
    return h.hexdigest()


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


def save_checkpoint(directory, state, iteration: int, success_at, extra: dict, config_dict) -> Path:
    """Writes ``state`` after ``iteration`` completed iterations; returns the checkpoint's path."""
    import jax

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_flatten(jax.device_get(state))[0]]
    meta = {
        "format_version": FORMAT_VERSION,
        "iteration": int(iteration),
        "success_at": [None if s is None else int(s) for s in success_at],
        "extra": _normalize(extra),
        "config": _normalize(config_dict),
        "num_leaves": len(leaves),
    }
    meta["sha256"] = _digest(leaves, meta)
    arrays = {f"leaf_{i:04d}": a for i, a in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)

    final = checkpoint_path(directory, iteration)
    write_atomic(final, lambda f: np.savez(f, **arrays))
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


def _read(path: Path):
    """``(meta, leaves)`` of a checkpoint; raises ``ValueError`` when it is damaged."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            n = int(meta["num_leaves"])
            leaves = [z[f"leaf_{i:04d}"] for i in range(n)]
    except Exception as e:  # truncated zip, bad CRC, missing entry, bad JSON, ...
        raise ValueError(f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"format version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    stored = meta.pop("sha256", None)
    if stored != _digest(leaves, meta):
        raise ValueError("checksum mismatch")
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
