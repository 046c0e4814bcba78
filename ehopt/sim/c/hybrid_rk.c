/* Event-driven stick/slip integration of an exact servo model: Dormand-Prince 5(4).
 *
 * Appended to the CasADi-generated right-hand side ``ehopt_f(z, t, mode, w, q) ->
 * z'`` of the closed loop on scaled states (``EHOPT_NX`` states, work sizes
 * ``EHOPT_SZ_*``), and compiled to one shared library (ehopt.sim.compiled_hybrid).
 *
 * One friction mode at a time (-1, +1 slipping, 0 stuck; the model's right-hand side
 * holds position and speed while stuck). After every accepted step the mode's exit
 * margin is checked: slipping in s, ``-s*v`` (an exit once it passes ``v_noise``);
 * stuck, ``|D| - Fc`` with the drive ``D = dcoef . z + doff`` affine in the states.
 * The switch time is the zero of the margin on the step's 4th-order dense output
 * (Illinois), taken on the exited side; the speed is set to zero there, the next
 * mode follows the Python paths' rule (stuck if |D| <= Fc after a slip, else the
 * sign of D) and the integration restarts. Steps are at most one output interval
 * long (exits are checked at least as often as on the output samples of the CVODES
 * paths) and land on every breakpoint of the reference. Outputs come from the dense
 * output. Error norm, step control and the initial step follow scipy's RK45.
 *
 * Return codes: 0 success, 1 step limit, 2 step size underflow (non-finite or
 * failing right-hand side), 3 too many events in one output interval, 4 event
 * buffer full.
 */
#include <math.h>
#include <string.h>

#define NX EHOPT_NX

typedef struct {
    const casadi_real *arg[EHOPT_SZ_ARG];
    casadi_real *res[EHOPT_SZ_RES];
    casadi_int iw[EHOPT_SZ_IW + 1];
    casadi_real work[EHOPT_SZ_W + 1];
    const double *w, *q;
    double mode;
    long nfev;
} Ctx;

static int rhs(Ctx *c, double t, const double *z, double *dz) {
    int i;
    c->arg[0] = z;
    c->arg[1] = &t;
    c->arg[2] = &c->mode;
    c->arg[3] = c->w;
    c->arg[4] = c->q;
    c->res[0] = dz;
    c->nfev++;
    if (ehopt_f(c->arg, c->res, c->iw, c->work, 0)) return 1;
    for (i = 0; i < NX; ++i)
        if (!isfinite(dz[i])) return 1;
    return 0;
}

/* Dormand-Prince 5(4), as scipy's RK45 */
static const double C2 = 1.0 / 5, C3 = 3.0 / 10, C4 = 4.0 / 5, C5 = 8.0 / 9;
static const double A21 = 1.0 / 5;
static const double A31 = 3.0 / 40, A32 = 9.0 / 40;
static const double A41 = 44.0 / 45, A42 = -56.0 / 15, A43 = 32.0 / 9;
static const double A51 = 19372.0 / 6561, A52 = -25360.0 / 2187, A53 = 64448.0 / 6561,
                    A54 = -212.0 / 729;
static const double A61 = 9017.0 / 3168, A62 = -355.0 / 33, A63 = 46732.0 / 5247,
                    A64 = 49.0 / 176, A65 = -5103.0 / 18656;
static const double B1 = 35.0 / 384, B3 = 500.0 / 1113, B4 = 125.0 / 192, B5 = -2187.0 / 6784,
                    B6 = 11.0 / 84;
static const double E1 = -71.0 / 57600, E3 = 71.0 / 16695, E4 = -71.0 / 1920,
                    E5 = 17253.0 / 339200, E6 = -22.0 / 525, E7 = 1.0 / 40;
static const double DP_P[7][4] = {
    {1.0, -8048581381.0 / 2820520608, 8663915743.0 / 2820520608, -12715105075.0 / 11282082432},
    {0.0, 0.0, 0.0, 0.0},
    {0.0, 131558114200.0 / 32700410799, -68118460800.0 / 10900136933,
     87487479700.0 / 32700410799},
    {0.0, -1754552775.0 / 470086768, 14199869525.0 / 1410260304, -10690763975.0 / 1880347072},
    {0.0, 127303824393.0 / 49829197408, -318862633887.0 / 49829197408,
     701980252875.0 / 199316789632},
    {0.0, -282668133.0 / 205662961, 2019193451.0 / 616988883, -1453857185.0 / 822651844},
    {0.0, 40617522.0 / 29380423, -110615467.0 / 29380423, 69997945.0 / 29380423},
};

/* One step of size h from (t, z) with K[0] = f(t, z); fills K[1..6] (K[6] = f(t+h, zn)).
 * A step that ends on a breakpoint of the input evaluates its last stages at t_cap, the
 * last double before it: the input's value on the step, not the one after its jump.
 * Returns the RMS error norm (inf if the right-hand side failed). */
static double dp_step(Ctx *c, double t, const double *z, double h, double K[7][NX], double *zn,
                      double rtol, double atol, double t_cap) {
    double y[NX], e, sc, err = 0.0, t_end = fmin(t + h, t_cap);
    int i;
    for (i = 0; i < NX; ++i) y[i] = z[i] + h * A21 * K[0][i];
    if (rhs(c, t + C2 * h, y, K[1])) return INFINITY;
    for (i = 0; i < NX; ++i) y[i] = z[i] + h * (A31 * K[0][i] + A32 * K[1][i]);
    if (rhs(c, t + C3 * h, y, K[2])) return INFINITY;
    for (i = 0; i < NX; ++i) y[i] = z[i] + h * (A41 * K[0][i] + A42 * K[1][i] + A43 * K[2][i]);
    if (rhs(c, t + C4 * h, y, K[3])) return INFINITY;
    for (i = 0; i < NX; ++i)
        y[i] = z[i] + h * (A51 * K[0][i] + A52 * K[1][i] + A53 * K[2][i] + A54 * K[3][i]);
    if (rhs(c, t + C5 * h, y, K[4])) return INFINITY;
    for (i = 0; i < NX; ++i)
        y[i] = z[i] + h * (A61 * K[0][i] + A62 * K[1][i] + A63 * K[2][i] + A64 * K[3][i] +
                           A65 * K[4][i]);
    if (rhs(c, t_end, y, K[5])) return INFINITY;
    for (i = 0; i < NX; ++i)
        zn[i] = z[i] + h * (B1 * K[0][i] + B3 * K[2][i] + B4 * K[3][i] + B5 * K[4][i] +
                            B6 * K[5][i]);
    if (rhs(c, t_end, zn, K[6])) return INFINITY;
    for (i = 0; i < NX; ++i) {
        e = h * (E1 * K[0][i] + E3 * K[2][i] + E4 * K[3][i] + E5 * K[4][i] + E6 * K[5][i] +
                 E7 * K[6][i]);
        sc = atol + rtol * fmax(fabs(z[i]), fabs(zn[i]));
        err += (e / sc) * (e / sc);
    }
    return sqrt(err / NX);
}

/* Dense output at theta in [0, 1] of the step (t, z) -> (t + h). */
static void dense(const double *z, double h, double K[7][NX], double theta, double *out) {
    double b[7];
    int i, j;
    for (j = 0; j < 7; ++j)
        b[j] = theta * (DP_P[j][0] +
                        theta * (DP_P[j][1] + theta * (DP_P[j][2] + theta * DP_P[j][3])));
    for (i = 0; i < NX; ++i) {
        double s = 0.0;
        for (j = 0; j < 7; ++j) s += b[j] * K[j][i];
        out[i] = z[i] + h * s;
    }
}

/* scipy's select_initial_step (Hairer, Norsett and Wanner), order 5. */
static double initial_step(Ctx *c, double t, const double *z, const double *f0, double span,
                           double rtol, double atol) {
    double d0 = 0, d1 = 0, d2 = 0, h0, h1, sc, y1[NX], f1[NX];
    int i;
    if (span <= 0) return 0;
    for (i = 0; i < NX; ++i) {
        sc = atol + fabs(z[i]) * rtol;
        d0 += (z[i] / sc) * (z[i] / sc);
        d1 += (f0[i] / sc) * (f0[i] / sc);
    }
    d0 = sqrt(d0 / NX);
    d1 = sqrt(d1 / NX);
    h0 = (d0 < 1e-5 || d1 < 1e-5) ? 1e-6 : 0.01 * d0 / d1;
    h0 = fmin(h0, span);
    for (i = 0; i < NX; ++i) y1[i] = z[i] + h0 * f0[i];
    if (rhs(c, t + h0, y1, f1)) return h0 * 1e-3;
    for (i = 0; i < NX; ++i) {
        sc = atol + fabs(z[i]) * rtol;
        d2 += ((f1[i] - f0[i]) / sc) * ((f1[i] - f0[i]) / sc);
    }
    d2 = sqrt(d2 / NX) / h0;
    if (d1 <= 1e-15 && d2 <= 1e-15)
        h1 = fmax(1e-6, h0 * 1e-3);
    else
        h1 = pow(0.01 / fmax(d1, d2), 1.0 / 5);
    return fmin(fmin(100 * h0, h1), span);
}

typedef struct {
    int iv;
    const double *dcoef;
    double doff, fc, sv, v_noise;
} Friction;

static double drive(const Friction *fr, const double *z) {
    double d = fr->doff;
    int i;
    for (i = 0; i < NX; ++i) d += fr->dcoef[i] * z[i];
    return d;
}

/* exit margin of the mode: > 0 exited */
static double margin(const Friction *fr, int mode, const double *z) {
    if (mode == 0) return fabs(drive(fr, z)) - fr->fc;
    return -mode * fr->sv * z[fr->iv];
}

static int next_mode(const Friction *fr, int mode, const double *z) {
    double d = drive(fr, z);
    if (mode != 0 && fabs(d) <= fr->fc) return 0;
    return (d > 0) - (d < 0);
}

int ehopt_hybrid_run(const double *z0, const double *tgrid, int n, const double *w,
                     const double *q, int mode0, int events, int iv, const double *dcoef,
                     double doff, double fc, double sv, double v_noise, const double *bps,
                     int nbp, double rtol, double atol, long max_steps, int max_per_sample,
                     double *zs, int *modes, double *ev_t, int *ev_before, int *ev_after,
                     int ev_cap, int *n_ev, double *info) {
    Ctx c;
    Friction fr = {iv, dcoef, doff, fc, sv, v_noise};
    double K[7][NX], z[NX], zn[NX], ze[NX], t, h, err, fac, t_end = tgrid[n];
    double h_max = (n > 0) ? (tgrid[1] - tgrid[0]) : 0.0;
    long steps = 0, rejects = 0;
    int k = 1, ib = 0, mode = mode0, rejected = 0, nev = 0, last_iv = -1, same_iv = 0;
    int code = 0;

    memset(&c, 0, sizeof c);
    c.w = w;
    c.q = q;
    c.mode = mode;
    memcpy(z, z0, sizeof z);
    memcpy(zs, z0, sizeof z);
    modes[0] = mode;
    t = tgrid[0];
    while (ib < nbp && bps[ib] <= t) ++ib;
    if (rhs(&c, t, z, K[0])) {
        code = 2;
        goto done;
    }
    h = fmin(initial_step(&c, t, z, K[0], t_end - t, rtol, atol), h_max);
    while (k <= n) {
        double t_lim = (ib < nbp && bps[ib] < t_end) ? bps[ib] : t_end, t_new, t_stop, hs;
        int last = 0, exited = 0;
        if (h > h_max) h = h_max;
        hs = h;
        if (t + 1.0001 * h >= t_lim) { /* land on the breakpoint or the end */
            hs = t_lim - t;
            last = 1;
        }
        if (++steps > max_steps) {
            code = 1;
            goto done;
        }
        err = dp_step(&c, t, z, hs, K, zn, rtol, atol,
                      (last && t_lim < t_end) ? nextafter(t_lim, -INFINITY) : INFINITY);
        if (!(err <= 1.0)) {
            ++rejects;
            fac = isfinite(err) ? fmax(0.2, 0.9 * pow(err, -0.2)) : 0.2;
            h = hs * fac;
            rejected = 1;
            if (h < 1e-14 * fmax(1.0, fabs(t))) {
                code = 2;
                goto done;
            }
            continue;
        }
        t_new = last ? t_lim : t + hs;
        t_stop = t_new;
        if (events && margin(&fr, mode, zn) > (mode == 0 ? 0.0 : v_noise)) {
            /* the exit: zero of the margin on the dense output, taken on the exited side
               (Illinois, bisecting every fourth iteration) */
            double lo = 0.0, hi = 1.0, glo = margin(&fr, mode, z), ghi = margin(&fr, mode, zn);
            int side = 0, it;
            if (glo > 0) {
                hi = 0.0; /* exited (within the noise band) at the start of the step */
            } else {
                for (it = 0; it < 200 && (hi - lo) * hs > 2e-16 * fmax(1.0, fabs(t)); ++it) {
                    double th = (lo * ghi - hi * glo) / (ghi - glo), g;
                    if (it % 4 == 3 || !(th > lo && th < hi)) th = 0.5 * (lo + hi);
                    dense(z, hs, K, th, ze);
                    g = margin(&fr, mode, ze);
                    if (g > 0) {
                        hi = th;
                        ghi = g;
                        if (side == 1) glo *= 0.5;
                        side = 1;
                    } else {
                        lo = th;
                        glo = g;
                        if (side == -1) ghi *= 0.5;
                        side = -1;
                    }
                }
            }
            exited = 1;
            if (hi >= 1.0) {
                memcpy(ze, zn, sizeof ze);
            } else {
                dense(z, hs, K, hi, ze);
                t_stop = t + hi * hs;
            }
        }
        /* output samples in (t, t_stop] */
        while (k <= n && tgrid[k] <= t_stop) {
            if (tgrid[k] == t_new && !exited)
                memcpy(zs + (size_t)k * NX, zn, sizeof zn);
            else
                dense(z, hs, K, (tgrid[k] - t) / hs, zs + (size_t)k * NX);
            modes[k] = mode;
            ++k;
        }
        if (exited) {
            int after;
            ze[iv] = 0.0; /* every transition at zero sliding speed */
            after = next_mode(&fr, mode, ze);
            t = t_stop;
            if (nev >= ev_cap) {
                code = 4;
                goto done;
            }
            if (k - 1 == last_iv) {
                if (++same_iv > max_per_sample) {
                    code = 3;
                    goto done;
                }
            } else {
                last_iv = k - 1;
                same_iv = 1;
            }
            ev_t[nev] = t_stop;
            ev_before[nev] = mode;
            ev_after[nev] = after;
            ++nev;
            if (k - 1 >= 1 && t_stop == tgrid[k - 1]) {
                /* the exit fell on a sample: that sample shows the state after it */
                memcpy(zs + (size_t)(k - 1) * NX, ze, sizeof ze);
                modes[k - 1] = after;
            }
            memcpy(z, ze, sizeof z);
            mode = after;
            c.mode = mode;
            rejected = 0;
            if (k > n) break;
            if (rhs(&c, t, z, K[0])) {
                code = 2;
                goto done;
            }
            h = fmin(initial_step(&c, t, z, K[0], t_end - t, rtol, atol), h_max);
            if (!(h > 0)) h = 1e-9;
            continue;
        }
        memcpy(z, zn, sizeof z);
        t = t_new;
        if (last && ib < nbp && t_new == bps[ib]) {
            /* the input jumps here: the right-hand side anew, the step size carries over */
            ++ib;
            if (rhs(&c, t, z, K[0])) {
                code = 2;
                goto done;
            }
            rejected = 0;
            continue;
        }
        memcpy(K[0], K[6], sizeof K[0]);
        fac = (err == 0.0) ? 10.0 : fmin(10.0, 0.9 * pow(err, -0.2));
        if (rejected) fac = fmin(fac, 1.0);
        rejected = 0;
        if (!last) h = hs * fac;
    }
done:
    *n_ev = nev;
    info[0] = t;
    info[1] = (double)steps;
    info[2] = (double)c.nfev;
    info[3] = (double)rejects;
    return code;
}
