"""The rotary servo's own simulation modules: the scipy reference, the paper's reproduction.

`scipy_reference` integrates the rotary closed loop from its equations on scipy
(the independent check of `ehopt.sim.closed_loop`); `paper_study` and
`paper_claims` reproduce the seed paper's scenarios and judge its claims.

May import: ehopt.model (a part of `ehopt.sim`).
"""
