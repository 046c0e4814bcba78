"""The rotary servo's own linear analysis: its trim, theory, figures and study.

`operating_points` trims the rotary servo at user-given conditions (the shipped
``operating_points.toml``); `analysis` holds its hydraulic theory, root loci and step
checks on its `LinearPlant`, `plots` their figures; `study` is the ``linearize`` study
of its Params. The root locus of any family's loop is `ehopt.linear.locus`.
Any other family's operating points and linear study are `ehopt.linear.family_linear`
and `ehopt.linear.family_study`.

May import: ehopt.model and ehopt.sim (a part of `ehopt.linear`).
"""
