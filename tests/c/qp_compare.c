/* Test shim: the range-space ehopt_qp solver and the previous LU solver (ref_qp.c) on the
 * same data, each with its own static workspace. Built by tests/test_qp.py. */
#include "ehopt_qp.h"
#include "ref_qp.c"

static ehopt_qp_work new_work;
static ref_qp_work old_work;

int qp_new(int n, int m, const double *H, const double *g, const double *A, const double *b,
           const double *lb, const double *ub, double *x, int max_iter, int *iter)
{
    ehopt_qp_options o = ehopt_qp_default_options();
    o.max_iter = max_iter;
    const int rc = ehopt_qp_solve(&new_work, &o, n, m, H, g, A, b, lb, ub, x);
    *iter = new_work.iter;
    return rc;
}

int qp_old(int n, int m, const double *H, const double *g, const double *A, const double *b,
           const double *lb, const double *ub, double *x, int max_iter, int *iter)
{
    ref_qp_options o = ref_qp_default_options();
    o.max_iter = max_iter;
    const int rc = ref_qp_solve(&old_work, &o, n, m, H, g, A, b, lb, ub, x);
    *iter = old_work.iter;
    return rc;
}

int qp_new_guess(int n, int m, const double *H, const double *g, const double *A,
                 const double *b, const double *lb, const double *ub, const int *guess_bound,
                 const int *guess_row, double *x, int max_iter, int *iter, int *warm,
                 int *bound_out, int *row_out)
{
    ehopt_qp_options o = ehopt_qp_default_options();
    o.max_iter = max_iter;
    const int rc =
        ehopt_qp_solve_guess(&new_work, &o, n, m, H, g, A, b, lb, ub, guess_bound, guess_row, x);
    *iter = new_work.iter;
    *warm = new_work.warm;
    for (int j = 0; j < n; ++j)
        bound_out[j] = new_work.bound[j];
    for (int i = 0; i < m; ++i)
        row_out[i] = new_work.row[i];
    return rc;
}
