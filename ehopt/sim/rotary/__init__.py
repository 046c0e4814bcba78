"""The rotary servo's own simulation modules: the scipy reference, the paper's reproduction.

`scipy_reference` integrates the rotary closed loop from its equations on scipy
(the independent check of `ehopt.sim.closed_loop`); `paper_study` and
`paper_claims` reproduce the seed paper's scenarios and judge its claims; `bench`
times the exact simulator against scipy and the batched Monte Carlo on it (the
``simulate`` and ``robustness`` topics of ``studies/benchmark.py``).

May import: ehopt.model (a part of `ehopt.sim`).
"""
