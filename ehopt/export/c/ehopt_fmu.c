/*
 * ehopt_fmu.c: FMI 2.0 functions of ehopt's servo FMUs (Co-Simulation, and Model Exchange when
 * EHOPT_MODEL_EXCHANGE is 1). Shipped with ehopt; compiled with ehopt_servo.c (the servo core)
 * and two generated files:
 *
 *   ehopt_model.c/.h      CasADi-generated C of the library's own model of the servo family:
 *                         ehopt_rhs(x, u, mode, p) -> xdot (exact nonlinearities: saturation,
 *                         deadband, the flow law; friction by the mode),
 *                         ehopt_law(x, ref, Kp, Kd, p) -> (u_cmd, u_sat) (the paper's law),
 *                         ehopt_friction, ehopt_output, ehopt_rest (and ehopt_range)
 *   ehopt_fmu_config.h    value references, start values and validity rules of the variables,
 *                         the family's roles and its sampled law
 *
 * Co-Simulation: fmi2DoStep integrates with the core's fixed-step RK4 (see ehopt_servo.c).
 * Model Exchange: the importer integrates the states; two event indicators carry the
 * friction switches (slipping: mode*speed and 1; stuck: level - drive and level + drive) and
 * fmi2NewDiscreteStates applies the same rules; a sampled controller is a time event at
 * t0 + k*Ts. With a position range (the cylinder's stroke) two more indicators are the
 * distances to its ends: reaching one is a state event, where fmi2NewDiscreteStates stops
 * with an error naming the time (the model description says completedIntegratorStepNotNeeded,
 * so an importer such as FMPy never calls fmi2CompletedIntegratorStep, which checks too).
 *
 * Both start at rest (ehopt_rest) under the parameters as set when initialisation ends, and
 * fmi2ExitInitializationMode refuses a parameter set the family's table refuses (the
 * deadband below the saturation, the family's cross-field rules), naming the parameter.
 *
 * Memory: one block per instance from the importer's allocateMemory (plus its name); nothing
 * is written outside it, nothing is allocated after fmi2Instantiate. C99, libm and libc only.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "ehopt_servo.h"

/* ------------------------------------------------------------------------- FMI functions */

const char *fmi2GetTypesPlatform(void)
{
    return fmi2TypesPlatform;
}

const char *fmi2GetVersion(void)
{
    return fmi2Version;
}

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    Instance *c = (Instance *) comp;
    (void) nCategories;
    (void) categories;
    c->logging = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    Instance *c;
    size_t len;
    (void) fmuResourceLocation;
    (void) visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        return NULL;
    }
    if (instanceName == NULL) {
        instanceName = "";
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, EHOPT_GUID) != 0) {
        if (functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "GUID %s does not match this FMU's %s",
                              fmuGUID ? fmuGUID : "(null)", EHOPT_GUID);
        }
        return NULL;
    }
    if (fmuType != fmi2CoSimulation && !(EHOPT_MODEL_EXCHANGE && fmuType == fmi2ModelExchange)) {
        if (functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "this FMU does not support the interface type %d",
                              (int) fmuType);
        }
        return NULL;
    }
    c = (Instance *) functions->allocateMemory(1, sizeof(Instance));
    if (c == NULL) {
        return NULL;
    }
    len = strlen(instanceName);
    c->name = (char *) functions->allocateMemory(len + 1, 1);
    if (c->name == NULL) {
        functions->freeMemory(c);
        return NULL;
    }
    memcpy(c->name, instanceName, len + 1);
    c->cb = *functions;
    c->type = fmuType;
    c->logging = loggingOn;
    memcpy(c->r, ehopt_real_start, sizeof c->r);
    memcpy(c->iv, ehopt_int_start, sizeof c->iv);
    c->t0 = 0.0;
    c->phase = PHASE_INSTANTIATED;
    ehopt_reset_state(c);
    return c;
}

void fmi2FreeInstance(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    fmi2CallbackFreeMemory release;
    if (c == NULL) {
        return;
    }
    release = c->cb.freeMemory;
    release(c->name);
    release(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *c = (Instance *) comp;
    (void) toleranceDefined;
    (void) tolerance;
    (void) stopTimeDefined;
    (void) stopTime;
    if (c->phase != PHASE_INSTANTIATED) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2SetupExperiment is only allowed after instantiation");
        return ehopt_refuse(c);
    }
    if (!isfinite(startTime)) {
        snprintf(c->message, MESSAGE_SIZE, "startTime = %g s must be finite", startTime);
        return ehopt_refuse(c);
    }
    c->t0 = startTime;
    ehopt_reset_state(c);
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    if (c->phase != PHASE_INSTANTIATED) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2EnterInitializationMode is only allowed after "
                 "instantiation or reset");
        return ehopt_refuse(c);
    }
    c->phase = PHASE_INIT;
    ehopt_reset_state(c);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    if (c->phase != PHASE_INIT) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2ExitInitializationMode outside initialization");
        return ehopt_refuse(c);
    }
    if (ehopt_check_combined(c) != 0) {
        return ehopt_refuse(c);
    }
    ehopt_reset_state(c);
    c->phase = PHASE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    c->phase = PHASE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp)
{
    Instance *c = (Instance *) comp;
    memcpy(c->r, ehopt_real_start, sizeof c->r);
    memcpy(c->iv, ehopt_int_start, sizeof c->iv);
    c->t0 = 0.0;
    c->phase = PHASE_INSTANTIATED;
    ehopt_reset_state(c);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= EHOPT_N_REAL) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2GetReal: no Real with value reference %u",
                     (unsigned) vr[i]);
            return ehopt_refuse(c);
        }
    }
    if (c->phase != PHASE_ERROR) {
        ehopt_update_outputs(c);   /* direct feedthrough: an input set since the last step counts */
    }
    for (i = 0; i < nvr; ++i) {
        value[i] = c->r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= EHOPT_N_INTEGER) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2GetInteger: no Integer with value reference "
                     "%u", (unsigned) vr[i]);
            return ehopt_refuse(c);
        }
        value[i] = vr[i] == VRI_FRICTION_MODE ? c->mode : c->iv[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    Instance *c = (Instance *) comp;
    (void) vr;
    (void) value;
    if (nvr == 0) {
        return fmi2OK;
    }
    snprintf(c->message, MESSAGE_SIZE, "this FMU has no Boolean variables");
    return ehopt_refuse(c);
}

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    Instance *c = (Instance *) comp;
    (void) vr;
    (void) value;
    if (nvr == 0) {
        return fmi2OK;
    }
    snprintf(c->message, MESSAGE_SIZE, "this FMU has no String variables");
    return ehopt_refuse(c);
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {   /* all or nothing: check every value first */
        if (vr[i] >= EHOPT_N_REAL) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2SetReal: no Real with value reference %u",
                     (unsigned) vr[i]);
            return ehopt_refuse(c);
        }
        if (!ehopt_settable(c, ehopt_real_set[vr[i]])) {
            snprintf(c->message, MESSAGE_SIZE, "%s cannot be set %s", ehopt_real_name[vr[i]],
                     ehopt_real_set[vr[i]] == EHOPT_SET_NEVER ? "(it is computed by the FMU)"
                                                              : "after initialization");
            return ehopt_refuse(c);
        }
        if (ehopt_check_real(c, vr[i], value[i]) != 0) {
            return ehopt_refuse(c);
        }
    }
    for (i = 0; i < nvr; ++i) {
        c->r[vr[i]] = value[i];
    }
    if (c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT) {
        ehopt_reset_state(c);      /* start values such as theta_load_start take effect */
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    Instance *c = (Instance *) comp;
    size_t i;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= EHOPT_N_INTEGER) {
            snprintf(c->message, MESSAGE_SIZE, "fmi2SetInteger: no Integer with value reference "
                     "%u", (unsigned) vr[i]);
            return ehopt_refuse(c);
        }
        if (!ehopt_settable(c, ehopt_int_set[vr[i]])) {
            snprintf(c->message, MESSAGE_SIZE, "%s cannot be set %s", ehopt_int_name[vr[i]],
                     ehopt_int_set[vr[i]] == EHOPT_SET_NEVER ? "(it is computed by the FMU)"
                                                             : "after initialization");
            return ehopt_refuse(c);
        }
        if (value[i] < ehopt_int_lo[vr[i]] || value[i] > ehopt_int_hi[vr[i]]) {
            snprintf(c->message, MESSAGE_SIZE, "%s = %d must lie in %d..%d; value not set",
                     ehopt_int_name[vr[i]], (int) value[i], ehopt_int_lo[vr[i]],
                     ehopt_int_hi[vr[i]]);
            return ehopt_refuse(c);
        }
    }
    for (i = 0; i < nvr; ++i) {
        c->iv[vr[i]] = value[i];
    }
    if (c->phase == PHASE_INSTANTIATED || c->phase == PHASE_INIT) {
        ehopt_reset_state(c);
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    return fmi2GetBoolean(comp, vr, nvr, (fmi2Boolean *) value);
}

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    return fmi2GetString(comp, vr, nvr, (fmi2String *) value);
}

static fmi2Status unsupported(fmi2Component comp, const char *what)
{
    Instance *c = (Instance *) comp;
    snprintf(c->message, MESSAGE_SIZE, "%s is not supported by this FMU", what);
    return ehopt_refuse(c);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void) s;
    return unsupported(c, "fmi2GetFMUstate");
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s)
{
    (void) s;
    return unsupported(c, "fmi2SetFMUstate");
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void) s;
    return unsupported(c, "fmi2FreeFMUstate");
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n)
{
    (void) s;
    (void) n;
    return unsupported(c, "fmi2SerializedFMUstateSize");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n)
{
    (void) s;
    (void) b;
    (void) n;
    return unsupported(c, "fmi2SerializeFMUstate");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
                                   fmi2FMUstate *s)
{
    (void) b;
    (void) n;
    (void) s;
    return unsupported(c, "fmi2DeSerializeFMUstate");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vu[],
                                        size_t nu, const fmi2ValueReference vk[], size_t nk,
                                        const fmi2Real dvk[], fmi2Real dvu[])
{
    (void) vu;
    (void) nu;
    (void) vk;
    (void) nk;
    (void) dvk;
    (void) dvu;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

/* ------------------------------------------------------------------------- Co-Simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[])
{
    (void) vr;
    (void) nvr;
    (void) order;
    (void) value;
    return unsupported(c, "fmi2SetRealInputDerivatives (inputs are held over a step)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[], fmi2Real value[])
{
    (void) vr;
    (void) nvr;
    (void) order;
    (void) value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *c = (Instance *) comp;
    double t_end;
    (void) noSetFMUStatePriorToCurrentPoint;
    if (c->type != fmi2CoSimulation || c->phase != PHASE_STEP) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2DoStep outside the co-simulation step mode");
        return ehopt_refuse(c);
    }
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        snprintf(c->message, MESSAGE_SIZE, "communicationStepSize = %g s must be positive",
                 communicationStepSize);
        return ehopt_refuse(c);
    }
    if (fabs(currentCommunicationPoint - c->t) > 1e-9 * fmax(1.0, fabs(c->t))) {
        snprintf(c->message, MESSAGE_SIZE, "currentCommunicationPoint = %.17g s is not the "
                 "FMU's time %.17g s", currentCommunicationPoint, c->t);
        return ehopt_refuse(c);
    }
    if (ehopt_check_combined(c) != 0) {
        return ehopt_refuse(c);
    }
#if !EHOPT_CLOSED_LOOP
    if (!isfinite(c->r[VR_U])) {
        snprintf(c->message, MESSAGE_SIZE, "input u = %g V is not finite", c->r[VR_U]);
        return ehopt_refuse(c);
    }
#endif
    t_end = currentCommunicationPoint + communicationStepSize;
#if EHOPT_SAMPLED
    {
        double eps = 1e-9 * c->r[VR_SAMPLE_TIME_S];
        for (;;) {
            double t_k = ehopt_sample_time(c, c->k), stop;
            if (t_k <= c->t + eps) {   /* a sample is due now: the inputs of this instant */
                ehopt_controller_sample(c);
                continue;
            }
            stop = t_k < t_end - eps ? t_k : t_end;
            if (ehopt_integrate(c, stop) != 0) {
                return ehopt_fail(c);
            }
            if (stop == t_end) {
                break;
            }
        }
    }
#else
    if (ehopt_integrate(c, t_end) != 0) {
        return ehopt_fail(c);
    }
#endif
    c->t = t_end;
    ehopt_update_outputs(c);
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    return unsupported(c, "fmi2CancelStep (fmi2DoStep never runs asynchronously)");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *c = (Instance *) comp;
    if (s == fmi2LastSuccessfulTime) {
        *value = c->t;
        return fmi2OK;
    }
    return unsupported(comp, "fmi2GetRealStatus of this kind");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void) s;
    (void) value;
    return unsupported(c, "fmi2GetStringStatus");
}

/* ------------------------------------------------------------------------- Model Exchange */

#if EHOPT_MODEL_EXCHANGE
static fmi2Status me_only(Instance *c, const char *what)
{
    if (c->type != fmi2ModelExchange) {
        snprintf(c->message, MESSAGE_SIZE, "%s is a model-exchange function", what);
        return ehopt_refuse(c);
    }
    return fmi2OK;
}

fmi2Status fmi2EnterEventMode(fmi2Component comp)
{
    return me_only((Instance *) comp, "fmi2EnterEventMode");
}

fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *info)
{
    Instance *c = (Instance *) comp;
    if (me_only(c, "fmi2NewDiscreteStates") != fmi2OK) {
        return fmi2Error;
    }
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    if (ehopt_check_combined(c) != 0) {
        return ehopt_refuse(c);
    }
    if (ehopt_check_range(c, 1) != 0) {   /* at an end of the stroke: the state event */
        info->terminateSimulation = fmi2True;
        return ehopt_fail(c);
    }
    /* friction: the importer located a switch (or it is due at this event anyway); its root
       finder may stop where the indicator is exactly 0 (the drive at the level, the speed at
       0), so a margin of 0 switches too, or the indicator would stay at or below 0 and never
       cross again */
    if (ehopt_margin(c, c->x, c->mode) >= 0.0) {
        int before = c->mode;
        c->mode = ehopt_next_mode(c, c->mode, c->x);
        if (before != 0) {
            c->x[EHOPT_SPEED_STATE] = 0.0;
            info->valuesOfContinuousStatesChanged = fmi2True;
        }
        if (c->mode != before) {
            c->events += 1;
        }
    }
#if EHOPT_SAMPLED
    {
        double eps = 1e-9 * c->r[VR_SAMPLE_TIME_S];
        while (ehopt_sample_time(c, c->k) <= c->t + eps) {
            ehopt_controller_sample(c);
        }
        info->nextEventTimeDefined = fmi2True;
        info->nextEventTime = ehopt_sample_time(c, c->k);
    }
#endif
    ehopt_update_outputs(c);
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp)
{
    return me_only((Instance *) comp, "fmi2EnterContinuousTimeMode");
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp,
                                       fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation)
{
    Instance *c = (Instance *) comp;
    (void) noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    if (ehopt_check_range(c, 0) != 0) {   /* the position left its range (the stroke) */
        *terminateSimulation = fmi2True;
        return ehopt_fail(c);
    }
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time)
{
    Instance *c = (Instance *) comp;
    c->t = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx)
{
    Instance *c = (Instance *) comp;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2SetContinuousStates: %u states, expected %d",
                 (unsigned) nx, N_STATES);
        return ehopt_refuse(c);
    }
    memcpy(c->x, x, sizeof c->x);
    if (c->mode == 0) {
        c->x[EHOPT_SPEED_STATE] = 0.0;   /* stuck: the sliding speed stays exactly at rest */
    }
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real dx[], size_t nx)
{
    Instance *c = (Instance *) comp;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetDerivatives: %u states, expected %d",
                 (unsigned) nx, N_STATES);
        return ehopt_refuse(c);
    }
    if (ehopt_derivatives(c, c->x, c->mode, dx) != 0) {
        snprintf(c->message, MESSAGE_SIZE, "model evaluation failed at t = %.9g s", c->t);
        return ehopt_fail(c);
    }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real z[], size_t ni)
{
    Instance *c = (Instance *) comp;
    double drive = 0.0, tc = 0.0;
    if (ni != N_EVENT_INDICATORS) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetEventIndicators: %u indicators, expected %d",
                 (unsigned) ni, N_EVENT_INDICATORS);
        return ehopt_refuse(c);
    }
    ehopt_friction_drive(c, c->x, &drive, &tc);
    if (c->mode == 0) {
        z[0] = tc - drive;   /* < 0: breaks away forward */
        z[1] = tc + drive;   /* < 0: breaks away backward */
    } else {
        z[0] = c->mode * c->x[EHOPT_SPEED_STATE];   /* < 0: the speed reversed */
        z[1] = 1.0;
    }
#if EHOPT_HAS_RANGE
    if (ehopt_range_margins(c, c->x, &z[2], &z[3]) != 0) {   /* <= 0: at or past an end */
        snprintf(c->message, MESSAGE_SIZE, "model evaluation failed at t = %.9g s", c->t);
        return ehopt_fail(c);
    }
#endif
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx)
{
    Instance *c = (Instance *) comp;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetContinuousStates: %u states, expected %d",
                 (unsigned) nx, N_STATES);
        return ehopt_refuse(c);
    }
    memcpy(x, c->x, sizeof c->x);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[],
                                             size_t nx)
{
    Instance *c = (Instance *) comp;
    size_t i;
    if (nx != N_STATES) {
        snprintf(c->message, MESSAGE_SIZE, "fmi2GetNominalsOfContinuousStates: %u states, "
                 "expected %d", (unsigned) nx, N_STATES);
        return ehopt_refuse(c);
    }
    for (i = 0; i < N_STATES; ++i) {
        x_nominal[i] = ehopt_state_nominal[i];
    }
    return fmi2OK;
}
#endif
