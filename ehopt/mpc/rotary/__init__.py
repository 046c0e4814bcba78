"""The rotary servo's own NMPC study: ``mpc_compare`` with its sine and ramp, the compiled C
steps and the paper's operating cases (`study`), its figures (`study_figures`) and its
summary in sentences (`study_summary`); any other family's comparison is
`ehopt.mpc.family_study`.

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit, ehopt.tuning (a part of
`ehopt.mpc`).
"""
