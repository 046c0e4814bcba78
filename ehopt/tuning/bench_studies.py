"""The ``"tune_studies"`` benchmark: wall time of whole tuning studies, as a user runs them.

Each study is ``python studies/tune_pd.py [STUDY] --out TMP --quiet`` in a subprocess
(a fresh interpreter, as on the command line), timed with its CPU time (the children's
``getrusage``):

- the cylinder's study (``studies/tune_pd_cylinder.toml``) once into an empty JIT cache
  (*cold*: every compiled function built, as on a fresh machine) and ``repeats`` times
  with the cache warm;
- the main job (the rotary servo's default study, the peer), ``repeats`` times warm,
  each run right after a cylinder run, so that the ratio cylinder / main job of each
  pair is measured under the same load.

Goal (the servo-families issue): the cylinder's study under 2 minutes on this machine,
cold and warm. The spread of the repeats and the load average before and after are
recorded with them: the machine is shared.
"""

from __future__ import annotations

import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ehopt.tuning.bench import load_average

__all__ = ["GOAL_CYLINDER_STUDY_S", "benchmark_studies", "spread", "time_command"]

GOAL_CYLINDER_STUDY_S = 120.0


def time_command(
    cmd: list[str], env: dict[str, str] | None = None, cwd: Path | None = None
) -> dict:
    """Run ``cmd`` once; its wall and CPU time [s] (user + system of the children).

    Raises RuntimeError (with the command's last lines of output) when it fails: a
    failed study is no timing.
    """
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        tail = "\n".join((out.stdout + out.stderr).strip().splitlines()[-5:])
        raise RuntimeError(f"{' '.join(cmd)} failed with exit code {out.returncode}:\n{tail}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu}


def spread(values: list[float]) -> dict:
    """Median, least and largest of ``values``, and the values themselves."""
    return {
        "median": statistics.median(values),
        "min": min(values),
        "max": max(values),
        "values": list(values),
    }


def benchmark_studies(studies: Path, quick: bool = False, repeats: int = 3) -> dict:
    """Run the measurements above; returns the ``"tune_studies"`` block.

    ``studies``: the repository's ``studies`` folder (``tune_pd.py`` and
    ``tune_pd_cylinder.toml``); ``quick``: the studies' ``--quick`` versions, one warm
    repeat (a smoke run: its times say nothing of the goal, which is then not judged).
    """
    repeats = 1 if quick else int(repeats)
    if repeats < 1:
        raise ValueError(f"repeats = {repeats}: at least one run of each study")
    script, cylinder_study = Path(studies) / "tune_pd.py", Path(studies) / "tune_pd_cylinder.toml"
    for path in (script, cylinder_study):
        if not path.is_file():
            raise FileNotFoundError(f"studies = {studies}: no {path.name} there")

    def study_cmd(study: Path | None, out: Path) -> list[str]:
        cmd = [sys.executable, str(script), *([str(study)] if study is not None else [])]
        return cmd + ["--out", str(out), "--quiet"] + (["--quick"] if quick else [])

    load_before = load_average()
    env = {**os.environ, "MPLBACKEND": "Agg"}
    with tempfile.TemporaryDirectory(prefix="ehopt_bench_studies_") as tmp:
        tmp = Path(tmp)
        cold_env = {**env, "EHOPT_CACHE": str(tmp / "cold_cache")}
        cold = time_command(study_cmd(cylinder_study, tmp / "cold"), cold_env)
        cylinder, main_job = [], []
        for i in range(repeats):
            cylinder.append(time_command(study_cmd(cylinder_study, tmp / f"c{i}"), env))
            main_job.append(time_command(study_cmd(None, tmp / f"r{i}"), env))
    ratios = [c["wall_s"] / r["wall_s"] for c, r in zip(cylinder, main_job, strict=True)]
    warm = spread([c["wall_s"] for c in cylinder])
    block = {
        "quick": quick,
        "case": (
            "python studies/tune_pd.py studies/tune_pd_cylinder.toml (the cylinder's study) "
            "and python studies/tune_pd.py (the main job), each a fresh interpreter"
        ),
        "cylinder_cold": cold,
        "cylinder_warm_wall_s": warm,
        "cylinder_warm_cpu_s": spread([c["cpu_s"] for c in cylinder]),
        "main_job_wall_s": spread([r["wall_s"] for r in main_job]),
        "main_job_cpu_s": spread([r["cpu_s"] for r in main_job]),
        "ratio_cylinder_to_main_job": spread(ratios),
        "goal": {"cylinder_study_s_below": GOAL_CYLINDER_STUDY_S},
        "load_average": {"before": load_before, "after": load_average()},
        "cpu_count": os.cpu_count(),
    }
    if quick:
        block["goal_met"] = None
        block["verdict"] = "quick studies: a smoke run, the 2-minute goal is not judged"
        return block
    met = cold["wall_s"] < GOAL_CYLINDER_STUDY_S and warm["max"] < GOAL_CYLINDER_STUDY_S
    block["goal_met"] = met
    block["verdict"] = (
        f"cylinder study: cold cache {cold['wall_s']:.1f} s, warm {warm['median']:.1f} s "
        f"(min {warm['min']:.1f}, max {warm['max']:.1f} over {repeats} runs); goal "
        f"{GOAL_CYLINDER_STUDY_S:g} s {'met' if met else 'NOT met'}; the main job "
        f"{block['main_job_wall_s']['median']:.1f} s, ratio "
        f"{block['ratio_cylinder_to_main_job']['median']:.2f}"
    )
    return block
