"""The rotary servo's own physical-limit modules: its collocation NLP, warm start and study.

`collocation` transcribes its minimum-time OCPs (`ehopt.limit.time_optimal`) on the
shared Radau layout (`ehopt.limit.radau`), `bangbang` is their warm start, `study` the
``time_optimal`` study. Any other family's limit is `ehopt.limit.family_limit`.

May import: ehopt.model, ehopt.sim and ehopt.linear (a part of `ehopt.limit`).
"""
