/* Component equations shared by the three powertrain models: road load and the vehicle step,
 * Willans-line engine, loss-model electric machine, internal-resistance battery.
 * Header-only (static inline) so each model compiles to one self-contained library.
 * Equations and sources: vehicle_models/fmi/readme.md. */
#ifndef COMPONENTS_H
#define COMPONENTS_H

#include <math.h>

#define G_MPS2 9.80665
#define RPM_TO_RADPS 0.10471975511965977
#define FOUR_PI 12.566370614359172
#define MAX_TABLE 32

static inline double clampd(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }
static inline double maxd(double a, double b) { return a > b ? a : b; }
static inline double mind(double a, double b) { return a < b ? a : b; }

/* Piecewise-linear interpolation, clamped at both ends (x ascending). */
static inline double interp1(const double *x, const double *y, int n, double xq) {
    if (xq <= x[0]) return y[0];
    if (xq >= x[n - 1]) return y[n - 1];
    int i = 1;
    while (x[i] < xq) i++;
    double f = (xq - x[i - 1]) / (x[i] - x[i - 1]);
    return y[i - 1] + f * (y[i] - y[i - 1]);
}

/* ---------------------------------------------------------------- road load + vehicle step */

typedef struct {
    double mass_kg, crr, cda_m2, air_density_kgpm3;
    double traction_force_max_n; /* tyre friction limit on the driven axle */
    double brake_force_max_n;    /* service brake limit (positive number) */
} Road;

/* Traction battery from the battery_* fields (the EV's and HEV's parameters.toml). */
#define battery_from_params(p) ((Battery){                                                  \
    .capacity_as = (p)->battery_capacity_ah * 3600.0,                                        \
    .voc_soc0_v = (p)->battery_voc_soc0_v, .voc_soc1_v = (p)->battery_voc_soc1_v,            \
    .resistance_ohm = (p)->battery_resistance_ohm,                                           \
    .power_discharge_max_w = (p)->battery_power_discharge_max_w,                             \
    .power_charge_max_w = (p)->battery_power_charge_max_w})

/* Engine geometry and friction (bar in the parameter files, Pa here), for the models that have
 * an engine; the speed table must already be in e->speed_radps. */
#define engine_friction_from_params(e, p) do {                                              \
    (e)->displacement_m3 = (p)->engine_displacement_l * 1e-3;                                \
    (e)->fmep_a_pa = (p)->fmep_a_bar * 1e5;                                                  \
    (e)->fmep_b_pa_per_krpm = (p)->fmep_b_bar_per_krpm * 1e5;                                \
    (e)->fmep_c_pa_per_krpm2 = (p)->fmep_c_bar_per_krpm2 * 1e5;                              \
    (e)->pmep_max_pa = (p)->pmep_max_bar * 1e5;                                              \
    (e)->speed_min_radps = (e)->speed_radps[0];                                              \
    (e)->speed_max_radps = (e)->speed_radps[(e)->n - 1];                                     \
} while (0)

/* Every model's Params carries the road-load fields under these names (its parameters.toml). */
#define road_from_params(p) ((Road){                                                        \
    .mass_kg = (p)->mass_kg, .crr = (p)->crr, .cda_m2 = (p)->cda_m2,                         \
    .air_density_kgpm3 = (p)->air_density_kgpm3,                                             \
    .traction_force_max_n = (p)->tyre_friction_coeff * (p)->mass_kg * G_MPS2 *               \
                            (p)->driven_axle_load_fraction,                                  \
    .brake_force_max_n = (p)->mass_kg * (p)->brake_decel_max_mps2})

static inline double rolling_force_n(const Road *r, double v_mps) {
    /* Rolling resistance acts only while the wheels turn; at rest the brakes hold the car. */
    return v_mps > 0.0 ? r->mass_kg * G_MPS2 * r->crr : 0.0;
}
static inline double aero_force_n(const Road *r, double v_mps) {
    return 0.5 * r->air_density_kgpm3 * r->cda_m2 * v_mps * v_mps;
}

typedef double (*MaxForceFn)(const void *ctx, double v_mean_mps);

typedef struct {
    double v1_mps, v_mean_mps, force_n, f_roll_n, f_aero_n;
    int saturated;
} VehicleStep;

/* One quasi-static step with the driver's one-step look-ahead (deadbeat) demand: the driver asks
 * for exactly the force that brings the car to the trace speed at the end of the step. Forces are
 * evaluated at the step's mean speed, so F * v_mean * dt = d(kinetic) + road-load work exactly,
 * which makes the energy bookkeeping close to round-off. If the powertrain cannot deliver the
 * demand, the car accelerates with what it can deliver and falls behind the trace. */
static inline VehicleStep vehicle_step(const Road *r, double m_eff_kg, double v0, double v_target,
                                       double dt, MaxForceFn fmax, const void *ctx) {
    VehicleStep st;
    double v1 = v_target;
    double vm = 0.5 * (v0 + v1);
    double f_req = m_eff_kg * (v1 - v0) / dt + rolling_force_n(r, vm) + aero_force_n(r, vm);
    st.saturated = 0;
    double f_cap = mind(fmax(ctx, vm), r->traction_force_max_n);
    if (f_req > f_cap) {
        st.saturated = 1;
        /* Fixed point on the mean speed; converges in a few iterations because dt * dF/dv << m. */
        for (int it = 0; it < 6; it++) {
            double f_max = mind(fmax(ctx, vm), r->traction_force_max_n);
            v1 = v0 + dt * (f_max - rolling_force_n(r, vm) - aero_force_n(r, vm)) / m_eff_kg;
            if (v1 < 0.0) v1 = 0.0;
            vm = 0.5 * (v0 + v1);
        }
    } else if (f_req < -r->brake_force_max_n) {
        st.saturated = 1;
        for (int it = 0; it < 6; it++) {
            v1 = v0 + dt * (-r->brake_force_max_n - rolling_force_n(r, vm) - aero_force_n(r, vm)) / m_eff_kg;
            if (v1 < 0.0) v1 = 0.0;
            vm = 0.5 * (v0 + v1);
        }
    }
    st.v1_mps = v1;
    st.v_mean_mps = vm;
    st.f_roll_n = rolling_force_n(r, vm);
    st.f_aero_n = aero_force_n(r, vm);
    /* Recompute the force from the realised motion so the bookkeeping is exact. */
    st.force_n = m_eff_kg * (v1 - v0) / dt + st.f_roll_n + st.f_aero_n;
    return st;
}

/* ---------------------------------------------------------------- Willans-line engine */

typedef struct {
    int n;
    double speed_radps[MAX_TABLE], torque_max_nm[MAX_TABLE];
    double displacement_m3;
    double fmep_a_pa, fmep_b_pa_per_krpm, fmep_c_pa_per_krpm2; /* friction mean effective pressure */
    double pmep_max_pa;          /* pumping mep at closed throttle, falls linearly to 0 at full load */
    double indicated_efficiency; /* derived so that the map's peak brake efficiency is as specified */
    double speed_min_radps, speed_max_radps;
} Engine;

static inline double engine_torque_max_nm(const Engine *e, double w) {
    if (w < e->speed_min_radps * 0.999 || w > e->speed_max_radps * 1.001) return 0.0;
    return interp1(e->speed_radps, e->torque_max_nm, e->n, w);
}

/* Friction + pumping torque at speed w and brake torque t (Willans offset, speed dependent). */
static inline double engine_loss_torque_nm(const Engine *e, double w, double t) {
    double krpm = w / RPM_TO_RADPS / 1000.0;
    double fmep = e->fmep_a_pa + e->fmep_b_pa_per_krpm * krpm + e->fmep_c_pa_per_krpm2 * krpm * krpm;
    double tmax = interp1(e->speed_radps, e->torque_max_nm, e->n, w);
    double load = clampd(t / tmax, 0.0, 1.0);
    double pmep = e->pmep_max_pa * (1.0 - load);
    return (fmep + pmep) * e->displacement_m3 / FOUR_PI;
}

/* Fuel power (LHV basis) for brake torque t at speed w; zero if the brake torque is at or below
 * the motoring torque (fuel cut-off). */
static inline double engine_fuel_power_w(const Engine *e, double w, double t) {
    double p_ind = (t + engine_loss_torque_nm(e, w, t)) * w;
    return p_ind > 0.0 ? p_ind / e->indicated_efficiency : 0.0;
}

/* Set indicated_efficiency so that max over the full-load curve of brake efficiency equals
 * peak_eff. Brake efficiency on a Willans line is e_ind * T / (T + T_loss), highest at full load. */
static inline double engine_calibrate(Engine *e, double peak_eff) {
    double best = 0.0;
    for (int k = 0; k <= 400; k++) {
        double w = e->speed_min_radps + (e->speed_max_radps - e->speed_min_radps) * k / 400.0;
        double t = engine_torque_max_nm(e, w);
        double ratio = t / (t + engine_loss_torque_nm(e, w, t));
        if (ratio > best) best = ratio;
    }
    e->indicated_efficiency = peak_eff / best;
    return e->indicated_efficiency;
}

/* Highest full-load torque available at any speed >= w (an engine behind a slipping launch
 * clutch or torque converter can rev up to its torque peak). */
static inline double engine_torque_max_above_nm(const Engine *e, double w, double *w_at) {
    double best = engine_torque_max_nm(e, maxd(w, e->speed_min_radps));
    *w_at = maxd(w, e->speed_min_radps);
    for (int i = 0; i < e->n; i++) {
        if (e->speed_radps[i] >= w && e->torque_max_nm[i] > best) {
            best = e->torque_max_nm[i];
            *w_at = e->speed_radps[i];
        }
    }
    return best;
}

/* ---------------------------------------------------------------- electric machine */

typedef struct {
    double torque_max_nm, power_max_w, speed_max_radps;
    /* Normalised loss model: P_loss = scale * P_max * (c0 + c_cu (T/Tmax)^2 + c_fe w/wmax + c_w (w/wmax)^3) */
    double c0, c_cu, c_fe, c_w;
    double scale;
} Machine;

static inline double machine_torque_limit_nm(const Machine *m, double w) {
    double aw = fabs(w);
    if (aw > m->speed_max_radps * 1.001) return 0.0;
    return (aw * m->torque_max_nm > m->power_max_w) ? m->power_max_w / aw : m->torque_max_nm;
}

static inline double machine_loss_w(const Machine *m, double t, double w) {
    double tn = t / m->torque_max_nm, wn = fabs(w) / m->speed_max_radps;
    /* The constant (inverter/excitation) term applies only while torque is produced. */
    double c0 = (t != 0.0) ? m->c0 : 0.0;
    return m->scale * m->power_max_w * (c0 + m->c_cu * tn * tn + m->c_fe * wn + m->c_w * wn * wn * wn);
}

/* Electrical power (motor convention: > 0 drawn from the bus) for shaft torque t at speed w. */
static inline double machine_elec_power_w(const Machine *m, double t, double w) {
    return t * w + machine_loss_w(m, t, w);
}

/* Choose `scale` so that the peak motoring efficiency over the torque-speed envelope is peak_eff.
 * eta = P / (P + scale * L) is maximal where L/P is minimal, so scale follows in closed form. */
static inline double machine_calibrate(Machine *m, double peak_eff) {
    double min_ratio = 1e300;
    m->scale = 1.0;
    for (int i = 1; i <= 120; i++) {
        double w = m->speed_max_radps * i / 120.0;
        double tl = machine_torque_limit_nm(m, w);
        for (int j = 1; j <= 120; j++) {
            double t = tl * j / 120.0;
            double ratio = machine_loss_w(m, t, w) / (t * w);
            if (ratio < min_ratio) min_ratio = ratio;
        }
    }
    m->scale = (1.0 / peak_eff - 1.0) / min_ratio;
    return m->scale;
}

/* Scale a machine's losses from a reference machine (linear scaling of the normalised map):
 * the loss weights are calibrated once on the reference's envelope (torque_ref_nm, power_ref_w,
 * speed_ref_radps) to its measured peak efficiency, and the scaled machine keeps that `scale`,
 * so its losses at the same normalised point (T/T_max, w/w_max) are the same fraction of its
 * rated power. Under pure axial (length) scaling - torque and power times k at the same speeds -
 * every loss grows by exactly k and the efficiency map is unchanged (Stipetic, Zarko & Popescu,
 * IET Electr. Power Appl. 10(3) 2016; Ramakrishnan et al., IEEE Trans. Transp. Electrif. 4(1)
 * 2018). Recalibrating the scaled machine to the reference's peak efficiency instead would let
 * the no-load losses grow with the torque rating (it did: x3.07 for a 300 N m / 66 kW MG2).
 * Returns the derived peak efficiency of the scaled machine. */
static inline double machine_scale_from_reference(Machine *m, double torque_ref_nm, double power_ref_w,
                                                  double speed_ref_radps, double peak_eff_ref) {
    Machine ref = *m;
    ref.torque_max_nm = torque_ref_nm;
    ref.power_max_w = power_ref_w;
    ref.speed_max_radps = speed_ref_radps;
    m->scale = machine_calibrate(&ref, peak_eff_ref);
    double min_ratio = 1e300;
    for (int i = 1; i <= 120; i++) {
        double w = m->speed_max_radps * i / 120.0;
        double tl = machine_torque_limit_nm(m, w);
        for (int j = 1; j <= 120; j++) {
            double t = tl * j / 120.0;
            double ratio = machine_loss_w(m, t, w) / (t * w);
            if (ratio < min_ratio) min_ratio = ratio;
        }
    }
    return 1.0 / (1.0 + min_ratio);
}

/* ---------------------------------------------------------------- battery */

typedef struct {
    double capacity_as;     /* charge capacity, A s */
    double voc_soc0_v, voc_soc1_v; /* open-circuit voltage, linear in SOC over the usable window */
    double resistance_ohm;
    double power_discharge_max_w, power_charge_max_w; /* terminal power limits (positive numbers) */
} Battery;

static inline double battery_voc_v(const Battery *b, double soc) {
    return b->voc_soc0_v + (b->voc_soc1_v - b->voc_soc0_v) * soc;
}

typedef struct { double current_a, voc_v, p_chem_w, p_loss_w; } BatteryFlow;

/* Current for terminal power p_w (> 0 discharge) from P = Voc I - R I^2; beyond the maximum
 * deliverable power the current saturates at Voc / 2R. */
static inline BatteryFlow battery_flow(const Battery *b, double soc, double p_w) {
    BatteryFlow f;
    f.voc_v = battery_voc_v(b, soc);
    double disc = f.voc_v * f.voc_v - 4.0 * b->resistance_ohm * p_w;
    if (disc < 0.0) disc = 0.0;
    f.current_a = (f.voc_v - sqrt(disc)) / (2.0 * b->resistance_ohm);
    f.p_chem_w = f.voc_v * f.current_a;
    f.p_loss_w = b->resistance_ohm * f.current_a * f.current_a;
    return f;
}

#endif
