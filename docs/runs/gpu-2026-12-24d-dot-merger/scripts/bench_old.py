"""scripts/bench.py with the old forms patched in (gpujobs/oldforms.py)."""
import runpy, sys
from pathlib import Path
sys.path.insert(0, str(Path.cwd() / "gpujobs"))
import oldforms
oldforms.use(merge=True, oldsys=True)
sys.argv = ["scripts/bench.py"] + sys.argv[1:]
runpy.run_path("scripts/bench.py", run_name="__main__")
