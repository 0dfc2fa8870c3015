"""Where one learning iteration's device time goes, kernel by kernel and source line by line.

    python scripts/profile_iteration.py CONFIG [--seeds K] [--warmup T] [--top 40]
        [--phase Learner._iteration] [--set section.key=value ...] [--json OUT]

Runs ``T`` iterations of ``CONFIG`` with ``K`` seeds batched as ``kdpp-train`` batches them (so
the store and the dictionary have grown as a run's would), then traces iteration ``T + 1`` with
``jax.profiler`` and prints, from the trace and the compiled program's HLO text:

* the iteration's time from the host (traced), the device time summed over its kernels ("busy")
  and the number of kernels;
* the time by the line of ``--phase`` (default ``Learner._iteration``: exploration, growth,
  regression, test rollout; ``Learner.regression`` splits the regression) that called it;
* the ``--top`` kernels by time, each with its calls, its HLO instruction, that instruction's
  shape and the library's source line it came from (the HLO metadata);
* the time by source line (every kernel of one line of ``kdpp_jax`` summed).

On a GPU the kernels are the device's (``/device:GPU`` in the trace, each carrying its HLO
instruction); on the CPU they are the thunks of the host's trace that name an HLO instruction,
so the tables run everywhere, but only a GPU's say where a GPU's time goes. The figures are one
traced call: the profiler adds its own overhead to the host time, not to the kernels' times.
XLA's GPU command buffers are turned off for the trace (``--command-buffers`` keeps them), since
a kernel run inside one carries no HLO instruction (:data:`NO_COMMAND_BUFFERS`).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

#: one HLO instruction of an ``as_text()`` dump: ``%name = shape opcode(...)``, with its metadata
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*)$")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_SOURCE = re.compile(r'source_file="([^"]*)" source_line=(\d+)')
_FRAME_ID = re.compile(r"stack_frame_id=(\d+)")
_TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")
#: instructions that contain others (their thunks' times on the CPU include their bodies')
CONTAINERS = ("while", "conditional", "call")


def _shape_and_opcode(rest: str) -> tuple[str, str]:
    """``(shape, opcode)`` of the text after an instruction's ``=`` (a tuple shape has spaces)."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += {"(": 1, ")": -1}.get(ch, 0)
            if depth == 0:
                shape, tail = rest[:i + 1], rest[i + 1:].lstrip()
                break
        else:
            return rest, ""
    else:
        shape, _, tail = rest.partition(" ")
    return shape, re.match(r"[\w\-]*", tail).group(0)


def _stack_frames(lines: list[str]):
    """``frame id -> [(file, line, function), ...]``, innermost first, from the tables that
    newer XLA writes at the top of a module's text (an instruction's metadata then names its
    ``stack_frame_id``). The printer of jaxlib 0.10-0.11 writes each ``parent_frame_id`` one
    past the frame it names, a root's as its own id's ``1`` past nothing (checked against the
    call chains of this library's programs); a text with a ``parent_frame_id=0`` is read as the
    other convention, ids as written and 0 for none."""
    tables, current = {name: {} for name in _TABLES}, None
    for line in lines:
        if line in _TABLES:
            current = line
        elif current and not line.strip():
            current = None
        elif current:
            key, _, rest = line.partition(" ")
            tables[current][int(key)] = rest
    files = {k: os.path.basename(v.strip('"')) for k, v in tables["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
    locs = {}
    for k, v in tables["FileLocations"].items():
        m = re.match(r"\{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)", v)
        if m:
            locs[k] = (files.get(int(m[1]), "?"), int(m[3]), funcs.get(int(m[2]), "?"))
    parsed = {}
    for k, v in tables["StackFrames"].items():
        m = re.match(r"\{file_location_id=(\d+) parent_frame_id=(\d+)\}", v)
        if m:
            parsed[k] = (int(m[1]), int(m[2]))
    shift = 0 if any(parent == 0 for _, parent in parsed.values()) else 1
    frames = {k: (loc, parent - shift) for k, (loc, parent) in parsed.items()}

    def stack(frame: int):
        out, seen = [], set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            loc, frame = frames[frame]
            if loc in locs:
                out.append(locs[loc])
        return out

    return stack


def hlo_instructions(hlo_text: str) -> dict:
    """``{instruction name: dict(shape, opcode, op_name, stack)}`` of a compiled program's HLO
    text; ``stack`` the call stack it came from, ``[(file, line, function), ...]`` innermost
    first (the metadata's stack frame, or its one ``source_file``/``source_line``)."""
    lines = hlo_text.splitlines()
    stack = _stack_frames(lines)
    out = {}
    for line in lines:
        m = _INSTRUCTION.match(line)
        if not m:
            continue
        shape, opcode = _shape_and_opcode(m.group(2))
        op = _OP_NAME.search(line)
        frame, src = _FRAME_ID.search(line), _SOURCE.search(line)
        frames = (stack(int(frame.group(1))) if frame else
                  [(os.path.basename(src.group(1)), int(src.group(2)), "")] if src else [])
        out[m.group(1)] = dict(shape=shape, opcode=opcode, op_name=op.group(1) if op else "",
                               stack=frames)
    return out


def frame_text(frame) -> str:
    file, line, function = frame
    return f"{file}:{line} {function}".rstrip()


def code_at(where: str) -> str:
    """The source text of a ``"file:line ..."`` of this project's package or envs, stripped
    (``""`` if not found): the phase table shows what each line of the iteration does."""
    m = re.match(r"([\w.]+):(\d+)", where)
    if not m:
        return ""
    for folder in ("kdpp_jax", "envs"):
        path = ROOT / folder / m.group(1)
        if path.is_file():
            lines = path.read_text().splitlines()
            n = int(m.group(2))
            return lines[n - 1].strip() if 0 < n <= len(lines) else ""
    return ""


#: the function whose lines name an iteration's phases (exploration, growth, regression, test)
PHASE_FUNCTION = "Learner._iteration"


def device_events(events: list[dict], instructions: dict,
                  module: str | None = None) -> list[tuple[str, str, float]]:
    """``(kernel name, HLO instruction, microseconds)`` of every kernel in a trace's events: a
    GPU's (``/device:GPU`` processes; their ``hlo_op`` argument names the instruction; with
    ``module``, only those whose ``hlo_module`` argument is that program's, where the events
    carry one) if it has any, else the host's thunks named after an instruction of
    ``instructions``."""
    pids = {e["pid"]: e.get("args", {}).get("name", "") for e in events
            if e.get("ph") == "M" and e.get("name") == "process_name"}
    timed = [e for e in events if e.get("ph") == "X" and "dur" in e]
    gpu = [e for e in timed if "/device:GPU" in pids.get(e.get("pid"), "")]
    if gpu:
        if module and any("hlo_module" in (e.get("args") or {}) for e in gpu):
            gpu = [e for e in gpu if (e.get("args") or {}).get("hlo_module") == module]
        return [(e["name"], (e.get("args") or {}).get("hlo_op", ""), float(e["dur"])) for e in gpu]
    return [(e["name"], e["name"], float(e["dur"])) for e in timed
            if e["name"] in instructions and instructions[e["name"]]["opcode"] not in CONTAINERS]


def kernel_table(kernels, instructions: dict, phase_function: str = PHASE_FUNCTION) -> list[dict]:
    """The kernels grouped by (name, HLO instruction), longest first: calls, seconds, the
    instruction's shape and op_name, ``source`` (the innermost frame, ``"file:line function"``)
    and ``phase`` (the outermost frame in ``phase_function``: the line of the iteration that
    called it; ``""`` if none)."""
    by = collections.defaultdict(lambda: [0.0, 0])
    for name, op, us in kernels:
        by[(name, op)][0] += us
        by[(name, op)][1] += 1
    rows = []
    for (name, op), (us, calls) in by.items():
        info = instructions.get(op, dict(shape="", op_name="", stack=[]))
        stack = info["stack"]
        phases = [f for f in stack if f[2] == phase_function]
        rows.append(dict(kernel=name, hlo=op, calls=calls, seconds=us * 1e-6, shape=info["shape"],
                         op_name=info["op_name"],
                         source=frame_text(stack[0]) if stack else "",
                         phase=frame_text(phases[-1]) if phases else "",
                         stack=[frame_text(f) for f in stack]))
    return sorted(rows, key=lambda r: -r["seconds"])


def summed_by(rows: list[dict], key: str) -> list[dict]:
    """:func:`kernel_table`'s rows summed by ``key`` (``"source"`` or ``"phase"``; ``""``: no
    metadata), longest first."""
    by = collections.defaultdict(lambda: [0.0, 0])
    for r in rows:
        by[r[key]][0] += r["seconds"]
        by[r[key]][1] += r["calls"]
    return sorted((dict(where=s, seconds=t, calls=n) for s, (t, n) in by.items()),
                  key=lambda r: -r["seconds"])


def trace_events(directory: str) -> list[dict]:
    """The events of the one Perfetto trace ``jax.profiler.trace(directory,
    create_perfetto_trace=True)`` wrote."""
    files = glob.glob(f"{directory}/**/*.trace.json.gz", recursive=True)
    if len(files) != 1:
        raise RuntimeError(f"expected one trace under {directory}, found {files}")
    with gzip.open(files[0]) as f:
        trace = json.load(f)
    return trace["traceEvents"] if isinstance(trace, dict) else trace


def profile(config: str, seeds: int = 1, warmup: int = 3, overrides=(),
            phase_function: str = PHASE_FUNCTION) -> dict:
    """One traced iteration after ``warmup`` of ``config`` with ``seeds`` seeds: the host time,
    the kernel, source and phase tables (phases: the lines of ``phase_function``), the
    dictionary sizes and the stored samples."""
    import jax
    import numpy as np

    from bench import iteration_keys, seeded_run
    from kdpp_jax.train import device_description, stack_states

    if seeds < 1 or warmup < 1:
        raise ValueError(f"seeds and warmup must be >= 1, got {seeds} and {warmup}")
    cfg, learner, step = seeded_run(config, overrides, warmup + 1)
    state = stack_states([learner.init()] * seeds)
    keys_at = iteration_keys(cfg.run.seed, seeds)
    for t in range(warmup):
        state, metrics = step(state, keys_at(t))
        jax.block_until_ready(metrics)
    key = jax.block_until_ready(keys_at(warmup))  # made before the trace: not in its kernels
    text = step.lower(state, key).compile().as_text()
    instructions = hlo_instructions(text)
    module = re.match(r"HloModule ([\w.\-]+)", text)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        with jax.profiler.trace(d, create_perfetto_trace=True):
            _, metrics = step(state, key)
            jax.block_until_ready(metrics)
        host = time.perf_counter() - t0
        kernels = device_events(trace_events(d), instructions, module and module.group(1))
    rows = kernel_table(kernels, instructions, phase_function)
    return dict(phase_function=phase_function, device=device_description(), config=str(config),
                seeds=seeds, warmup=warmup, overrides=list(overrides), host_seconds_traced=host,
                busy_seconds=sum(r["seconds"] for r in rows), kernel_count=len(kernels),
                dictionary_size=np.asarray(metrics["dictionary_size"]).ravel().tolist(),
                samples=np.asarray(metrics["samples"]).ravel().tolist(),
                kernels=rows, sources=summed_by(rows, "source"), phases=summed_by(rows, "phase"))


def print_profile(p: dict, top: int) -> None:
    print(f"# {p['config']} on {p['device']}: {p['seeds']} seed(s), iteration {p['warmup'] + 1}, "
          f"dictionary {p['dictionary_size']}, samples {p['samples']}")
    print(f"host (traced) {p['host_seconds_traced'] * 1e3:.2f} ms, busy "
          f"{p['busy_seconds'] * 1e3:.2f} ms in {p['kernel_count']} kernels")
    busy = p["busy_seconds"] or 1.0
    print(f"\nby the line of {p['phase_function']} that called it:")
    for r in p["phases"]:
        print(f"{r['seconds'] * 1e3:8.3f} ms {100 * r['seconds'] / busy:5.1f}% {r['calls']:5d}  "
              f"{r['where'] or '(none)'}  {code_at(r['where'])[:70]}")
    print(f"\n{'ms':>8s} {'calls':>5s}  kernel [HLO instruction] shape  source  (phase)")
    for r in p["kernels"][:top]:
        print(f"{r['seconds'] * 1e3:8.3f} {r['calls']:5d}  {r['kernel'][:70]} [{r['hlo']}] "
              f"{r['shape'][:50]}  {r['source'] or '-'}  ({r['phase'] or '-'})")
    print(f"\n{'ms':>8s} {'calls':>5s}  source (innermost frame)")
    for r in p["sources"][:top]:
        print(f"{r['seconds'] * 1e3:8.3f} {r['calls']:5d}  {r['where'] or '(no metadata)'}")


#: XLA's flag that runs no kernel in a GPU command buffer (CUDA graph). Inside one, a kernel's
#: trace event names the buffer (``command_buffer_1202``), not its HLO instruction, so the tables
#: could not place it: on an H100 (ten seeds of ``configs/arm4.toml`` with ``gram_inverse``,
#: 2026-12-23) 72.9% of the busy time had no source line with XLA's default, none of it but
#: the runtime's own copies without (busy 31.41 against 31.29 ms). The script sets it unless
#: ``--command-buffers``; it acts only where jax has not started yet (a fresh process).
NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="


def without_command_buffers() -> None:
    """Adds :data:`NO_COMMAND_BUFFERS` to ``XLA_FLAGS`` (read when jax's backend starts)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_enable_command_buffer" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + NO_COMMAND_BUFFERS).strip()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("config")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--warmup", type=int, default=3, help="iterations run before the traced one")
    p.add_argument("--top", type=int, default=40)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--phase", default=PHASE_FUNCTION,
                   help="the function whose lines the phase table names, e.g. Learner.regression")
    p.add_argument("--json", type=Path)
    p.add_argument("--command-buffers", action="store_true",
                   help="keep XLA's GPU command buffers (its default; see NO_COMMAND_BUFFERS)")
    a = p.parse_args(argv)
    if a.seeds < 1 or a.warmup < 1 or a.top < 1:
        p.error("--seeds, --warmup and --top must be >= 1")
    if not a.command_buffers:
        without_command_buffers()
    from kdpp_jax.config import ConfigError

    try:
        result = profile(a.config, a.seeds, a.warmup, a.set, a.phase)
    except ConfigError as e:
        p.error(str(e))
    print_profile(result, a.top)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"\nwrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
