"""The rotary servo's own physical-limit modules: the bang-bang warm start and the study.

`bangbang` is the warm start of its minimum-time OCPs (`ehopt.limit.time_optimal`);
`study` is the ``time_optimal`` study. Any other family's limit is
`ehopt.limit.family_limit`.

May import: ehopt.model, ehopt.sim and ehopt.linear (a part of `ehopt.limit`).
"""
