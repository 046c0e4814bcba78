/* The previous ehopt_qp solver (LU of the whole KKT system every iteration), kept as the
 * reference the range-space solver is compared against in tests/test_qp.py. Test-only. */
/* ehopt_qp: a dense primal active-set solver for small strictly convex QPs.
 *
 *     min  1/2 x'Hx + g'x   s.t.  lb <= x <= ub,  A x <= b
 *
 * H (n x n, symmetric positive definite) and A (m x n) are dense, column-major
 * (as CasADi writes dense matrices). Bounds may be +-HUGE_VAL (none).
 *
 * Method (Nocedal & Wright, Numerical Optimization, Alg. 16.3): from a feasible
 * start, each iteration solves the equality-constrained QP on the working set
 * (bounds in it fix their variable, so only the free variables and the active
 * rows enter the KKT system, factorised afresh by LU with partial pivoting),
 * steps to the first blocking constraint, and drops the constraint with the
 * most negative multiplier at a working-set minimiser. The start's bounds that
 * x sits on exactly form the initial working set: an RTI step whose previous
 * plan saturated the input starts from those bounds (the warm start).
 *
 * C99, no allocation: the caller owns the workspace, sized by REF_QP_NMAX and
 * REF_QP_MMAX (from ref_qp_config.h).
 */
#ifndef REF_QP_H
#define REF_QP_H


#ifndef REF_QP_NMAX
#define REF_QP_NMAX 64
#endif
#ifndef REF_QP_MMAX
#define REF_QP_MMAX 128
#endif

#define REF_QP_OK 0             /* converged: KKT conditions hold to the tolerances */
#define REF_QP_MAX_ITER 1       /* iteration limit reached; x feasible, not optimal */
#define REF_QP_INFEASIBLE_START (-1) /* the start violates a bound or a row */
#define REF_QP_SINGULAR (-2)    /* a KKT system was singular (H not positive definite?) */
#define REF_QP_BAD_SIZE (-3)    /* n or m out of range */
#define REF_QP_NONFINITE (-4)   /* a non-finite number appeared */

typedef struct {
    int max_iter;       /* iteration limit (each: one KKT factorisation) */
    double tol_feas;    /* feasibility of the start, relative to 1 + |b_i| */
    double tol_dual;    /* multipliers >= -tol_dual * (1 + max|g|) count as >= 0 */
} ref_qp_options;

typedef struct {
    /* result */
    int iter;                        /* iterations of the last solve */
    int n_active;                    /* working-set size at the solution */
    int bound[REF_QP_NMAX];        /* -1 at lower, +1 at upper, 0 free */
    int row[REF_QP_MMAX];          /* 1 if the row is in the working set */
    double lam_row[REF_QP_MMAX];   /* row multipliers at the solution (>= 0) */
    /* scratch */
    double kkt[(REF_QP_NMAX + REF_QP_MMAX) * (REF_QP_NMAX + REF_QP_MMAX)];
    double sol[REF_QP_NMAX + REF_QP_MMAX];
    int piv[REF_QP_NMAX + REF_QP_MMAX];
    int free_var[REF_QP_NMAX];
    int act_row[REF_QP_MMAX];
    double q[REF_QP_NMAX];
    double p[REF_QP_NMAX];
    double ax[REF_QP_MMAX];
} ref_qp_work;

/* Default options: 200 iterations, tol_feas 1e-9, tol_dual 1e-12. */
ref_qp_options ref_qp_default_options(void);

/* Solve from the feasible start x (in: start, out: solution).
 * Returns one of the REF_QP_* codes above; w holds the working set and
 * the iteration count. */
int ref_qp_solve(ref_qp_work *w, const ref_qp_options *opt, int n, int m,
                   const double *H, const double *g, const double *A, const double *b,
                   const double *lb, const double *ub, double *x);

#endif
/* ehopt_qp: dense primal active-set QP solver (see ehopt_qp.h for the method). */

#include <math.h>

ref_qp_options ref_qp_default_options(void)
{
    ref_qp_options o;
    o.max_iter = 200;
    o.tol_feas = 1e-9;
    o.tol_dual = 1e-12;
    return o;
}

/* LU factorisation with partial pivoting of the s x s column-major matrix a,
 * in place (LAPACK getrf layout: whole rows swapped). 0 ok, -1 singular. */
static int lu_factor(double *a, int s, int *piv, double anorm)
{
    const double tiny = 1e-15 * anorm;
    for (int k = 0; k < s; ++k) {
        int r = k;
        double big = fabs(a[k + k * s]);
        for (int i = k + 1; i < s; ++i) {
            const double v = fabs(a[i + k * s]);
            if (v > big) {
                big = v;
                r = i;
            }
        }
        piv[k] = r;
        if (!(big > tiny)) /* also catches NaN */
            return -1;
        if (r != k) {
            for (int j = 0; j < s; ++j) {
                const double t = a[k + j * s];
                a[k + j * s] = a[r + j * s];
                a[r + j * s] = t;
            }
        }
        const double inv = 1.0 / a[k + k * s];
        for (int i = k + 1; i < s; ++i)
            a[i + k * s] *= inv;
        for (int j = k + 1; j < s; ++j) {
            const double f = a[k + j * s];
            if (f != 0.0) {
                for (int i = k + 1; i < s; ++i)
                    a[i + j * s] -= a[i + k * s] * f;
            }
        }
    }
    return 0;
}

static void lu_solve(const double *a, int s, const int *piv, double *x)
{
    for (int k = 0; k < s; ++k) {
        const int r = piv[k];
        if (r != k) {
            const double t = x[k];
            x[k] = x[r];
            x[r] = t;
        }
    }
    for (int j = 0; j < s; ++j) {
        const double xj = x[j];
        if (xj != 0.0) {
            for (int i = j + 1; i < s; ++i)
                x[i] -= a[i + j * s] * xj;
        }
    }
    for (int j = s - 1; j >= 0; --j) {
        x[j] /= a[j + j * s];
        const double xj = x[j];
        for (int i = 0; i < j; ++i)
            x[i] -= a[i + j * s] * xj;
    }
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

int ref_qp_solve(ref_qp_work *w, const ref_qp_options *opt, int n, int m,
                   const double *H, const double *g, const double *A, const double *b,
                   const double *lb, const double *ub, double *x)
{
    w->iter = 0;
    w->n_active = 0;
    if (n < 1 || n > REF_QP_NMAX || m < 0 || m > REF_QP_MMAX)
        return REF_QP_BAD_SIZE;
    double gmax = 0.0, anorm = 0.0;
    for (int j = 0; j < n; ++j) {
        if (!isfinite(g[j]) || !isfinite(x[j]))
            return REF_QP_NONFINITE;
        gmax = fmax(gmax, fabs(g[j]));
        for (int i = 0; i < n; ++i)
            anorm = fmax(anorm, fabs(H[i + j * n]));
        for (int i = 0; i < m; ++i)
            anorm = fmax(anorm, fabs(A[i + j * m]));
    }
    if (!isfinite(anorm))
        return REF_QP_NONFINITE;
    const double tol_dual = opt->tol_dual * (1.0 + gmax);
    /* the start: onto the bounds it is within tol_feas of; bounds it sits on start the set */
    for (int j = 0; j < n; ++j) {
        if (x[j] < lb[j]) {
            if (lb[j] - x[j] > opt->tol_feas * (1.0 + fabs(lb[j])))
                return REF_QP_INFEASIBLE_START;
            x[j] = lb[j];
        }
        if (x[j] > ub[j]) {
            if (x[j] - ub[j] > opt->tol_feas * (1.0 + fabs(ub[j])))
                return REF_QP_INFEASIBLE_START;
            x[j] = ub[j];
        }
        w->bound[j] = (x[j] == lb[j]) ? (lb[j] == ub[j] ? 2 : -1) : (x[j] == ub[j] ? 1 : 0);
    }
    row_values(n, m, A, x, w->ax);
    for (int i = 0; i < m; ++i) {
        if (!isfinite(b[i]) && b[i] < 0)
            return REF_QP_INFEASIBLE_START;
        if (w->ax[i] - b[i] > opt->tol_feas * (1.0 + fabs(b[i])))
            return REF_QP_INFEASIBLE_START;
        w->row[i] = 0;
        w->lam_row[i] = 0.0;
    }
    int at_minimiser = 0; /* the last step was a full one: x minimises on the working set */
    for (int iter = 0; iter < opt->max_iter; ++iter) {
        w->iter = iter + 1;
        int nf = 0, mr = 0;
        for (int j = 0; j < n; ++j) {
            double qj = g[j];
            for (int i = 0; i < n; ++i)
                qj += H[j + i * n] * x[i];
            w->q[j] = qj;
            if (w->bound[j] == 0)
                w->free_var[nf++] = j;
        }
        for (int i = 0; i < m; ++i) {
            if (w->row[i])
                w->act_row[mr++] = i;
        }
        if (mr > nf)
            return REF_QP_SINGULAR;
        const int s = nf + mr;
        double *K = w->kkt;
        for (int c = 0; c < nf; ++c) {
            const int jc = w->free_var[c];
            for (int r = 0; r < nf; ++r)
                K[r + c * s] = H[w->free_var[r] + jc * n];
            for (int r = 0; r < mr; ++r)
                K[nf + r + c * s] = A[w->act_row[r] + (long)jc * m];
            w->sol[c] = -w->q[jc];
        }
        for (int c = 0; c < mr; ++c) {
            const int ic = w->act_row[c];
            for (int r = 0; r < nf; ++r)
                K[r + (nf + c) * s] = A[ic + (long)w->free_var[r] * m];
            for (int r = 0; r < mr; ++r)
                K[nf + r + (nf + c) * s] = 0.0;
            w->sol[nf + c] = 0.0;
        }
        if (s > 0) {
            if (lu_factor(K, s, w->piv, anorm) != 0)
                return REF_QP_SINGULAR;
            lu_solve(K, s, w->piv, w->sol);
        }
        for (int j = 0; j < n; ++j)
            w->p[j] = 0.0;
        double pmax = 0.0;
        for (int r = 0; r < nf; ++r) {
            const double pr = w->sol[r];
            if (!isfinite(pr))
                return REF_QP_NONFINITE;
            w->p[w->free_var[r]] = pr;
            pmax = fmax(pmax, fabs(pr));
        }
        if (at_minimiser || pmax == 0.0) {
            /* multipliers: rows from the KKT solve, bounds from the gradient residual */
            double worst = -tol_dual;
            int drop_row = -1, drop_var = -1;
            for (int r = 0; r < mr; ++r) {
                const double lam = w->sol[nf + r];
                if (lam < worst) {
                    worst = lam;
                    drop_row = w->act_row[r];
                    drop_var = -1;
                }
            }
            for (int j = 0; j < n; ++j) {
                const int bj = w->bound[j];
                if (bj != -1 && bj != 1)
                    continue;
                double res = w->q[j];
                for (int r = 0; r < mr; ++r)
                    res += A[w->act_row[r] + (long)j * m] * w->sol[nf + r];
                const double nu = bj == -1 ? res : -res;
                if (nu < worst) {
                    worst = nu;
                    drop_var = j;
                    drop_row = -1;
                }
            }
            if (drop_row < 0 && drop_var < 0) {
                for (int r = 0; r < mr; ++r)
                    w->lam_row[w->act_row[r]] = w->sol[nf + r];
                int na = mr;
                for (int j = 0; j < n; ++j)
                    na += w->bound[j] != 0;
                w->n_active = na;
                return REF_QP_OK;
            }
            if (drop_row >= 0)
                w->row[drop_row] = 0;
            else
                w->bound[drop_var] = 0;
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
            for (int r = 0; r < nf; ++r) {
                const double a = A[i + (long)w->free_var[r] * m];
                ap += a * w->sol[r];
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
        for (int r = 0; r < nf; ++r) {
            const int j = w->free_var[r];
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
        for (int r = 0; r < nf; ++r) {
            const int j = w->free_var[r];
            x[j] += alpha * w->p[j];
        }
        if (block_var >= 0) {
            x[block_var] = block_side < 0 ? lb[block_var] : ub[block_var];
            w->bound[block_var] = block_side;
        } else if (block_row >= 0) {
            w->row[block_row] = 1;
        }
        row_values(n, m, A, x, w->ax);
        at_minimiser = block_var < 0 && block_row < 0;
    }
    return REF_QP_MAX_ITER;
}
