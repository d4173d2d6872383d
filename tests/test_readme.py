"""The README's composition example runs exactly as written; its commands match .ci/run."""

import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_example_runs():
    block = README.split("<!-- readme-example -->", 1)[1]
    code = re.search(r"```python\n(.*?)```", block, re.S).group(1)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    records = re.findall(r"^(True|False) (\d+) (\d+) (\d\.\d\d)$", out.stdout, re.M)
    assert len(records) == 2, out.stdout
    assert all(int(steps) > 0 for _, steps, _, _ in records)


def test_ci_runs_the_readme_commands():
    ci = (ROOT / ".ci" / "run").read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", README, re.S)
    setup, tests = commands[0], commands[1]
    install = setup.split(" && .venv/bin/t3vf-rl eval")[0]
    assert install in ci and tests in ci
