/* ehopt_qp: dense primal active-set QP solver (see ehopt_qp.h for the method). */
#include "ehopt_qp.h"

#include <math.h>

ehopt_qp_options ehopt_qp_default_options(void)
{
    ehopt_qp_options o;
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

int ehopt_qp_solve(ehopt_qp_work *w, const ehopt_qp_options *opt, int n, int m,
                   const double *H, const double *g, const double *A, const double *b,
                   const double *lb, const double *ub, double *x)
{
    w->iter = 0;
    w->n_active = 0;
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
            return EHOPT_QP_SINGULAR;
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
                return EHOPT_QP_SINGULAR;
            lu_solve(K, s, w->piv, w->sol);
        }
        for (int j = 0; j < n; ++j)
            w->p[j] = 0.0;
        double pmax = 0.0;
        for (int r = 0; r < nf; ++r) {
            const double pr = w->sol[r];
            if (!isfinite(pr))
                return EHOPT_QP_NONFINITE;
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
                return EHOPT_QP_OK;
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
    return EHOPT_QP_MAX_ITER;
}
