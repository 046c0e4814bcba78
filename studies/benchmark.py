"""Speed benchmarks against peers measured in the same run -> ``results/benchmark.json``.

Topics (each merged into the JSON file under its own key, others kept):

- ``simulate``: the exact closed-loop simulator against scipy ``solve_ivp``
  (LSODA, BDF, Radau) on the same equations, its profile, batches over
  processes (`ehopt.sim.rotary.bench.benchmark_simulate`);
- ``robustness``: closed-loop simulations per second of the batched Monte
  Carlo (`ehopt.sim.rotary.bench.benchmark_sweep`);
- ``mpc``: NMPC solve time per sample, Python RTI and the compiled C step, against
  do-mpc (`ehopt.mpc.bench`), for the rotary servo;
- ``mpc_cylinder``: the cylinder's compiled measured-output step beside it (the
  settings of ``results/mpc_compare_cylinder`` when it is there, else the cylinder's
  defaults; its own topic, so that it is measured without re-running do-mpc);
- ``tune``: the tuning NLP against Nelder-Mead (`ehopt.tuning.bench`);
- ``tune_studies``: the cylinder's whole tuning study, cold and warm, beside the main
  job (`ehopt.tuning.bench_studies`);
- ``families``: a 1 s exact step of each servo family, rotary and cylinder
  (`ehopt.sim.bench_families`).

Usage::

    python studies/benchmark.py [--quick]
        [--topic simulate|robustness|mpc|mpc_cylinder|tune|tune_studies|families|all]
        [--out results/benchmark.json]

Timings are wall-clock on a possibly shared machine: the load average before
and after is recorded with them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ehopt.io import merge_topic, read_topics

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "results" / "benchmark.json"
TOPICS = ("simulate", "robustness", "mpc", "mpc_cylinder", "tune", "tune_studies", "families")


def _simulate(quick: bool) -> tuple[dict, str]:
    from ehopt.sim.rotary.bench import benchmark_simulate

    block = benchmark_simulate(quick)
    b = block["batch"]
    line = (
        f"{block['verdict']}\nbatch of {b['n_simulations']}: serial "
        f"{b['serial']['sims_per_s']:.1f} sims/s, {b['process_pool']['workers']} processes "
        f"{b['process_pool']['sims_per_s']:.1f} sims/s"
    )
    return block, line


def _robustness(quick: bool) -> tuple[dict, str]:
    from ehopt.sim.rotary.bench import benchmark_sweep

    block = benchmark_sweep(quick)
    line = (
        f"robustness: {block['closed_loop_simulations_per_s']:.0f} closed-loop simulations/s "
        f"({block['speedup_vs_event_driven_serial']:.0f}x the event-driven simulator)"
    )
    return block, line


def _mpc(quick: bool) -> tuple[dict, str]:
    from ehopt.export.mpc_runtime import compiled_rti_builder
    from ehopt.mpc.bench import benchmark_mpc

    # the compiled C step beside the Python RTI (skipped, and said so, without gcc/make)
    block = benchmark_mpc(quick=quick, compiled_builder=compiled_rti_builder)
    return block, f"mpc: {block['verdict']}"


def _mpc_cylinder(quick: bool) -> tuple[dict, str]:
    cyl = _cylinder(quick)
    line = f"mpc_cylinder: the C step was not timed ({cyl.get('skipped')})"
    if "c" in cyl:
        c, g = cyl["c"], cyl["goal"]
        line = (
            f"mpc_cylinder: measured-output C step (N = {cyl['horizon']}, Ts = "
            f"{1e3 * cyl['dt_s']:g} ms): wall p50 {c['p50_ms']:.3g} ms, p99 {c['p99_ms']:.3g} ms; "
            f"CPU p50 {c['cpu']['p50_ms']:.3g} ms ({'met' if g['p50_met_cpu'] else 'NOT met'}), "
            f"p99 {c['cpu']['p99_ms']:.3g} ms ({'met' if g['p99_met_cpu'] else 'NOT met'}); "
            f"repeats CPU p99 {', '.join(f'{v:.3g}' for v in c['repeats']['cpu_p99_ms'])} ms "
            f"over {c['samples']} samples"
        )
    return cyl, line


def _cylinder(quick: bool) -> dict:
    """The cylinder's C ehopt_mpc_step_measured at its study's N and Ts (or its defaults)."""
    import json

    from ehopt.export.mpc_runtime import compiled_rti_builder
    from ehopt.export.mpc_settings import default_settings, study_settings
    from ehopt.model.implementation import CYLINDER_DEPLOYABLE
    from ehopt.model.presets import load_preset
    from ehopt.mpc.bench import benchmark_measured_family

    folder = DEFAULT_OUT.parent / "mpc_compare_cylinder"
    if (folder / "summary.json").is_file():
        summary = json.loads((folder / "summary.json").read_text())
        settings = study_settings(summary, "measured", label="results/mpc_compare_cylinder")
        steps = summary.get("steps", {"extend_50mm": 0.05, "retract_50mm": -0.05})
    else:
        settings = default_settings(load_preset("cylinder"), "measured")
        steps = {"extend_50mm": 0.05, "retract_50mm": -0.05}
    return benchmark_measured_family(
        settings,
        CYLINDER_DEPLOYABLE,
        steps,
        compiled_rti_builder,
        t_final=0.1 if quick else 0.3,
        repeats=1 if quick else 2,
    )


def _tune(quick: bool) -> tuple[dict, str]:
    from ehopt.tuning.bench import benchmark_tune

    block = benchmark_tune(quick=quick)
    return block, f"tune: {block['verdict']}"


def _tune_studies(quick: bool) -> tuple[dict, str]:
    from ehopt.tuning.bench_studies import benchmark_studies

    block = benchmark_studies(Path(__file__).resolve().parent, quick=quick)
    return block, f"tune_studies: {block['verdict']}"


def _families(quick: bool) -> tuple[dict, str]:
    from ehopt.sim.bench_families import benchmark_families

    block = benchmark_families(quick=quick)
    return block, f"families: {block['verdict']}"


RUNNERS = {
    "simulate": _simulate,
    "robustness": _robustness,
    "mpc": _mpc,
    "mpc_cylinder": _mpc_cylinder,
    "tune": _tune,
    "tune_studies": _tune_studies,
    "families": _families,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and gain pairs (smoke)")
    ap.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"JSON file to merge the topics into (default: {DEFAULT_OUT})",
    )
    ap.add_argument(
        "--topic",
        choices=(*TOPICS, "all"),
        default="all",
        help="which topic(s) to measure and merge (default: all)",
    )
    args = ap.parse_args(argv)
    try:
        read_topics(args.out)  # a bad --out fails now, before minutes of timing
    except ValueError as err:
        print(f"benchmark: --out {err}", file=sys.stderr)
        return 2
    if args.topic != "all":
        topics = (args.topic,)
    else:
        # the tune topics take minutes: in "all" only for full runs (the quick smoke
        # test keeps a sentinel "tune" key)
        quick_topics = ("mpc", "mpc_cylinder", "robustness", "simulate", "families")
        topics = quick_topics if args.quick else ("tune", "tune_studies", *quick_topics)
    for topic in topics:
        block, line = RUNNERS[topic](args.quick)
        path = merge_topic(args.out, topic, block)
        print(line)
        print(f"wrote key '{topic}' of {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
