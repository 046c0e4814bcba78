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
- saturated drive (a family's `MPCSpec.hold_saturated`; the cylinder's): a
  measurement taken after a sample over which the valve held a saturated command does
  not update ``d`` (a Schmidt "consider" correction: the gain row of ``d`` is zero, the
  Joseph form keeps the covariance consistent for that gain, so ``d`` and its variance
  are kept and the states' covariance with it is updated). At the bound the command no
  longer moves the valve, the state's response carries no information on the command's
  effect, and an acceleration the model gets wrong there (the cylinder's: a mass or
  friction error, the entrained air near cavitation) would be attributed to ``d``,
  which then jumps and makes the NMPC brake on a wrong force when it leaves the bound.
  The rotary servo's leakage deviation stays observable at the bound: it keeps the
  plain correction (and its functions, three inputs).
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
from ehopt.model.paramset import ParamSet as Params
from ehopt.model.presets import family_of
from ehopt.mpc.config import OCPConfig
from ehopt.mpc.ocp import compile_function
from ehopt.mpc.prediction import (
    load_rows,
    mpc_spec,
    rest_scaled,
    scale_of,
    scaled_ode,
    step_function,
)

__all__ = [
    "EKF",
    "EstimatorConfig",
    "ekf_functions",
    "hold_threshold",
    "initial_estimate",
    "measurement_sigma",
]

NX = 5  # the rotary servo's: scaled state (4) + the leakage deviation (a family: n + 1)


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise levels and options of the EKF.

    Attributes
    ----------
    position_sigma_rad, speed_sigma_rad_s : measurement noise rms of the load angle
        [rad] and the motor speed [rad/s] the filter assumes (sensor noise and
        converter rounding; `measurement_sigma` forms them from an `Implementation`)
    pressure_sigma_pa : rms of a load-pressure sensor [Pa]; None: no pressure sensor
    process_sigma : (n + 1,) process-noise rms per sample of the scaled states and d
        (rotary: ``[theta/1 rad, omega/100 rad/s, p_load/1 MPa, q/1e-4 m^3/s, d]``, d the
        leakage deviation [1]; a family: its states over their scales, then the
        deviation of its `MPCSpec.disturbance`)
    initial_sigma : (n + 1,) initial uncertainty rms, same units
    output_sigma : rms [SI; the position in its load unit] of each sensor of the family's
        `MPCSpec.sensors`, in that order (None: ``position_sigma_rad``,
        ``speed_sigma_rad_s`` and ``pressure_sigma_pa``, the rotary rig's); with it the
        three are unused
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
    output_sigma: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("position_sigma_rad", "speed_sigma_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value} must be finite and > 0")
        p = self.pressure_sigma_pa
        if p is not None and not (math.isfinite(p) and p > 0):
            raise ValueError(f"pressure_sigma_pa = {p} must be finite and > 0 (or None)")
        n = len(tuple(self.initial_sigma))
        for name in ("process_sigma", "initial_sigma"):
            value = tuple(getattr(self, name))
            if len(value) != n or n < 3 or not all(math.isfinite(v) and v > 0 for v in value):
                raise ValueError(
                    f"{name} = {value!r} must be n + 1 finite numbers > 0 (states and the "
                    f"deviation; initial_sigma has {n})"
                )
        o = self.output_sigma
        finite = o is None or all(
            isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in o
        )
        if o is not None and not (len(o) >= 1 and finite):
            raise ValueError(f"output_sigma = {o!r} must be finite numbers > 0 (or None)")
        lo, hi = self.leak_range
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1 <= hi):
            raise ValueError(f"leak_range = {self.leak_range!r} must satisfy 0 < low <= 1 <= high")

    @property
    def n_outputs(self) -> int:
        """Measured outputs: the family's sensors (rotary: load angle, motor speed and
        with ``pressure_sigma_pa`` the load pressure)."""
        if self.output_sigma is not None:
            return len(self.output_sigma)
        return 2 if self.pressure_sigma_pa is None else 3

    def sigmas(self) -> list[float]:
        """Measurement rms of each output, in the order of ``y``."""
        if self.output_sigma is not None:
            return [float(v) for v in self.output_sigma]
        sig = [self.position_sigma_rad, self.speed_sigma_rad_s]
        return sig if self.pressure_sigma_pa is None else [*sig, self.pressure_sigma_pa]


def sensor_states(params: Params, config: EstimatorConfig) -> tuple[int, ...]:
    """State indices the outputs ``y`` read: the family's `MPCSpec.sensors` (rotary with a
    load-pressure sensor: and its first pressure state)."""
    family, spec = mpc_spec(params)
    states = tuple(spec.sensors)
    if config.output_sigma is None and config.pressure_sigma_pa is not None:
        states = (*states, family.limits(params).pressure_states[0])
    if len(states) != config.n_outputs:
        raise ValueError(
            f"output_sigma has {config.n_outputs} entries but the {family.name} family's "
            f"sensors read {len(states)} states {states}"
        )
    return states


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


def _output(params: Params, xi, states: tuple[int, ...]):
    """Measured outputs of the augmented state: the sensors' states in SI, the position
    state as the load position (rotary: load angle [rad], motor speed [rad/s], (p [Pa]))."""
    spec, scale, ip = mpc_spec(params)[1], scale_of(params), load_rows(params)[0]
    y = [spec.to_load(params, xi[i] * scale[i]) if i == ip else xi[i] * scale[i] for i in states]
    return ca.vertcat(*y)


def hold_threshold(params: Params) -> float | None:
    """Command magnitude [V] at and beyond which a held command counts as saturated for the
    estimator (`MPCSpec.hold_saturated` times the input bound), or None (the family's
    correction always updates ``d``)."""
    family, spec = mpc_spec(params)
    if spec.hold_saturated is None:
        return None
    return float(spec.hold_saturated) * float(getattr(params, family.saturation))


def ekf_functions(
    params: Params, ocp: OCPConfig, config: EstimatorConfig
) -> tuple[ca.Function, ca.Function]:
    """``(correct, predict)``: the EKF's two halves as CasADi functions.

    ``correct(xi (n + 1), P (n + 1, n + 1), y (ny)) -> (xi+, P+)``: the measurement update
    with ``y`` the family's sensors (rotary: load angle [rad], motor speed [rad/s] (and
    load pressure [Pa])). A family with `MPCSpec.hold_saturated` has a fourth input
    ``hold`` [1]: 1 after a sample with a saturated held command (`hold_threshold`):
    the gain row of ``d`` is then zero (see the module docstring), 0 the plain update.
    ``predict(xi, P, u) -> (xi+, P+)``: one sample Ts under the valve command ``u`` [V].
    ``xi = [z (scaled state), d (deviation)]``; ``P`` its covariance (column-major in C).
    """
    ny = config.n_outputs
    n = family_of(params).n_states
    nxi = n + 1
    if len(config.process_sigma) != nxi:
        raise ValueError(
            f"process_sigma has {len(config.process_sigma)} entries: the "
            f"{family_of(params).name} family's EKF has {nxi} (its {n} states and d)"
        )
    xi, P = ca.SX.sym("xi", nxi, 1), ca.SX.sym("P", nxi, nxi)
    y, u = ca.SX.sym("y", ny), ca.SX.sym("u")
    # correction: K = P H' (H P H' + R)^-1, Joseph form (I-KH) P (I-KH)' + K R K'
    R = ca.DM(np.diag(np.square(config.sigmas())))
    h = _output(params, xi, sensor_states(params, config))
    H = ca.jacobian(h, xi)  # constant: outputs are linear in the scaled state
    S = H @ P @ H.T + R
    K = P @ H.T @ ca.inv(S)
    ins, names = [xi, P, y], ["xi", "P", "y"]
    if hold_threshold(params) is not None:
        # consider update of d: its gain row times (1 - hold); the Joseph form below is
        # the exact covariance of any gain, so P stays consistent with the held d
        hold = ca.SX.sym("hold")
        mask = ca.vertcat(ca.SX.ones(n), 1 - hold)
        K = ca.diag(mask) @ K
        ins, names = [*ins, hold], [*names, "hold"]
    xi_c = xi + K @ (y - h)
    IKH = ca.SX.eye(nxi) - K @ H
    P_c = IKH @ P @ IKH.T + K @ R @ K.T
    P_c = 0.5 * (P_c + P_c.T)
    correct = ca.Function(
        "ehopt_mpc_ekf_correct",
        ins,
        [ca.densify(xi_c), ca.densify(P_c)],
        names,
        ["xi_c", "P_c"],
        {"cse": True},
    )
    # prediction: z+ = Phi(z, u, d) (leakage Le (1 + d)), d+ = d
    f_d = scaled_ode(params, ocp.smoothing, leak_input=True)
    # the NMPC's own step (MPCSpec.w_matrix: the family's ROS2 matrix)
    w_matrix = mpc_spec(params)[1].w_matrix
    phi = step_function(f_d, ocp.integrator, ocp.dt, ocp.n_substeps, w_matrix=w_matrix)
    xi_p = ca.vertcat(phi(xi[:n], u, xi[n]), xi[n])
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


def initial_estimate(params: Params, y: np.ndarray, states: tuple[int, ...] | None = None):
    """Augmented state (n + 1,) from a first measurement: the family's rest state at the
    measured position, the measured states read, d = 0 (rotary: angle and speed read,
    p = q = d = 0). ``states``: what ``y`` reads (default the family's sensors, with a
    third output the rotary servo's load pressure)."""
    spec, scale, ip = mpc_spec(params)[1], scale_of(params), load_rows(params)[0]
    if states is None:
        states = tuple(spec.sensors)
        if len(y) > len(states):
            states = (*states, family_of(params).limits(params).pressure_states[0])
    position = float(y[states.index(ip)])
    xi = np.zeros(len(scale) + 1)
    xi[: len(scale)] = rest_scaled(params, position)
    for value, i in zip(y, states, strict=True):
        xi[i] = (spec.from_load(params, float(value)) if i == ip else float(value)) / scale[i]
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
        self.n = family_of(params).n_states
        self._states = sensor_states(params, self.config)
        self._scale, self._ip = scale_of(params), load_rows(params)[0]
        self._spec = mpc_spec(params)[1]
        nxi = self.n + 1
        xi, P = ca.MX.sym("xi", nxi), ca.MX.sym("P", nxi, nxi)
        u, y = ca.MX.sym("u"), ca.MX.sym("y", self.config.n_outputs)
        self._hold_u = hold_threshold(params)
        # the flag of the correction after a sample under u: the C driver's comparison
        extra = [] if self._hold_u is None else [ca.if_else(ca.fabs(u) >= self._hold_u, 1, 0)]
        self.step_fn = ca.Function(
            "ehopt_mpc_ekf_step",
            [xi, P, u, y],
            self.correct_fn(*self.predict_fn(xi, P, u), y, *extra),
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
        """Forget the estimate; ``xi0`` (n + 1,) starts the filter (default: the first
        measurement)."""
        self.xi = None if xi0 is None else np.array(xi0, dtype=float)
        self.P = self.P0.copy()
        self._u_held = None

    def correct(self, y: np.ndarray) -> np.ndarray:
        """Measurement update with ``y`` (the sensors, SI; rotary [rad, rad/s(, Pa)]);
        returns ``xi_(k|k)`` (n + 1,)."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.config.n_outputs,) or not np.all(np.isfinite(y)):
            raise ValueError(f"y = {y!r} must be {self.config.n_outputs} finite numbers")
        if self.xi is None:
            self.xi = initial_estimate(self.params, y, self._states)
        if self._u_held is None:  # no sample before this measurement: nothing held
            xi, P = self.correct_fn(self.xi, self.P, y, *([] if self._hold_u is None else [0.0]))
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
        """The estimate after the pending time update (n + 1,), without consuming it."""
        if self._u_held is None:
            return self.xi.copy()
        return np.asarray(self.predict_fn(self.xi, self.P, self._u_held)[0]).ravel()

    @property
    def state(self) -> np.ndarray:
        """Estimated plant state (n,), SI."""
        return self.xi[: self.n] * self._scale

    @property
    def disturbance(self) -> float:
        """Estimated deviation d [1] (rotary: of the leakage), the factor ``1 + d`` clipped
        to ``leak_range``."""
        lo, hi = self.config.leak_range
        return float(np.clip(1.0 + self.xi[self.n], lo, hi) - 1.0)

    def position_sigma(self) -> float:
        """Standard deviation of the estimated load position [rad or m] (from P)."""
        ip = self._ip
        sigma = math.sqrt(max(self.P[ip, ip], 0.0)) * self._scale[ip]
        return self._spec.to_load(self.params, sigma)
