/* CV model state and the outputs it adds to the common set. */
#ifndef CV_MODEL_H
#define CV_MODEL_H

#include "components.h"

#define MODEL_EXTRA_OUTPUTS(X) \
    X(gear, "1", "Engaged gear (1..8)") \
    X(engine_speed_rpm, "rpm", "Engine speed") \
    X(engine_torque_nm, "N.m", "Engine brake torque") \
    X(engine_power_w, "W", "Engine brake power") \
    X(fuel_cut_time_s, "s", "Time in deceleration fuel cut-off") \
    X(idle_time_s, "s", "Time at idle with the launch element open") \
    X(clutch_loss_energy_j, "J", "Launch slip loss (part of driveline losses)")

#define CV_MAX_GEARS 12

typedef struct {
    /* derived at setup */
    Road road;
    Engine engine;
    int n_gears;
    double ratio[CV_MAX_GEARS];   /* gear * final drive */
    double m_eff_kg[CV_MAX_GEARS]; /* with engine-side inertia coupled in that gear */
    double m_eff_open_kg;          /* launch element open */
    double eta_drive;
    double w_idle, w_cut, w_engage, w_shift_min, w_shift_full, w_hyst;
    double p_rated_w;
    double aux_mech_w;
    double fuel_j_per_l;
    /* dynamic */
    double v_mps;
    int gear;
    double time_since_shift_s;
    int cap_gear; /* gear used by the capability function during a step */
} ModelState;

#endif
