"""Numeric calls of CasADi-generated C functions straight through ctypes.

Calling a `casadi.Function` from Python converts every argument to a DM, dispatches
through CasADi's call machinery and converts the results back: 40-60 us per call
whatever the arithmetic (measured on this project's 2-core machine), which for the
NMPC's small per-sample functions (a model step, the EKF update, the reference
preview) costs more than the arithmetic itself. `CompiledFunction` loads the shared
library `ehopt.mpc.ocp.compile_function` built and calls the generated entry point
``name(arg, res, iw, w, mem)`` (CasADi's C API for generated code) on preallocated
buffers: the same machine code as `casadi.external` runs, so the same numbers bit
for bit, for a few microseconds of call overhead. Symbolic arguments (building other
functions from it) go to the wrapped `casadi.Function`, available as ``.function``;
every other attribute is the wrapped function's.
"""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np

__all__ = ["CompiledFunction"]

_INT = ctypes.c_longlong  # casadi_int of the generated code (CodeGenerator default)
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)


class CompiledFunction:
    """A compiled CasADi function, called numerically through ctypes.

    Parameters
    ----------
    function : the `casadi.external` of ``so_file`` (or any function of the same
        signature): names, shapes and sparsity come from it
    so_file : the shared library generated from ``function`` (exports ``function.name()``)

    Calling it with numbers (floats, numpy arrays, DMs of the input shapes) returns
    dense numpy arrays of the output shapes (2-D, as ``np.asarray`` of a DM), one array
    for one output, else a tuple; with any symbolic argument it returns what
    ``function`` returns.
    """

    def __init__(self, function: ca.Function, so_file: str):
        self.function = function
        name = function.name()
        self._lib = ctypes.CDLL(so_file)  # kept: the entry points live as long as it is loaded
        self._entry = getattr(self._lib, name)
        self._entry.restype = ctypes.c_int
        sz = [_INT() for _ in range(4)]
        work = getattr(self._lib, f"{name}_work")
        if work(*[ctypes.byref(s) for s in sz]) != 0:
            raise RuntimeError(f"{name}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (int(s.value) for s in sz)
        for hook in ("incref",):
            if hasattr(self._lib, f"{name}_{hook}"):
                getattr(self._lib, f"{name}_{hook}")()
        self._mem = 0
        if hasattr(self._lib, f"{name}_checkout"):
            self._mem = int(getattr(self._lib, f"{name}_checkout")())
        self._iw = (_INT * max(sz_iw, 1))()
        self._w = np.zeros(max(sz_w, 1))
        self._in = [self._layout(function.sparsity_in(i)) for i in range(function.n_in())]
        self._out = [self._layout(function.sparsity_out(i)) for i in range(function.n_out())]
        self._arg = (_DOUBLE_P * max(sz_arg, function.n_in()))()
        self._res = (_DOUBLE_P * max(sz_res, function.n_out()))()
        for i, (buf, *_) in enumerate(self._in):
            self._arg[i] = buf.ctypes.data_as(_DOUBLE_P)
        for i, (buf, *_) in enumerate(self._out):
            self._res[i] = buf.ctypes.data_as(_DOUBLE_P)
        self._w_p = self._w.ctypes.data_as(_DOUBLE_P)

    @staticmethod
    def _layout(sp: ca.Sparsity):
        """(nonzero buffer, shape, flat column-major indices of the nonzeros or None if dense)."""
        shape = (sp.size1(), sp.size2())
        buf = np.zeros(max(sp.nnz(), 1))
        if sp.is_dense():
            return buf, shape, None
        rows, cols = np.asarray(sp.row()), np.asarray(sp.get_col())
        return buf, shape, rows + cols * shape[0]

    def __getattr__(self, attr):
        return getattr(self.function, attr)

    def __call__(self, *args):
        if len(args) != len(self._in) or any(isinstance(a, (ca.MX, ca.SX)) for a in args):
            return self.function(*args)
        for a, (buf, shape, nz) in zip(args, self._in, strict=True):
            arr = np.asarray(a, dtype=float)
            flat = arr.ravel(order="F") if arr.shape == shape else arr.ravel()
            matrix = arr.ndim == 2 and min(arr.shape) > 1 and arr.shape != shape
            if matrix or flat.size != shape[0] * shape[1]:
                raise ValueError(
                    f"{self.function.name()}: argument of shape {arr.shape} for an input of "
                    f"shape {shape}"
                )
            buf[: flat.size if nz is None else len(nz)] = flat if nz is None else flat[nz]
        if self._entry(self._arg, self._res, self._iw, self._w_p, self._mem) != 0:
            raise RuntimeError(f"{self.function.name()} failed")
        outs = []
        for buf, shape, nz in self._out:
            n = shape[0] * shape[1]
            if nz is None:
                outs.append(buf[:n].reshape(shape, order="F").copy())
            else:
                dense = np.zeros(n)
                dense[nz] = buf[: len(nz)]
                outs.append(dense.reshape(shape, order="F"))
        return outs[0] if len(outs) == 1 else tuple(outs)
