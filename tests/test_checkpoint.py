"""Checkpoints: exact round trip, damaged files skipped, config mismatches refused, and a killed or
interrupted ``kdpp-train`` that resumes to the same metrics as an uninterrupted run."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from kdpp_jax.checkpoint import list_checkpoints, load_latest_checkpoint, save_checkpoint
from kdpp_jax.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]

# TINY of test_config.py with 6 iterations and a little more work per iteration, so that a
# subprocess can be signalled between two checkpoints
TINY6 = """
[env]
name = "arm"
num_joints = 2

[kdpp]
num_trajectories = 5
steps_per_trajectory = 12
test_steps = 8
max_iterations = 6
dictionary_capacity = 96
chunk_size = 32
"""

ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def write(tmp_path, text, name="tiny.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture
def learner_state(tmp_path):
    """A real batched LearnerState (2 seeds, float32) with every leaf filled with random values."""
    from kdpp_jax.learner import make_learner
    from kdpp_jax.train import build_env, stack_states

    cfg = load_config(write(tmp_path, TINY6))
    learner = make_learner(build_env(cfg), cfg.kdpp, dtype=np.float32)
    state = stack_states([learner.init()] * 2)
    rng = np.random.default_rng(0)

    def fill(x):
        x = np.asarray(x)
        if x.dtype == bool:
            return rng.random(x.shape) < 0.5
        if np.issubdtype(x.dtype, np.integer):
            return rng.integers(-1000, 1000, x.shape).astype(x.dtype)
        return rng.standard_normal(x.shape).astype(x.dtype)

    return cfg, jax.tree_util.tree_map(fill, state), state


def assert_same_tree(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


EXTRA = {"final_reward": [-1.5, None], "test_return": [-3.0, None], "dictionary_size": [4, 5],
         "successes": [True, False]}


def test_round_trip_is_exact_and_keeps_two(tmp_path, learner_state):
    cfg, state, template = learner_state
    d = tmp_path / "ck"
    for t in (1, 2, 3):
        save_checkpoint(d, state, t, [1, None], EXTRA, cfg.to_dict())
    assert [t for t, _ in list_checkpoints(d)] == [2, 3]
    assert sorted(p.name for p in d.iterdir()) == ["ckpt-00002.npz", "ckpt-00003.npz"]  # no temps
    ck = load_latest_checkpoint(d, template, cfg.to_dict())
    assert ck.iteration == 3 and ck.success_at == [1, None] and ck.extra == EXTRA
    assert ck.path.name == "ckpt-00003.npz"
    assert_same_tree(ck.state, state)
    assert load_latest_checkpoint(tmp_path / "empty", template, cfg.to_dict()) is None


def _padded_leaves():
    """Leaves shaped like a learner state's, each padded past a leading box, with the values a
    bit-level packing must keep: NaN with a payload, -0.0, infinities, and near misses."""
    rng = np.random.default_rng(3)
    c = 96
    factor = np.broadcast_to(np.eye(c), (2, c, c)).copy()  # a factor: identity on the padding
    low = np.tril(rng.standard_normal((2, 40, 40)))
    low[0, 3, 1] = np.frombuffer(np.uint64(0x7FF8000000000ABC).tobytes(), np.float64)[0]
    low[1, 5, 2], low[1, 6, 0] = -0.0, -np.inf
    factor[:, :40, :40] = low
    g = np.zeros((2, c, c))  # P P^T: symmetric, zero on the padding
    x = rng.standard_normal((2, 50, 50))
    g[:, :50, :50] = x + np.swapaxes(x, 1, 2)
    near = g.copy()  # one bit short of symmetric: stored as a box
    near[1, 10, 3] = np.nextafter(near[1, 10, 3], np.inf)
    minus_zero = np.zeros((2, c, c))  # -0.0 on the padding is not padding
    minus_zero[1, 90, 91] = -0.0
    store = np.zeros((2, 4000, 3), np.float32)
    store[:, :1234] = rng.standard_normal((2, 1234, 3))
    valid = np.zeros((2, 40000), bool)
    valid[0, :777] = True
    counts = np.zeros(30000, np.int32)
    counts[:10] = 7
    return {"factor": factor, "gram": g, "near": near, "minus_zero": minus_zero,
            "all_padding": np.zeros((2, c, c)), "store": store, "valid": valid, "counts": counts,
            "small": rng.standard_normal((2, 8, 8)), "full": rng.standard_normal((2, c, c))}


def test_packed_leaves_read_back_bit_for_bit_and_smaller(tmp_path):
    """Format 2 stores a large leaf's leading box (and of a triangular or symmetric square box
    its lower triangle): each leaf reads back with the same bits, and the layouts are the ones
    the comparisons on the bits give."""
    import io

    from kdpp_jax.checkpoint import _read, _write_npz, leaf_layout

    leaves = _padded_leaves()
    want = {"factor": ("eye", [2, 40, 40], "lower"), "gram": ("zeros", [2, 50, 50], "symmetric"),
            "near": ("zeros", [2, 50, 50], None), "minus_zero": ("zeros", [2, 92, 92], None),
            "all_padding": ("zeros", [0, 0, 0], None), "store": ("zeros", [2, 1234, 3], None),
            "valid": ("zeros", [1, 777], None), "counts": ("zeros", [10], None),
            "small": None, "full": None}
    layouts = []
    for name, a in leaves.items():
        layout = leaf_layout(a)
        layouts.append(layout)
        got = None if layout is None else (layout["pad"], layout["box"], layout["triangle"])
        assert got == want[name], name
    buf = io.BytesIO()
    _write_npz(buf, list(leaves.values()), layouts, {"format_version": 2, "num_leaves": len(leaves),
                                                     "layout": layouts})
    raw = sum(a.nbytes for a in leaves.values())
    assert buf.tell() < 0.5 * raw
    f = tmp_path / "ckpt-00001.npz"
    f.write_bytes(buf.getvalue())
    _, back = _read(f)
    for (name, a), b in zip(leaves.items(), back):
        assert b.dtype == a.dtype and b.shape == a.shape, name
        assert np.ascontiguousarray(b).tobytes() == np.ascontiguousarray(a).tobytes(), name


@pytest.mark.parametrize("small", [False, True], ids=["default-tiles", "tiny-tiles"])
def test_random_padded_leaves_round_trip(tmp_path, monkeypatch, small):
    """Random leaves of every rank and kind, padded or not, zero-dimensional ones too, written
    and read back: the same bits, with the library's tile sizes and with tiles so small that
    every streamed path (row pieces, triangle blocks, mirrored tiles) runs."""
    from kdpp_jax import checkpoint as ckm

    monkeypatch.setattr(ckm, "PACK_MIN_BYTES", 1)
    if small:
        for name, value in (("PACK_TILE", 7), ("PACK_ROWS", 3), ("SMALL_TRIANGLE", 2),
                            ("PACK_PIECE_BYTES", 16)):
            monkeypatch.setattr(ckm, name, value)
    rng = np.random.default_rng(11)
    leaves, kinds = [], set()
    for _ in range(150):
        ndim = int(rng.integers(0, 5))
        shape = tuple(int(n) for n in rng.integers(1, 9, ndim))
        if ndim >= 2 and rng.random() < 0.6:
            shape = shape[:-1] + (shape[-2],)
        dtype = rng.choice([np.float64, np.float32, np.float16, np.int32, np.uint8, bool])
        a = np.zeros(shape, dtype)
        if ndim >= 2 and shape[-1] == shape[-2] and rng.random() < 0.4:
            a[...] = np.eye(shape[-1], dtype=dtype)
        box = tuple(slice(0, int(rng.integers(0, n + 1))) for n in shape)
        fill = rng.standard_normal(a[box].shape) * 3
        a[box] = fill.astype(dtype) if dtype is not bool else fill > 0
        if ndim >= 2 and shape[-1] == shape[-2]:
            form = rng.integers(0, 3)
            if form == 1:
                a = np.tril(a)
            elif form == 2:
                a = a + np.swapaxes(a, -1, -2) if dtype is not bool else a | np.swapaxes(a, -1, -2)
        if a.dtype.kind == "f" and a.size > 2:
            flat = a.reshape(-1)
            flat[int(rng.integers(0, a.size))] = -0.0
            flat[int(rng.integers(0, a.size))] = np.nan
        layout = ckm.leaf_layout(a)
        kinds.add(None if layout is None else (layout["pad"], layout["triangle"]))
        leaves.append(a)
    layouts = [ckm.leaf_layout(a) for a in leaves]
    with open(tmp_path / "ckpt-00001.npz", "wb") as f:
        ckm._write_npz(f, leaves, layouts, {"format_version": 2, "num_leaves": len(leaves),
                                            "layout": layouts})
    _, back = ckm._read(tmp_path / "ckpt-00001.npz")
    for a, b in zip(leaves, back, strict=True):
        assert b.dtype == a.dtype and b.shape == a.shape
        assert b.tobytes() == np.ascontiguousarray(a).tobytes()
    assert {("zeros", "lower"), ("eye", "lower"), ("zeros", "symmetric"), ("zeros", None),
            None} <= kinds


@pytest.mark.parametrize("unit", [1, 8, 256])
def test_leaves_trimmed_on_the_device_make_the_same_file(tmp_path, monkeypatch, x64, unit):
    """A checkpoint whose leaves lost their padding on the device before their host copy (a
    GPU's way) is the same file, entry for entry, as one of the whole leaves: the padding found on
    the device is the one the host finds (identity or zeros, on the bits; -0.0 and NaN are not
    padding), whatever the rows kept past it."""
    import zipfile

    from kdpp_jax import checkpoint as ckm

    leaves = dict(_padded_leaves())
    rng = np.random.default_rng(5)
    eye_at_end = np.zeros((3, 64, 64), np.float32)  # the last element 1, the rest not the identity
    eye_at_end[:, -1, -1], eye_at_end[0, :5, :5] = 1, rng.standard_normal((5, 5))
    wide = np.zeros((70, 700), np.int16)
    wide[:9, :300] = rng.integers(-5, 5, (9, 300))
    leaves.update(eye_at_end=eye_at_end, wide=wide, full_eye=np.eye(300),
                  last_row=np.pad(rng.standard_normal((2, 1, 80)), ((0, 0), (79, 0), (0, 0))))
    state = {k: jax.numpy.asarray(v) for k, v in leaves.items()}
    monkeypatch.setattr(ckm, "TRIM_MIN_BYTES", 1)
    monkeypatch.setattr(ckm, "TRIM_UNIT", unit)
    backend = jax.default_backend()
    monkeypatch.setitem(ckm.DEVICE_TRIM, backend, True)
    host, _ = ckm._snapshot(state, 1, [None], {}, {})
    trimmed = {k for k, h in zip(sorted(leaves), host) if isinstance(h, ckm.Trimmed)}
    if unit == 1:
        assert {"factor", "gram", "store", "counts", "wide"} <= trimmed
        assert host[sorted(leaves).index("factor")].box.shape == (2, 40, 40)
    # nothing past the last row to cut, too small, more than TRIM_MAX_FRACTION kept
    assert not {"full", "last_row", "small", "minus_zero"} & trimmed
    for name, h in zip(sorted(leaves), host):
        whole = leaves[name]
        if isinstance(h, ckm.Trimmed):
            assert h.shape == whole.shape and h.box.shape != whole.shape
            assert h.box.shape[:-2] == whole.shape[:-2]
            assert h.pad == ("eye" if name in ("factor", "eye_at_end", "full_eye") else "zeros")
    on_device = ckm.save_checkpoint(tmp_path / "trim", state, 1, [None], EXTRA, {})
    monkeypatch.setitem(ckm.DEVICE_TRIM, backend, False)
    on_host = ckm.save_checkpoint(tmp_path / "whole", state, 1, [None], EXTRA, {})
    with zipfile.ZipFile(on_device) as a, zipfile.ZipFile(on_host) as b:  # (their times differ)
        assert a.namelist() == b.namelist()
        for name in a.namelist():
            assert a.read(name) == b.read(name), name
    _, back = ckm._read(on_device)
    for name, b in zip(sorted(leaves), back):
        assert b.tobytes() == np.ascontiguousarray(leaves[name]).tobytes(), name


def test_a_format_1_checkpoint_still_resumes(tmp_path, learner_state):
    """Checkpoints written before packing (format 1: every leaf as it is, ``numpy.savez``) read
    back as they were written."""
    import json

    from kdpp_jax.checkpoint import _digest

    cfg, state, template = learner_state
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
    meta = {"format_version": 1, "iteration": 4, "success_at": [None, 2], "extra": EXTRA,
            "config": json.loads(json.dumps(cfg.to_dict())), "num_leaves": len(leaves)}
    meta["sha256"] = _digest(leaves, meta)
    arrays = {f"leaf_{i:04d}": a for i, a in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    (tmp_path / "ck").mkdir()
    np.savez(tmp_path / "ck" / "ckpt-00004.npz", **arrays)
    ck = load_latest_checkpoint(tmp_path / "ck", template, cfg.to_dict())
    assert ck.iteration == 4 and ck.success_at == [None, 2]
    assert_same_tree(ck.state, state)


def test_an_initial_state_checkpoint_is_small(tmp_path, x64):
    """A fresh float64 state (an empty dictionary: the factor the identity, ``P P^T`` zero, no
    samples) packs to a small fraction of its arrays' bytes (its leaves under
    ``PACK_MIN_BYTES`` are stored as they are) and restores exactly."""
    from kdpp_jax.learner import make_learner
    from kdpp_jax.train import build_env, stack_states

    cfg = load_config(write(tmp_path, TINY6))
    state = stack_states([make_learner(build_env(cfg), cfg.kdpp, dtype=np.float64).init()] * 2)
    path = save_checkpoint(tmp_path / "ck", state, 1, [None, None], EXTRA, cfg.to_dict())
    raw = sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(state))
    assert raw > 200_000 and path.stat().st_size < 0.2 * raw
    ck = load_latest_checkpoint(tmp_path / "ck", state, cfg.to_dict())
    assert_same_tree(ck.state, state)


def test_kept_inverse_round_trips_and_old_states_are_refused(tmp_path, x64):
    """With ``run.gram_inverse`` the state keeps the factor's inverse as one more leaf (None, no
    leaf, without it): it round-trips exactly, and a checkpoint of the other kind is refused with
    the reason rather than restored into the wrong arrays."""
    from kdpp_jax.learner import make_learner
    from kdpp_jax.train import build_env, stack_states

    cfg = load_config(write(tmp_path, TINY6), ["run.gram_inverse=true"])
    env = build_env(cfg)
    with_inv = make_learner(env, cfg.kdpp, dtype=np.float64, gram_inverse=True).init()
    plain = make_learner(env, cfg.kdpp, dtype=np.float64).init()
    assert plain.inv is None and with_inv.inv.shape == (96, 96)
    assert len(jax.tree_util.tree_leaves(with_inv)) == len(jax.tree_util.tree_leaves(plain)) + 1
    state = stack_states([with_inv._replace(inv=with_inv.inv * 2.0)] * 2)
    save_checkpoint(tmp_path / "inv", state, 1, [None, None], EXTRA, cfg.to_dict())
    ck = load_latest_checkpoint(tmp_path / "inv", stack_states([with_inv] * 2), cfg.to_dict())
    assert_same_tree(ck.state, state)
    with pytest.raises(ConfigError, match="cannot be resumed with this code"):
        load_latest_checkpoint(tmp_path / "inv", stack_states([plain] * 2), cfg.to_dict(),
                               force=True)


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_damaged_newest_is_skipped(tmp_path, learner_state, capsys, damage):
    cfg, state, template = learner_state
    d = tmp_path / "ck"
    save_checkpoint(d, state, 1, [None, None], EXTRA, cfg.to_dict())
    other = jax.tree_util.tree_map(lambda x: x + 1, state)
    newest = save_checkpoint(d, other, 2, [None, None], EXTRA, cfg.to_dict())
    data = bytearray(newest.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 3] ^= 0xFF
    newest.write_bytes(bytes(data))
    ck = load_latest_checkpoint(d, template, cfg.to_dict())
    assert ck.iteration == 1
    assert_same_tree(ck.state, state)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ckpt-00002.npz" in err[0] and "warning" in err[0]


def test_config_mismatch(tmp_path, learner_state):
    cfg, state, template = learner_state
    d = tmp_path / "ck"
    save_checkpoint(d, state, 1, [None, None], EXTRA, cfg.to_dict())
    other = load_config(write(tmp_path, TINY6, "b.toml"), ["kdpp.gamma=0.9"]).to_dict()
    with pytest.raises(ConfigError) as e:
        load_latest_checkpoint(d, template, other)
    assert "kdpp.gamma" in str(e.value) and "\n" not in str(e.value)
    ck = load_latest_checkpoint(d, template, other, force=True)
    assert ck.iteration == 1
    assert_same_tree(ck.state, state)
    # arrays that cannot fit the template are refused even with force
    from kdpp_jax.train import stack_states
    three = stack_states([jax.tree_util.tree_map(lambda x: x[0], template)] * 3)
    with pytest.raises(ConfigError, match="does not fit"):
        load_latest_checkpoint(d, three, other, force=True)


def test_a_key_added_since_counts_at_its_default(tmp_path, learner_state):
    """A checkpoint written before a config key existed resumes while the key is at its default
    here, and names the key where it is not."""
    import json
    cfg, state, template = learner_state
    old = json.loads(json.dumps(cfg.to_dict()))
    del old["algo"]["num_block_sizes"], old["kdpp"]["explore_schedule"]
    d = tmp_path / "ck"
    save_checkpoint(d, state, 1, [None, None], EXTRA, old)
    ck = load_latest_checkpoint(d, template, cfg.to_dict())
    assert ck.iteration == 1
    other = load_config(write(tmp_path, TINY6, "b.toml"), ["algo.num_block_sizes=1"]).to_dict()
    with pytest.raises(ConfigError, match="algo.num_block_sizes"):
        load_latest_checkpoint(d, template, other)
    save_checkpoint(d, state, 2, [None, None], EXTRA, cfg.to_dict())  # a key the live one lacks
    lacking = json.loads(json.dumps(cfg.to_dict()))
    del lacking["algo"]["num_block_sizes"]
    with pytest.raises(ConfigError, match="algo.num_block_sizes"):
        load_latest_checkpoint(d, template, lacking)


def test_grid_baseline_keys_do_not_stop_a_kdpp_resume(tmp_path, learner_state):
    """[algo] keys that only DPP and LSPI read (a config file's ``feature_scale``, the grid's
    centres) are no difference for a KDPP checkpoint; ones KDPP reads, and the name, still are;
    for DPP every key counts."""
    from kdpp_jax.checkpoint import config_difference

    cfg, state, template = learner_state
    d = tmp_path / "ck"
    save_checkpoint(d, state, 1, [None, None], EXTRA, cfg.to_dict())
    path = write(tmp_path, TINY6, "b.toml")
    grid = load_config(path, ["algo.feature_scale='unit'", "algo.state_centers=5"]).to_dict()
    assert load_latest_checkpoint(d, template, grid).iteration == 1
    with pytest.raises(ConfigError, match="algo.num_block_sizes"):
        load_latest_checkpoint(d, template, load_config(path, ["algo.num_block_sizes=1"]).to_dict())
    dpp = dict(cfg.to_dict(), algo=dict(cfg.to_dict()["algo"], name="dpp"))
    assert config_difference(dpp, dict(dpp, algo=dict(dpp["algo"], feature_scale="unit"))) == (
        "algo.feature_scale")
    assert config_difference(cfg.to_dict(), dpp) == "algo.name"


# --- the command line ---------------------------------------------------------------------------


# kdpp-train with its checkpoints made as on a GPU on the CPU too: written in the background,
# the leaves trimmed before their host copy (every one packed: the tiny config's are small)
BACKGROUND_MAIN = ("import sys; from kdpp_jax import checkpoint; checkpoint.BACKGROUND['cpu'] = "
                   "True; checkpoint.DEVICE_TRIM['cpu'] = True; checkpoint.TRIM_MIN_BYTES = 0; "
                   "checkpoint.PACK_MIN_BYTES = 1; checkpoint.TRIM_UNIT = 8; "
                   "from kdpp_jax.train import main; sys.exit(main(sys.argv[1:]))")


def start(args, out_dir, log_name, background=False):
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    log = open(out_dir.parent / log_name, "w+")
    how = ["-c", BACKGROUND_MAIN] if background else ["-m", "kdpp_jax.train"]
    proc = subprocess.Popen([sys.executable, *how, *map(str, args)],
                            stdout=log, stderr=subprocess.STDOUT, text=True, env=ENV)
    return proc, log


def run(args, out_dir, log_name, timeout=240, background=False):
    proc, log = start(args, out_dir, log_name, background)
    proc.wait(timeout=timeout)
    log.seek(0)
    return proc.returncode, log.read()


def wait_for(path: Path, proc, timeout=240):
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, "the run ended before the checkpoint appeared"
        assert time.monotonic() < deadline
        time.sleep(0.002)


def signal_after_first_checkpoint(tmp_path, sig, log_name, background=False):
    """A run of TINY6 sent ``sig`` once its first checkpoint exists; returns its config, output
    directory, exit code and log (which must hold no traceback)."""
    cfg = write(tmp_path, TINY6)
    out = tmp_path / "run"
    proc, log = start([cfg, "--seeds", 2, "--out", out], out, log_name, background)
    try:
        wait_for(out / "ckpt-00001.npz", proc)
        proc.send_signal(sig)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    log.seek(0)
    text = log.read()
    assert "Traceback" not in text
    return cfg, out, rc, text


def rows(out_dir):
    out = []
    for line in (out_dir / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        r.pop("wall_s")
        out.append(r)
    return out


def summary(out_dir):
    s = json.loads((out_dir / "summary.json").read_text())
    s.pop("wall_s"), s.pop("wall_s_per_iteration")
    s.pop("peak_memory_bytes")  # measurements of the processes, not of the run
    s.pop("memory_by_piece")
    return s


def pieces(out_dir):
    return json.loads((out_dir / "summary.json").read_text())["memory_by_piece"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run, started in the background (it overlaps the first test using it)."""
    base = tmp_path_factory.mktemp("ref")
    cfg = write(base, TINY6)
    out = base / "run"
    proc, log = start([cfg, "--seeds", 2, "--out", out, "--quiet"], out, "ref.log")
    state = {}

    def get():
        if not state:
            proc.wait(timeout=240)
            log.seek(0)
            assert proc.returncode == 0, log.read()
            state.update(rows=rows(out), summary=summary(out))
            assert len(state["rows"]) == 2 * state["summary"]["iterations_run"]
        return state

    yield get
    if proc.poll() is None:
        proc.kill()


#: checkpoints written in the foreground, and in the background with -m slow (a subprocess run
#: each, about 25 s on 2 cores): the default suite keeps the background writer's own tests
#: (``test_a_background_run_writes_what_a_foreground_one_does``, ``test_the_background_writer_*``)
FOREGROUND_THEN_BACKGROUND = pytest.mark.parametrize(
    "background", [False, pytest.param(True, marks=pytest.mark.slow)],
    ids=["foreground", "background"])


@FOREGROUND_THEN_BACKGROUND
def test_killed_run_resumes_identically(tmp_path, reference, background):
    cfg = write(tmp_path, TINY6)
    out = tmp_path / "run"
    proc, _ = start([cfg, "--seeds", 2, "--out", out], out, "killed.log", background)
    try:
        wait_for(out / "ckpt-00002.npz", proc)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=60) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (out / "summary.json").exists()
    done = list_checkpoints(out)[-1][0]
    assert 2 <= done < 6
    rc, log = run(["--resume", out], out, "resumed.log")
    assert rc == 0, log
    ref = reference()
    assert rows(out) == ref["rows"]
    assert summary(out) == ref["summary"]
    # the killed process's memory came with its checkpoint; the run's peak is the larger one
    first, second = pieces(out)
    assert first["after_restore_bytes"] is None and first["peak_bytes"] > 0
    assert second["kind"] == first["kind"] == "host_rss"  # the CPU: no device statistics
    s = json.loads((out / "summary.json").read_text())
    assert s["peak_memory_bytes"] == max(first["peak_bytes"], second["peak_bytes"])


@FOREGROUND_THEN_BACKGROUND
def test_sigint_saves_and_resumes(tmp_path, reference, background):
    cfg, out, rc, text = signal_after_first_checkpoint(tmp_path, signal.SIGINT, "sigint.log",
                                                       background)
    assert rc == 130
    m = re.search(r"^kdpp-train: interrupted at iteration (\d+); resume with: "
                  r"kdpp-train --resume (.+)$", text, re.M)
    assert m, text
    n = int(m.group(1))
    assert 1 <= n < 6 and m.group(2) == str(out)
    assert list_checkpoints(out)[-1][0] == n
    # a config that differs from the checkpoint's is refused (one line, exit 2), unless --force
    other = write(tmp_path, TINY6.replace("num_trajectories = 5", "num_trajectories = 5\ngamma = 0.9"),
                  "other.toml")
    rc, err = run([other, "--seeds", 2, "--resume", out], out, "mismatch.log")
    assert rc == 2 and "kdpp.gamma" in err and len(err.strip().splitlines()) == 1, err
    rc, err = run([cfg, "--seeds", 2, "--resume", out, "--quiet"], out, "resumed.log")
    assert rc == 0, err
    ref = reference()
    assert rows(out) == ref["rows"]
    assert summary(out) == ref["summary"]


def test_a_background_run_writes_what_a_foreground_one_does(tmp_path, reference):
    """Checkpoints written in the background (a GPU's way) give the run's metrics and summary,
    and its last checkpoint is on disk, whole, when the run returns."""
    cfg = write(tmp_path, TINY6)
    out = tmp_path / "run"
    rc, log = run([cfg, "--seeds", 2, "--out", out, "--quiet"], out, "bg.log", background=True)
    assert rc == 0, log
    ref = reference()
    assert rows(out) == ref["rows"] and summary(out) == ref["summary"]
    done = ref["summary"]["iterations_run"]
    kept = [t for t, _ in list_checkpoints(out)]  # one due mid-run may have been skipped
    assert kept[-1] == done and len(kept) == 2 and not list(out.glob(".ckpt-*"))


def test_the_background_writer_keeps_order_snapshots_and_errors(tmp_path, learner_state,
                                                                 capsys):
    """``CheckpointWriter(background=True)``: each save holds the state and metadata as they were
    when it was called, writes keep their order, and a failed write raises from ``wait``."""
    from kdpp_jax.checkpoint import CheckpointWriter

    cfg, state, template = learner_state
    saved = []
    writer = CheckpointWriter(background=True, on_saved=saved.append)
    d = tmp_path / "ck"
    extra = {"final_reward": [-1.0, None]}
    for t in (1, 2, 3):
        writer.save(d, jax.tree_util.tree_map(lambda x: x + t, state), t, [None, None], extra,
                    cfg.to_dict())
        extra["final_reward"][0] = -1.0 - t  # after the call: not in checkpoint t
    writer.wait()
    assert saved == [1, 2, 3] and [t for t, _ in list_checkpoints(d)] == [2, 3]
    ck = load_latest_checkpoint(d, template, cfg.to_dict())
    assert ck.iteration == 3 and ck.extra["final_reward"] == [-3.0, None]
    assert_same_tree(ck.state, jax.tree_util.tree_map(lambda x: x + 3, state))
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    writer.save(blocked, state, 4, [None, None], {}, cfg.to_dict())  # returns before the write
    with pytest.raises(OSError):
        writer.wait()
    writer.wait()  # the error is raised once
    assert saved == [1, 2, 3]
    writer.save(blocked, state, 4, [None, None], {}, cfg.to_dict())
    writer.wait(quiet=True)  # while another error is on its way: a warning, not a raise
    assert "a checkpoint could not be written" in capsys.readouterr().err
    # a save due while a write is in progress is skipped when asked, and takes no copy
    import threading
    release = threading.Event()
    writer = CheckpointWriter(background=True, on_saved=lambda t: release.wait(30))
    assert writer.save(d, state, 5, [None, None], {}, cfg.to_dict())
    assert writer.busy
    assert not writer.save(d, state, 6, [None, None], {}, cfg.to_dict(), skip_if_busy=True)
    release.set()
    writer.wait()
    assert writer.save(d, state, 8, [None, None], {}, cfg.to_dict(), skip_if_busy=True)
    writer.wait()
    # a second signal abandons a write in progress: wait() then returns at once
    release.clear()
    writer.save(d, state, 9, [None, None], {}, cfg.to_dict())
    thread = writer._thread
    writer.abandon()
    writer.wait()
    assert thread.is_alive() and not writer.busy
    release.set()
    thread.join(30)
    assert [t for t, _ in list_checkpoints(d)] == [8, 9]  # the newest two; 9 finished alone


def test_sigterm_saves_like_sigint(tmp_path):
    """SIGTERM (a scheduler's time limit; scripts/reproduce.py's --timeout) stops after the
    iteration in progress with its checkpoint, exit code 143."""
    _, out, rc, text = signal_after_first_checkpoint(tmp_path, signal.SIGTERM, "sigterm.log")
    assert rc == 143
    m = re.search(r"^kdpp-train: interrupted at iteration (\d+); resume with", text, re.M)
    assert m, text
    assert list_checkpoints(out)[-1][0] == int(m.group(1)) >= 1
    assert not (out / "summary.json").exists()


def test_checkpoint_every_zero_saves_only_the_end(tmp_path, capsys):
    from kdpp_jax.train import main

    cfg = write(tmp_path, TINY6)
    out = tmp_path / "run"
    # 2 seeds, as the other runs here: the same program, so it comes from the compilation cache
    code, text = run([cfg, "--seeds", 2, "--out", out, "--quiet", "--checkpoint-every", 0], out,
                     "every0.log")
    assert code == 0, text
    names = sorted(p.name for p in out.glob("ckpt-*.npz"))
    done = json.loads((out / "summary.json").read_text())["iterations_run"]
    assert names == [f"ckpt-{done:05d}.npz"]
    # refused before anything runs: in this process (a subprocess would only add jax's start)
    assert main([str(cfg), "--out", str(out), "--checkpoint-every", "-1"]) == 2
    assert "--checkpoint-every must be >= 0" in capsys.readouterr().err


def test_digest_hashes_the_array_bytes_without_copying_them():
    import hashlib
    import tracemalloc

    from kdpp_jax.checkpoint import _digest

    def by_copies(leaves, meta):  # the digest as first written: every leaf's bytes copied out
        h = hashlib.sha256()
        for leaf in leaves:
            a = np.ascontiguousarray(leaf)
            h.update(f"{a.dtype.str}{a.shape};".encode())
            h.update(a.tobytes())
        h.update(json.dumps(meta, sort_keys=True).encode())
        return h.hexdigest()

    rng = np.random.default_rng(0)
    leaves = [rng.normal(size=(7, 5)), np.asfortranarray(rng.normal(size=(4, 6))),
              rng.normal(size=(6, 8))[::2, 1::3], np.array(3, np.int32), np.zeros((0, 3)),
              rng.random(9) > 0.5, rng.integers(0, 9, (2, 3, 4)).astype(np.uint32)]
    meta = {"iteration": 3, "extra": {"a": [1, 2]}}
    assert _digest(leaves, meta) == by_copies(leaves, meta)  # checkpoints written before load
    assert _digest(leaves, meta) != by_copies(leaves[:-1] + [leaves[-1] + 1], meta)

    big = [np.ones((1024, 4096))]  # 32 MiB
    tracemalloc.start()
    try:
        _digest(big, meta)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak


def test_seed_sub_runs_stopped_in_the_second_seed_resume_to_the_whole_run(tmp_path):
    """DPP with the kept factor runs its seeds as sub-runs: a SIGTERM in seed 1 (seed 0
    completed) leaves seed 1's checkpoint, and --resume reuses seed 0, continues seed 1 from
    there and merges the metrics and summary of the uninterrupted run."""
    cfg = write(tmp_path, TINY6)
    kept = ["--seeds", 2, "--set", "algo.name=dpp", "--set", "algo.incremental_factor=true",
            "--set", "algo.num_block_sizes=1", "--checkpoint-every", 1]  # one block: a smaller
    # program to trace in each of the three processes
    ref = tmp_path / "ref"
    rc, text = run([cfg, *kept, "--out", ref, "--quiet"], ref, "ref.log")  # first: the others
    assert rc == 0, text  # find its program in the compilation cache
    out = tmp_path / "run"
    stopped, log = start([cfg, *kept, "--out", out], out, "stopped.log")
    try:
        wait_for(out / "seed-01" / "ckpt-00001.npz", stopped)
        stopped.send_signal(signal.SIGTERM)
        assert stopped.wait(timeout=120) == 143
    finally:
        if stopped.poll() is None:
            stopped.kill()
    log.seek(0)
    assert "Traceback" not in log.read()
    assert (out / "seed-00" / "summary.json").exists() and not (out / "summary.json").exists()
    assert list_checkpoints(out / "seed-01") and not list_checkpoints(out / "seed-00")
    stamp = (out / "seed-00" / "metrics.jsonl").stat().st_mtime_ns
    rc, text = run([cfg, *kept, "--resume", out, "--quiet"], out, "resumed.log")
    assert rc == 0, text
    assert (out / "seed-00" / "metrics.jsonl").stat().st_mtime_ns == stamp  # not run again
    assert rows(out) == rows(ref)
    assert summary(out) == summary(ref)
    assert not list_checkpoints(out / "seed-01")  # a completed sub-run keeps none
    # seed 0 ran in the stopped process, seed 1 in both
    assert [p["seed"] for p in pieces(out)] == [0, 1, 1]
    assert [p["seed"] for p in pieces(ref)] == [0, 1]


def test_device_cut_keeps_at_most_the_max_fraction(monkeypatch, x64):
    """A leaf is cut on the device only where the part kept is at most ``TRIM_MAX_FRACTION`` of
    it: a 64 x 64 leaf holding a 50 x 50 block (0.61 of it) is cut under the limit of 0.9 and
    copied whole under 0.5."""
    from kdpp_jax import checkpoint as ckm

    leaf = np.zeros((64, 64))
    leaf[:50, :50] = np.random.default_rng(3).standard_normal((50, 50))
    state = {"leaf": jax.numpy.asarray(leaf)}
    monkeypatch.setattr(ckm, "PACK_MIN_BYTES", 1)
    monkeypatch.setattr(ckm, "TRIM_MIN_BYTES", 1)
    monkeypatch.setattr(ckm, "TRIM_UNIT", 1)
    monkeypatch.setitem(ckm.DEVICE_TRIM, jax.default_backend(), True)
    kinds = {}
    for limit in (0.9, 0.5):
        monkeypatch.setattr(ckm, "TRIM_MAX_FRACTION", limit)
        (host,), _ = ckm._snapshot(state, 1, [None], {}, {})
        kinds[limit] = host.box.shape if isinstance(host, ckm.Trimmed) else None
        whole = host.box if isinstance(host, ckm.Trimmed) else np.asarray(host)
        np.testing.assert_array_equal(whole, leaf[:50, :50] if kinds[limit] else leaf)
    assert kinds == {0.9: (50, 50), 0.5: None}
