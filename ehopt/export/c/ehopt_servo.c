/*
 * ehopt_servo.c: the servo inside ehopt's FMUs: model evaluation, integration, friction modes,
 * the sampled controller, outputs and checks. The FMI functions are in ehopt_fmu.c. The same
 * for every servo family: the family's model, friction element, outputs, rest state and law
 * come from the generated ehopt_model.c and ehopt_fmu_config.h.
 *
 * Friction with stiction is hybrid, as in ehopt's event-driven simulator: the friction mode
 * (+1, -1 slipping with the Coulomb level times the mode, 0 stuck with a zero sliding
 * acceleration) is discrete state. A slipping mode ends when mode*speed turns negative (speed:
 * the sliding speed state, EHOPT_SPEED_STATE): at zero speed the contact sticks if |drive| <=
 * level, else it reverses (drive: the friction element's driving force or torque, e.g. the
 * rotary servo's Vm*p_load against Tc). The stuck mode ends when |drive| > level.
 *
 * Co-Simulation integration: classical fourth-order Runge-Kutta at a fixed internal step
 * (parameter h_internal; the communication interval is cut into equal steps no longer than
 * it). After each step the mode's exit condition is checked; if it holds, the switching
 * instant is located inside the step (Illinois regula falsi on the mode's margin, to 1e-13 of
 * the step), the state there is taken with zero sliding speed, the new mode is chosen as
 * above, and the rest of the step is integrated in it. A sampled controller is updated at t0 + k*Ts
 * (integration stops there): the converters read the sensors (own Gaussian noise, clipping,
 * rounding), the PD law as in ehopt.sim.sampled.PDLaw, the output converter, then the delay
 * line and the zero-order hold.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define EHOPT_WITH_LAW 1   /* ehopt_fmu_config.h: define the family's sampled law here */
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
    c->arg[3] = c->r;        /* r[0..EHOPT_N_PARAMS-1]: the parameters in the table's order */
    c->res[0] = xdot;
    return ehopt_rhs(c->arg, c->res, c->iw, c->w, 0);
}

#if EHOPT_CLOSED_LOOP && !EHOPT_SAMPLED
static int eval_law(Instance *c, const double *x, double *u_cmd, double *u_sat)
{
    c->arg[0] = x;
    c->arg[1] = &c->r[VRR_REF];
    c->arg[2] = &c->r[VR_KP];
    c->arg[3] = &c->r[VR_KD];
    c->arg[4] = c->r;
    c->res[0] = u_cmd;
    c->res[1] = u_sat;
    return ehopt_law(c->arg, c->res, c->iw, c->w, 0);
}
#endif

/* the measured position and speed outputs of the family at x */
static int eval_output(Instance *c, const double *x, double *position, double *speed)
{
    c->arg[0] = x;
    c->arg[1] = c->r;
    c->res[0] = position;
    c->res[1] = speed;
    return ehopt_output(c->arg, c->res, c->iw, c->w, 0);
}

/* the friction element's driving force or torque and its Coulomb level at x */
int ehopt_friction_drive(Instance *c, const double *x, double *drive, double *level)
{
    c->arg[0] = x;
    c->arg[1] = c->r;
    c->res[0] = drive;
    c->res[1] = level;
    return ehopt_friction(c->arg, c->res, c->iw, c->w, 0);
}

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

/* > 0: the friction mode has ended (stuck: drive beyond the level; slipping: speed reversed) */
double ehopt_margin(Instance *c, const double *x, int mode)
{
    if (mode == 0) {
        double drive = 0.0, level = 0.0;
        ehopt_friction_drive(c, x, &drive, &level);
        return fabs(drive) - level;
    }
    return -mode * x[EHOPT_SPEED_STATE];
}

/* the mode after a switch at zero speed (ehopt.sim.hybrid.HybridIntegrator._next_mode) */
int ehopt_next_mode(Instance *c, int mode, const double *x)
{
    double drive = 0.0, level = 0.0;
    ehopt_friction_drive(c, x, &drive, &level);
    if (mode != 0 && fabs(drive) <= level) {
        return 0;
    }
    return (drive > 0.0) - (drive < 0.0);
}

/* the position's distances to the ends of its range, > 0 inside (0: no range) */
int ehopt_range_margins(Instance *c, const double *x, double *above_lo, double *below_hi)
{
#if EHOPT_HAS_RANGE
    double position = 0.0, speed = 0.0, lo = 0.0, hi = 0.0;
    if (eval_output(c, x, &position, &speed) != 0) {
        return 1;
    }
    c->arg[0] = c->r;
    c->res[0] = &lo;
    c->res[1] = &hi;
    if (ehopt_range(c->arg, c->res, c->iw, c->w, 0) != 0) {
        return 1;
    }
    *above_lo = position - lo;
    *below_hi = hi - position;
#else
    (void) c;
    (void) x;
    *above_lo = 1.0;
    *below_hi = 1.0;
#endif
    return 0;
}

/* 1 (message set) if the position has left the family's range (its stroke), else 0; with
   at_end, reaching an end counts too (model exchange: the importer's root finder stops the
   integration where a range indicator crosses 0, on it or just past it) */
int ehopt_check_range(Instance *c, int at_end)
{
#if EHOPT_HAS_RANGE
    double position = 0.0, speed = 0.0, lo = 0.0, hi = 0.0;
    int out;
    eval_output(c, c->x, &position, &speed);
    c->arg[0] = c->r;
    c->res[0] = &lo;
    c->res[1] = &hi;
    ehopt_range(c->arg, c->res, c->iw, c->w, 0);
    out = at_end ? (position <= lo || position >= hi) : (position < lo || position > hi);
    if (out) {
        snprintf(c->message, MESSAGE_SIZE,
                 "the position %s = %.9g %s leaves its range [%g, %g] %s at t = %.9g s: the "
                 "reference or the gains drive the load past its end stop", EHOPT_POSITION_NAME,
                 position, EHOPT_POSITION_UNIT, lo, hi, EHOPT_POSITION_UNIT, c->t);
        return 1;
    }
#else
    (void) c;
    (void) at_end;
#endif
    return 0;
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
        xs[EHOPT_SPEED_STATE] = 0.0;   /* every switch happens at zero sliding speed */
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
        if (ehopt_check_range(c, 0) != 0) {
            return 1;
        }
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
    double n_pos = 0.0, n_speed = 0.0, position = 0.0, speed = 0.0, y_pos, y_speed, alpha, u;
    int d = c->iv[VRI_DELAY_SAMPLES];
#if EHOPT_SPEED_FROM_POSITION
    if (r[VRR_POSITION_NOISE] > 0.0) {
        double a, b;
        normal_pair(c, &a, &b);
        n_pos = a * r[VRR_POSITION_NOISE];
    }
#else
    if (r[VRR_POSITION_NOISE] > 0.0 || r[VRR_SPEED_NOISE] > 0.0) {
        double a, b;
        normal_pair(c, &a, &b);
        n_pos = a * r[VRR_POSITION_NOISE];
        n_speed = b * r[VRR_SPEED_NOISE];
    }
#endif
    eval_output(c, c->x, &position, &speed);
    y_pos = quantize(position + n_pos,
                     converter_step(r[VRR_POSITION_RANGE], c->iv[VRI_POSITION_BITS]),
                     r[VRR_POSITION_RANGE]);
#if EHOPT_SPEED_FROM_POSITION
    /* PDLaw.step: the difference of two readings over Ts, the first against itself */
    (void) n_speed;
    (void) speed;
    if (!c->has_previous) {
        c->previous = y_pos;
        c->has_previous = 1;
    }
    y_speed = (y_pos - c->previous) / r[VR_SAMPLE_TIME_S];
    c->previous = y_pos;
#else
    y_speed = quantize(speed + n_speed,
                       converter_step(r[VRR_SPEED_RANGE], c->iv[VRI_SPEED_BITS]),
                       r[VRR_SPEED_RANGE]);
#endif
    /* PDLaw.step: filter, law, saturation, in its order */
    alpha = r[VR_SPEED_FILTER_S] > 0.0 ? 1.0 - exp(-r[VR_SAMPLE_TIME_S] / r[VR_SPEED_FILTER_S])
                                       : 1.0;
    if (alpha == 1.0) {
        c->filtered = y_speed;
    } else {
        c->filtered = c->filtered + alpha * (y_speed - c->filtered);
    }
    u = ehopt_sampled_law(r, r[VRR_REF], y_pos, c->filtered);
    u = u < -r[VRR_SATURATION] ? -r[VRR_SATURATION]
                               : (u > r[VRR_SATURATION] ? r[VRR_SATURATION] : u);
    u = quantize(u, converter_step(r[VRR_SATURATION], c->iv[VRI_OUTPUT_BITS]),
                 r[VRR_SATURATION]);
    /* delay line of d samples: the value computed now reaches the valve at t_(k+d) */
    c->line[(c->head + d) % (d + 1)] = u;
    c->held = c->line[c->head];
    c->head = (c->head + 1) % (d + 1);
    c->r[VRR_POSITION_MEASURED] = y_pos;
    c->r[VRR_SPEED_MEASURED] = y_speed;
    c->k += 1;
}
#endif

/* ----------------------------------------------------------------------- state and outputs */

void ehopt_update_outputs(Instance *c)
{
    double xdot[N_STATES], position = 0.0, speed = 0.0;
    int i;
    for (i = 0; i < N_STATES; ++i) {
        c->r[ehopt_state_vr[i]] = c->x[i];
    }
    if (eval_output(c, c->x, &position, &speed) == 0) {
        c->r[VRR_POSITION] = position;
        c->r[VRR_SPEED] = speed;
    }
    if (ehopt_derivatives(c, c->x, c->mode, xdot) == 0) {
        for (i = 0; i < N_STATES; ++i) {
            c->r[ehopt_der_vr[i]] = xdot[i];
        }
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

/* the servo at rest at the start position (the family's rest state); controller memory
   cleared; the friction mode as ehopt.sim.events.initial_mode chooses it */
void ehopt_reset_state(Instance *c)
{
    double drive = 0.0, level = 0.0, start = c->r[VRR_START];
    int i;
    c->t = c->t0;
    c->arg[0] = &start;
    c->arg[1] = c->r;
    c->res[0] = c->x;
    if (ehopt_rest(c->arg, c->res, c->iw, c->w, 0) != 0) {
        for (i = 0; i < N_STATES; ++i) {
            c->x[i] = 0.0;
        }
    }
    if (c->x[EHOPT_SPEED_STATE] != 0.0) {
        c->mode = (c->x[EHOPT_SPEED_STATE] > 0.0) - (c->x[EHOPT_SPEED_STATE] < 0.0);
    } else {
        ehopt_friction_drive(c, c->x, &drive, &level);
        c->mode = fabs(drive) <= level ? 0 : (drive > 0.0) - (drive < 0.0);
    }
    c->events = 0;
    c->k = 0;
    c->filtered = 0.0;
    c->previous = 0.0;
    c->has_previous = 0;
    c->head = 0;
    c->held = 0.0;
    for (i = 0; i <= EHOPT_MAX_DELAY; ++i) {
        c->line[i] = 0.0;
    }
#if EHOPT_SAMPLED
    seed_random(c, c->iv[VRI_NOISE_SEED]);
    c->r[VRR_POSITION_MEASURED] = 0.0;
    c->r[VRR_SPEED_MEASURED] = 0.0;
#endif
    ehopt_update_outputs(c);
}

#if EHOPT_N_RULES > 0
/* v with the fewest significant digits that read back as v (a message names the value the
   importer set, as Python's repr does) */
static void shortest(double v, char *out, size_t size)
{
    int digits;
    for (digits = 1; digits < 17; ++digits) {
        snprintf(out, size, "%.*g", digits, v);
        if (strtod(out, NULL) == v) {
            return;
        }
    }
    snprintf(out, size, "%.17g", v);
}

/* a bound of a rule's message: "name = value" for a parameter, the number otherwise */
static void bound_text(const char *name, double v, char *out, size_t size)
{
    char number[32];
    shortest(v, number, sizeof number);
    if (name[0] != '\0') {
        snprintf(out, size, "%s = %s", name, number);
    } else {
        snprintf(out, size, "%s", number);
    }
}

/* the family's cross-field rules (Family.param_rules, lo < value < hi): 1 and the message of
   the first one broken, else 0 */
static int check_rules(Instance *c)
{
    double value[EHOPT_N_RULES], lo[EHOPT_N_RULES], hi[EHOPT_N_RULES];
    char v[32], a[96], b[96], blame[96];
    int k;
    c->arg[0] = c->r;
    c->res[0] = value;
    c->res[1] = lo;
    c->res[2] = hi;
    if (ehopt_rules(c->arg, c->res, c->iw, c->w, 0) != 0) {
        snprintf(c->message, MESSAGE_SIZE, "the parameters' rules could not be evaluated");
        return 1;
    }
    for (k = 0; k < EHOPT_N_RULES; ++k) {
        int below = !ehopt_rule_has_hi[k] || value[k] < hi[k];
        int above = !ehopt_rule_has_lo[k] || value[k] > lo[k];
        if (below && above) {   /* also false for a NaN value: refused */
            continue;
        }
        shortest(value[k], v, sizeof v);
        bound_text(ehopt_rule_lo_name[k], lo[k], a, sizeof a);
        bound_text(ehopt_rule_hi_name[k], hi[k], b, sizeof b);
        blame[0] = '\0';
        if (ehopt_rule_blame[k] >= 0) {
            char w[32];
            shortest(c->r[ehopt_rule_blame[k]], w, sizeof w);
            snprintf(blame, sizeof blame, "%s = %s%s: ", ehopt_real_name[ehopt_rule_blame[k]],
                     w, ehopt_rule_blame_unit[k]);
        }
        if (ehopt_rule_has_lo[k] && ehopt_rule_has_hi[k]) {
            snprintf(c->message, MESSAGE_SIZE, "%s%s = %s%s must lie inside (%s, %s)%s (%s)",
                     blame, ehopt_rule_name[k], v, ehopt_rule_unit[k], a, b, ehopt_rule_unit[k],
                     ehopt_rule_why[k]);
        } else {
            snprintf(c->message, MESSAGE_SIZE, "%s%s = %s%s must be %s %s%s (%s)", blame,
                     ehopt_rule_name[k], v, ehopt_rule_unit[k], ehopt_rule_has_hi[k] ? "below"
                     : "above", ehopt_rule_has_hi[k] ? b : a, ehopt_rule_unit[k],
                     ehopt_rule_why[k]);
        }
        return 1;
    }
    return 0;
}
#endif

/* checks that involve more than one variable (each value was checked when set): the deadband
   below the saturation, then the family's rules */
int ehopt_check_combined(Instance *c)
{
#if EHOPT_HAS_DEADBAND
    if (!(c->r[VRR_DEADBAND] < c->r[VRR_SATURATION])) {
        snprintf(c->message, MESSAGE_SIZE,
                 "%s = %.17g V must be below %s = %.17g V, otherwise the saturated drive "
                 "can never open the valve", EHOPT_DEADBAND_NAME, c->r[VRR_DEADBAND],
                 EHOPT_SATURATION_NAME, c->r[VRR_SATURATION]);
        return 1;
    }
#endif
#if EHOPT_N_RULES > 0
    if (check_rules(c) != 0) {
        return 1;
    }
#endif
    (void) c;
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
