"""docs/runs/bench-h200-2026-12-24b/scripts/ctime.py with the P P^T update's last-step widths off
(env FIXED=1, under the widths patch beside this file): every step gram_block wide."""
import os, runpy, sys
import kdpp_jax.learner as L
if os.environ.get("FIXED") == "1":
    L.step_widths = lambda block, unit: (block,)
sys.argv = ["ctime.py"] + sys.argv[1:]
here = os.path.dirname(os.path.abspath(__file__))
runpy.run_path(os.path.join(here, "..", "..", "bench-h200-2026-12-24b", "scripts", "ctime.py"),
               run_name="__main__")
