"""Smoke tests of the plotting script on a synthetic run directory."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_plot_trace_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    rows = [{"seed": 0, "iteration": t, "success": t == 2,
             "trace_cap_angle": [0.01 * t * k for k in range(10)]} for t in range(3)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "plot_trace.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    png = tmp_path / "trace_cap_angle.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "plot_trace.py"), str(tmp_path),
                          "--metric", "nope"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no trace_nope" in bad.stderr


def test_kdpp_plot_learning_curves(tmp_path):
    pytest.importorskip("matplotlib")
    from kdpp_jax.plot import curves, main

    run = tmp_path / "run"
    run.mkdir()
    rows = [{"seed": s, "iteration": t, "test_return": -100.0 + 10 * t + s, "final_reward": -5.0 + t,
             "dictionary_size": 10 * t, "wall_s": 0.5} for s in range(2) for t in range(4 if s else 2)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    c = curves(run)
    assert c["test_return"].shape == (4, 2)
    assert c["test_return"][3, 0] == c["test_return"][1, 0]  # seed 0 froze after iteration 1
    assert main([str(run)]) == 0 and (run / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    assert main([str(tmp_path / "missing")]) == 2


def test_draw_arm_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    rows = [{"seed": 0, "iteration": 0, "final_reward": -3.0,
             "trace_obs": [[0.05 * k, -0.05 * k, 0.0] for k in range(1, 9)]}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "config.json").write_text(json.dumps({"env": {"name": "arm", "num_joints": 3}}))
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "draw_arm.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "arm_reaching.png").read_bytes()[:4] == b"\x89PNG"


def test_link_points_by_hand():
    sys.path.insert(0, str(ROOT / "scripts"))
    from draw_arm import link_points

    import numpy as np

    pts = link_points(np.array([np.pi / 2, -np.pi / 2]))
    np.testing.assert_allclose(pts, [[0, 0], [0, 0.5], [0.5, 0.5]], atol=1e-12)
