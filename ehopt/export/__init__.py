"""Artefacts that leave the tool: generated C controllers (one module per artefact kind).

- `ehopt.export.mpc`: the NMPC as a self-contained C folder (one real-time
  iteration per call), and `ehopt.export.mpc_runtime`: that folder built and
  loaded through ctypes as a controller for `ehopt.mpc.run_closed_loop`.

May import: ehopt.model, ehopt.sim, ehopt.linear, ehopt.limit, ehopt.tuning, ehopt.mpc.
"""
