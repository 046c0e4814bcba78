/* ehopt_qp: a dense primal active-set solver for small strictly convex QPs.
 *
 *     min  1/2 x'Hx + g'x   s.t.  lb <= x <= ub,  A x <= b
 *
 * H (n x n, symmetric positive definite) and A (m x n) are dense, column-major
 * (as CasADi writes dense matrices). Bounds may be +-HUGE_VAL (none).
 *
 * Method (Nocedal & Wright, Numerical Optimization, Alg. 16.3): from a feasible
 * start, each iteration solves the equality-constrained QP on the working set,
 * steps to the first blocking constraint, and drops the constraint with the
 * most negative multiplier at a working-set minimiser. The start's bounds that
 * x sits on exactly form the initial working set: an RTI step whose previous
 * plan saturated the input starts from those bounds (the warm start).
 *
 * Linear algebra (range space, as in Goldfarb & Idnani, Math. Prog. 27, 1983):
 * H = L L' is factorised once per solve; the working set's normals C (bounds as
 * rows e_j', general rows of A) are kept as the QR factorisation
 * L^-1 C' = Q [R; 0], stored as J = L^-T Q (n x n) and R (k x k, upper). The
 * working-set step is p = -J2 J2' q (J2: the last n - k columns of J, q = Hx + g)
 * and the multipliers solve R mu = -J1' q: O(n^2) per iteration. A constraint
 * entering appends a column to R (Givens rotations on J), one leaving deletes a
 * column (Givens rotations restore R): O(n^2) each, no refactorisation.
 *
 * C99, no allocation: the caller owns the workspace, sized by EHOPT_QP_NMAX and
 * EHOPT_QP_MMAX (from ehopt_qp_config.h).
 */
#ifndef EHOPT_QP_H
#define EHOPT_QP_H

#include "ehopt_qp_config.h" /* EHOPT_QP_NMAX, EHOPT_QP_MMAX of this build */

#ifndef EHOPT_QP_NMAX
#define EHOPT_QP_NMAX 64
#endif
#ifndef EHOPT_QP_MMAX
#define EHOPT_QP_MMAX 128
#endif

#define EHOPT_QP_OK 0             /* converged: KKT conditions hold to the tolerances */
#define EHOPT_QP_MAX_ITER 1       /* iteration limit reached; x feasible, not optimal */
#define EHOPT_QP_INFEASIBLE_START (-1) /* the start violates a bound or a row */
#define EHOPT_QP_SINGULAR (-2)    /* H not positive definite, or a working set dependent */
#define EHOPT_QP_BAD_SIZE (-3)    /* n or m out of range */
#define EHOPT_QP_NONFINITE (-4)   /* a non-finite number appeared */

typedef struct {
    int max_iter;       /* iteration limit (each: one working-set step or drop) */
    double tol_feas;    /* feasibility of the start, relative to 1 + |b_i| */
    double tol_dual;    /* multipliers >= -tol_dual * (1 + max|g|) count as >= 0 */
} ehopt_qp_options;

typedef struct {
    /* result */
    int iter;                        /* iterations of the last solve */
    int n_active;                    /* working-set size at the solution */
    int warm;                        /* 1: the last solve started from its working-set guess */
    int bound[EHOPT_QP_NMAX];        /* -1 at lower, +1 at upper, 0 free */
    int row[EHOPT_QP_MMAX];          /* 1 if the row is in the working set */
    double lam_row[EHOPT_QP_MMAX];   /* row multipliers at the solution (>= 0) */
    /* scratch */
    double J[EHOPT_QP_NMAX * EHOPT_QP_NMAX]; /* L^-T Q, column-major */
    double R[EHOPT_QP_NMAX * EHOPT_QP_NMAX]; /* upper triangular, leading dimension NMAX */
    int ws_var[EHOPT_QP_NMAX];       /* working-set entry: variable of a bound, or -1 */
    int ws_row[EHOPT_QP_NMAX];       /* working-set entry: row of A, or -1 */
    double ws_sign[EHOPT_QP_NMAX];   /* bound normal: -1 (lower) or +1 (upper, fixed) */
    double d[EHOPT_QP_NMAX];
    double mu[EHOPT_QP_NMAX];       /* multipliers in working-set order */
    double nu[EHOPT_QP_NMAX];       /* bound multipliers by variable */
    double q[EHOPT_QP_NMAX];
    double p[EHOPT_QP_NMAX];
    double ax[EHOPT_QP_MMAX];
    double x0[EHOPT_QP_NMAX];       /* the start, kept while a guess is tried */
    double axw[EHOPT_QP_MMAX];      /* row values at a guess's minimiser */
} ehopt_qp_work;

/* Default options: 200 iterations, tol_feas 1e-9, tol_dual 1e-12. */
ehopt_qp_options ehopt_qp_default_options(void);

/* Solve from the feasible start x (in: start, out: solution).
 * Returns one of the EHOPT_QP_* codes above; w holds the working set and
 * the iteration count. */
int ehopt_qp_solve(ehopt_qp_work *w, const ehopt_qp_options *opt, int n, int m,
                   const double *H, const double *g, const double *A, const double *b,
                   const double *lb, const double *ub, double *x);

/* The same, from a guess of the working set (e.g. the previous sample's, shifted):
 * guess_bound[j] = -1 / +1 guesses variable j at its lower / upper bound (0: not),
 * guess_row[i] = 1 guesses row i active (either pointer may be 0: none). The minimiser
 * on the guessed set (from the start x) is the starting point when it satisfies every
 * constraint (w->warm = 1); otherwise the solve starts from x as ehopt_qp_solve does.
 * Either way the answer is the QP's unique solution; only the iterations differ. */
int ehopt_qp_solve_guess(ehopt_qp_work *w, const ehopt_qp_options *opt, int n, int m,
                         const double *H, const double *g, const double *A, const double *b,
                         const double *lb, const double *ub, const int *guess_bound,
                         const int *guess_row, double *x);

#endif
