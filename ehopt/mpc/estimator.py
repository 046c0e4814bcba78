"""State estimation from the rig's sensors: an extended Kalman filter on the prediction model.

The seed's rig measures the load angle (position transducer) and the motor
speed (tachogenerator), nothing else; many hydraulic servos add a load-pressure
transducer. The NMPC needs the full state ``[theta, omega, p_load, q]`` and a
model that matches the plant in steady state. Method:

- model: the NMPC's own discrete prediction model (`ehopt.mpc.prediction`: the
  smooth servo on scaled states, one ROS2 step of Ts), augmented with the
  leakage deviation ``d`` [1] (the model's leakage is ``Le (1 + d)``) as a
  slowly varying parameter (random walk). Why the leakage and not an input
  disturbance: the leakage is the parameter that moves most (oil viscosity:
  x0.41 to x2.46 between 20 and 60 degC oil in the uncertainty preset), and its
  error is a flow ``dLe * p_load`` that changes sign with the load pressure, so
  it weakens the braking exactly when the motor brakes; a constant input
  disturbance fitted while accelerating would make the predicted braking
  stronger instead. Steady model error on a ramp (leakage, friction, a valve
  offset) shows up as a constant flow at a constant, non-zero load pressure,
  which ``d`` absorbs: the NMPC predicts with it and the ramp is tracked
  without offset (the disturbance-model argument: one integrating disturbance
  for the one tracked output, observable while the load pressure is not zero).
- filter: the extended Kalman filter on ``xi = [z (4, scaled), d]``, the
  Jacobians by CasADi (exact derivatives of the ROS2 step), Joseph-form
  covariance update (stays symmetric positive semi-definite in floating
  point). Measurement noise: the sensor noise plus the converters' rounding
  (step^2 / 12); process noise: `EstimatorConfig` (the smooth model's
  errors: stiction and the valve's square-root law near zero, the pressure
  mode at 10^4 rad/s).
- timing (design.md's sampled loop, delay ``D`` samples): at ``t_k`` the
  filter corrects its prediction ``xi_(k|k-1)`` with ``y_k``; the NMPC then plans
  from ``xi_(k|k)`` (and predicts over its delay with the commands in flight);
  then the filter predicts ``xi_(k+1|k)`` with the command the valve holds over
  ``[t_k, t_(k+1))``: the one computed ``D`` samples earlier.

Why an EKF and not a moving-horizon estimator: one 5-state correction and
prediction cost a few microseconds in generated C, well inside the 2 ms
sample next to the real-time iteration; an MHE would solve a second
optimisation problem per sample for a plant whose nonlinearity over one
sample is mild (the prediction model is smooth; its stiff pressure mode is
handled by the L-stable ROS2 step).

Both functions, ``ehopt_mpc_ekf_correct`` and ``ehopt_mpc_ekf_predict``, are
CasADi functions that the Python filter calls and the C export generates
(`ehopt.export.mpc`), so the two run the same arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ehopt.model.implementation import Implementation
from ehopt.model.params import Params
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.ocp import compile_function
from ehopt.mpc.prediction import SCALE, scaled_ode, step_function

__all__ = ["EKF", "EstimatorConfig", "ekf_functions", "initial_estimate", "measurement_sigma"]

NX = 5  # scaled state (4) + input disturbance


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise levels and options of the EKF.

    Attributes
    ----------
    position_sigma_rad, speed_sigma_rad_s : measurement noise rms of the load angle
        [rad] and the motor speed [rad/s] the filter assumes (sensor noise and
        converter rounding; `measurement_sigma` forms them from an `Implementation`)
    pressure_sigma_pa : rms of a load-pressure sensor [Pa]; None: no pressure sensor
    process_sigma : (5,) process-noise rms per sample of ``[theta/1 rad, omega/100 rad/s,
        p_load/1 MPa, q/1e-4 m^3/s, d]`` (scaled units; d the leakage deviation [1])
    initial_sigma : (5,) initial uncertainty rms, same units
    leak_range : the leakage factor ``1 + d`` the NMPC predicts with is clipped to this
        range (the estimate itself is not): the prediction model stays a servo with a
        positive leakage while the filter is still converging
    """

    position_sigma_rad: float = 5e-4
    speed_sigma_rad_s: float = 0.2
    pressure_sigma_pa: float | None = None
    process_sigma: tuple[float, ...] = (1e-5, 2e-3, 0.05, 0.02, 0.02)
    initial_sigma: tuple[float, ...] = (1e-3, 0.01, 2.0, 1.0, 0.5)
    leak_range: tuple[float, float] = (0.2, 5.0)

    def __post_init__(self) -> None:
        for name in ("position_sigma_rad", "speed_sigma_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value} must be finite and > 0")
        p = self.pressure_sigma_pa
        if p is not None and not (math.isfinite(p) and p > 0):
            raise ValueError(f"pressure_sigma_pa = {p} must be finite and > 0 (or None)")
        for name in ("process_sigma", "initial_sigma"):
            value = tuple(getattr(self, name))
            if len(value) != NX or not all(math.isfinite(v) and v > 0 for v in value):
                raise ValueError(f"{name} = {value!r} must be {NX} finite numbers > 0")
        lo, hi = self.leak_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1 <= hi):
            raise ValueError(f"leak_range = {self.leak_range!r} must satisfy 0 < low <= 1 <= high")

    @property
    def n_outputs(self) -> int:
        """Measured outputs: load angle, motor speed (and load pressure)."""
        return 2 if self.pressure_sigma_pa is None else 3


def measurement_sigma(implementation: Implementation) -> tuple[float, float]:
    """Load-angle [rad] and motor-speed [rad/s] measurement rms of an implementation.

    Sensor noise and converter rounding (uniform over one step: step^2/12) add in
    variance; an ideal, noise-free sensor still gets a floor (1e-6 rad, 1e-3 rad/s)
    so that the filter's innovation covariance stays invertible.
    """
    imp = implementation
    pos = math.hypot(imp.position_noise_rms_rad, imp.position_step_rad / math.sqrt(12))
    spd = math.hypot(imp.speed_noise_rms_rad_s, imp.speed_step_rad_s / math.sqrt(12))
    return max(pos, 1e-6), max(spd, 1e-3)


def _output(params: Params, xi, n_outputs: int):
    """Measured outputs of the augmented state: load angle [rad], motor speed [rad/s], (p [Pa])."""
    y = [xi[0] * SCALE[0] / params.n, xi[1] * SCALE[1]]
    if n_outputs == 3:
        y.append(xi[2] * SCALE[2])
    return ca.vertcat(*y)


def ekf_functions(
    params: Params, ocp: OCPConfig, config: EstimatorConfig
) -> tuple[ca.Function, ca.Function]:
    """``(correct, predict)``: the EKF's two halves as CasADi functions.

    ``correct(xi (5), P (5, 5), y (ny)) -> (xi+, P+)``: the measurement update with
    ``y`` = load angle [rad], motor speed [rad/s] (and load pressure [Pa]).
    ``predict(xi, P, u) -> (xi+, P+)``: one sample Ts under the valve command ``u`` [V].
    ``xi = [z (scaled state), d (leakage deviation)]``; ``P`` its covariance
    (column-major in C).
    """
    ny = config.n_outputs
    xi, P = ca.SX.sym("xi", NX), ca.SX.sym("P", NX, NX)
    y, u = ca.SX.sym("y", ny), ca.SX.sym("u")
    # correction: K = P H' (H P H' + R)^-1, Joseph form (I-KH) P (I-KH)' + K R K'
    sig = [config.position_sigma_rad, config.speed_sigma_rad_s]
    if ny == 3:
        sig.append(config.pressure_sigma_pa)
    R = ca.DM(np.diag(np.square(sig)))
    h = _output(params, xi, ny)
    H = ca.jacobian(h, xi)  # constant: outputs are linear in the scaled state
    S = H @ P @ H.T + R
    K = P @ H.T @ ca.inv(S)
    xi_c = xi + K @ (y - h)
    IKH = ca.SX.eye(NX) - K @ H
    P_c = IKH @ P @ IKH.T + K @ R @ K.T
    P_c = 0.5 * (P_c + P_c.T)
    correct = ca.Function(
        "ehopt_mpc_ekf_correct",
        [xi, P, y],
        [ca.densify(xi_c), ca.densify(P_c)],
        ["xi", "P", "y"],
        ["xi_c", "P_c"],
        {"cse": True},
    )
    # prediction: z+ = Phi(z, u, d) (leakage Le (1 + d)), d+ = d
    f_d = scaled_ode(params, ocp.smoothing, leak_input=True)
    phi = step_function(f_d, ocp.integrator, ocp.dt, ocp.n_substeps)
    xi_p = ca.vertcat(phi(xi[:4], u, xi[4]), xi[4])
    F = ca.jacobian(xi_p, xi)
    Q = ca.DM(np.diag(np.square(config.process_sigma)))
    P_p = F @ P @ F.T + Q
    P_p = 0.5 * (P_p + P_p.T)
    predict = ca.Function(
        "ehopt_mpc_ekf_predict",
        [xi, P, u],
        [ca.densify(xi_p), ca.densify(P_p)],
        ["xi", "P", "u"],
        ["xi_p", "P_p"],
        {"cse": True},
    )
    return correct, predict


def initial_estimate(params: Params, y: np.ndarray) -> np.ndarray:
    """Augmented state (5,) from a first measurement: angle and speed read, p = q = d = 0."""
    xi = np.zeros(NX)
    xi[0] = float(y[0]) * params.n / SCALE[0]
    xi[1] = float(y[1]) / SCALE[1]
    if len(y) > 2:
        xi[2] = float(y[2]) / SCALE[2]
    return xi


class EKF:
    """The extended Kalman filter of the module docstring, in Python (the C export's twin).

    Parameters
    ----------
    params : prediction-model parameters (nominal)
    ocp : the NMPC's OCP configuration (sample time, integrator, smoothing)
    config : noise levels and options
    jit : compile both functions to C (gcc -O2, cached; falls back to the CasADi VM
        when no compiler works)
    """

    def __init__(
        self,
        params: Params,
        ocp: OCPConfig,
        config: EstimatorConfig | None = None,
        *,
        jit: bool = False,
    ):
        self.params, self.ocp = params, ocp
        self.config = config or EstimatorConfig()
        self.correct_fn, self.predict_fn = ekf_functions(params, ocp, self.config)
        # the prediction of the last sample and this sample's correction in one call (one
        # Python -> CasADi crossing less per sample; the same arithmetic as the two)
        xi, P = ca.MX.sym("xi", NX), ca.MX.sym("P", NX, NX)
        u, y = ca.MX.sym("u"), ca.MX.sym("y", self.config.n_outputs)
        self.step_fn = ca.Function(
            "ehopt_mpc_ekf_step", [xi, P, u, y], self.correct_fn(*self.predict_fn(xi, P, u), y)
        ).expand()
        if jit:
            try:
                self.correct_fn = compile_function(self.correct_fn)
                self.predict_fn = compile_function(self.predict_fn)
                self.step_fn = compile_function(self.step_fn)
            except RuntimeError:
                pass  # no compiler: the same functions, interpreted
        self.P0 = np.diag(np.square(self.config.initial_sigma))
        self.xi: np.ndarray | None = None
        self.P = self.P0.copy()
        self._u_held: float | None = None  # command held since the last correction

    def reset(self, xi0: np.ndarray | None = None) -> None:
        """Forget the estimate; ``xi0`` (5,) starts the filter (default: the first measurement)."""
        self.xi = None if xi0 is None else np.array(xi0, dtype=float)
        self.P = self.P0.copy()
        self._u_held = None

    def correct(self, y: np.ndarray) -> np.ndarray:
        """Measurement update with ``y`` [rad, rad/s(, Pa)]; returns ``xi_(k|k)`` (5,)."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.config.n_outputs,) or not np.all(np.isfinite(y)):
            raise ValueError(f"y = {y!r} must be {self.config.n_outputs} finite numbers")
        if self.xi is None:
            self.xi = initial_estimate(self.params, y)
        if self._u_held is None:
            xi, P = self.correct_fn(self.xi, self.P, y)
        else:  # the pending time update first, then the correction
            xi, P = self.step_fn(self.xi, self.P, self._u_held, y)
            self._u_held = None
        self.xi, self.P = np.asarray(xi).ravel(), np.asarray(P)
        return self.xi.copy()

    def predict(self, u: float) -> None:
        """Time update over one sample under the valve command ``u`` [V] held over it.

        Deferred to the next `correct` (which runs both in one call); `predicted`
        gives the predicted estimate now.
        """
        if self._u_held is not None:
            self._apply_pending()
        self._u_held = float(u)

    def _apply_pending(self) -> None:
        xi, P = self.predict_fn(self.xi, self.P, self._u_held)
        self.xi, self.P = np.asarray(xi).ravel(), np.asarray(P)
        self._u_held = None

    def predicted(self) -> np.ndarray:
        """The estimate after the pending time update (5,), without consuming it."""
        if self._u_held is None:
            return self.xi.copy()
        return np.asarray(self.predict_fn(self.xi, self.P, self._u_held)[0]).ravel()

    @property
    def state(self) -> np.ndarray:
        """Estimated plant state (4,), SI."""
        return self.xi[:4] * SCALE

    @property
    def disturbance(self) -> float:
        """Estimated leakage deviation d [1], the factor ``1 + d`` clipped to ``leak_range``."""
        lo, hi = self.config.leak_range
        return float(np.clip(1.0 + self.xi[4], lo, hi) - 1.0)

    def position_sigma(self) -> float:
        """Standard deviation of the estimated load angle [rad] (from P)."""
        return math.sqrt(max(self.P[0, 0], 0.0)) * SCALE[0] / self.params.n
