"""ctime.py with the P P^T update's last-step widths off (env FIXED=1): every step gram_block wide."""
import os, runpy, sys
import kdpp_jax.learner as L
if os.environ.get("FIXED") == "1":
    L.step_widths = lambda block, unit: (block,)
sys.argv = ["ctime.py"] + sys.argv[1:]
runpy.run_path(os.path.join(os.path.dirname(__file__), "ctime.py"), run_name="__main__")
