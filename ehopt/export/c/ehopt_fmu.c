/*
 * ehopt_fmu.c: FMI 2.0 core of ehopt's servo FMUs (Co-Simulation, and Model Exchange when
 * EHOPT_MODEL_EXCHANGE is 1). Shipped with ehopt; compiled together with two generated files:
 *
 *   ehopt_model.c/.h      CasADi-generated C of the library's own model (ehopt.model.servo):
 *                         ehopt_rhs(x, u, mode, p) -> xdot (exact nonlinearities: saturation,
 *                         deadband, sqrt flow law; friction by the mode) and
 *                         ehopt_law(x, ref, Kp, Kd, p) -> (u_cmd, u_sat) (the paper's law)
 *   ehopt_fmu_config.h    value references, start values and validity rules of the variables
 *
 * Friction with stiction is hybrid, as in ehopt's event-driven simulator: the friction mode
 * (+1, -1 slipping with friction torque Tc*mode, 0 stuck with omega' = 0) is discrete state.
 * A slipping mode ends when mode*omega turns negative: at omega = 0 the motor sticks if
 * |Vm*p_load| <= Tc, else it reverses. The stuck mode ends when |Vm*p_load| > Tc.
 *
 * Co-Simulation: classical fourth-order Runge-Kutta at a fixed internal step (parameter
 * h_internal; the communication interval is cut into equal steps no longer than it). After each
 * step the mode's exit condition is checked; if it holds, the switching instant is located
 * inside the step (Illinois regula falsi on the mode's margin, to 1e-13 of the step), the state
 * there is taken with omega = 0, the new mode is chosen as above, and the rest of the step is
 * integrated in it. A sampled controller is updated at t0 + k*Ts (integration stops there): the
 * converters read the sensors (own Gaussian noise, clipping, rounding), the PD law as in
 * ehopt.sim.sampled.PDLaw, the output converter, then the delay line and the zero-order hold.
 *
 * Model Exchange: the importer integrates the four states; two event indicators carry the
 * friction switches (slipping: mode*omega and 1; stuck: Tc - Vm*p_load and Tc + Vm*p_load) and
 * fmi2NewDiscreteStates applies the same rules; a sampled controller is a time event at
 * t0 + k*Ts.
 *
 * Memory: one block per instance from the importer's allocateMemory (plus its name); nothing
 * is written outside it, nothing is allocated after fmi2Instantiate. C99, libm and libc only.
 */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "ehopt_fmu_config.h"
#include "ehopt_model.h"

#define N_STATES 4
#define N_EVENT_INDICATORS 2
#define MAX_EVENTS_PER_STEP 50
#define MESSAGE_SIZE 512

typedef enum {
    PHASE_INSTANTIATED,
    PHASE_INIT,
    PHASE_STEP,       /* co-simulation stepping, or model-exchange event/continuous-time mode */
    PHASE_TERMINATED,
    PHASE_ERROR
} Phase;

typedef struct {
    fmi2CallbackFunctions cb;
    char *name;
    fmi2Type type;
    fmi2Boolean logging;
    Phase phase;
    double r[EHOPT_N_REAL];
    int iv[EHOPT_N_INTEGER];
    double t0, t;            /* start time, current time [s] */
    double x[N_STATES];      /* theta [rad], omega [rad/s], p_load [Pa], q [m^3/s] */
    int mode;                /* friction mode: -1, 0 (stuck), +1 */
    long events;             /* friction switches so far */
    /* sampled controller */
    long long k;             /* index of the next controller sample */
    double filtered;         /* speed filter state [rad/s] */
    double line[EHOPT_MAX_DELAY + 1];
    int head;
    double held;             /* voltage held at the valve [V] */
    unsigned long long rng[4];
    /* CasADi work memory */
    const casadi_real *arg[EHOPT_SZ_ARG];
    casadi_real *res[EHOPT_SZ_RES];
    casadi_int iw[EHOPT_SZ_IW + 1];
    casadi_real w[EHOPT_SZ_W + 1];
    char message[MESSAGE_SIZE];
} Instance;

/* ------------------------------------------------------------------------------- logging */

static void log_message(Instance *c, fmi2Status status, const char *category)
{
    if (c->cb.logger == NULL || (status == fmi2OK && !c->logging)) {
        return;
    }
    c->cb.logger(c->cb.componentEnvironment, c->name, status, category, "%s", c->message);
}

/* bad arguments: refused, the instance stays usable for a corrected call */
static fmi2Status refuse(Instance *c)
{
    log_message(c, fmi2Error, "logStatusError");
    return fmi2Error;
}

/* the computation failed: the instance is in error */
static fmi2Status fail(Instance *c)
{
    c->phase = PHASE_ERROR;
    log_message(c, fmi2Error, "logStatusError");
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
static int derivatives(Instance *c, const double *x, int mode, double *xdot)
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
    if (derivatives(c, x, mode, k1) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        y[i] = x[i] + 0.5 * h * k1[i];
    }
    if (derivatives(c, y, mode, k2) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        y[i] = x[i] + 0.5 * h * k2[i];
    }
    if (derivatives(c, y, mode, k3) != 0) {
        return 1;
    }
    for (i = 0; i < N_STATES; ++i) {
        y[i] = x[i] + h * k3[i];
    }
    if (derivatives(c, y, mode, k4) != 0) {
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
static double margin(const Instance *c, const double *x, int mode)
{
    if (mode == 0) {
        return fabs(c->r[VR_VM] * x[2]) - c->r[VR_TC];
    }
    return -mode * x[1];
}

/* the mode after a switch at omega = 0 (ehopt.sim.hybrid.HybridIntegrator._next_mode) */
static int next_mode(const Instance *c, int mode, const double *x)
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
        g_hi = margin(c, xe, c->mode);
        if (g_hi <= 0.0) {
            memcpy(c->x, xe, sizeof xe);
            return 0;
        }
        /* the mode ends inside the step: earliest s in [0, rem] where its margin turns > 0 */
        g_lo = margin(c, c->x, c->mode);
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
                g = margin(c, xs, c->mode);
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
        c->mode = next_mode(c, c->mode, xs);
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
static int integrate(Instance *c, double t_stop)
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

static double sample_time(const Instance *c, long long k)
{
    return c->t0 + (double) k * c->r[VR_SAMPLE_TIME_S];
}

/* one controller update at t_k (ehopt.sim.sampled.simulate_sampled, one sample) */
static void controller_sample(Instance *c)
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

static void update_outputs(Instance *c)
{
    double xdot[N_STATES];
    c->r[VR_THETA] = c->x[0];
    c->r[VR_THETA_LOAD] = c->x[0] / c->r[VR_N];
    c->r[VR_OMEGA] = c->x[1];
    c->r[VR_P_LOAD] = c->x[2];
    c->r[VR_Q] = c->x[3];
    if (derivatives(c, c->x, c->mode, xdot) == 0) {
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
static void reset_state(Instance *c)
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
    update_outputs(c);
}

/* checks that involve more than one variable (each value was checked when set) */
static int check_combined(Instance *c)
{
    if (!(c->r[VR_BETA] < c->r[VR_U_MAX])) {
        snprintf(c->message, MESSAGE_SIZE,
                 "beta = %.17g V must be below u_max = %.17g V, otherwise the saturated drive "
                 "can never open the valve", c->r[VR_BETA], c->r[VR_U_MAX]);
        return 1;
    }
    return 0;
}

static int check_real(Instance *c, fmi2ValueReference vr, double v)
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

static int settable(const Instance *c, int when)
{
    if (when == EHOPT_SET_ALWAYS) {
        return c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT || c->phase == PHASE_STEP;
    }
    if (when == EHOPT_SET_INIT) {
        return c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT;
    }
    return 0;
}

/* ------------------------------------------------------------------------- FMI functions */

const char *fmi2GetTypesPlatform(void)
{
    return fmi2TypesPlatform;
}

const char *fmi2GetVersion(void)
{
    return fmi2Version;
}

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    Instance *c = (Instance *) comp;
    (void) nCategories;
    (void) categories;
    c->logging = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    Instance *c;
    size_t len;
    (void) fmuResourceLocation;
    (void) visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        return NULL;
    }
    if (instanceName == NULL) {
        instanceName = "";
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, EHOPT_GUID) != 0) {
        if (functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "GUID %s does not match this FMU's %s",
                              fmuGUID ? fmuGUID : "(null)", EHOPT_GUID);
        }
        return NULL;
    }
    if (fmuType != fmi2CoSimulation && !(EHOPT_MODEL_EXCHANGE && fmuType == fmi2ModelExchange)) {
        if (functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "this FMU does not support the interface type %d",
                              (int) fmuType);
        }
        return NULL;
    }
    c = (Instance *) functions->allocateMemory(1, sizeof(Instance));
    if (c == NULL) {
        return NULL;
    }
    len = strlen(instanceName);
    c->name = (char *) functions->allocateMemory(len + 1, 1);
    if (c->name == NULL) {
        functions->freeMemory(c);
        return NULL;
    }
    memcpy(c->name, instanceName, len + 1);
    c->cb = *functions;
    c->type = fmuType;
    c->logging = loggingOn;
    memcpy(c->r, ehopt_real_start, sizeof c->r);
    memcpy(c->iv, ehopt_int_start, sizeof c->iv);
    c->t0 = 0.0;
    c->phase = PHASE_INSTANTIATED;
    reset_state(c);
    return c;
}

void fmi2FreeInstance(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    fmi2CallbackFreeMemory release;
    if (c == NULL) {
        return;
    }
    release = c->cb.freeMemory;
    release(c->name);
    release(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *c = (Instance *) comp;
    (void) toleranceDefined;
    (void) tolerance;
    (void) stopTimeDefined;
    (void) stopTime;
    if (c->phase != PHASE_INSTANTIATED) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2SetupExperiment is only allowed after instantiation");
        return refuse(c);
    }
    if (!isfinite(startTime)) {
        snprintf(c->message, MESSAGE_SIZE, "startTime = %g s must be finite", startTime);
        return refuse(c);
    }
    c->t0 = startTime;
    reset_state(c);
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    if (c->phase != PHASE_INSTANTIATED) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2EnterInitializationMode is only allowed after "
                 "instantiation or reset");
        return refuse(c);
    }
    c->phase = PHASE_INIT;
    reset_state(c);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    if (c->phase != PHASE_INIT) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2ExitInitializationMode outside initialization");
        return refuse(c);
    }
    if (check_combined(c) != 0) {
        return refuse(c);
    }
    reset_state(c);
    c->phase = PHASE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    c->phase = PHASE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    memcpy(c->r, ehopt_real_start, sizeof c->r);
    memcpy(c->iv, ehopt_int_start, sizeof c->iv);
    c->t0 = 0.0;
    c->phase = PHASE_INSTANTIATED;
    reset_state(c);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= EHOPT_N_REAL) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2GetReal: no Real with value reference %u",
                     (unsigned) vr[i]);
            return refuse(c);
        }
    }
    if (c->phase != PHASE_ERROR) {
        update_outputs(c);   /* direct feedthrough: an input set since the last step counts */
    }
    for (i = 0; i < nvr; ++i) {
        value[i] = c->r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= EHOPT_N_INTEGER) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2GetInteger: no Integer with value reference "
                     "%u", (unsigned) vr[i]);
            return refuse(c);
        }
        value[i] = vr[i] == VRI_FRICTION_MODE ? c->mode : c->iv[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    Instance *c = (Instance *) comp;
    (void) vr;
    (void) value;
    if (nvr == 0) {
        return fmi2OK;
    }
    snprintf(c->message, MESSAGE_SIZE, "this FMU has no Boolean variables");
    return refuse(c);
}

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    Instance *c = (Instance *) comp;
    (void) vr;
    (void) value;
    if (nvr == 0) {
        return fmi2OK;
    }
    snprintf(c->message, MESSAGE_SIZE, "this FMU has no String variables");
    return refuse(c);
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {   /* all or nothing: check every value first */
        if (vr[i] >= EHOPT_N_REAL) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2SetReal: no Real with value reference %u",
                     (unsigned) vr[i]);
            return refuse(c);
        }
        if (!settable(c, ehopt_real_set[vr[i]])) {
            snprintf(c->message, MESSAGE_SIZE, "%s cannot be set %s", ehopt_real_name[vr[i]],
                     ehopt_real_set[vr[i]] == EHOPT_SET_NEVER ? "(it is computed by the FMU)"
                                                              : "after initialization");
            return refuse(c);
        }
        if (check_real(c, vr[i], value[i]) != 0) {
            return refuse(c);
        }
    }
    for (i = 0; i < nvr; ++i) {
        c->r[vr[i]] = value[i];
    }
    if (c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT) {
        reset_state(c);      /* start values such as theta_load_start take effect */
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= EHOPT_N_INTEGER) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2SetInteger: no Integer with value reference "
                     "%u", (unsigned) vr[i]);
            return refuse(c);
        }
        if (!settable(c, ehopt_int_set[vr[i]])) {
            snprintf(c->message, MESSAGE_SIZE, "%s cannot be set %s", ehopt_int_name[vr[i]],
                     ehopt_int_set[vr[i]] == EHOPT_SET_NEVER ? "(it is computed by the FMU)"
                                                             : "after initialization");
            return refuse(c);
        }
        if (value[i] < ehopt_int_lo[vr[i]] || value[i] > ehopt_int_hi[vr[i]]) {
            snprintf(c->message, MESSAGE_SIZE, "%s = %d must lie in %d..%d; value not set",
                     ehopt_int_name[vr[i]], (int) value[i], ehopt_int_lo[vr[i]],
                     ehopt_int_hi[vr[i]]);
            return refuse(c);
        }
    }
    for (i = 0; i < nvr; ++i) {
        c->iv[vr[i]] = value[i];
    }
    if (c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT) {
        reset_state(c);
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    return fmi2GetBoolean(comp, vr, nvr, (fmi2Boolean *) value);
}

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    return fmi2GetString(comp, vr, nvr, (fmi2String *) value);
}

static fmi2Status unsupported(fmi2Component comp, const char *what)
{
    Instance *c = (Instance *) comp;
    snprintf(c->message, MESSAGE_SIZE, "%s is not supported by this FMU", what);
    return refuse(c);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void) s;
    return unsupported(c, "fmi2GetFMUstate");
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s)
{
    (void) s;
    return unsupported(c, "fmi2SetFMUstate");
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void) s;
    return unsupported(c, "fmi2FreeFMUstate");
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n)
{
    (void) s;
    (void) n;
    return unsupported(c, "fmi2SerializedFMUstateSize");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{
    (void) s;
    (void) b;
    (void) n;
    return unsupported(c, "fmi2SerializeFMUstate");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
                                   fmi2FMUstate *s)
{
    (void) b;
    (void) n;
    (void) s;
    return unsupported(c, "fmi2DeSerializeFMUstate");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vu[],
                                        size_t nu, const fmi2ValueReference vk[], size_t nk,
                                        const fmi2Real dvk[], fmi2Real dvu[])
{
    (void) vu;
    (void) nu;
    (void) vk;
    (void) nk;
    (void) dvk;
    (void) dvu;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

/* ------------------------------------------------------------------------- Co-Simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[])
{
    (void) vr;
    (void) nvr;
    (void) order;
    (void) value;
    return unsupported(c, "fmi2SetRealInputDerivatives (inputs are held over a step)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[], fmi2Real value[])
{
    (void) vr;
    (void) nvr;
    (void) order;
    (void) value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *c = (Instance *) comp;
    double t_end;
    (void) noSetFMUStatePriorToCurrentPoint;
    if (c->type != fmi2CoSimulation || c->phase != PHASE_STEP) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2DoStep outside the co-simulation step mode");
        return refuse(c);
    }
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        snprintf(c->message, MESSAGE_SIZE, "communicationStepSize = %g s must be positive",
                 communicationStepSize);
        return refuse(c);
    }
    if (fabs(currentCommunicationPoint - c->t) > 1e-9 * fmax(1.0, fabs(c->t))) {
        snprintf(c->message, MESSAGE_SIZE, "currentCommunicationPoint = %.17g s is not the "
                 "FMU's time %.17g s", currentCommunicationPoint, c->t);
        return refuse(c);
    }
    if (check_combined(c) != 0) {
        return refuse(c);
    }
#if !EHOPT_CLOSED_LOOP
    if (!isfinite(c->r[VR_U])) {
        snprintf(c->message, MESSAGE_SIZE, "input u = %g V is not finite", c->r[VR_U]);
        return refuse(c);
    }
#endif
    t_end = currentCommunicationPoint + communicationStepSize;
#if EHOPT_SAMPLED
    {
        double eps = 1e-9 * c->r[VR_SAMPLE_TIME_S];
        for (;;) {
            double t_k = sample_time(c, c->k), stop;
            if (t_k <= c->t + eps) {   /* a sample is due now: the inputs of this instant */
                controller_sample(c);
                continue;
            }
            stop = t_k < t_end - eps ? t_k : t_end;
            if (integrate(c, stop) != 0) {
                return fail(c);
            }
            if (stop == t_end) {
                break;
            }
        }
    }
#else
    if (integrate(c, t_end) != 0) {
        return fail(c);
    }
#endif
    c->t = t_end;
    update_outputs(c);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    return unsupported(c, "fmi2CancelStep (fmi2DoStep never runs asynchronously)");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *c = (Instance *) comp;
    if (s == fmi2LastSuccessfulTime) {
        *value = c->t;
        return fmi2OK;
    }
    return unsupported(comp, "fmi2GetRealStatus of this kind");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetStringStatus");
}

/* ------------------------------------------------------------------------- Model Exchange */

#if EHOPT_MODEL_EXCHANGE
static fmi2Status me_only(Instance *c, const char *what)
{
    if (c->type != fmi2ModelExchange) {
        snprintf(c->message, MESSAGE_SIZE, "%s is a model-exchange function", what);
        return refuse(c);
    }
    return fmi2OK;
}

fmi2Status fmi2EnterEventMode(fmi2Component comp)
{
    return me_only((Instance *) comp, "fmi2EnterEventMode");
}

fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *info)
{
    Instance *c = (Instance *) comp;
    if (me_only(c, "fmi2NewDiscreteStates") != fmi2OK) {
        return fmi2Error;
    }
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    if (check_combined(c) != 0) {
        return refuse(c);
    }
    /* friction: the importer located a switch (or it is due at this event anyway) */
    if (margin(c, c->x, c->mode) > 0.0) {
        int before = c->mode;
        c->mode = next_mode(c, c->mode, c->x);
        if (before != 0) {
            c->x[1] = 0.0;
            info->valuesOfContinuousStatesChanged = fmi2True;
        }
        if (c->mode != before) {
            c->events += 1;
        }
    }
#if EHOPT_SAMPLED
    {
        double eps = 1e-9 * c->r[VR_SAMPLE_TIME_S];
        while (sample_time(c, c->k) <= c->t + eps) {
            controller_sample(c);
        }
        info->nextEventTimeDefined = fmi2True;
        info->nextEventTime = sample_time(c, c->k);
    }
#endif
    update_outputs(c);
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp)
{
    return me_only((Instance *) comp, "fmi2EnterContinuousTimeMode");
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp,
                                       fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation)
{
    (void) comp;
    (void) noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time)
{
    Instance *c = (Instance *) comp;
    c->t = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx)
{
    Instance *c = (Instance *) comp;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2SetContinuousStates: %u states, expected %d",
                 (unsigned) nx, N_STATES);
        return refuse(c);
    }
    memcpy(c->x, x, sizeof c->x);
    if (c->mode == 0) {
        c->x[1] = 0.0;       /* stuck: omega' = 0, the speed stays exactly at rest */
    }
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real dx[], size_t nx)
{
    Instance *c = (Instance *) comp;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetDerivatives: %u states, expected %d",
                 (unsigned) nx, N_STATES);
        return refuse(c);
    }
    if (derivatives(c, c->x, c->mode, dx) != 0) {
        snprintf(c->message, MESSAGE_SIZE, "model evaluation failed at t = %.9g s", c->t);
        return fail(c);
    }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real z[], size_t ni)
{
    Instance *c = (Instance *) comp;
    double drive = c->r[VR_VM] * c->x[2], tc = c->r[VR_TC];
    if (ni != N_EVENT_INDICATORS) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetEventIndicators: %u indicators, expected %d",
                 (unsigned) ni, N_EVENT_INDICATORS);
        return refuse(c);
    }
    if (c->mode == 0) {
        z[0] = tc - drive;   /* < 0: breaks away forward */
        z[1] = tc + drive;   /* < 0: breaks away backward */
    } else {
        z[0] = c->mode * c->x[1];   /* < 0: the speed reversed */
        z[1] = 1.0;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx)
{
    Instance *c = (Instance *) comp;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetContinuousStates: %u states, expected %d",
                 (unsigned) nx, N_STATES);
        return refuse(c);
    }
    memcpy(x, c->x, sizeof c->x);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[],
                                             size_t nx)
{
    Instance *c = (Instance *) comp;
    size_t i;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetNominalsOfContinuousStates: %u states, "
                 "expected %d", (unsigned) nx, N_STATES);
        return refuse(c);
    }
    for (i = 0; i < N_STATES; ++i) {
        x_nominal[i] = ehopt_state_nominal[i];
    }
    return fmi2OK;
}
#endif
