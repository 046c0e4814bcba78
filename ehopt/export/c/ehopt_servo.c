/*
 * ehopt_servo.c: the servo inside ehopt's FMUs: model evaluation, integration, friction modes,
 * the sampled controller, outputs and checks. The FMI functions are in ehopt_fmu.c.
 *
 * Friction with stiction is hybrid, as in ehopt's event-driven simulator: the friction mode
 * (+1, -1 slipping with friction torque Tc*mode, 0 stuck with omega' = 0) is discrete state.
 * A slipping mode ends when mode*omega turns negative: at omega = 0 the motor sticks if
 * |Vm*p_load| <= Tc, else it reverses. The stuck mode ends when |Vm*p_load| > Tc.
 *
 * Co-Simulation integration: classical fourth-order Runge-Kutta at a fixed internal step
 * (parameter h_internal; the communication interval is cut into equal steps no longer than
 * it). After each step the mode's exit condition is checked; if it holds, the switching
 * instant is located inside the step (Illinois regula falsi on the mode's margin, to 1e-13 of
 * the step), the state there is taken with omega = 0, the new mode is chosen as above, and the
 * rest of the step is integrated in it. A sampled controller is updated at t0 + k*Ts
 * (integration stops there): the converters read the sensors (own Gaussian noise, clipping,
 * rounding), the PD law as in ehopt.sim.sampled.PDLaw, the output converter, then the delay
 * line and the zero-order hold.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "ehopt_servo.h"

/* ------------------------------------------------------------------------------- logging */

void ehopt_log_message(Instance *c, fmi2Status status, const char *category)
{
    if (c->cb.logger == NULL || (status == fmi2OK && !c->logging)) {
        return;
    }
    c->cb.logger(c->cb.componentEnvironment, c->name, status, category, "%s", c->message);
}

/* bad arguments: refused, the instance stays usable for a corrected call */
fmi2Status ehopt_refuse(Instance *c)
{
    ehopt_log_message(c, fmi2Error, "logStatusError");
    return fmi2Error;
}

/* the computation failed: the instance is in error */
fmi2Status ehopt_fail(Instance *c)
{
    c->phase = PHASE_ERROR;
    ehopt_log_message(c, fmi2Error, "logStatusError");
    return fmi2Error;
}

/* ------------------------------------------------------------------------------- the model */

static int eval_rhs(Instance *c, const double *x, double u, int mode, double *xdot)
{
    double m = (double) mode;
    c->arg[0] = x;
    c->arg[1] = &u;
    c->arg[2] = &m;
    c->arg[3] = c->r;        /* r[0..15]: the parameters in canonical order */
    c->res[0] = xdot;
    return ehopt_rhs(c->arg, c->res, c->iw, c->w, 0);
}

#if EHOPT_CLOSED_LOOP && !EHOPT_SAMPLED
static int eval_law(Instance *c, const double *x, double *u_cmd, double *u_sat)
{
    c->arg[0] = x;
    c->arg[1] = &c->r[VR_THETA_LOAD_REF];
    c->arg[2] = &c->r[VR_KP];
    c->arg[3] = &c->r[VR_KD];
    c->arg[4] = c->r;
    c->res[0] = u_cmd;
    c->res[1] = u_sat;
    return ehopt_law(c->arg, c->res, c->iw, c->w, 0);
}
#endif

/* state derivative under the drive of the current kind: plant input, held sample or analog law */
int ehopt_derivatives(Instance *c, const double *x, int mode, double *xdot)
{
    double u;
#if EHOPT_CLOSED_LOOP && !EHOPT_SAMPLED
    double u_sat;
    if (eval_law(c, x, &u, &u_sat) != 0) {
        return 1;
    }
#elif EHOPT_SAMPLED
    u = c->held;
#else
    u = c->r[VR_U];
#endif
    return eval_rhs(c, x, u, mode, xdot);
}

static int rk4(Instance *c, const double *x, int mode, double h, double *out)
{
    double k1[N_STATES], k2[N_STATES], k3[N_STATES], k4[N_STATES], y[N_STATES];
    int i;
    if (ehopt_derivatives(c, x, mode, k1) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        y[i] = x[i] + 0.5 * h * k1[i];
    }
    if (ehopt_derivatives(c, y, mode, k2) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        y[i] = x[i] + 0.5 * h * k2[i];
    }
    if (ehopt_derivatives(c, y, mode, k3) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        y[i] = x[i] + h * k3[i];
    }
    if (ehopt_derivatives(c, y, mode, k4) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        out[i] = x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        if (!isfinite(out[i])) {
            return 1;
        }
    }
    return 0;
}

/* > 0: the friction mode has ended (stuck: drive beyond Tc; slipping: speed reversed) */
double ehopt_margin(const Instance *c, const double *x, int mode)
{
    if (mode == 0) {
        return fabs(c->r[VR_VM] * x[2]) - c->r[VR_TC];
    }
    return -mode * x[1];
}

/* the mode after a switch at omega = 0 (ehopt.sim.hybrid.HybridIntegrator._next_mode) */
int ehopt_next_mode(const Instance *c, int mode, const double *x)
{
    double drive = c->r[VR_VM] * x[2];
    if (mode != 0 && fabs(drive) <= c->r[VR_TC]) {
        return 0;
    }
    return (drive > 0.0) - (drive < 0.0);
}

/* one internal step of length h, through every friction switch inside it */
static int substep(Instance *c, double h)
{
    double rem = h, xe[N_STATES], xs[N_STATES];
    int events = 0;
    while (rem > 0.0) {
        double lo = 0.0, hi = rem, g_lo, g_hi;
        int side = 0, it;
        if (rk4(c, c->x, c->mode, rem, xe) != 0) {
            snprintf(c->message, MESSAGE_SIZE,
                     "non-finite state integrating from t = %.9g s (friction mode %d)", c->t,
                     c->mode);
            return 1;
        }
        g_hi = ehopt_margin(c, xe, c->mode);
        if (g_hi <= 0.0) {
            memcpy(c->x, xe, sizeof xe);
            return 0;
        }
        /* the mode ends inside the step: earliest s in [0, rem] where its margin turns > 0 */
        g_lo = ehopt_margin(c, c->x, c->mode);
        if (g_lo > 0.0) {
            hi = 0.0;
            memcpy(xs, c->x, sizeof xs);
        } else {
            for (it = 0; it < 200 && hi - lo > 1e-13 * h; ++it) {
                double s = hi - g_hi * (hi - lo) / (g_hi - g_lo), g;
                if (!(s > lo && s < hi)) {
                    s = 0.5 * (lo + hi);
                }
                if (rk4(c, c->x, c->mode, s, xs) != 0) {
                    return 1;
                }
                g = ehopt_margin(c, xs, c->mode);
                if (g > 0.0) {
                    hi = s;
                    g_hi = g;
                    if (side == 1) {
                        g_lo *= 0.5;
                    }
                    side = 1;
                } else {
                    lo = s;
                    g_lo = g;
                    if (side == -1) {
                        g_hi *= 0.5;
                    }
                    side = -1;
                }
            }
            if (rk4(c, c->x, c->mode, hi, xs) != 0) {
                return 1;
            }
        }
        c->mode = ehopt_next_mode(c, c->mode, xs);
        xs[1] = 0.0;         /* every switch happens at omega = 0 */
        memcpy(c->x, xs, sizeof xs);
        rem -= hi;
        c->events += 1;
        if (++events > MAX_EVENTS_PER_STEP) {
            snprintf(c->message, MESSAGE_SIZE,
                     "more than %d friction switches in one internal step near t = %.9g s "
                     "(stick-slip chattering): lower h_internal",
                     MAX_EVENTS_PER_STEP, c->t);
            return 1;
        }
    }
    return 0;
}

/* integrate from c->t to t_stop in equal internal steps of at most h_internal */
int ehopt_integrate(Instance *c, double t_stop)
{
    double span = t_stop - c->t, h;
    long n, i;
    if (span <= 0.0) {
        return 0;
    }
    n = (long) ceil(span / c->r[VR_H_INTERNAL] - 1e-9);
    if (n < 1) {
        n = 1;
    }
    h = span / (double) n;
    for (i = 0; i < n; ++i) {
        if (substep(c, h) != 0) {
            return 1;
        }
        c->t = (i + 1 == n) ? t_stop : c->t + h;
    }
    return 0;
}

/* ------------------------------------------------------------------ the sampled controller */

#if EHOPT_SAMPLED
/* xoshiro256** seeded by splitmix64: the FMU's own noise (not numpy's realisation) */
static unsigned long long splitmix64(unsigned long long *s)
{
    unsigned long long z = (*s += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static unsigned long long rotl(unsigned long long v, int k)
{
    return (v << k) | (v >> (64 - k));
}

static unsigned long long next_random(Instance *c)
{
    unsigned long long *s = c->rng, result = rotl(s[1] * 5, 7) * 9, t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
}

static void seed_random(Instance *c, int seed)
{
    unsigned long long s = (unsigned long long) seed;
    int i;
    for (i = 0; i < 4; ++i) {
        c->rng[i] = splitmix64(&s);
    }
}

/* two independent standard normal numbers (Box-Muller) */
static void normal_pair(Instance *c, double *a, double *b)
{
    double u1 = 1.0 - ldexp((double) (next_random(c) >> 11), -53);   /* (0, 1] */
    double u2 = ldexp((double) (next_random(c) >> 11), -53);
    double radius = sqrt(-2.0 * log(u1)), angle = 6.283185307179586 * u2;
    *a = radius * cos(angle);
    *b = radius * sin(angle);
}

/* ehopt.model.implementation.quantize: clip to +-full_scale, round half up to the step */
static double quantize(double v, double step, double full_scale)
{
    v = v < -full_scale ? -full_scale : (v > full_scale ? full_scale : v);
    if (step <= 0.0) {
        return v;
    }
    return step * floor(v / step + 0.5);
}

static double converter_step(double full_scale, int bits)
{
    return bits == 0 ? 0.0 : 2.0 * full_scale / ldexp(1.0, bits);
}

double ehopt_sample_time(const Instance *c, long long k)
{
    return c->t0 + (double) k * c->r[VR_SAMPLE_TIME_S];
}

/* one controller update at t_k (ehopt.sim.sampled.simulate_sampled, one sample) */
void ehopt_controller_sample(Instance *c)
{
    const double *r = c->r;
    double n_theta = 0.0, n_omega = 0.0, y_theta, y_omega, alpha, e1, e2, u;
    int d = c->iv[VRI_DELAY_SAMPLES];
    if (r[VR_POSITION_NOISE_RMS_RAD] > 0.0 || r[VR_SPEED_NOISE_RMS_RAD_S] > 0.0) {
        double a, b;
        normal_pair(c, &a, &b);
        n_theta = a * r[VR_POSITION_NOISE_RMS_RAD];
        n_omega = b * r[VR_SPEED_NOISE_RMS_RAD_S];
    }
    y_theta = quantize(c->x[0] / r[VR_N] + n_theta,
                       converter_step(r[VR_POSITION_RANGE_RAD], c->iv[VRI_POSITION_BITS]),
                       r[VR_POSITION_RANGE_RAD]);
    y_omega = quantize(c->x[1] + n_omega,
                       converter_step(r[VR_SPEED_RANGE_RAD_S], c->iv[VRI_SPEED_BITS]),
                       r[VR_SPEED_RANGE_RAD_S]);
    /* PDLaw.step: filter, law, saturation, in its order */
    alpha = r[VR_SPEED_FILTER_S] > 0.0 ? 1.0 - exp(-r[VR_SAMPLE_TIME_S] / r[VR_SPEED_FILTER_S])
                                       : 1.0;
    if (alpha == 1.0) {
        c->filtered = y_omega;
    } else {
        c->filtered = c->filtered + alpha * (y_omega - c->filtered);
    }
    e1 = r[VR_KS] * r[VR_THETA_LOAD_REF] - r[VR_KS] * y_theta;
    e2 = -r[VR_KT] * c->filtered;
    u = r[VR_KA] * (r[VR_KP] * e1 + r[VR_KD] * e2);
    u = u < -r[VR_U_MAX] ? -r[VR_U_MAX] : (u > r[VR_U_MAX] ? r[VR_U_MAX] : u);
    u = quantize(u, converter_step(r[VR_U_MAX], c->iv[VRI_OUTPUT_BITS]), r[VR_U_MAX]);
    /* delay line of d samples: the value computed now reaches the valve at t_(k+d) */
    c->line[(c->head + d) % (d + 1)] = u;
    c->held = c->line[c->head];
    c->head = (c->head + 1) % (d + 1);
    c->r[VR_THETA_LOAD_MEASURED] = y_theta;
    c->r[VR_OMEGA_MEASURED] = y_omega;
    c->k += 1;
}
#endif

/* ----------------------------------------------------------------------- state and outputs */

void ehopt_update_outputs(Instance *c)
{
    double xdot[N_STATES];
    c->r[VR_THETA] = c->x[0];
    c->r[VR_THETA_LOAD] = c->x[0] / c->r[VR_N];
    c->r[VR_OMEGA] = c->x[1];
    c->r[VR_P_LOAD] = c->x[2];
    c->r[VR_Q] = c->x[3];
    if (ehopt_derivatives(c, c->x, c->mode, xdot) == 0) {
        c->r[VR_DER_THETA] = xdot[0];
        c->r[VR_DER_OMEGA] = xdot[1];
        c->r[VR_DER_P_LOAD] = xdot[2];
        c->r[VR_DER_Q] = xdot[3];
    }
#if EHOPT_CLOSED_LOOP && EHOPT_SAMPLED
    c->r[VR_U] = c->held;
#elif EHOPT_CLOSED_LOOP
    {
        double u_cmd, u_sat;
        if (eval_law(c, c->x, &u_cmd, &u_sat) == 0) {
            c->r[VR_U] = u_sat;
        }
    }
#endif
    c->iv[VRI_FRICTION_MODE] = c->mode;
}

/* the servo at rest at theta_load_start; controller memory cleared */
void ehopt_reset_state(Instance *c)
{
    int i;
    c->t = c->t0;
    c->x[0] = c->r[VR_N] * c->r[VR_THETA_LOAD_START];
    c->x[1] = c->x[2] = c->x[3] = 0.0;
    c->mode = 0;             /* at rest with p_load = 0: |Vm*p_load| <= Tc */
    c->events = 0;
    c->k = 0;
    c->filtered = 0.0;
    c->head = 0;
    c->held = 0.0;
    for (i = 0; i <= EHOPT_MAX_DELAY; ++i) {
        c->line[i] = 0.0;
    }
#if EHOPT_SAMPLED
    seed_random(c, c->iv[VRI_NOISE_SEED]);
    c->r[VR_THETA_LOAD_MEASURED] = 0.0;
    c->r[VR_OMEGA_MEASURED] = 0.0;
#endif
    ehopt_update_outputs(c);
}

/* checks that involve more than one variable (each value was checked when set) */
int ehopt_check_combined(Instance *c)
{
    if (!(c->r[VR_BETA] < c->r[VR_U_MAX])) {
        snprintf(c->message, MESSAGE_SIZE,
                 "beta = %.17g V must be below u_max = %.17g V, otherwise the saturated drive "
                 "can never open the valve", c->r[VR_BETA], c->r[VR_U_MAX]);
        return 1;
    }
    return 0;
}

int ehopt_check_real(Instance *c, fmi2ValueReference vr, double v)
{
    const char *why = NULL;
    int rule = ehopt_real_rule[vr];
    if (!isfinite(v)) {
        why = "must be finite";
    } else if (rule == EHOPT_RULE_POSITIVE && !(v > 0.0)) {
        why = "must be positive";
    } else if (rule == EHOPT_RULE_NONNEGATIVE && !(v >= 0.0)) {
        why = "must be nonnegative";
    } else if (rule == EHOPT_RULE_NONZERO && v == 0.0) {
        why = "must be nonzero";
    } else if (v < ehopt_real_lo[vr] || v > ehopt_real_hi[vr]) {
        why = "is out of its range";
    }
    if (why != NULL) {
        snprintf(c->message, MESSAGE_SIZE, "%s = %.17g %s (range [%g, %g]); value not set",
                 ehopt_real_name[vr], v, why, ehopt_real_lo[vr], ehopt_real_hi[vr]);
        return 1;
    }
    return 0;
}

int ehopt_settable(const Instance *c, int when)
{
    if (when == EHOPT_SET_ALWAYS) {
        return c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT || c->phase == PHASE_STEP;
    }
    if (when == EHOPT_SET_INIT) {
        return c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT;
    }
    return 0;
}
