"""Progress lines: on a terminal by default, forced or silenced by flags, throttled counts."""

from __future__ import annotations

import io

import casadi as ca
import numpy as np
import pytest

from ehopt.model import references
from ehopt.model.presets import load_preset
from ehopt.progress import Progress
from ehopt.sim.sweep import SweepSpec, run_sweep


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_default_writes_only_to_a_terminal():
    pipe, tty = io.StringIO(), _Tty()
    Progress("study", stream=pipe).say("hello")
    Progress("study", stream=tty).say("hello")
    assert pipe.getvalue() == ""
    assert tty.getvalue() == "study: hello\n"


@pytest.mark.parametrize(
    ("quiet", "force", "expected"), [(True, False, False), (False, True, True)]
)
def test_flags_silence_or_force(monkeypatch, quiet, force, expected):
    tty = _Tty()
    monkeypatch.setattr("sys.stderr", tty)
    p = Progress.from_flags("x", quiet=quiet, force=force)
    p.say("line")
    assert p.enabled is expected
    assert (tty.getvalue() == "x: line\n") is expected


def test_counts_are_throttled_but_the_last_is_written():
    buf = io.StringIO()
    p = Progress("mc", enabled=True, stream=buf)
    for k in range(1, 101):
        p.count(k, 100, "draws")
    lines = buf.getvalue().splitlines()
    assert lines[0] == "mc: draws: 1/100 (1 %)"
    assert lines[-1] == "mc: draws: 100/100 (100 %)"
    assert len(lines) == 2  # the 98 in between come within the throttle interval


def test_child_keeps_the_switch_and_extends_the_label():
    buf = io.StringIO()
    Progress("robustness", enabled=True, stream=buf).child("nominal").say("go")
    assert buf.getvalue() == "robustness/nominal: go\n"
    assert not Progress.off().child("a").enabled


def test_ipopt_callback_reports_iterations_and_costs_nothing_when_off():
    x = ca.MX.sym("x", 2)
    nlp = {"x": x, "f": (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2, "g": x[0] + x[1]}
    assert Progress.off().ipopt_callback("fit", 2, 1) is None
    buf = io.StringIO()
    cb = Progress("t", enabled=True, stream=buf).ipopt_callback("rosenbrock", 2, 1, every=5)
    opts = {"iteration_callback": cb, "ipopt": {"print_level": 0, "sb": "yes"}}
    solver = ca.nlpsol("s", "ipopt", nlp, {**opts, "print_time": False})
    solver(x0=[-1.0, 1.0], lbg=-10, ubg=10)
    assert solver.stats()["return_status"] == "Solve_Succeeded"
    lines = buf.getvalue().splitlines()
    assert lines and all(line.startswith("t: rosenbrock: IPOPT iteration ") for line in lines)
    assert lines[0].startswith("t: rosenbrock: IPOPT iteration 5, objective ")


def test_sweep_reports_simulations_done():
    buf = io.StringIO()
    spec = SweepSpec(references.step(1.0), 0.2, jit=False)
    values = np.tile(load_preset("paper").to_vector(), (6, 1))
    run_sweep(spec, values, 3.0, 3.0, chunk_size=3, progress=Progress("s", True, buf))
    assert buf.getvalue().splitlines()[-1].startswith("s: simulations: 6/6 (100 %)")
