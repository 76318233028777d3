/* EV model state and the outputs it adds to the common set. */
#ifndef EV_MODEL_H
#define EV_MODEL_H

#include "components.h"

#define MODEL_EXTRA_OUTPUTS(X) \
    X(motor_speed_rpm, "rpm", "Machine speed") \
    X(motor_torque_nm, "N.m", "Machine shaft torque (motoring > 0)") \
    X(motor_power_w, "W", "Machine electrical power (motoring > 0)")

typedef struct {
    Road road;
    Machine motor;
    Battery battery;
    double m_eff_kg;
    double w_per_v; /* machine speed per vehicle speed, rad/s per m/s */
    /* dynamic */
    double v_mps, soc;
} ModelState;

#endif
