/* Human drivers: Wiedemann 99 as VISSIM defines it, with a perception/reaction delay, plus a
 * collision-freedom guard. One call per simulation step for every human at once.
 *
 * Written for this project from the published formulation (docs/calibration.md cites it):
 * thresholds SDXc/SDXo/SDXv (AX, ABX, SDX), SDV, CLDV, OPDV; four regimes; random terms in the
 * CC1 threshold (v_slower) and in the free acceleration; CC7 oscillation while following.
 *
 * Vehicles are addressed by a global index k (0..n_all-1) into per-driver state arrays; the
 * rows of one step are the humans present in that step.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

typedef struct {
    double cc0, cc2, cc3, cc4, cc5, cc6, cc7, cc8, cc9;
    double dt_s;
    double decel_mps2;      /* the driver's own braking limit (W99's regimes are cut here) */
    double emergency_mps2;  /* guard: leader and follower brake at most this hard */
    double guard_margin_m;  /* bumper-to-bumper gap kept if both brake at emergency_mps2 */
    double accel_b1, accel_m1, accel_b2, accel_m2; /* capability min(b1 + m1 v, b2 + m2 v) */
    double free_gap_m;      /* a leader further than this is no leader (free driving) */
    double stand_speed_mps; /* start_hold 1: slower than this a driver stands, and creeps at
                               most this fast until it starts; 0: below this the start-up
                               delay replaces the perception delay (the first version) */
    double start_speed_mps; /* start_hold 1: a leader faster than this has departed */
    double own_speed_share; /* the driver's own speed is seen this share of its perception
                               delay late (1: as late as the gap and the leader; 0: at once) */
    int32_t hist;           /* ring buffer length per driver (> largest delay in steps) */
    int32_t anticipate;     /* 1: extrapolate the delayed observation over the delay (HDM) */
    int32_t follow_hold;    /* 1: regime f holds the previous acceleration; 0: +-CC7 only */
    int32_t start_hold;     /* 1: a standing driver starts its start-up delay after its leader
                               departs; 0: the start-up delay is a longer perception delay */
} HumanParams;

enum { OBS = 5 }; /* gap, own speed, leader speed, leader acceleration, own acceleration */

enum { R_FREE = 0, R_CLOSE_A = 1, R_APPROACH_B = 2, R_FOLLOW_F = 3, R_FREE_W = 4 };

static double w99(const HumanParams *p, double cc1, double vdes, double dx, double v,
                  double vl, double al, double a_old, double u_slower, double u_free,
                  int *regime) {
    const double dv = vl - v; /* < 0: closing in */
    double sdxc = p->cc0;
    if (vl > 0.0) {
        /* v_slower: the driver's own speed unless closing in on a leader that is not braking
           hard; then a random speed between the two (the CC1 threshold's random term). */
        const double v_slower = (dv >= 0.0 || al < -1.0) ? v : vl + dv * (u_slower - 0.5);
        sdxc += cc1 * fmax(0.0, v_slower);
    }
    const double sdxo = sdxc + p->cc2;
    const double sdxv = sdxo + p->cc3 * (dv - p->cc4);
    const double sdv = p->cc6 * dx * dx / 10000.0;
    const double sdvc = vl > 0.0 ? p->cc4 - sdv : 0.0;
    const double sdvo = v > p->cc5 ? sdv + p->cc5 : sdv;
    double a;
    if (dv < sdvo && dx <= sdxc) { /* A: too close, decelerate to increase distance */
        *regime = R_CLOSE_A;
        a = 0.0;
        if (v > 0.0) {
            if (dv < 0.0) {
                a = dx > p->cc0 ? fmin(al + dv * dv / (p->cc0 - dx), 0.0)
                                : fmin(al + 0.5 * (dv - sdvo), 0.0);
            }
            a = a > -p->cc7 ? -p->cc7 : fmax(a, -10.0 + 0.5 * sqrt(v));
        }
    } else if (dv < sdvc && dx < sdxv) { /* B: closing in on a slower leader */
        *regime = R_APPROACH_B;
        a = fmax(0.5 * dv * dv / (sdxc - dx - 0.1), -10.0);
    } else if (dv < sdvo && dx < sdxo) { /* f: following, hold the acceleration, +-CC7 */
        *regime = R_FOLLOW_F;
        if (p->follow_hold)  /* w99-demo / SUMO: the previous acceleration, at least CC7 */
            a = a_old <= 0.0 ? fmin(a_old, -p->cc7) : fmax(a_old, p->cc7);
        else                 /* only the oscillation acceleration, towards the leader's speed */
            a = dv >= 0.0 ? p->cc7 : -p->cc7;
    } else { /* w: free, accelerate towards the desired speed */
        *regime = R_FREE_W;
        a = 0.0;
        if (dx > sdxc) {
            const double v80 = 80.0 / 3.6;
            /* CC8 at standstill to CC9 at 80 km/h, plus a random term in [0, 1) m/s^2 */
            const double a_max = p->cc8 + (p->cc9 - p->cc8) * fmin(v, v80) / v80 + u_free;
            a = dx < sdxo ? fmin(dv * dv / (sdxo - dx), a_max) : a_max;
        }
    }
    (void)vdes;
    return a;
}

/* Largest next speed such that, if the leader brakes at B from now and the follower at B from
   the next step, the gap at standstill stays >= margin (ballistic position update). */
static double safe_speed(double Bl, double Bf, double dt, double margin, double gap, double v,
                         double vl) {
    /* v'^2 / (2 Bf) + v' dt / 2 <= D: the follower stops behind a leader stopping at Bl */
    const double D = gap - margin - 0.5 * v * dt + 0.5 * vl * vl / Bl;
    if (D <= 0.0) return 0.0;
    return 0.5 * (-Bf * dt + sqrt(Bf * Bf * dt * dt + 8.0 * Bf * D));
}

/* One step for m humans. gap_m NaN = no leader. Returns the number of steps bound 2 (the
   emergency guard) acted. out_regime: W99 regime (R_*); out_guard: 0 none, 1 the alert bound,
   2 the emergency guard lowered the acceleration. */
int human_step(const HumanParams *p, int32_t m, const int64_t *k, const double *v_now,
               const double *gap_now, const double *vl_now, const double *al_now,
               const double *u_slower, const double *u_free,
               const double *cc1, const double *vdes, const int32_t *delay_steps,
               const int32_t *start_delay_steps,
               double *ring, int32_t *count, double *a_old, int32_t *stand,
               double *out_acc, int8_t *out_regime, int8_t *out_guard) {
    int guarded = 0;
    const int H = p->hist;
    for (int32_t i = 0; i < m; ++i) {
        const int64_t kk = k[i];
        double *r = ring + (size_t)kk * (size_t)H * OBS;
        /* push the current observation */
        const int32_t c = count[kk];
        double *slot = r + (size_t)(c % H) * OBS;
        slot[0] = gap_now[i];
        slot[1] = v_now[i];
        slot[2] = vl_now[i];
        slot[3] = al_now[i];
        slot[4] = a_old[kk];
        count[kk] = c + 1;
        /* the observation delay_steps ago (the oldest one while the history is shorter) */
        /* start_rule "speed" (the first version): a standing driver sees with its start-up
           delay; "leader" keeps the perception delay and holds the start (below) */
        int32_t back = (!p->start_hold && v_now[i] < p->stand_speed_mps) ? start_delay_steps[kk]
                                                                          : delay_steps[kk];
        if (back > c) back = c;
        if (back > H - 1) back = H - 1;
        const double *o = r + (size_t)((c - back) % H) * OBS;
        const double v = v_now[i];
        /* The own speed (vestibular and optical flow) is a different stimulus from the gap
           and the leader: its delay may be a share of the perception delay. Share 1 reads the
           same slot as the rest, bit for bit. */
        const double *ov = o;
        int32_t back_v = back;
        if (p->own_speed_share < 1.0) {
            back_v = (int32_t)floor(p->own_speed_share * back + 0.5);
            ov = r + (size_t)((c - back_v) % H) * OBS;
        }
        double gap_d = o[0], v_d = ov[1], vl_d = o[2], al_d = o[3];
        if (p->anticipate && back > 0) {
            /* Temporal anticipation of the human driver model (Treiber, Kesting, Helbing 2006):
               own speed extrapolated with the own acceleration, speed difference held. */
            const double tau = back * p->dt_s, dvd = vl_d - v_d;
            v_d = fmax(0.0, v_d + back_v * p->dt_s * ov[4]);
            vl_d = fmax(0.0, v_d + dvd);
            gap_d = gap_d + tau * dvd;
        }
        int regime = R_FREE;
        double a;
        const int has_leader = !isnan(gap_d) && gap_d < p->free_gap_m;
        if (has_leader) {
            /* W99's dx is front-to-rear distance incl. the standstill distance semantics of
               CC0: the bumper-to-bumper gap. */
            a = w99(p, cc1[kk], vdes[kk], gap_d, v_d, vl_d, al_d, a_old[kk], u_slower[i],
                    u_free[i], &regime);
        } else {
            const double v80 = 80.0 / 3.6;
            a = p->cc8 + (p->cc9 - p->cc8) * fmin(v_d, v80) / v80 + u_free[i];
            regime = R_FREE;
        }
        /* relax to the desired speed (at most its distance per second), capability, own
           braking limit, no reversing */
        a = fmin(a, vdes[kk] - v);
        const double cap = fmin(p->accel_b1 + p->accel_m1 * v, p->accel_b2 + p->accel_m2 * v);
        a = fmin(a, cap);
        a = fmax(a, -p->decel_mps2);
        if (p->start_hold) {
            /* Start-up ("slow-to-start"): a driver that has come to a stand stays there until
               its leader has been moving (faster than start_speed_mps, seen now) for the
               driver's start-up delay; a leader that stops again restarts the count. So the
               time between a leader's departure and its follower's is the start-up delay,
               which sets the speed of a jam's downstream front (docs/calibration.md).
               stand: -1 moving; >= 0 standing, steps since the leader departed; -2 started,
               not yet faster than stand_speed_mps (cannot come to a stand again before). */
            const double v_stand = p->stand_speed_mps;
            if (stand[kk] == -1 && v < v_stand) stand[kk] = 0;
            else if (stand[kk] == -2 && v >= v_stand) stand[kk] = -1;
            if (stand[kk] >= 0) {
                const int leader_gone = isnan(gap_now[i]) || gap_now[i] >= p->free_gap_m ||
                                        vl_now[i] >= p->start_speed_mps;
                stand[kk] = leader_gone ? stand[kk] + 1 : 0;
                /* until then W99 may only creep it forward, at most at v_stand */
                if (stand[kk] > start_delay_steps[kk]) stand[kk] = -2;
                else a = fmin(a, (v_stand - v) / p->dt_s);
            }
        }
        /* Two bounds on the current (not the perceived) situation, Gipps-type: the largest
           next speed from which the follower can stop behind a leader that brakes from now.
           1 (alert): the leader brakes at emergency_mps2, the follower at decel_mps2 -- a
             driver keeps a gap from which his own hard braking suffices, never brakes more;
           2 (guard): both brake at emergency_mps2 -- acts only where bound 1 cannot be kept
           within decel_mps2 (after a cut-in, behind a leader braking beyond decel_mps2); it
           keeps every follower collision-free as long as no leader brakes harder than
           emergency_mps2 (docs/calibration.md gives the induction). */
        int g = 0;
        if (!isnan(gap_now[i])) {
            const double dt = p->dt_s;
            const double a1 = (safe_speed(p->emergency_mps2, p->decel_mps2, dt, p->guard_margin_m,
                                          gap_now[i], v, vl_now[i]) - v) / dt;
            if (a > a1) {
                a = fmax(a1, -p->decel_mps2);
                g = 1;
            }
            const double a2 = (safe_speed(p->emergency_mps2, p->emergency_mps2, dt,
                                          p->guard_margin_m, gap_now[i], v, vl_now[i]) - v) / dt;
            if (a > a2) {
                a = fmax(a2, -p->emergency_mps2);
                g = 2;
                ++guarded;
            }
        }
        if (v + a * p->dt_s < 0.0) a = -v / p->dt_s;
        a_old[kk] = a;
        out_acc[i] = a;
        out_regime[i] = (int8_t)regime;
        out_guard[i] = (int8_t)g;
    }
    return guarded;
}
