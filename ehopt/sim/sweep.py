"""Monte-Carlo sweeps of the exact closed loop: many parameter sets, batched, on any executor.

Thousands of closed loops of a servo family's exact model (stiction, hard
saturation, deadband; the family named by `SweepSpec.family`, the rotary servo
by default) are simulated with the batched fixed-step simulator
of `ehopt.sim.batch`, in chunks. Each chunk is one CasADi ``map`` over the
machine's cores; the chunks go to any `concurrent.futures.Executor`: the
calling process (``"threads"``), a process pool (``"processes"``), a local
Dask cluster (``"dask-local"``) or a Dask scheduler at an address
(``"tcp://host:8786"``), with no change to the calling code
(`sweep_executor`). Workers rebuild the simulator from a plain, picklable
`SweepSpec`, so nothing CasADi crosses a process boundary.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ehopt.model.families import FAMILIES, ROTARY
from ehopt.model.family import Family
from ehopt.model.implementation import Implementation
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.model.references import Reference
from ehopt.model.uncertainty import Samples, Uncertainty
from ehopt.progress import Progress
from ehopt.sim.batch import BatchSimulator
from ehopt.sim.batch_sampled import SampledBatchSimulator

__all__ = [
    "MonteCarloResult",
    "SweepSpec",
    "evaluate_chunk",
    "metric_summary",
    "monte_carlo",
    "run_sweep",
    "family_spec",
    "spec_family",
    "summarize",
    "sweep_executor",
    "SCHEDULERS",
]

SCHEDULERS = ("threads", "processes", "dask-local")
METRICS = ("rise_time_s", "overshoot_pct", "final_error_pct", "settling_time_s", "iae")
# An overshoot below this (% of the step) counts as none: the batch scheme's
# discretisation error on overshoot is ~0.05 % of the step (see ehopt.sim.batch).
OVERSHOOT_THRESHOLD_PCT = 0.1


@dataclass(frozen=True)
class SweepSpec:
    """Everything a worker needs to rebuild the batch simulator (plain, hashable data).

    Attributes
    ----------
    reference : position reference relative to the family's origin (a step for step metrics)
    t_final : record length [s]
    dt : sample time [s]
    substeps : integration steps per sample
    threads : CasADi map threads per chunk (None: all cores of the worker)
    jit : compile to C (None: when a compiler is found)
    implementation : a sampled controller (`ehopt.sim.batch_sampled`; ``dt`` and
        ``substeps`` then follow from its sample time), or None for the analog loop
    family : the servo family of the rows: a name of `ehopt.model.families.FAMILIES`
        (picklable, for process and Dask workers), a `Family` of your own (in-process
        executors only), or None: the rotary servo (`monte_carlo` and the certificate
        set it from their nominal parameters)
    """

    reference: Reference
    t_final: float = 2.0
    dt: float = 1e-3
    substeps: int = 10
    threads: int | None = None
    jit: bool | None = None
    implementation: Implementation | None = None
    family: str | Family | None = None

    @property
    def sampled(self) -> bool:
        return self.implementation is not None and self.implementation.sampled


def spec_family(spec: SweepSpec) -> Family:
    """The `Family` a spec names (None: the rotary servo)."""
    f = spec.family
    if f is None:
        return ROTARY
    if isinstance(f, Family):
        return f
    if f not in FAMILIES:
        raise ValueError(
            f"SweepSpec.family = {f!r} is not a known servo family; known: "
            f"{', '.join(FAMILIES)} (or pass your own Family)"
        )
    return FAMILIES[f]


def family_spec(spec: SweepSpec, params: ParamSet) -> SweepSpec:
    """``spec`` for the family of ``params``: its ``family`` set where None (a name where the
    family is a shipped one), a ValueError where it names another family."""
    family = family_of(params)
    if spec.family is None:
        name = family.name if FAMILIES.get(family.name) is family else family
        return dataclasses.replace(spec, family=name)
    if spec_family(spec) is not family:
        raise ValueError(
            f"the sweep is for the {spec_family(spec).name} family, the parameters are "
            f"{family.name} ones"
        )
    return spec


@lru_cache(maxsize=8)
def _simulator(spec: SweepSpec) -> BatchSimulator | SampledBatchSimulator:
    # One per worker process and spec: building and compiling costs ~0.3 s.
    family = spec_family(spec)
    if spec.sampled:
        return SampledBatchSimulator(
            spec.reference,
            spec.t_final,
            spec.implementation,
            threads=spec.threads,
            jit=spec.jit,
            family=family,
        )
    return BatchSimulator(
        spec.reference,
        spec.t_final,
        dt=spec.dt,
        substeps=spec.substeps,
        threads=spec.threads,
        jit=spec.jit,
        family=family,
    )


def evaluate_chunk(
    spec: SweepSpec,
    values: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    keep: bool = False,
    draws: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Simulate one chunk and return its step metrics (runs in a worker).

    Parameters
    ----------
    spec : the sweep definition
    values : (n, n_p) parameter sets of the spec's family, SI, the table's order
        (rotary: (n, 16), `Params.names()` order)
    kp, kd : (n,) gains
    keep : also return the load-position trajectories ``position`` (n, N+1) (the
        family's position, absolute)
    draws : (n,) noise draw indices of a sampled, noisy controller (default 0..n-1)

    Returns
    -------
    ``{metric: (n,)}`` for ``METRICS`` plus ``rose``, ``settled``,
    ``stuck_at_end``, ``success`` and the wall time of the chunk (and ``left_range``,
    the position left the family's range, for a family with one: the cylinder).
    """
    sim = _simulator(spec)
    res = sim.run(values, kp, kd, draws=draws) if spec.sampled else sim.run(values, kp, kd)
    out = res.step_metrics()
    out["stuck_at_end"] = res.stuck_at_end
    out["success"] = res.success
    if res.left_range is not None:
        out["left_range"] = res.left_range
    out["wall_time_s"] = np.array([res.stats["wall_time_s"]])
    if keep:
        out["position"] = res.position
    return out


class _InlineExecutor(cf.Executor):
    """Runs each task at submit time in this process (CasADi threads use the cores)."""

    def submit(self, fn, /, *args, **kwargs):
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as err:  # noqa: BLE001 - handed to the caller via the future
            fut.set_exception(err)
        return fut


@contextlib.contextmanager
def sweep_executor(scheduler: str | None = None, workers: int | None = None) -> Iterator[tuple]:
    """An executor for `run_sweep`, as a context manager yielding ``(executor, info)``.

    Parameters
    ----------
    scheduler : ``"threads"`` (default: this process, CasADi map threads on
        every core), ``"processes"`` (a `ProcessPoolExecutor`), ``"dask-local"``
        (a `distributed.LocalCluster` started and closed here) or the address
        of a running Dask scheduler (``"tcp://host:port"``)
    workers : processes / Dask workers (default: the number of cores)

    ``info`` describes the backend (name, workers) for provenance, and
    ``threads_per_task``: the CasADi map threads a chunk should use there
    (`SweepSpec.threads`; 1 where the workers already fill the cores).
    """
    scheduler = scheduler or "threads"
    n = workers or os.cpu_count() or 1
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"workers = {workers!r} must be an integer >= 1")
    if scheduler == "threads":
        yield _InlineExecutor(), {"scheduler": "threads", "workers": 1, "threads_per_task": None}
        return
    if scheduler == "processes":
        with cf.ProcessPoolExecutor(max_workers=n) as pool:
            yield pool, {"scheduler": "processes", "workers": n, "threads_per_task": 1}
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ValueError(
            f"scheduler {scheduler!r} needs Dask: pip install 'dask[distributed]' "
            "(or the ehopt 'dask' extra)"
        ) from None
    if scheduler == "dask-local":
        with (
            LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
            ) as cluster,
            Client(cluster) as client,
        ):
            yield (
                client.get_executor(),
                {
                    "scheduler": "dask-local",
                    "workers": n,
                    "threads_per_task": 1,
                },
            )
        return
    if "://" not in scheduler:
        raise ValueError(
            f"scheduler {scheduler!r}: expected one of {list(SCHEDULERS)} "
            "or a Dask scheduler address such as tcp://127.0.0.1:8786"
        )
    with Client(scheduler) as client:
        count = len(client.scheduler_info().get("workers", {}))
        yield (
            client.get_executor(),
            {
                "scheduler": scheduler,
                "workers": count,
                "threads_per_task": 1,
            },
        )


def run_sweep(
    spec: SweepSpec,
    values: np.ndarray,
    kp: np.ndarray | float,
    kd: np.ndarray | float,
    executor: cf.Executor | None = None,
    chunk_size: int = 64,
    keep: bool = False,
    progress: Progress | None = None,
    first_draw: int = 0,
) -> dict[str, np.ndarray]:
    """Simulate every row of ``values`` with gains ``kp``, ``kd`` in chunks on ``executor``.

    Row ``i`` of a sampled, noisy sweep sees noise draw ``first_draw + i``.

    Returns the concatenated outputs of `evaluate_chunk` (in input order) plus
    ``wall_time_s`` (whole sweep) and ``simulations_per_s``. ``progress`` gets
    the simulations done as the chunks come back (default: none).
    """
    progress = progress or Progress.off()
    values = np.atleast_2d(np.asarray(values, dtype=float))
    n = values.shape[0]
    kp = np.broadcast_to(np.asarray(kp, dtype=float), (n,))
    kd = np.broadcast_to(np.asarray(kd, dtype=float), (n,))
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size = {chunk_size!r} must be an integer >= 1")
    executor = executor or _InlineExecutor()
    wall = time.perf_counter()
    bounds = [(i, min(i + chunk_size, n)) for i in range(0, n, chunk_size)]
    futures = [
        executor.submit(
            evaluate_chunk,
            spec,
            values[a:b].copy(),
            kp[a:b].copy(),
            kd[a:b].copy(),
            keep,
            np.arange(first_draw + a, first_draw + b),
        )
        for a, b in bounds
    ]
    parts = []
    for (_, b), future in zip(bounds, futures, strict=True):
        parts.append(future.result())
        progress.count(b, n, "simulations", wall)
    wall = time.perf_counter() - wall
    keys = [k for k in parts[0] if k != "wall_time_s"]
    out = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    out["chunk_wall_time_s"] = np.concatenate([p["wall_time_s"] for p in parts])
    out["wall_time_s"] = wall
    out["simulations_per_s"] = n / wall if wall > 0 else math.inf
    return out


def metric_summary(x: np.ndarray) -> dict[str, float | int | None]:
    """Mean, std, min, percentiles (5, 50, 95), max and count of the finite entries of ``x``."""
    ok = np.isfinite(x)
    if not ok.any():
        return {"count": 0, "undefined": int(x.size)}
    v = x[ok]
    p5, p50, p95 = np.percentile(v, [5, 50, 95])
    return {
        "count": int(v.size),
        "undefined": int(x.size - v.size),
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        "min": float(v.min()),
        "p5": float(p5),
        "median": float(p50),
        "p95": float(p95),
        "max": float(v.max()),
    }


@dataclass(frozen=True)
class MonteCarloResult:
    """Monte-Carlo closed-loop step responses of one gain pair.

    Attributes
    ----------
    kp, kd : the gains
    samples : the parameter samples (values (n, n_p), temperature (n,))
    metrics : ``{name: (n,)}`` rise time [s], overshoot and final error [% of
        the step], settling time [s], IAE [position unit s]; NaN where undefined
    rose, settled, stuck_at_end, success : (n,) booleans
    summary : distributions (see `metric_summary`), probabilities and worst cases
    stats : sweep wall time, simulations per second, backend
    """

    kp: float
    kd: float
    samples: Samples
    metrics: dict[str, np.ndarray]
    rose: np.ndarray
    settled: np.ndarray
    stuck_at_end: np.ndarray
    success: np.ndarray
    summary: dict
    stats: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.rose)

    @property
    def ok(self) -> bool:
        """Every simulation finished with finite states."""
        return bool(np.all(self.success))


def _worst(samples: Samples, values: np.ndarray, i: int) -> dict:
    return {
        "sample": int(i),
        "value": float(values[i]),
        "temperature_degC": float(samples.temperature[i]),
        "params": {name: float(samples.column(name)[i]) for name in samples.varied},
    }


def summarize(
    samples: Samples, metrics: dict[str, np.ndarray], rose: np.ndarray, success: np.ndarray
) -> dict:
    """Distribution summaries, probability of overshoot, worst cases (JSON-able)."""
    over = metrics["overshoot_pct"]
    out: dict = {
        "n": int(len(rose)),
        "failed_simulations": int(np.sum(~success)),
        "overshoot_threshold_pct": OVERSHOOT_THRESHOLD_PCT,
        "probability_of_overshoot": float(np.mean(over > OVERSHOOT_THRESHOLD_PCT)),
        "probability_of_no_rise": float(np.mean(~rose)),
        "distributions": {k: metric_summary(v) for k, v in metrics.items()},
        "worst_case": {},
    }
    n = len(rose)
    # probability estimates carry a binomial standard error
    p = out["probability_of_overshoot"]
    out["probability_of_overshoot_std_error"] = math.sqrt(max(p * (1 - p), 0.0) / n)
    # a response that never reaches 90 % has an infinitely bad rise time
    rise = np.where(rose, metrics["rise_time_s"], np.inf)
    for key, values in (
        ("rise_time_s", rise),
        ("overshoot_pct", over),
        ("abs_final_error_pct", np.abs(metrics["final_error_pct"])),
    ):
        finite_or_inf = np.where(np.isnan(values), -np.inf, values)
        i = int(np.argmax(finite_or_inf))
        out["worst_case"][key] = _worst(samples, values, i)
    return out


def monte_carlo(
    nominal: ParamSet,
    kp: float,
    kd: float,
    uncertainty: Uncertainty,
    n_samples: int,
    spec: SweepSpec,
    *,
    seed: int | None = 0,
    samples: Samples | None = None,
    executor: cf.Executor | None = None,
    chunk_size: int = 64,
    progress: Progress | None = None,
) -> MonteCarloResult:
    """Monte-Carlo step responses of the gains ``kp``, ``kd`` under ``uncertainty``.

    Parameters
    ----------
    nominal : nominal parameters the uncertainty spreads around (any family: the
        uncertainty must be for the same one)
    kp, kd : controller gains (>= 0)
    uncertainty : parameter distributions (see `ehopt.model.uncertainty`)
    n_samples : number of parameter sets drawn (ignored if ``samples`` given)
    spec : reference (a step), record length and integration settings (its family:
        None, set from ``nominal``, or the nominal's)
    seed : random seed of the draw (the same seed gives the same samples, so
        two designs can be compared on identical plants)
    samples : use these samples instead of drawing
    executor : where the chunks run (see `sweep_executor`; default: here)
    chunk_size : simulations per chunk (one CasADi map call)
    progress : draws done out of the total, as the chunks come back (default: none)

    Returns
    -------
    MonteCarloResult
    """
    if spec.reference.kind != "step":
        raise ValueError(
            f"the Monte Carlo reports step metrics; reference is {spec.reference.kind}"
        )
    for name, g in (("kp", kp), ("kd", kd)):
        if not (isinstance(g, (int, float, np.floating)) and math.isfinite(g) and g >= 0):
            raise ValueError(f"{name} = {g!r} must be a finite number >= 0")
    spec = family_spec(spec, nominal)
    if samples is None:
        samples = uncertainty.sample(nominal, n_samples, seed=seed)
    out = run_sweep(
        spec, samples.values, kp, kd, executor=executor, chunk_size=chunk_size, progress=progress
    )
    metrics = {k: out[k] for k in METRICS}
    summary = summarize(samples, metrics, out["rose"], out["success"])
    stats = {
        "wall_time_s": out["wall_time_s"],
        "simulations_per_s": out["simulations_per_s"],
        "chunk_size": chunk_size,
        "substeps": spec.substeps,
        "dt_s": spec.dt,
    }
    return MonteCarloResult(
        float(kp),
        float(kd),
        samples,
        metrics,
        out["rose"],
        out["settled"],
        out["stuck_at_end"],
        out["success"],
        summary,
        stats,
    )
