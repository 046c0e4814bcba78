/* ehopt_mpc: the NMPC of ehopt as one real-time iteration per call (hand-written driver).
 *
 * Each call of ehopt_mpc_step does what ehopt.mpc.controller.NMPC.step does with
 * solver "rti" (the Python reference; see ehopt_mpc.h for the interface):
 *   1. delay compensation: the measured state predicted EHOPT_MPC_DELAY samples
 *      ahead with the commands already sent (ehopt_mpc_phi, the model's step);
 *   2. the reference preview (ehopt_mpc_preview): state and input references and
 *      the no-overshoot sides from the N+1 reference samples;
 *   3. linearisation at the shifted guess (ehopt_mpc_lin: model steps, their
 *      Jacobians, the brake tail), condensing onto the input corrections and
 *      the overshoot slack (ehopt_mpc_condense): CasADi-generated;
 *   4. the dense QP (ehopt_qp.c, primal active set) from the feasible start
 *      du = 0, sigma = the largest row violation, warm-started by the previous
 *      solution's working set shifted by one sample (its minimiser, when feasible,
 *      is the start) or else by the bounds the start sits on;
 *   5. on success the guess and the plan are updated and u = plan[0]; on failure
 *      the previous plan shifted by one sample is applied while it lasts, then
 *      the saturated PD law; then the guess is shifted for the next call.
 * ehopt_mpc_prepare / ehopt_mpc_feedback split the same iteration at the
 * measurement: prepare builds the QP at the guess's own initial state (steps 2-3,
 * before the sample), feedback shifts its gradient, row bounds and state
 * corrections to the measured state by their exact Jacobians (ehopt_mpc_sens:
 * they are affine in it) and does steps 1, 4 and 5.
 * ehopt_mpc_step_measured is the same iteration on the rig's sensors: the extended
 * Kalman filter (ehopt_mpc_ekf_correct, CasADi-generated from ehopt.mpc.estimator)
 * corrects its estimate of the state and of the leakage deviation d with the measured
 * load angle and motor speed, the iteration runs from the estimate with the model's
 * leakage Le (1 + d), and the filter predicts one sample ahead (ehopt_mpc_ekf_predict)
 * with the command the valve holds over the coming sample. It and the estimator are
 * compiled only in a measured-output export (EHOPT_MPC_MEASURED 1 in ehopt_mpc.h); a
 * full-state export has ehopt_mpc_step and its split only.
 * All memory is static: nothing is allocated, ever.
 */
#ifdef EHOPT_MPC_TIMING
#define _POSIX_C_SOURCE 199309L
#include <time.h>
#endif

#include "ehopt_mpc.h"

#include <math.h>
#include <string.h>

#include "ehopt_mpc_config.h"
#include "ehopt_mpc_gen.h"
#include "ehopt_qp.h"

#ifndef EHOPT_MPC_MEASURED
#error "EHOPT_MPC_MEASURED is not defined: ehopt_mpc.h of another export?"
#endif

#define N EHOPT_MPC_N
#define NT EHOPT_MPC_NT
#define NC (N + NT)
#define NV (N + 1)
#define NT1 (NT > 0 ? NT : 1)
#define D1 (EHOPT_MPC_DELAY > 0 ? EHOPT_MPC_DELAY : 1)

#if NV > EHOPT_QP_NMAX || NC > EHOPT_QP_MMAX
#error "QP sizes exceed EHOPT_QP_NMAX / EHOPT_QP_MMAX (set them in ehopt_mpc_config.h)"
#endif

static const double scale[4] = EHOPT_MPC_SCALE;

/* CasADi work arrays, shared by the generated functions (called one at a time) */
static const casadi_real *cg_arg[EHOPT_MPC_SZ_ARG];
static casadi_real *cg_res[EHOPT_MPC_SZ_RES];
static casadi_int cg_iw[EHOPT_MPC_SZ_IW > 0 ? EHOPT_MPC_SZ_IW : 1];
static casadi_real cg_w[EHOPT_MPC_SZ_W > 0 ? EHOPT_MPC_SZ_W : 1];

/* controller state */
static int initialised = 0, cold = 1, have_memory = 0, have_plan = 0, plan_age = 0;
static double zbar[4 * (N + 1)], ubar[N], plan[N], pending[D1];
static double u_prev = 0.0, memory_r = 0.0, memory_side = 0.0;
static int last_qp_status = 0, last_qp_iter = 0;
static double last_times[3];
/* leakage deviation the model runs with: 0 for the full-state step, the estimate's otherwise */
static double dist = 0.0;
#if EHOPT_MPC_MEASURED
/* estimator: xi = [z (scaled state), d], its covariance (column-major), commands in flight */
#define NXI 5
static double xi[NXI], Pxi[NXI * NXI], held_line[D1], xi_corrected[NXI];
static int est_started = 0;
static const double ekf_p0[NXI] = EHOPT_MPC_EKF_P0;
#endif

/* per-call data */
static double zmeas[4], rnode[N + 1], zref[4 * (N + 1)], uref[N], side[N + 1];
static double gaps[4 * N], Acat[16 * N], Bcat[4 * N], th_tail[NT1], J_tail[4 * NT1];
static double H[NV * NV], g[NV], A[NC * NV], uba[NC], lbx[NV], ubx[NV];
static double G[4 * (N + 1) * N], c[4 * (N + 1)], v[NV];
/* preparation/feedback: sensitivities to the measured state, the prepared sample's data */
static double dg_dz[NV * 4], duba_dz[NC * 4], dc_dz[4 * (N + 1) * 4];
static double ref_prepared[N + 1];
static int prepared = 0, have_ref = 0; /* have_ref: a prepare awaits its feedback */
static ehopt_qp_work qp_work;
static ehopt_qp_options qp_options;
/* the last solution's working set shifted by one sample: the next QP's guess */
static int guess_bound[NV], guess_row[NC], have_guess = 0;

static double now(void)
{
#ifdef EHOPT_MPC_TIMING
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#else
    return 0.0;
#endif
}

static double clip(double u, double lo, double hi) { return u < lo ? lo : (u > hi ? hi : u); }

static int phi(const double *z, double u, double *z_next)
{
    double zin[4];
    memcpy(zin, z, sizeof zin); /* z_next may alias z */
    cg_arg[0] = zin;
    cg_arg[1] = &u;
    cg_arg[2] = &dist;
    cg_res[0] = z_next;
    return ehopt_mpc_phi(cg_arg, cg_res, cg_iw, cg_w, 0);
}

static int preview(double r_prev, double side_prev, double first)
{
    cg_arg[0] = rnode;
    cg_arg[1] = &r_prev;
    cg_arg[2] = &side_prev;
    cg_arg[3] = &first;
    cg_arg[4] = &dist;
    cg_res[0] = zref;
    cg_res[1] = uref;
    cg_res[2] = side;
    return ehopt_mpc_preview(cg_arg, cg_res, cg_iw, cg_w, 0);
}

static int linearise(void)
{
    cg_arg[0] = zbar;
    cg_arg[1] = ubar;
    cg_arg[2] = &side[N];
    cg_arg[3] = &dist;
    cg_res[0] = gaps;
    cg_res[1] = Acat;
    cg_res[2] = Bcat;
    cg_res[3] = th_tail;
    cg_res[4] = J_tail;
    return ehopt_mpc_lin(cg_arg, cg_res, cg_iw, cg_w, 0);
}

static void set_condense_args(void)
{
    const double *in[12] = {gaps, Acat, Bcat, th_tail, J_tail, zbar, ubar, zmeas, zref, uref, side, &u_prev};
    for (int i = 0; i < 12; ++i)
        cg_arg[i] = in[i];
}

static int condense(void)
{
    set_condense_args();
    double *out[8] = {H, g, A, uba, lbx, ubx, G, c};
    for (int i = 0; i < 8; ++i)
        cg_res[i] = out[i];
    return ehopt_mpc_condense(cg_arg, cg_res, cg_iw, cg_w, 0);
}

static int sensitivities(void)
{
    set_condense_args();
    cg_res[0] = dg_dz;
    cg_res[1] = duba_dz;
    cg_res[2] = dc_dz;
    return ehopt_mpc_sens(cg_arg, cg_res, cg_iw, cg_w, 0);
}

/* the QP from the feasible start du = 0, sigma = max(0, largest row violation) */
static int solve_qp(void)
{
    double sigma = 0.0;
    for (int j = 0; j < N; ++j)
        v[j] = clip(0.0, lbx[j], ubx[j]);
    for (int i = 0; i < NC; ++i) {
        double row = 0.0;
        for (int j = 0; j < N; ++j)
            row += A[i + j * NC] * v[j];
        sigma = fmax(sigma, row - uba[i]); /* the slack column of A is -1 */
    }
    v[N] = clip(sigma, lbx[N], ubx[N]);
    int status = ehopt_qp_solve_guess(&qp_work, &qp_options, NV, NC, H, g, A, uba, lbx, ubx,
                                      have_guess ? guess_bound : 0, have_guess ? guess_row : 0, v);
    last_qp_iter = qp_work.iter;
    have_guess = 0;
    if (status != EHOPT_QP_OK)
        return status;
    /* input k and node k+1's row move one sample earlier; the last repeats (as the
       shifted plan does), the slack's bound and the tail's rows stay */
    for (int j = 0; j < N; ++j) {
        const int bj = qp_work.bound[j + 1 < N ? j + 1 : N - 1];
        guess_bound[j] = bj == 2 ? 0 : bj;
        guess_row[j] = qp_work.row[j + 1 < N ? j + 1 : N - 1];
    }
    guess_bound[N] = qp_work.bound[N] == 2 ? 0 : qp_work.bound[N];
    for (int i = N; i < NC; ++i)
        guess_row[i] = qp_work.row[i];
    have_guess = 1;
    /* the Python RTI's acceptance test: primal violation of the returned point */
    double viol = 0.0, vmax = 0.0;
    for (int j = 0; j < NV; ++j) {
        if (!isfinite(v[j]))
            return EHOPT_QP_NONFINITE;
        viol = fmax(viol, fmax(lbx[j] - v[j], v[j] - ubx[j]));
        vmax = fmax(vmax, fabs(v[j]));
    }
    for (int i = 0; i < NC; ++i) {
        double row = 0.0;
        for (int j = 0; j < NV; ++j)
            row += A[i + j * NC] * v[j];
        viol = fmax(viol, row - uba[i]);
    }
    return viol > EHOPT_MPC_VIOL_TOL * (1.0 + vmax) ? EHOPT_MPC_VIOLATION : EHOPT_QP_OK;
}

static double pd_fallback(const double x[4], double ref0)
{
    const double e1 = EHOPT_MPC_KS * ref0 - EHOPT_MPC_KS * x[0] / EHOPT_MPC_GEAR;
    const double e2 = -EHOPT_MPC_KT * x[1];
    const double u = EHOPT_MPC_KA * (EHOPT_MPC_KP * e1 + EHOPT_MPC_KD * e2);
    return clip(u, -EHOPT_MPC_U_MAX, EHOPT_MPC_U_MAX);
}

static double fallback(const double x[4], double ref0)
{
    if (have_plan && plan_age < N)
        return plan[plan_age++];
    return pd_fallback(x, ref0);
}

static void shift(int ok)
{
    if (!ok) { /* restart the guess from the measurement: the old one led nowhere */
        for (int k = 0; k <= N; ++k)
            memcpy(&zbar[4 * k], zmeas, 4 * sizeof(double));
        if (have_plan) {
            const int k0 = plan_age < N - 1 ? plan_age : N - 1;
            for (int k = 0; k < N; ++k)
                ubar[k] = plan[k0 + k < N ? k0 + k : N - 1];
        } else {
            for (int k = 0; k < N; ++k)
                ubar[k] = 0.0;
        }
        return;
    }
    double z_end[4];
    phi(&zbar[4 * N], ubar[N - 1], z_end);
    memmove(zbar, &zbar[4], 4 * N * sizeof(double));
    memcpy(&zbar[4 * N], z_end, sizeof z_end);
    memmove(ubar, &ubar[1], (N - 1) * sizeof(double));
}

int ehopt_mpc_init(void)
{
    ehopt_mpc_lin_incref();
    ehopt_mpc_condense_incref();
    ehopt_mpc_phi_incref();
    ehopt_mpc_preview_incref();
    ehopt_mpc_sens_incref();
#if EHOPT_MPC_MEASURED
    ehopt_mpc_ekf_correct_incref();
    ehopt_mpc_ekf_predict_incref();
#endif
    qp_options = ehopt_qp_default_options();
    qp_options.max_iter = EHOPT_MPC_QP_MAX_ITER;
    memset(zbar, 0, sizeof zbar);
    memset(ubar, 0, sizeof ubar);
    memset(plan, 0, sizeof plan);
    memset(pending, 0, sizeof pending);
    u_prev = memory_r = memory_side = 0.0;
    cold = 1;
    have_memory = have_plan = plan_age = 0;
    last_qp_status = last_qp_iter = 0;
    have_guess = 0;
    last_times[0] = last_times[1] = last_times[2] = 0.0;
    prepared = have_ref = 0;
    memset(ref_prepared, 0, sizeof ref_prepared);
    dist = 0.0;
#if EHOPT_MPC_MEASURED
    est_started = 0;
    memset(xi, 0, sizeof xi);
    memset(xi_corrected, 0, sizeof xi_corrected);
    memset(Pxi, 0, sizeof Pxi);
    memset(held_line, 0, sizeof held_line);
#endif
    initialised = 1;
    return 0;
}

void ehopt_mpc_free(void)
{
    if (!initialised)
        return;
    ehopt_mpc_lin_decref();
    ehopt_mpc_condense_decref();
    ehopt_mpc_phi_decref();
    ehopt_mpc_preview_decref();
    ehopt_mpc_sens_decref();
#if EHOPT_MPC_MEASURED
    ehopt_mpc_ekf_correct_decref();
    ehopt_mpc_ekf_predict_decref();
#endif
    initialised = 0;
}

int ehopt_mpc_horizon(void) { return N; }
double ehopt_mpc_sample_time(void) { return EHOPT_MPC_TS; }
int ehopt_mpc_delay_samples(void) { return EHOPT_MPC_DELAY; }
int ehopt_mpc_qp_status(void) { return last_qp_status; }
int ehopt_mpc_qp_iterations(void) { return last_qp_iter; }

void ehopt_mpc_timing(double seconds[3])
{
    for (int i = 0; i < 3; ++i)
        seconds[i] = last_times[i];
}

static int check_inputs(const double *x, const double *ref)
{
    if (!initialised)
        return EHOPT_MPC_ERR_NOT_INITIALISED;
    if (x != NULL) {
        for (int i = 0; i < 4; ++i)
            if (!isfinite(x[i]))
                return EHOPT_MPC_ERR_NONFINITE;
    }
    if (ref != NULL) {
        for (int k = 0; k <= N; ++k)
            if (!isfinite(ref[k]))
                return EHOPT_MPC_ERR_NONFINITE;
    }
    return 0;
}

/* step 1: the measured state, predicted over the delay, and the cold start's guess */
static void measure(const double x[4])
{
    for (int i = 0; i < 4; ++i)
        zmeas[i] = x[i] / scale[i];
    for (int j = 0; j < EHOPT_MPC_DELAY; ++j) /* where the state will be when u arrives */
        phi(zmeas, pending[j], zmeas);
    if (cold) {
        for (int k = 0; k <= N; ++k)
            memcpy(&zbar[4 * k], zmeas, sizeof zmeas);
        memset(ubar, 0, sizeof ubar);
        cold = 0;
    }
}

/* step 2: references and sides at the nodes t + (d + k) Ts (the last d held) */
static void preview_ref(const double *ref, double theta_load0)
{
    for (int k = 0; k <= N; ++k)
        rnode[k] = ref[k + EHOPT_MPC_DELAY < N ? k + EHOPT_MPC_DELAY : N];
    if (have_memory)
        preview(memory_r, memory_side, 0.0);
    else
        preview(theta_load0, 0.0, 1.0);
    memory_r = rnode[0];
    memory_side = side[0];
    have_memory = 1;
}

/* steps 4-5: the QP, the plan or the fallback, the shift; returns 0 or 1 */
static int finish(const double x[4], double ref0, double *u, double t_qp0)
{
    const int status = solve_qp();
    last_times[2] = now() - t_qp0;
    last_qp_status = status;
    const int ok = status == EHOPT_QP_OK;
    if (!ok)
        have_guess = 0; /* the next QP starts afresh */
    double u_now;
    if (ok) {
        const int nz = 4 * (N + 1);
        for (int r = 0; r < nz; ++r) {
            double dz = c[r];
            for (int j = 0; j < N; ++j)
                dz += G[r + j * nz] * v[j];
            zbar[r] += dz;
        }
        for (int k = 0; k < N; ++k) {
            ubar[k] = clip(ubar[k] + v[k], -EHOPT_MPC_U_MAX, EHOPT_MPC_U_MAX);
            plan[k] = ubar[k];
        }
        have_plan = 1;
        plan_age = 1; /* plan[0] is applied now */
        u_now = plan[0];
    } else {
        u_now = fallback(x, ref0);
    }
    u_prev = u_now;
    if (EHOPT_MPC_DELAY > 0) {
        memmove(pending, &pending[1], (D1 - 1) * sizeof(double));
        pending[D1 - 1] = u_now;
    }
    shift(ok);
    *u = u_now;
    return ok ? EHOPT_MPC_OK : EHOPT_MPC_FALLBACK;
}

/* one iteration from the state x with the model's leakage deviation dist (set by the caller) */
static int step_from(const double x[4], const double *ref, double *u)
{
    prepared = 0;
    have_ref = 0;
    measure(x);
    preview_ref(ref, zmeas[0] * scale[0] / EHOPT_MPC_GEAR);
    const double t0 = now();
    linearise();
    const double t1 = now();
    condense();
    const double t2 = now();
    last_times[0] = t1 - t0;
    last_times[1] = t2 - t1;
    return finish(x, ref[0], u, t2);
}

int ehopt_mpc_step(const double x[4], const double *ref, double *u)
{
    if (x == NULL || ref == NULL || u == NULL)
        return initialised ? EHOPT_MPC_ERR_NULL : EHOPT_MPC_ERR_NOT_INITIALISED;
    const int bad = check_inputs(x, ref);
    if (bad)
        return bad;
    dist = 0.0; /* the full state is measured: the nominal model */
    return step_from(x, ref, u);
}

#if EHOPT_MPC_MEASURED
/* the estimator's thin driver: correct, iterate from the estimate, predict */
int ehopt_mpc_step_measured(const double y[2], const double *ref, double *u)
{
    if (y == NULL || ref == NULL || u == NULL)
        return initialised ? EHOPT_MPC_ERR_NULL : EHOPT_MPC_ERR_NOT_INITIALISED;
    const int bad = check_inputs(NULL, ref);
    if (bad)
        return bad;
    if (!isfinite(y[0]) || !isfinite(y[1]))
        return EHOPT_MPC_ERR_NONFINITE;
    if (!est_started) { /* first sample: angle and speed as read, p = q = d = 0 */
        memset(xi, 0, sizeof xi);
        memset(Pxi, 0, sizeof Pxi);
        xi[0] = y[0] * EHOPT_MPC_GEAR / scale[0];
        xi[1] = y[1] / scale[1];
        for (int i = 0; i < NXI; ++i)
            Pxi[i * (NXI + 1)] = ekf_p0[i];
        est_started = 1;
    }
    double xi_in[NXI], P_in[NXI * NXI], x[4];
    memcpy(xi_in, xi, sizeof xi);
    memcpy(P_in, Pxi, sizeof Pxi);
    cg_arg[0] = xi_in;
    cg_arg[1] = P_in;
    cg_arg[2] = y;
    cg_res[0] = xi;
    cg_res[1] = Pxi;
    ehopt_mpc_ekf_correct(cg_arg, cg_res, cg_iw, cg_w, 0);
    memcpy(xi_corrected, xi, sizeof xi);
    for (int i = 0; i < 4; ++i)
        x[i] = xi[i] * scale[i];
    dist = clip(1.0 + xi[NXI - 1], EHOPT_MPC_LEAK_LO, EHOPT_MPC_LEAK_HI) - 1.0;
    const int rc = step_from(x, ref, u);
    /* the valve holds, over the coming sample, the command computed DELAY samples ago */
    double held = *u;
    if (EHOPT_MPC_DELAY > 0) {
        held = held_line[0];
        memmove(held_line, &held_line[1], (D1 - 1) * sizeof(double));
        held_line[D1 - 1] = *u;
    }
    memcpy(xi_in, xi, sizeof xi);
    memcpy(P_in, Pxi, sizeof Pxi);
    cg_arg[0] = xi_in;
    cg_arg[1] = P_in;
    cg_arg[2] = &held;
    cg_res[0] = xi;
    cg_res[1] = Pxi;
    ehopt_mpc_ekf_predict(cg_arg, cg_res, cg_iw, cg_w, 0);
    return rc;
}

void ehopt_mpc_estimate(double out[5])
{
    for (int i = 0; i < 4; ++i)
        out[i] = xi_corrected[i] * scale[i];
    out[4] = xi_corrected[NXI - 1];
}
#endif /* EHOPT_MPC_MEASURED */

int ehopt_mpc_prepare(const double *ref)
{
    if (ref == NULL)
        return initialised ? EHOPT_MPC_ERR_NULL : EHOPT_MPC_ERR_NOT_INITIALISED;
    const int bad = check_inputs(NULL, ref);
    if (bad)
        return bad;
    memcpy(ref_prepared, ref, sizeof ref_prepared);
    have_ref = 1;
    dist = 0.0; /* the split serves the full-state step */
    if (cold) { /* no guess yet: the first feedback runs the whole iteration */
        prepared = 0;
        return 1;
    }
    /* the QP at the guess's initial state: c_0 = 0 until the measurement shifts it */
    memcpy(zmeas, zbar, sizeof zmeas);
    preview_ref(ref, zmeas[0] * scale[0] / EHOPT_MPC_GEAR);
    const double t0 = now();
    linearise();
    const double t1 = now();
    condense();
    sensitivities();
    last_times[0] = t1 - t0;
    last_times[1] = now() - t1;
    prepared = 1;
    return 0;
}

int ehopt_mpc_feedback(const double x[4], double *u)
{
    if (x == NULL || u == NULL)
        return initialised ? EHOPT_MPC_ERR_NULL : EHOPT_MPC_ERR_NOT_INITIALISED;
    const int bad = check_inputs(x, NULL);
    if (bad)
        return bad;
    if (!have_ref)
        return EHOPT_MPC_ERR_NOT_PREPARED;
    have_ref = 0;
    if (!prepared) /* deferred (first sample): the whole iteration */
        return ehopt_mpc_step(x, ref_prepared, u);
    const double t0 = now();
    double dz0[4];
    measure(x);
    for (int i = 0; i < 4; ++i)
        dz0[i] = zmeas[i] - zbar[i];
    for (int i = 0; i < 4; ++i) {
        const double d = dz0[i];
        for (int r = 0; r < NV; ++r)
            g[r] += dg_dz[r + i * NV] * d;
        for (int r = 0; r < NC; ++r)
            uba[r] += duba_dz[r + i * NC] * d;
        for (int r = 0; r < 4 * (N + 1); ++r)
            c[r] += dc_dz[r + i * 4 * (N + 1)] * d;
    }
    prepared = 0;
    return finish(x, ref_prepared[0], u, t0);
}
