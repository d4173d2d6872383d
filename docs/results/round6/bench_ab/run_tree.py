"""Run a script against the t3vf_rl of another tree: drop the editable finder, put the tree first."""
import runpy
import sys

tree, script = sys.argv[1], sys.argv[2]
sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower() and "editable" not in type(f).__module__]
sys.path.insert(0, tree)
sys.argv = [script, *sys.argv[3:]]
runpy.run_path(script, run_name="__main__")
