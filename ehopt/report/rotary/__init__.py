"""Reports of the rotary servo's own studies: the paper, linearize, time_optimal, mpc_compare.

May import: ehopt.model and ehopt.io (a part of `ehopt.report`).
"""
