"""The rotary servo's own linear analysis: its trim (operating points) and its study.

`operating_points` trims the rotary servo at user-given conditions (the shipped
``operating_points.toml``); `study` is the ``linearize`` study of its Params.
Any other family's operating points and linear study are `ehopt.linear.family_linear`
and `ehopt.linear.family_study`.

May import: ehopt.model and ehopt.sim (a part of `ehopt.linear`).
"""
