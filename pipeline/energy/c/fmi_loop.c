/* The per-step loop of pipeline/energy/generic_fmu.py in C: set inputs, doStep, get outputs,
 * through the FMU's own FMI functions (addresses taken from the library fmpy loaded).
 * Python-side, the same loop costs ~2 us of interpreter overhead per step per FMI call; here
 * it is the FMU's own cost only. Compiled on first use; the Python loop is the fallback.
 *
 * inputs:  n_steps x n_in values, row k set before the step from t0 + k h
 * outputs: n_steps x n_out values, row k read after that step
 * Returns -1 when every step succeeded, else the failing step; *what = 0 set, 1 doStep, 2 get,
 * *status = the FMI status returned. A status of Warning (1) counts as success (FMI). */
#include <stdbool.h>
#include <stddef.h>

typedef int (*set2_t)(void *, const unsigned *, size_t, const double *);
typedef int (*step2_t)(void *, double, double, int);
typedef int (*get2_t)(void *, const unsigned *, size_t, double *);

long fmi2_loop(void *set, void *step, void *get, void *comp,
               const unsigned *in_vr, size_t n_in, const double *inputs,
               const unsigned *out_vr, size_t n_out, double *outputs,
               double t0, double h, size_t n_steps, int *what, int *status) {
    set2_t set_real = (set2_t)set;
    step2_t do_step = (step2_t)step;
    get2_t get_real = (get2_t)get;
    for (size_t k = 0; k < n_steps; k++) {
        int s;
        if (n_in && (s = set_real(comp, in_vr, n_in, inputs + k * n_in)) > 1) { *what = 0; *status = s; return (long)k; }
        if ((s = do_step(comp, t0 + (double)k * h, h, 1)) > 1) { *what = 1; *status = s; return (long)k; }
        if (n_out && (s = get_real(comp, out_vr, n_out, outputs + k * n_out)) > 1) { *what = 2; *status = s; return (long)k; }
    }
    return -1;
}

typedef int (*set3_t)(void *, const unsigned *, size_t, const double *, size_t);
typedef int (*step3_t)(void *, double, double, bool, bool *, bool *, bool *, double *);
typedef int (*get3_t)(void *, const unsigned *, size_t, double *, size_t);

long fmi3_loop(void *set, void *step, void *get, void *inst,
               const unsigned *in_vr, size_t n_in, const double *inputs,
               const unsigned *out_vr, size_t n_out, double *outputs,
               double t0, double h, size_t n_steps, int *what, int *status) {
    set3_t set_f64 = (set3_t)set;
    step3_t do_step = (step3_t)step;
    get3_t get_f64 = (get3_t)get;
    bool event, terminate, early;
    double last;
    for (size_t k = 0; k < n_steps; k++) {
        int s;
        if (n_in && (s = set_f64(inst, in_vr, n_in, inputs + k * n_in, n_in)) > 1) { *what = 0; *status = s; return (long)k; }
        if ((s = do_step(inst, t0 + (double)k * h, h, true, &event, &terminate, &early, &last)) > 1) { *what = 1; *status = s; return (long)k; }
        if (terminate) { *what = 1; *status = 4; return (long)k; }
        if (n_out && (s = get_f64(inst, out_vr, n_out, outputs + k * n_out, n_out)) > 1) { *what = 2; *status = s; return (long)k; }
    }
    return -1;
}
