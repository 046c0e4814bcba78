/* ehopt_qp: dense primal active-set QP solver, range-space linear algebra (see ehopt_qp.h). */
#include "ehopt_qp.h"

#include <math.h>

#define LD EHOPT_QP_NMAX /* leading dimension of J and R */
/* feasibility a working-set guess's start must have to be used (relative to 1 + |bound|) */
#define GUESS_TOL 1e-12
/* constraints a guess may gain (the most violated at its minimiser, one at a time) */
#define GUESS_REPAIRS 16

ehopt_qp_options ehopt_qp_default_options(void)
{
    ehopt_qp_options o;
    o.max_iter = 200;
    o.tol_feas = 1e-9;
    o.tol_dual = 1e-12;
    return o;
}

static void row_values(int n, int m, const double *A, const double *x, double *ax)
{
    for (int i = 0; i < m; ++i)
        ax[i] = 0.0;
    for (int j = 0; j < n; ++j) {
        const double xj = x[j];
        if (xj != 0.0) {
            const double *col = A + (long)j * m;
            for (int i = 0; i < m; ++i)
                ax[i] += col[i] * xj;
        }
    }
}

/* H = L L' (L lower, kept in R as scratch), then J = L^-T (upper). 0 ok, -1 not positive definite. */
static int factor(ehopt_qp_work *w, int n, const double *H)
{
    double *L = w->R;
    for (int j = 0; j < n; ++j) {
        double s = H[j + j * n];
        for (int k = 0; k < j; ++k)
            s -= L[j + k * LD] * L[j + k * LD];
        if (!(s > 1e-14 * fabs(H[j + j * n])) || !(s > 0.0)) /* also catches NaN */
            return -1;
        const double ljj = sqrt(s);
        L[j + j * LD] = ljj;
        for (int i = j + 1; i < n; ++i) {
            double t = H[i + j * n];
            for (int k = 0; k < j; ++k)
                t -= L[i + k * LD] * L[j + k * LD];
            L[i + j * LD] = t / ljj;
        }
    }
    /* row r of J = L^-T is column r of L^-1: solve L x = e_r */
    double *x = w->d;
    for (int r = 0; r < n; ++r) {
        for (int i = 0; i < r; ++i)
            w->J[r + i * LD] = 0.0;
        for (int i = r; i < n; ++i) {
            double t = i == r ? 1.0 : 0.0;
            for (int k = r; k < i; ++k)
                t -= L[i + k * LD] * x[k];
            x[i] = t / L[i + i * LD];
            w->J[r + i * LD] = x[i];
        }
    }
    return 0;
}

/* rotate columns a and b of J: (a, b) <- (c a + s b, -s a + c b) */
static void rotate_J(ehopt_qp_work *w, int n, int a, int b, double c, double s)
{
    double *ja = w->J + a * LD, *jb = w->J + b * LD;
    for (int r = 0; r < n; ++r) {
        const double t1 = ja[r], t2 = jb[r];
        ja[r] = c * t1 + s * t2;
        jb[r] = -s * t1 + c * t2;
    }
}

/* append the constraint with normal sign * e_var (var >= 0) or row cvec of A (var < 0) to the working
 * set of size *k: d = J'c, Givens rotations zero d[k+1..n-1], R gains column d[0..k].
 * 0 ok, -1 when the normal depends on the working set's. */
static int add_constraint(ehopt_qp_work *w, int n, int *k, const double *cvec, int m, int var,
                          int row, double sign)
{
    if (*k >= n)
        return -1; /* n independent normals already: any other depends on them */
    double *d = w->d, dmax = 0.0;
    for (int l = 0; l < n; ++l) {
        const double *jl = w->J + l * LD;
        double t = 0.0;
        if (var >= 0) {
            t = sign * jl[var];
        } else {
            for (int r = 0; r < n; ++r)
                t += jl[r] * cvec[(long)r * m];
        }
        d[l] = t;
        dmax = fmax(dmax, fabs(t));
    }
    const int kk = *k;
    for (int l = n - 1; l > kk; --l) {
        if (d[l] == 0.0)
            continue;
        const double h = sqrt(d[l - 1] * d[l - 1] + d[l] * d[l]);
        const double c = d[l - 1] / h, s = d[l] / h;
        d[l - 1] = h;
        d[l] = 0.0;
        rotate_J(w, n, l - 1, l, c, s);
    }
    if (!(fabs(d[kk]) > 1e-14 * dmax))
        return -1;
    for (int r = 0; r <= kk; ++r)
        w->R[r + kk * LD] = d[r];
    w->ws_var[kk] = var;
    w->ws_row[kk] = row;
    w->ws_sign[kk] = sign;
    *k = kk + 1;
    return 0;
}

/* delete working-set entry t: R loses column t, Givens rotations restore its triangle */
static void drop_constraint(ehopt_qp_work *w, int n, int *k, int t)
{
    const int kk = *k;
    double *R = w->R;
    for (int c = t; c < kk - 1; ++c) {
        for (int r = 0; r <= c + 1; ++r)
            R[r + c * LD] = R[r + (c + 1) * LD];
        w->ws_var[c] = w->ws_var[c + 1];
        w->ws_row[c] = w->ws_row[c + 1];
        w->ws_sign[c] = w->ws_sign[c + 1];
    }
    for (int c = t; c < kk - 1; ++c) {
        const double a = R[c + c * LD], b = R[c + 1 + c * LD];
        if (b == 0.0)
            continue;
        const double h = sqrt(a * a + b * b);
        const double cs = a / h, sn = b / h;
        R[c + c * LD] = h;
        R[c + 1 + c * LD] = 0.0;
        for (int cc = c + 1; cc < kk - 1; ++cc) {
            const double t1 = R[c + cc * LD], t2 = R[c + 1 + cc * LD];
            R[c + cc * LD] = cs * t1 + sn * t2;
            R[c + 1 + cc * LD] = -sn * t1 + cs * t2;
        }
        rotate_J(w, n, c, c + 1, cs, sn);
    }
    *k = kk - 1;
}

/* the working-set guess's start: the minimiser x0 + p of the QP on the guessed working set
 * W (bounds guess_bound[j] = -1 / +1, rows guess_row[i] = 1; dependent members skipped),
 * p = J1 R^-T r - J2 J2'q with r = b_W - C_W x0 and q = H x0 + g. Accepted (1) when it
 * satisfies every constraint to GUESS_TOL: x, the flags and *k then hold it; else 0, and
 * the caller starts over from x0. */
static int try_guess(ehopt_qp_work *w, int n, int m, const double *H, const double *g,
                     const double *A, const double *b, const double *lb, const double *ub,
                     const int *guess_bound, const int *guess_row, const double *x0, double *x,
                     int *k)
{
    *k = 0;
    for (int j = 0; j < n; ++j) { /* fixed variables always; then the guessed bounds */
        const int gb = w->bound[j] == 2 ? 2 : (guess_bound != 0 ? guess_bound[j] : 0);
        const int ok_side = (gb == -1 && lb[j] > -HUGE_VAL) || (gb == 1 && ub[j] < HUGE_VAL) || gb == 2;
        if (ok_side)
            add_constraint(w, n, k, 0, m, j, -1, gb == -1 ? -1.0 : 1.0); /* dependent: skipped */
    }
    for (int i = 0; i < m; ++i) {
        if (guess_row != 0 && guess_row[i] && b[i] < HUGE_VAL)
            add_constraint(w, n, k, A + i, m, -1, i, 1.0);
    }
    for (int j = 0; j < n; ++j) {
        double qj = g[j];
        for (int i = 0; i < n; ++i)
            qj += H[j + i * n] * x0[i];
        w->q[j] = qj;
    }
    for (int repair = 0;; ++repair) {
        /* s = R^-T r (in mu), then x = x0 + J1 s - J2 J2'q */
        double *s = w->mu;
        for (int t = 0; t < *k; ++t) {
            double r;
            if (w->ws_row[t] >= 0) {
                r = b[w->ws_row[t]] - w->ax[w->ws_row[t]];
            } else {
                const int j = w->ws_var[t];
                r = w->ws_sign[t] < 0 ? x0[j] - lb[j] : ub[j] - x0[j];
            }
            for (int c = 0; c < t; ++c)
                r -= w->R[c + t * LD] * s[c];
            s[t] = r / w->R[t + t * LD];
        }
        for (int j = 0; j < n; ++j)
            x[j] = x0[j];
        for (int l = 0; l < n; ++l) {
            const double *jl = w->J + l * LD;
            double coef = 0.0;
            if (l < *k) {
                coef = s[l];
            } else {
                for (int r = 0; r < n; ++r)
                    coef -= jl[r] * w->q[r];
            }
            for (int r = 0; r < n; ++r)
                x[r] += jl[r] * coef;
        }
        for (int t = 0; t < *k; ++t) { /* the guessed bounds exactly */
            const int j = w->ws_var[t];
            if (j >= 0)
                x[j] = w->bound[j] == 2 || w->ws_sign[t] > 0 ? ub[j] : lb[j];
        }
        /* the most violated constraint (relative), if any */
        double worst = GUESS_TOL;
        int bad_var = -1, bad_row = -1;
        double bad_sign = 0.0;
        for (int j = 0; j < n; ++j) {
            if (!isfinite(x[j]))
                return 0;
            const double lo = (lb[j] - x[j]) / (1.0 + fabs(lb[j]));
            const double hi = (x[j] - ub[j]) / (1.0 + fabs(ub[j]));
            if (lo > worst) {
                worst = lo;
                bad_var = j;
                bad_sign = -1.0;
            } else if (hi > worst) {
                worst = hi;
                bad_var = j;
                bad_sign = 1.0;
            }
        }
        row_values(n, m, A, x, w->axw);
        for (int i = 0; i < m; ++i) {
            const double v = (w->axw[i] - b[i]) / (1.0 + fabs(b[i]));
            if (v > worst) {
                worst = v;
                bad_row = i;
                bad_var = -1;
            }
        }
        if (bad_var < 0 && bad_row < 0)
            break;
        /* repair: the violated constraint joins the guess (a bound left in is exact) */
        if (repair >= GUESS_REPAIRS)
            return 0;
        const int k_before = *k;
        if (bad_var >= 0)
            add_constraint(w, n, k, 0, m, bad_var, -1, bad_sign);
        else
            add_constraint(w, n, k, A + bad_row, m, -1, bad_row, 1.0);
        if (*k == k_before)
            return 0; /* dependent on the guess: no start on it */
    }
    row_values(n, m, A, x, w->ax);
    for (int t = 0; t < *k; ++t) {
        if (w->ws_row[t] >= 0)
            w->row[w->ws_row[t]] = 1;
        else if (w->bound[w->ws_var[t]] != 2)
            w->bound[w->ws_var[t]] = w->ws_sign[t] < 0 ? -1 : 1;
    }
    for (int j = 0; j < n; ++j) { /* a start bound the guess left out is not in the set: the step decides */
        int in_set = 0;
        for (int t = 0; t < *k; ++t)
            in_set |= w->ws_var[t] == j;
        if (!in_set)
            w->bound[j] = 0;
    }
    return 1;
}

int ehopt_qp_solve(ehopt_qp_work *w, const ehopt_qp_options *opt, int n, int m,
                   const double *H, const double *g, const double *A, const double *b,
                   const double *lb, const double *ub, double *x)
{
    return ehopt_qp_solve_guess(w, opt, n, m, H, g, A, b, lb, ub, 0, 0, x);
}

int ehopt_qp_solve_guess(ehopt_qp_work *w, const ehopt_qp_options *opt, int n, int m,
                         const double *H, const double *g, const double *A, const double *b,
                         const double *lb, const double *ub, const int *guess_bound,
                         const int *guess_row, double *x)
{
    w->iter = 0;
    w->n_active = 0;
    w->warm = 0;
    if (n < 1 || n > EHOPT_QP_NMAX || m < 0 || m > EHOPT_QP_MMAX)
        return EHOPT_QP_BAD_SIZE;
    double gmax = 0.0, anorm = 0.0;
    for (int j = 0; j < n; ++j) {
        if (!isfinite(g[j]) || !isfinite(x[j]))
            return EHOPT_QP_NONFINITE;
        gmax = fmax(gmax, fabs(g[j]));
        for (int i = 0; i < n; ++i)
            anorm = fmax(anorm, fabs(H[i + j * n]));
        for (int i = 0; i < m; ++i)
            anorm = fmax(anorm, fabs(A[i + j * m]));
    }
    if (!isfinite(anorm))
        return EHOPT_QP_NONFINITE;
    const double tol_dual = opt->tol_dual * (1.0 + gmax);
    /* the start: onto the bounds it is within tol_feas of; bounds it sits on start the set */
    for (int j = 0; j < n; ++j) {
        if (x[j] < lb[j]) {
            if (lb[j] - x[j] > opt->tol_feas * (1.0 + fabs(lb[j])))
                return EHOPT_QP_INFEASIBLE_START;
            x[j] = lb[j];
        }
        if (x[j] > ub[j]) {
            if (x[j] - ub[j] > opt->tol_feas * (1.0 + fabs(ub[j])))
                return EHOPT_QP_INFEASIBLE_START;
            x[j] = ub[j];
        }
        w->bound[j] = (x[j] == lb[j]) ? (lb[j] == ub[j] ? 2 : -1) : (x[j] == ub[j] ? 1 : 0);
    }
    row_values(n, m, A, x, w->ax);
    for (int i = 0; i < m; ++i) {
        if (!isfinite(b[i]) && b[i] < 0)
            return EHOPT_QP_INFEASIBLE_START;
        if (w->ax[i] - b[i] > opt->tol_feas * (1.0 + fabs(b[i])))
            return EHOPT_QP_INFEASIBLE_START;
        w->row[i] = 0;
        w->lam_row[i] = 0.0;
    }
    if (factor(w, n, H) != 0)
        return EHOPT_QP_SINGULAR;
    int k = 0; /* working-set size: the first k columns of J span L^-1 C' */
    int at_minimiser = 0; /* the last step was a full one: x minimises on the working set */
    if (guess_bound != 0 || guess_row != 0) {
        for (int j = 0; j < n; ++j)
            w->x0[j] = x[j];
        if (try_guess(w, n, m, H, g, A, b, lb, ub, guess_bound, guess_row, w->x0, x, &k)) {
            w->warm = 1;
            at_minimiser = 1;
        } else { /* back to the start and its bounds */
            for (int j = 0; j < n; ++j) {
                x[j] = w->x0[j];
                w->bound[j] = (x[j] == lb[j]) ? (lb[j] == ub[j] ? 2 : -1) : (x[j] == ub[j] ? 1 : 0);
            }
            row_values(n, m, A, x, w->ax);
            if (factor(w, n, H) != 0)
                return EHOPT_QP_SINGULAR;
            k = 0;
        }
    }
    if (!w->warm) {
        for (int j = 0; j < n; ++j) {
            if (w->bound[j] != 0 &&
                add_constraint(w, n, &k, 0, m, j, -1, w->bound[j] == -1 ? -1.0 : 1.0) != 0)
                return EHOPT_QP_SINGULAR;
        }
    }
    for (int iter = 0; iter < opt->max_iter; ++iter) {
        w->iter = iter + 1;
        for (int j = 0; j < n; ++j) {
            double qj = g[j];
            for (int i = 0; i < n; ++i)
                qj += H[j + i * n] * x[i];
            w->q[j] = qj;
        }
        /* d = J'q; the step p = -J2 (J2'q) lies in the working set's null space */
        for (int l = 0; l < n; ++l) {
            const double *jl = w->J + l * LD;
            double t = 0.0;
            for (int r = 0; r < n; ++r)
                t += jl[r] * w->q[r];
            w->d[l] = t;
        }
        for (int j = 0; j < n; ++j)
            w->p[j] = 0.0;
        for (int l = k; l < n; ++l) {
            const double *jl = w->J + l * LD;
            const double dl = w->d[l];
            for (int r = 0; r < n; ++r)
                w->p[r] -= jl[r] * dl;
        }
        double pmax = 0.0;
        for (int j = 0; j < n; ++j) {
            if (w->bound[j] != 0) {
                w->p[j] = 0.0; /* exactly: a bound in the set holds its variable */
                continue;
            }
            if (!isfinite(w->p[j]))
                return EHOPT_QP_NONFINITE;
            pmax = fmax(pmax, fabs(w->p[j]));
        }
        if (at_minimiser || pmax == 0.0) {
            /* multipliers: R mu = -J1'q, in working-set order */
            for (int r = k - 1; r >= 0; --r) {
                double t = -w->d[r];
                for (int c = r + 1; c < k; ++c)
                    t -= w->R[r + c * LD] * w->mu[c];
                w->mu[r] = t / w->R[r + r * LD];
                if (!isfinite(w->mu[r]))
                    return EHOPT_QP_NONFINITE;
            }
            for (int t = 0; t < k; ++t) {
                if (w->ws_row[t] >= 0)
                    w->lam_row[w->ws_row[t]] = w->mu[t];
                else
                    w->nu[w->ws_var[t]] = w->mu[t];
            }
            /* the most negative: rows first, then bounds, each in index order */
            double worst = -tol_dual;
            int drop_row = -1, drop_var = -1;
            for (int i = 0; i < m; ++i) {
                if (w->row[i] && w->lam_row[i] < worst) {
                    worst = w->lam_row[i];
                    drop_row = i;
                }
            }
            for (int j = 0; j < n; ++j) {
                const int bj = w->bound[j];
                if ((bj == -1 || bj == 1) && w->nu[j] < worst) {
                    worst = w->nu[j];
                    drop_var = j;
                    drop_row = -1;
                }
            }
            if (drop_row < 0 && drop_var < 0) {
                w->n_active = k;
                return EHOPT_QP_OK;
            }
            for (int t = 0; t < k; ++t) {
                if ((drop_row >= 0 && w->ws_row[t] == drop_row) ||
                    (drop_row < 0 && w->ws_row[t] < 0 && w->ws_var[t] == drop_var)) {
                    drop_constraint(w, n, &k, t);
                    break;
                }
            }
            if (drop_row >= 0) {
                w->row[drop_row] = 0;
                w->lam_row[drop_row] = 0.0;
            } else {
                w->bound[drop_var] = 0;
            }
            at_minimiser = 0;
            continue;
        }
        /* ratio test: the first constraint the step reaches */
        double alpha = 1.0;
        int block_row = -1, block_var = -1, block_side = 0;
        for (int i = 0; i < m; ++i) {
            if (w->row[i])
                continue;
            double ap = 0.0, amax = 0.0;
            for (int j = 0; j < n; ++j) {
                if (w->bound[j] != 0)
                    continue;
                const double a = A[i + (long)j * m];
                ap += a * w->p[j];
                amax = fmax(amax, fabs(a));
            }
            if (ap > 1e-12 * amax * pmax) {
                const double slack = fmax(b[i] - w->ax[i], 0.0);
                const double a = slack / ap;
                if (a < alpha) {
                    alpha = a;
                    block_row = i;
                    block_var = -1;
                }
            }
        }
        for (int j = 0; j < n; ++j) {
            if (w->bound[j] != 0)
                continue;
            const double pj = w->p[j];
            double a = 2.0;
            int side = 0;
            if (pj < 0.0 && lb[j] > -HUGE_VAL) {
                a = fmax(x[j] - lb[j], 0.0) / -pj;
                side = -1;
            } else if (pj > 0.0 && ub[j] < HUGE_VAL) {
                a = fmax(ub[j] - x[j], 0.0) / pj;
                side = 1;
            }
            if (side != 0 && a < alpha) {
                alpha = a;
                block_var = j;
                block_side = side;
                block_row = -1;
            }
        }
        for (int j = 0; j < n; ++j) {
            if (w->bound[j] == 0)
                x[j] += alpha * w->p[j];
        }
        if (block_var >= 0) {
            x[block_var] = block_side < 0 ? lb[block_var] : ub[block_var];
            w->bound[block_var] = block_side;
            if (add_constraint(w, n, &k, 0, m, block_var, -1, (double)block_side) != 0)
                return EHOPT_QP_SINGULAR;
        } else if (block_row >= 0) {
            w->row[block_row] = 1;
            if (add_constraint(w, n, &k, A + block_row, m, -1, block_row, 1.0) != 0)
                return EHOPT_QP_SINGULAR;
        }
        row_values(n, m, A, x, w->ax);
        at_minimiser = block_var < 0 && block_row < 0;
    }
    return EHOPT_QP_MAX_ITER;
}
