/*
 * ehopt_servo.h: the servo core shared by the FMI functions (ehopt_fmu.c) and the model
 * (ehopt_servo.c): one instance's memory and the operations on it. See ehopt_servo.c.
 * The same for every servo family: its sizes, names and roles are in ehopt_fmu_config.h.
 */
#ifndef EHOPT_SERVO_H
#define EHOPT_SERVO_H

#include "fmi2Functions.h"
#include "ehopt_fmu_config.h"
#include "ehopt_model.h"

#define N_STATES EHOPT_N_STATES
/* the friction switches; with a position range (the cylinder's stroke) its two ends */
#define N_EVENT_INDICATORS (2 + 2 * EHOPT_HAS_RANGE)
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
    double x[N_STATES];      /* the family's states (SI), as ehopt_state_vr names them */
    int mode;                /* friction mode: -1, 0 (stuck), +1 */
    long events;             /* friction switches so far */
    /* sampled controller */
    long long k;             /* index of the next controller sample */
    double filtered;         /* speed filter state [speed unit] */
    double previous;         /* last position reading (speed from the position difference) */
    int has_previous;        /* 1 once there is a previous reading */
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

void ehopt_log_message(Instance *c, fmi2Status status, const char *category);
fmi2Status ehopt_refuse(Instance *c);
fmi2Status ehopt_fail(Instance *c);
int ehopt_derivatives(Instance *c, const double *x, int mode, double *xdot);
int ehopt_friction_drive(Instance *c, const double *x, double *drive, double *level);
double ehopt_margin(Instance *c, const double *x, int mode);
int ehopt_next_mode(Instance *c, int mode, const double *x);
int ehopt_check_range(Instance *c, int at_end);
int ehopt_range_margins(Instance *c, const double *x, double *above_lo, double *below_hi);
int ehopt_integrate(Instance *c, double t_stop);
void ehopt_update_outputs(Instance *c);
void ehopt_reset_state(Instance *c);
int ehopt_check_combined(Instance *c);
int ehopt_check_real(Instance *c, fmi2ValueReference vr, double v);
int ehopt_settable(const Instance *c, int when);
#if EHOPT_SAMPLED
void ehopt_controller_sample(Instance *c);
double ehopt_sample_time(const Instance *c, long long k);
#endif

#endif /* EHOPT_SERVO_H */
