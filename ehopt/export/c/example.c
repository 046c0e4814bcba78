/* example: the exported NMPC on a 1 rad step, closed loop on its own prediction model.
 *
 * A stand-in for the real servo (the exact plant, with stick/slip friction, lives in
 * ehopt's Python simulator): each sample the controller reads the model's outputs (a
 * measured-output export: load angle and motor speed, ehopt_mpc_step_measured) or its
 * whole state (a full-state export: ehopt_mpc_step), and the model integrates one
 * sample under the command (ehopt_mpc_phi, scaled states).
 * Prints the load angle and the command every 10 samples.
 */
#include <stdio.h>

#include "ehopt_mpc.h"
#include "ehopt_mpc_config.h"
#include "ehopt_mpc_gen.h"

int main(void)
{
    const double scale[4] = EHOPT_MPC_SCALE;
    const int n = ehopt_mpc_horizon();
    double ref[EHOPT_MPC_HORIZON + 1], x[4] = {0.0, 0.0, 0.0, 0.0}, z[4], u = 0.0;
    double in_flight[EHOPT_MPC_DELAY_SAMPLES + 1] = {0.0};
    const casadi_real *arg[EHOPT_MPC_SZ_ARG];
    casadi_real *res[EHOPT_MPC_SZ_RES];
    casadi_int iw[EHOPT_MPC_SZ_IW > 0 ? EHOPT_MPC_SZ_IW : 1];
    casadi_real w[EHOPT_MPC_SZ_W];
    if (ehopt_mpc_init() != 0)
        return 1;
    for (int k = 0; k <= n; ++k)
        ref[k] = 1.0; /* step of the load angle to 1 rad at t = 0 */
    printf("# %s NMPC, N = %d, Ts = %g s, delay %d sample(s)\n"
           "# t [s]  theta_load [rad]  u [V]  status\n",
           EHOPT_MPC_MEASURED ? "measured-output" : "full-state", n, ehopt_mpc_sample_time(),
           ehopt_mpc_delay_samples());
    for (int k = 0; k < 200; ++k) {
#if EHOPT_MPC_MEASURED
        const double y[2] = {x[0] / EHOPT_MPC_GEAR, x[1]}; /* load angle [rad], motor speed */
        const int status = ehopt_mpc_step_measured(y, ref, &u);
#else
        const int status = ehopt_mpc_step(x, ref, &u);
#endif
        if (status < 0)
            return 2;
        /* the plant gets the command computed EHOPT_MPC_DELAY_SAMPLES samples ago */
        in_flight[EHOPT_MPC_DELAY_SAMPLES] = u;
        const double u_applied = in_flight[0];
        for (int j = 0; j < EHOPT_MPC_DELAY_SAMPLES; ++j)
            in_flight[j] = in_flight[j + 1];
        if (k % 10 == 0)
            printf("%.4f  %.6f  %+.6f  %d\n", k * ehopt_mpc_sample_time(), x[0] / EHOPT_MPC_GEAR,
                   u_applied, status);
        for (int i = 0; i < 4; ++i)
            z[i] = x[i] / scale[i];
        arg[0] = z;
        arg[1] = &u_applied;
        arg[2] = 0; /* leakage deviation d: a NULL input is zero (the nominal model) */
        res[0] = z;
        ehopt_mpc_phi(arg, res, iw, w, 0);
        for (int i = 0; i < 4; ++i)
            x[i] = z[i] * scale[i];
    }
    printf("# final theta_load %.6f rad\n", x[0] / EHOPT_MPC_GEAR);
    ehopt_mpc_free();
    return 0;
}
