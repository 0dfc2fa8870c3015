"""Renders a strip of frames of a learned hand policy turning the cap.

    MUJOCO_GL=osmesa python scripts/render_hand.py RUN_DIR [--seed 0] [--frames 6] [--out FILE.png]

Loads the newest checkpoint of a ``kdpp-train configs/hand.toml`` run, runs the greedy test rollout
(MJX) to get the learned action sequence, replays it in C MuJoCo from the same initial state and
renders frames offscreen (``MUJOCO_GL=osmesa`` on a CPU machine, ``egl`` on a GPU one). Needs
matplotlib for the strip.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--seed", type=int, default=0, help="which seed of the run")
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--out")
    args = p.parse_args(argv)
    run = Path(args.run_dir)

    import jax
    import mujoco

    from kdpp_jax.checkpoint import load_latest_checkpoint
    from kdpp_jax.config import config_from_dict
    from kdpp_jax.train import build_learner, stack_states

    cfg = config_from_dict(json.loads((run / "config.json").read_text()))
    learner = build_learner(cfg)
    template = stack_states([learner.init()] * cfg.run.seeds)
    ck = load_latest_checkpoint(run, template, cfg.to_dict())
    if ck is None:
        print(f"render_hand: error: no checkpoint in {run}", file=sys.stderr)
        return 2
    state = jax.tree_util.tree_map(lambda x: x[args.seed], ck.state)
    test, _, _ = jax.jit(learner.test_rollout)(state.dictionary, state.alpha, state.hyper.kernel)
    actions = np.asarray(test.action)
    env = learner.env
    ref = env.mujoco_rollout(actions)
    m = env.mj_model
    d = mujoco.MjData(m)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = m.stat.center
    cam.distance, cam.azimuth, cam.elevation = 1.9 * m.stat.extent, 90.0, -55.0
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 1  # show the marker on the cap's rim
    renderer = mujoco.Renderer(m, 360, 360)
    cap = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "cap")
    steps = np.linspace(0, len(actions), args.frames).round().astype(int)
    images, angles = [], []
    for k in steps:
        d.qpos[:] = ref["qpos"][k]
        d.act[:] = ref["act"][k]
        mujoco.mj_forward(m, d)
        renderer.update_scene(d, cam, opt)
        images.append(renderer.render().copy())
        angles.append(math.degrees(ref["qpos"][k][m.jnt_qposadr[cap]] - ref["qpos"][0][m.jnt_qposadr[cap]]))
    renderer.close()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(images), figsize=(2.4 * len(images), 2.8))
    for ax, img, k, ang in zip(np.atleast_1d(axes), images, steps, angles):
        ax.imshow(img)
        ax.set_title(f"step {k} ({0.25 * k:.2f} s)\ncap {ang:.0f} deg", fontsize=9)
        ax.axis("off")
    fig.suptitle(f"learned greedy policy, seed {args.seed}, after {ck.iteration} iterations", fontsize=10)
    fig.tight_layout()
    out = Path(args.out) if args.out else run / "hand_frames.png"
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
