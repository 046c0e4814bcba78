"""Reports of the rotary servo's own studies: the paper's reproduction, linearize, time_optimal.

May import: ehopt.model and ehopt.io (a part of `ehopt.report`).
"""
