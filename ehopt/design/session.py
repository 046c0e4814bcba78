"""The design page's server-side session: the study, caches and background work.

One `DesignSession` serves every tab. It keeps no per-tab state: each request
carries the whole `DesignState`. The study's servo family (its preset's:
`ehopt.model.family.Family`) decides what the page shows and offers: its position
and states in their display units, its parameter overrides, its operating points
(`ehopt.linear.loop.operating_loop`), its time-optimal solver
(`ehopt.limit.dispatch.rise_limit`) and its exact simulator. It caches what is slow
and shared (compiled integrators live in `ehopt.sim`; here: linearised loops,
time-optimal trajectories and landscapes) and computes the slow things off the
request path on one background thread (`Worker`, newest request first), so a slider
move only costs the exact step simulations. The saved tuning results of the same
study (``results/<study name>/summary.json`` from ``ehopt design``) provide the
landscape and the NLP optimum (and the deployable design, when the summary has one)
without re-solving, when their scenarios equal the study's. "Tune from here" runs
`ehopt.tuning.study.tune_and_certify` warm-started at the current gains on its
own thread, one run at a time, with its progress lines kept for the page.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, replace
from pathlib import Path

from ehopt.design import views
from ehopt.design.inputs import (
    DesignState,
    FieldError,
    FieldSpec,
    amplitude_field,
    gain_fields,
    implementation_fields,
    override_field,
    parse_state,
)
from ehopt.limit.dispatch import rise_limit
from ehopt.limit.time_optimal import OptimalControlError
from ehopt.linear.loop import OperatingLoop, operating_loop, operating_points
from ehopt.linear.rotary.operating_points import TrimError
from ehopt.model.paramset import ParamSet
from ehopt.model.presets import family_of
from ehopt.progress import Progress
from ehopt.sim.hybrid import SimulationError
from ehopt.tuning.gains import Scenario
from ehopt.tuning.landscape import LANDSCAPE_KD, LANDSCAPE_KP, LANDSCAPE_N
from ehopt.tuning.study import tune_and_certify, tune_options
from ehopt.tuning.study_file import DEFAULT_STUDY_TOML, ScenarioSpec, Study

__all__ = ["DesignSession", "TuneJob", "Worker"]

LOCUS_KP = (0.01, 1000.0)  # Kp range of the root locus
_MAX_CACHE = 64


class Worker:
    """One daemon thread running keyed jobs, newest first, each key once.

    ``submit(key, fn)`` queues ``fn`` unless the key is done, queued or running; the
    result (or the exception) lands in ``results[key]``. At most `depth` jobs wait:
    older ones are dropped (the page asked for something newer since).
    """

    def __init__(self, depth: int = 6):
        self.results: OrderedDict[Hashable, dict] = OrderedDict()
        self._queue: list[tuple[Hashable, Callable]] = []
        self._running: Hashable | None = None
        self._cv = threading.Condition()
        self._stop = False
        self._depth = depth
        self._thread = threading.Thread(target=self._loop, name="ehopt-design-worker", daemon=True)
        self._thread.start()

    def get(self, key: Hashable) -> dict | None:
        with self._cv:
            return self.results.get(key)

    def submit(self, key: Hashable, fn: Callable[[], dict]) -> None:
        with self._cv:
            if key in self.results or key == self._running:
                return
            queued = [f for k, f in self._queue if k == key]  # asked again: move it up
            self._queue = [(k, f) for k, f in self._queue if k != key]
            self._queue.append((key, queued[0] if queued else fn))
            del self._queue[: -self._depth]
            self._cv.notify()

    def pending(self, key: Hashable) -> bool:
        with self._cv:
            return key == self._running or any(k == key for k, _ in self._queue)

    def wait(self, key: Hashable, fn: Callable[[], dict], timeout: float) -> dict | None:
        """Submit and wait up to ``timeout`` s for the result (None if not ready)."""
        self.submit(key, fn)
        end = time.monotonic() + timeout
        with self._cv:
            while key not in self.results and time.monotonic() < end and not self._stop:
                self._cv.wait(timeout=max(0.0, end - time.monotonic()))
            return self.results.get(key)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._queue.clear()
            self._cv.notify_all()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                key, fn = self._queue.pop()  # newest first
                self._running = key
            try:
                result = fn()
            except Exception as err:  # the job's failure is its result, shown on the page
                result = {"status": "failed", "message": f"{type(err).__name__}: {err}"}
            with self._cv:
                self._running = None
                self.results[key] = result
                while len(self.results) > _MAX_CACHE:
                    self.results.popitem(last=False)
                self._cv.notify_all()


class _Lines:
    """A text stream keeping complete lines (the `Progress` of a tuning run)."""

    def __init__(self):
        self.lines: list[str] = []
        self._part = ""
        self._lock = threading.Lock()

    def write(self, text: str) -> int:
        with self._lock:
            self._part += text
            *done, self._part = self._part.split("\n")
            self.lines.extend(d for d in done if d)
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


@dataclass
class TuneJob:
    """One "tune from here" run: its state, progress lines and result."""

    id: int
    state: DesignState
    status: str = "running"  # running | done | failed
    started: float = field(default_factory=time.perf_counter)
    stream: _Lines = field(default_factory=_Lines)
    result: dict | None = None
    message: str = ""

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "status": self.status,
            "elapsed_s": time.perf_counter() - self.started,
            "lines": list(self.stream.lines),
            "result": self.result,
            "message": self.message,
        }


def _page_specs(study: Study) -> tuple[ScenarioSpec, ...]:
    """The written scenarios (with a confidence region: each at the region's centre)."""
    if study.region is None:
        return study.scenario_specs
    return tuple(s for s in study.scenario_specs if s.region_point == "centre")


def _saved_matches(saved: dict, scenarios: tuple[Scenario, ...]) -> bool:
    rows = saved.get("scenarios") or []
    if len(rows) != len(scenarios):
        return False
    for row, sc in zip(rows, scenarios, strict=True):
        if row.get("amplitude") != sc.amplitude or row.get("t_final") != sc.t_final:
            return False
        if row.get("params") != sc.params.to_dict():
            return False
    return True


class DesignSession:
    """Everything the page's requests share (see the module docstring).

    Parameters
    ----------
    study : the tuning study (its scenarios, parameters, tolerances and NLP settings)
    quick : tune from here with the quick NLP settings; coarse landscape when computed
    tune_results : folder of a saved ``tune_pd`` run of this study (summary.json), or None
    study_text : the study's TOML when it was not read from a file (default: its file's
        text, or the built-in study's)
    """

    def __init__(
        self,
        study: Study,
        *,
        quick: bool = False,
        tune_results: Path | None = None,
        study_text: str | None = None,
    ):
        self.study = study
        self.quick = quick
        # the study's own text, for the study file a save writes (see `ehopt.design.save`)
        self.study_dir = None
        if study_text is not None:
            self.study_text = study_text
        elif study.source == "<default>":
            self.study_text = DEFAULT_STUDY_TOML
        elif Path(study.source).is_file():
            self.study_text = Path(study.source).read_text()
            self.study_dir = Path(study.source).resolve().parent
        else:
            raise ValueError(f"study {study.source!r} is no file: pass its TOML as study_text")
        self.specs = _page_specs(study)
        base = study.base
        self.scenario_params = tuple(
            base.with_(**s.changes) if s.changes else base for s in self.specs
        )
        # the linear analysis runs on the study's nominal parameters (region: its centre)
        region_names = () if study.region is None else study.region.names
        centre = {n: self.specs[0].changes[n] for n in region_names}
        self.nominal: ParamSet = base.with_(**centre) if centre else base
        self.family = family_of(self.nominal)
        self.ops = operating_points(self.nominal)  # {name: description}, the first: default
        self.op_names = tuple(self.ops)
        o = study.options
        kp0 = min(max(o.kp_initial, 0.05), o.kp_max)
        self.saved, self.saved_source = self._read_saved(tune_results)
        if self.saved is not None and self.saved.get("pd"):
            # the page starts at the saved optimum, to the 6 digits its fields show
            kp0, kd0 = (float(f"{self.saved['pd'][k]:.6g}") for k in ("kp", "kd"))
        else:
            kd0 = o.kd_initial
        fields: list[FieldSpec] = list(gain_fields(kp0, kd0, o.kp_max, o.kd_max, self.family))
        fields += [amplitude_field(i, s.name, s.amplitude, self.nominal)
                   for i, s in enumerate(self.specs)]  # fmt: skip
        fields += [override_field(ov, getattr(self.nominal, ov.name), self.nominal)
                   for ov in self.family.overrides()]  # fmt: skip
        fields += implementation_fields()
        self.fields = {f.key: f for f in fields}
        self.worker = Worker()
        self._plants: OrderedDict[tuple, OperatingLoop | str] = OrderedDict()
        self._plants_lock = threading.Lock()
        self._tune_lock = threading.Lock()
        self._jobs: dict[int, TuneJob] = {}
        self._job_ids = itertools.count(1)
        self.closed = False

    # ------------------------------------------------------------------ state
    def parse(self, raw: object) -> DesignState:
        """Validate a request's state (`ehopt.design.inputs.parse_state`)."""
        return parse_state(raw, self.fields, len(self.specs), self.nominal, self.op_names)

    def initial_state(self) -> DesignState:
        f = self.fields
        return DesignState(
            f["kp"].value,
            f["kd"].value,
            tuple(s.amplitude for s in self.specs),  # SI (the fields show them scaled)
            (),
            self.op_names[0],
        )

    def scenarios(self, state: DesignState) -> tuple[Scenario, ...]:
        """The study's scenarios at the state's amplitudes with the page's overrides."""
        ov = dict(state.overrides)
        return tuple(
            Scenario(s.name, a, s.t_final, p.with_(**ov) if ov else p)
            for s, a, p in zip(self.specs, state.amplitudes, self.scenario_params, strict=True)
        )

    def params(self, state: DesignState) -> ParamSet:
        """The nominal parameters with the page's overrides (linear analysis)."""
        ov = dict(state.overrides)
        return self.nominal.with_(**ov) if ov else self.nominal

    # ------------------------------------------------------------------ saved results
    def _read_saved(self, folder: Path | None) -> tuple[dict | None, str | None]:
        if folder is None:
            return None, None
        path = Path(folder) / "summary.json"
        try:
            saved = json.loads(path.read_text())
        except (OSError, ValueError):
            return None, None
        nominal = tuple(
            Scenario(s.name, s.amplitude, s.t_final, p)
            for s, p in zip(self.specs, self.scenario_params, strict=True)
        )
        if not isinstance(saved, dict) or not _saved_matches(saved, nominal):
            return None, None
        return saved, str(path)

    def markers(self) -> dict:
        """The NLP optimum and the deployable design of the saved results (None if absent)."""
        out: dict = {"nlp": None, "deployable": None, "source": self.saved_source}
        if self.saved is None:
            return out
        pd = self.saved.get("pd") or {}
        if pd.get("kp") is not None:
            out["nlp"] = {"kp": pd["kp"], "kd": pd["kd"], "certified": pd.get("certified")}
        dep = self.saved.get("deployable")
        if isinstance(dep, dict) and dep.get("kp") is not None:
            out["deployable"] = {
                "kp": dep["kp"],
                "kd": dep["kd"],
                "certified": dep.get("certified"),
                "implementation": dep.get("implementation"),
            }
        return out

    def family_view(self) -> dict:
        """The family as the page shows it: names, display units and factors (SI -> shown)."""
        f = self.family

        def quantity(q) -> dict:
            return {"name": q.name, "unit": q.shown_unit, "factor": q.display_factor,
                    "description": q.description}  # fmt: skip

        return {
            "name": f.name,
            "title": f.title,
            "origin": float(f.reference_origin(self.nominal)),
            "position": quantity(f.position.quantity),
            "speed": quantity(f.speed.quantity),
            "states": [quantity(f.states[i]) for i in f.page_states],
        }

    def config(self) -> dict:
        """What the page needs to build itself."""
        o = self.study.options
        return {
            "study": {
                "name": self.study.name,
                "source": self.study.source,
                "description": self.study.description,
                "region": self.study.region is not None,
            },
            "scenarios": [
                {"name": s.name, "amplitude": s.amplitude, "t_final": s.t_final} for s in self.specs
            ],
            "fields": [f.to_dict() for f in self.fields.values()],
            "family": self.family_view(),
            "operating_points": [{"name": n, "description": d} for n, d in self.ops.items()],
            "state": self.initial_state().to_dict(),
            "markers": self.markers(),
            "tolerances": {
                "overshoot_pct": o.certify_overshoot_pct,
                "final_error_pct": o.final_error_pct,
                "phase_margin_deg": o.phase_margin_deg,
            },
            "quick": self.quick,
        }

    # ------------------------------------------------------------------ step responses
    def _limit_job(self, params: ParamSet, amplitude: float) -> Callable[[], dict]:
        def job() -> dict:
            try:
                res = rise_limit(params, amplitude, quick=self.quick, raise_on_failure=False)
            except (OptimalControlError, ValueError, RuntimeError) as err:
                return {"status": "failed", "message": str(err)}
            if not res.success:
                return {"status": "failed", "message": f"IPOPT: {res.status}"}
            return {"status": "ready", "result": res}

        return job

    def limit(self, sc: Scenario, wait: float = 0.0) -> dict:
        """The time-optimal trajectory of a scenario: ready, failed or pending (queued)."""
        key = ("limit", sc.params, sc.amplitude)
        job = self._limit_job(sc.params, sc.amplitude)
        got = self.worker.wait(key, job, wait) if wait > 0 else self.worker.get(key)
        if got is None:
            self.worker.submit(key, job)
            return {"status": "pending"}
        return got

    def step(self, state: DesignState) -> dict:
        """Exact responses of every scenario at the state, with the limit when cached."""
        t0 = time.perf_counter()
        scenarios = self.scenarios(state)
        try:
            runs = views.step_runs(scenarios, state.kp, state.kd, state.implementation)
        except ValueError as err:  # a study horizon that is no multiple of Ts
            raise FieldError("impl.ts", state.ts, f"Ts = {state.ts:g} s: {err}") from None
        t_sim = time.perf_counter() - t0
        limits = [self.limit(sc) if self.study.time_optimal else None for sc in scenarios]
        return {
            "state": state.to_dict(),
            "scenarios": views.step_view(scenarios, runs, limits),
            "implementation": "analog loop"
            if state.implementation is None
            else state.implementation.describe(),
            "simulate_ms": 1e3 * t_sim,
            "compute_ms": 1e3 * (time.perf_counter() - t0),
        }

    # ------------------------------------------------------------------ linear analysis
    def plant(self, params: ParamSet, op: str) -> OperatingLoop:
        """The loop linearised at a named operating point (cached); FieldError if untrimmable."""
        key = (params, op)
        with self._plants_lock:
            got = self._plants.get(key)
        if got is None:
            try:
                got = operating_loop(params, op)
            except (TrimError, ValueError) as err:
                got = str(err)
            with self._plants_lock:
                self._plants[key] = got
                while len(self._plants) > _MAX_CACHE:
                    self._plants.popitem(last=False)
        if isinstance(got, str):
            raise FieldError("op", op, f"operating point {op!r}: {got}")
        return got

    def linear(self, state: DesignState) -> dict:
        """Root locus, poles, Bode and margins at the state's operating point."""
        t0 = time.perf_counter()
        params = self.params(state)
        plant = self.plant(params, state.op)
        key = ("locus", params, state.op, state.kd)
        with self._plants_lock:
            locus = self._plants.get(key)
        if locus is None:
            locus = views.kp_locus(plant, state.kd, LOCUS_KP)
            with self._plants_lock:
                self._plants[key] = locus
                while len(self._plants) > _MAX_CACHE:
                    self._plants.popitem(last=False)
        out = views.linear_view(plant, state.kp, state.kd, LOCUS_KP, locus)
        out["state"] = state.to_dict()
        out["compute_ms"] = 1e3 * (time.perf_counter() - t0)
        return out

    # ------------------------------------------------------------------ landscape
    def landscape(self, state: DesignState) -> dict:
        """The (Kp, Kd) landscape of the state's scenarios: saved, cached or pending."""
        scenarios = self.scenarios(state)
        tol = self.study.options.certify_overshoot_pct
        if self.saved is not None and _saved_matches(self.saved, scenarios):
            land = self.saved.get("landscape")
            if land:
                out = views.landscape_payload(land["kp"], land["kd"],
                    [[float("nan") if v is None else v for v in row] for row in land["rise_s"]],
                    [[float("nan") if v is None else v for v in row]
                     for row in land["overshoot_pct"]], tol)  # fmt: skip
                return {"status": "ready", "source": f"saved ({self.saved_source})", **out}
        key = ("landscape", scenarios)
        got = self.worker.get(key)
        if got is None:
            self.worker.submit(key, lambda: self._landscape_job(scenarios, tol))
            return {"status": "pending"}
        return got

    def _landscape_job(self, scenarios: tuple[Scenario, ...], tol: float) -> dict:
        import numpy as np

        n = LANDSCAPE_N[self.quick]
        t0 = time.perf_counter()
        o = self.study.options  # the tuning study's own grid (`ehopt.tuning.landscape`)
        kp = np.geomspace(LANDSCAPE_KP[0] * o.kp_max / 100, o.kp_max, n)
        kd = np.geomspace(LANDSCAPE_KD[0] * o.kd_max / 100, o.kd_max, n)
        out = views.landscape_grid(scenarios, kp, kd, tol)
        wall = time.perf_counter() - t0
        return {"status": "ready", "source": f"computed here ({n} x {n}, {wall:.1f} s)", **out}

    # ------------------------------------------------------------------ tune from here
    def start_tune(self, state: DesignState) -> TuneJob:
        """Start "tune from here" at the state's gains; RuntimeError if one is running."""
        with self._tune_lock:
            if any(j.status == "running" for j in self._jobs.values()):
                raise RuntimeError("a tuning run is already in progress (started from this or "
                                   "another tab); wait for it to finish")  # fmt: skip
            job = TuneJob(next(self._job_ids), state)
            self._jobs[job.id] = job
        threading.Thread(target=self._tune, args=(job,), name=f"ehopt-tune-{job.id}",
                         daemon=True).start()  # fmt: skip
        return job

    def job(self, job_id: int) -> TuneJob | None:
        return self._jobs.get(job_id)

    def _tune(self, job: TuneJob) -> None:
        state = job.state
        progress = Progress("tune", enabled=True, stream=job.stream)
        o = tune_options(self.study, self.quick)
        opts = replace(o, kp_initial=min(state.kp, o.kp_max), kd_initial=min(state.kd, o.kd_max))
        scenarios = self.scenarios(state)
        try:
            progress.say(f"warm start at Kp = {opts.kp_initial:.6g}, Kd = {opts.kd_initial:.6g}"
                         + (" (quick settings)" if self.quick else ""))  # fmt: skip
            if state.implementation is not None:
                progress.say("the NLP and its certification use the analog loop (the tuning "
                             "NLP has no sampled model); the page then shows the result "
                             f"sampled ({state.implementation.describe()})")  # fmt: skip
            nlp, cert, _, tightening = tune_and_certify(scenarios, opts, progress)
        except Exception as err:  # reported on the page; the server keeps serving
            job.status, job.message = "failed", f"{type(err).__name__}: {err}"
            progress.say(f"failed: {job.message}")
            return
        job.result = {
            "success": nlp.success,
            "status": nlp.status,
            "iterations": nlp.iterations,
            "wall_time_s": nlp.wall_time_s,
            "kp": nlp.kp,
            "kd": nlp.kd,
            "max_rise_time_s": nlp.objective_s,
            "certified": cert.passed,
            "reasons": cert.reasons,
            "tightening_rounds": len(tightening),
            "checks": [c.to_dict() for c in cert.checks],
        }
        if nlp.success:
            job.status = "done"
            verdict = "certified" if cert.passed else "NOT certified: " + "; ".join(cert.reasons)
            job.message = f"Kp = {nlp.kp:.6g}, Kd = {nlp.kd:.6g}; {verdict}"
        else:
            job.status = "failed"
            job.message = (f"the tuning NLP did not converge: {nlp.status} after "
                           f"{nlp.iterations} iterations (last iterate Kp = {nlp.kp:.6g}, "
                           f"Kd = {nlp.kd:.6g} is not a design)")  # fmt: skip
        progress.say(job.message)

    def close(self) -> None:
        self.closed = True
        self.worker.close()

    def warm_up(self, sweep: int = 5) -> float:
        """Queue the limits and landscape of the initial state; build the integrators.

        The exact simulator compiles an integrator for an output length on its second
        use; sweeping the gains over ``sweep`` x ``sweep`` log-spaced points twice here
        does most of those builds before the first slider move. Returns the time [s].
        """
        import numpy as np

        t0 = time.perf_counter()
        state = self.initial_state()
        self.step(state)
        self.landscape(state)
        kp_f, kd_f = self.fields["kp"], self.fields["kd"]
        if sweep < 1:
            return time.perf_counter() - t0
        # over the landscape's part of the sliders (Kp >= 1, Kd >= 0.5 at bounds of 100)
        kp_lo = max(kp_f.slider_lo, LANDSCAPE_KP[0] * kp_f.hi / 100)
        kd_lo = max(kd_f.slider_lo, LANDSCAPE_KD[0] * kd_f.hi / 100)
        for kp in np.geomspace(kp_lo, kp_f.slider_hi, sweep):
            for kd in np.geomspace(kd_lo, kd_f.slider_hi, sweep):
                for _ in range(2):
                    try:
                        views.step_runs(self.scenarios(state), float(kp), float(kd))
                    except SimulationError:  # an unstable loop leaving the stroke: built anyway
                        break
        return time.perf_counter() - t0
