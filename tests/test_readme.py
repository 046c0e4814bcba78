"""The README's Python example runs as written, and the top-level API is what it says."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import ehopt

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs_as_written(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no Python example"
    proc = subprocess.run(
        [sys.executable, "-c", blocks[0]], capture_output=True, text=True, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert "StepMetrics(rise_time_s=" in proc.stdout


def test_top_level_names_resolve_lazily():
    proc = subprocess.run(
        [sys.executable, "-c", "import sys, ehopt; print('casadi' in sys.modules)"],
        capture_output=True,
        text=True,
    )
    assert proc.stdout.strip() == "False"  # `import ehopt` does not load the solvers
    for name in ehopt.__all__:
        assert getattr(ehopt, name) is not None, name
    assert ehopt.tune is ehopt.tuning.study.tune
    assert ehopt.simulate.__module__ == "ehopt.sim.closed_loop"
