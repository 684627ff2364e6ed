/* The fused kernel of the offline simulation in C: tdfh_rt/sim/kernel.py's ideal-bench path, line
 * for line, the same operations in the same order on IEEE doubles, so its figures are equal bit for
 * bit to the Python kernel (and so to the daemon's loop). Built by tdfh_rt/sim/ckernel.py with
 * -O2 -ffp-contract=off (no fused multiply-add, no -ffast-math: nothing reassociated) and
 * -fno-builtin-sin/-cos (the very sin and cos of the C library that Python's math module calls).
 * Offline only: never loaded by a real-time run of the daemon (run --lockstep loads it for
 * tdfh_burst, its compiled tick, at the end of this file). The arithmetic: docs/simulation.md.
 *
 * Layout of the arrays (ckernel.py packs them; keep both in step, TDFH_ABI names the layout):
 *   p   parameters (P_* below), read only
 *   st  state (S_* below), read and written back
 *   eta1, eta2  the FFC's eta chains (m1 + 1 and m2 + 1 values), read and written back
 *   c1, c2      the FFC's c_0..c_{m-1}
 *   seg1, seg2  reference segments, 5 doubles each (t_i, t_f, g0, dg, inv); hold1, hold2 the held
 *               values (n + 1 each)
 *   steps       case 2's steps (start, phi) pairs, nsteps of them
 *   out   sq_th, sq_ps;  iout  saturated, k (last tick index), diverged, trace rows
 *   trace rows of 10 doubles (t, theta, psi, theta_ref, psi_ref, u_theta, u_psi, phi, ise_theta,
 *         ise_psi), every tr_every-th tick, at most tr_cap rows (tr_every 0: no trace)
 * Returns 0, or -1 where Python would raise ZeroDivisionError (det == 0 with phi known).
 */
#define _POSIX_C_SOURCE 199309L   /* clock_gettime under -std=c99 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#define TDFH_ABI 2

enum {
    P_T, P_HH, P_H6, P_ML2, P_D11, P_MGL, P_BT, P_BP, P_JP, P_KTT, P_KPT, P_KPP, P_KTP,
    P_TH_MIN, P_TH_MAX, P_BETA, P_S_MIN, P_S_MAX, P_S_STEP, P_C_LO, P_C_HI, P_LO, P_HI,
    /* FFC */
    P_CT1, P_CT2, P_HT1, P_HT2, P_AL1, P_AL2, P_TA1, P_TA2, P_F_D11, P_F_MGL, P_F_JP, P_F_ML2,
    P_F_KTT, P_F_KPT, P_F_KPP, P_F_KTP, P_I11, P_I12, P_I21, P_I22,
    /* LQR */
    P_LA, P_LB, P_K10, P_K11, P_K12, P_K13, P_K14, P_K15, P_K20, P_K21, P_K22, P_K23, P_K24, P_K25,
    P_G1, P_G2, P_LT,
    P_N
};

enum {
    S_TH, S_PS, S_THD, S_PSD, S_THRUST1, S_THRUST2, S_SPHI, S_UTH, S_UPS, S_U1, S_U2, S_PHI,
    S_THM, S_PSM, S_QD_TH, S_QD_PS, S_PREV_TH, S_PREV_PS, S_Z_TH, S_Z_PS, S_FRESH,
    S_N
};

enum { F_STOPS = 1, F_FFC = 2, F_PHI_KNOWN = 4, F_FF_MEASURED = 8 };

int tdfh_abi(void) { return TDFH_ABI; }
int tdfh_nparams(void) { return P_N; }
int tdfh_nstate(void) { return S_N; }

/* Reference.at on the segment table, as kernel.py inlines it (i: the running segment index). */
static inline void ref_at(double t, const double *seg, const double *hold, long n, long *ip,
                          double *r, double *rd, double *rdd)
{
    long i = *ip;
    while (i < n && t >= seg[5 * i + 1])
        i += 1;
    *ip = i;
    if (i == n || t < seg[5 * i]) {
        *r = hold[i];
        *rd = 0.0;
        *rdd = 0.0;
        return;
    }
    double t_i = seg[5 * i], g0 = seg[5 * i + 2], dg = seg[5 * i + 3], inv = seg[5 * i + 4];
    double x = (t - t_i) * inv;
    double x2 = x * x;
    double x3 = x2 * x;
    double x4 = x2 * x2;
    *r = g0 + dg * (x4 * x * (252.0 + x * (-1050.0 + x * (1800.0 + x * (-1575.0 + x * (
        700.0 - 126.0 * x))))));
    *rd = dg * (x4 * (1260.0 + x * (-6300.0 + x * (12600.0 + x * (-12600.0 + x * (
        6300.0 - 1260.0 * x)))))) * inv;
    *rdd = dg * (x3 * (5040.0 + x * (-31500.0 + x * (75600.0 + x * (-88200.0 + x * (
        50400.0 - 11340.0 * x)))))) * inv * inv;
}

/* The disturbance cases of tdfh_rt/control/disturbance.py. */
static inline double phi_of(int which, double t, const double *steps, long nsteps)
{
    switch (which) {
    case 2: {
        double value = 0.0;
        for (long j = 0; j < nsteps; j++) {
            if (t >= steps[2 * j])
                value = steps[2 * j + 1];
            else
                break;
        }
        return value;
    }
    case 3:
        return 0.6 * sin(t);
    case 4:
        return 0.2 * sin(t);
    case 5: {
        double u = t + 6.0;
        return 0.6 * sin(0.2 * u * sin(0.05 * u));
    }
    default:
        return 0.0;
    }
}

/* The plant's constants (model.Plant.step). */
struct plant {
    double mL2, d11, mgL, Bt, Bp, Jp;
};

/* One RK4 stage of eq. (10): the accelerations at (theta, theta', psi') with the torques held. */
static inline void accel(const struct plant *P, double t1, double t2, double th, double thd,
                         double psd, double *a, double *b)
{
    double c = cos(th);
    double msc = P->mL2 * sin(th) * c;
    *a = (t1 - msc * psd * psd - P->Bt * thd - P->mgL * c) / P->d11;
    *b = (t2 + 2.0 * msc * thd * psd - P->Bp * psd) / (P->Jp + P->mL2 * c * c);
}

/* Servo.step on the case's target: clamp, then the slew limit from the servo's last phi. */
static inline double servo_step(double target, double s_phi, double s_min, double s_max,
                                double s_step)
{
    if (!(target == target))
        target = 0.0;
    if (target < s_min)
        target = s_min;
    else if (target > s_max)
        target = s_max;
    double d = target - s_phi;
    if (d > s_step)
        d = s_step;
    else if (d < -s_step)
        d = -s_step;
    return s_phi + d;
}

/* FFCAxis.step: the output e_v[k] from e[k], the eta chain advanced to k + 1 in place. */
static inline double ffc_axis(double *eta, long m, const double *c, double ct, double ht,
                              double al, double Ta, double e)
{
    double top = eta[m];
    double ev = -ct * e + ht * top;
    for (long j = 0; j < m; j++) {
        ev -= c[j] * eta[j];
        eta[j] += Ta * eta[j + 1];
    }
    eta[m] = top + Ta * (e - al * top);
    return ev;
}

/* The rotor thrusts and the tilt to torques, then model.Plant.step: RK4 over one period with the
 * torques held, then the end stops. */
struct stepper {
    struct plant pc;
    double T, hh, h6, ktt, kpt, kpp, ktp, th_min, th_max;
};

static inline struct stepper stepper_of(const double *p)
{
    struct stepper S = {{p[P_ML2], p[P_D11], p[P_MGL], p[P_BT], p[P_BP], p[P_JP]},
                        p[P_T], p[P_HH], p[P_H6], p[P_KTT], p[P_KPT], p[P_KPP], p[P_KTP],
                        p[P_TH_MIN], p[P_TH_MAX]};
    return S;
}

static inline void plant_step(const struct stepper *S, int stops, double thrust1, double thrust2,
                              double phi, double *thp, double *psp, double *thdp, double *psdp)
{
    const double T = S->T, hh = S->hh, h6 = S->h6;
    double th = *thp, ps = *psp, thd = *thdp, psd = *psdp;
    double sp = sin(phi);
    double cp = cos(phi);
    double t1 = S->ktt * thrust1 + (S->kpp * sp + S->ktp * cp) * thrust2;
    double t2 = S->kpt * thrust1 + (S->kpp * cp + S->ktp * sp) * thrust2;
    double a1, b1, a2, b2, a3, b3, a4, b4;
    accel(&S->pc, t1, t2, th, thd, psd, &a1, &b1);
    double th2 = th + hh * thd;
    double thd2 = thd + hh * a1;
    double psd2 = psd + hh * b1;
    accel(&S->pc, t1, t2, th2, thd2, psd2, &a2, &b2);
    double th3 = th + hh * thd2;
    double thd3 = thd + hh * a2;
    double psd3 = psd + hh * b2;
    accel(&S->pc, t1, t2, th3, thd3, psd3, &a3, &b3);
    double th4 = th + T * thd3;
    double thd4 = thd + T * a3;
    double psd4 = psd + T * b3;
    accel(&S->pc, t1, t2, th4, thd4, psd4, &a4, &b4);
    th = th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4);
    ps = ps + h6 * (psd + 2.0 * psd2 + 2.0 * psd3 + psd4);
    thd = thd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
    psd = psd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4);
    if (stops) {
        if (th <= S->th_min) {
            th = S->th_min;
            if (thd < 0.0)
                thd = 0.0;
        } else if (th >= S->th_max) {
            th = S->th_max;
            if (thd > 0.0)
                thd = 0.0;
        }
    }
    *thp = th;
    *psp = ps;
    *thdp = thd;
    *psdp = psd;
}

/* The FFC's input inversion u = K(phi)^-1 w (phi known) or K(0)^-1 w; returns det K(phi) (1 when
 * phi is not known). */
static inline double invert(const double *p, int phi_known, double phi, double w1, double w2,
                            double *u1, double *u2)
{
    if (phi_known) {
        double sp = sin(phi);
        double cp = cos(phi);
        double q12 = p[P_F_KPP] * sp + p[P_F_KTP] * cp;
        double q22 = p[P_F_KPP] * cp + p[P_F_KTP] * sp;
        double det = p[P_F_KTT] * q22 - q12 * p[P_F_KPT];
        *u1 = (q22 * w1 - q12 * w2) / det;
        *u2 = (p[P_F_KTT] * w2 - p[P_F_KPT] * w1) / det;
        return det;
    }
    *u1 = p[P_I11] * w1 + p[P_I12] * w2;
    *u2 = p[P_I21] * w1 + p[P_I22] * w2;
    return 1.0;
}

static inline double clamp_out(double a, double lo, double hi)
{
    if (a - a != 0.0)   /* inf or NaN: NaN, as Controller._output */
        a = NAN;
    return a < lo ? lo : (a > hi ? hi : a);
}

/* FFC.step on the ideal bench: both axes, D(q) and g(q) on the measured pitch, the inversion;
 * returns det K (0: Python's ZeroDivisionError). */
static inline double ffc_u(const double *p, double *eta1, long m1, const double *c1, double *eta2,
                           long m2, const double *c2, int phi_known, double phi, double theta,
                           double e1, double e2, double r1dd, double r2dd, double *u1, double *u2)
{
    double v1 = r1dd + ffc_axis(eta1, m1, c1, p[P_CT1], p[P_HT1], p[P_AL1], p[P_TA1], e1);
    double v2 = r2dd + ffc_axis(eta2, m2, c2, p[P_CT2], p[P_HT2], p[P_AL2], p[P_TA2], e2);
    double c = cos(theta);
    double w1 = p[P_F_D11] * v1 + p[P_F_MGL] * c;
    double w2 = (p[P_F_JP] + p[P_F_ML2] * c * c) * v2;
    return invert(p, phi_known, phi, w1, w2, u1, u2);
}

/* LQR.step from its states (prev_*: the difference memory, already seeded on a fresh start): the
 * new rate estimates and the command; the integrators' update (z + T e) is the caller's. */
static inline void lqr_u(const double *p, int ff_measured, double theta, double psi, double e1,
                         double e2, double r1d, double r2d, double qd_th, double qd_ps,
                         double prev_th, double prev_ps, double z_th, double z_ps, double *qd1,
                         double *qd2, double *u1, double *u2)
{
    const double *K = p + P_K10;
    *qd1 = p[P_LA] * qd_th + p[P_LB] * (theta - prev_th);
    *qd2 = p[P_LA] * qd_ps + p[P_LB] * (psi - prev_ps);
    double ed1 = *qd1 - r1d;
    double ed2 = *qd2 - r2d;
    double c = ff_measured ? cos(theta) : 1.0;
    *u1 = p[P_G1] * c - (K[0] * e1 + K[1] * e2 + K[2] * ed1 + K[3] * ed2 + K[4] * z_th +
                         K[5] * z_ps);
    *u2 = p[P_G2] * c - (K[6] * e1 + K[7] * e2 + K[8] * ed1 + K[9] * ed2 + K[10] * z_th +
                         K[11] * z_ps);
}

int tdfh_run(const double *p, double *st, double *eta1, double *eta2, long m1, long m2,
             const double *c1, const double *c2,
             const double *seg1, const double *hold1, long n1,
             const double *seg2, const double *hold2, long n2,
             int which, const double *steps, long nsteps,
             long n_ticks, int flags, double *out, long *iout,
             double *trace, long tr_every, long tr_cap)
{
    const struct stepper S = stepper_of(p);
    const double T = p[P_T], beta = p[P_BETA];
    const double s_min = p[P_S_MIN], s_max = p[P_S_MAX], s_step = p[P_S_STEP];
    const double c_lo = p[P_C_LO], c_hi = p[P_C_HI], lo = p[P_LO], hi = p[P_HI];
    const double lT = p[P_LT];
    const int stops = (flags & F_STOPS) != 0;
    const int is_ffc = (flags & F_FFC) != 0;
    const int phi_known = (flags & F_PHI_KNOWN) != 0;
    const int ff_measured = (flags & F_FF_MEASURED) != 0;

    double th = st[S_TH], ps = st[S_PS], thd = st[S_THD], psd = st[S_PSD];
    double thrust1 = st[S_THRUST1], thrust2 = st[S_THRUST2], s_phi = st[S_SPHI];
    double u_th = st[S_UTH], u_ps = st[S_UPS], u1 = st[S_U1], u2 = st[S_U2];
    double phi = st[S_PHI], th_m = st[S_THM], ps_m = st[S_PSM];
    double qd_th = st[S_QD_TH], qd_ps = st[S_QD_PS], prev_th = st[S_PREV_TH];
    double prev_ps = st[S_PREV_PS], z_th = st[S_Z_TH], z_ps = st[S_Z_PS];
    int fresh = st[S_FRESH] != 0.0;

    double sq_th = 0.0, sq_ps = 0.0;
    long saturated = 0, k = 0, tr_rows = 0, tr_n = 0;
    int diverged = 0, status = 0;
    long i1 = 0, i2 = 0;

    for (k = 0; k < n_ticks; k++) {
        double t = (double)k * T;
        double r1, r1d, r1dd, r2, r2d, r2dd;
        th_m = th;
        ps_m = ps;
        ref_at(t, seg1, hold1, n1, &i1, &r1, &r1d, &r1dd);
        ref_at(t, seg2, hold2, n2, &i2, &r2, &r2d, &r2dd);
        /* servo (Servo.step) */
        phi = servo_step(phi_of(which, t, steps, nsteps), s_phi, s_min, s_max, s_step);
        s_phi = phi;
        /* controller */
        double e1 = th_m - r1;
        double e2 = ps_m - r2;
        if (is_ffc) {
            if (ffc_u(p, eta1, m1, c1, eta2, m2, c2, phi_known, phi, th_m, e1, e2, r1dd, r2dd,
                      &u1, &u2) == 0.0) {
                status = -1;
                break;
            }
        } else {
            if (fresh) {
                prev_th = th_m;
                prev_ps = ps_m;
                fresh = 0;
            }
            lqr_u(p, ff_measured, th_m, ps_m, e1, e2, r1d, r2d, qd_th, qd_ps, prev_th, prev_ps,
                  z_th, z_ps, &qd_th, &qd_ps, &u1, &u2);
            prev_th = th_m;
            prev_ps = ps_m;
            z_th = z_th + lT * e1;
            z_ps = z_ps + lT * e2;
        }
        /* output stage (Controller._output, output_average 1) */
        u_th = clamp_out(u1, c_lo, c_hi);
        u_ps = clamp_out(u2, c_lo, c_hi);
        /* bookkeeping (simulate); ideal sensing: the measured error is the true error */
        if (!(lo < u1 && u1 < hi && lo < u2 && u2 < hi))
            saturated += 1;
        sq_th += e1 * e1;
        sq_ps += e2 * e2;
        if (tr_every) {
            if (tr_n == 0 && tr_rows < tr_cap) {
                double *row = trace + 10 * tr_rows;
                row[0] = t;
                row[1] = th;
                row[2] = ps;
                row[3] = r1;
                row[4] = r2;
                row[5] = u_th;
                row[6] = u_ps;
                row[7] = phi;
                row[8] = T * sq_th;
                row[9] = T * sq_ps;
                tr_rows += 1;
            }
            tr_n += 1;
            if (tr_n == tr_every)
                tr_n = 0;
        }
        /* actuation (rotor lag) and plant (model.Plant.step: RK4, then the end stops) */
        thrust1 += beta * (u_th - thrust1);
        thrust2 += beta * (u_ps - thrust2);
        plant_step(&S, stops, thrust1, thrust2, phi, &th, &ps, &thd, &psd);
        if (!(fabs(th) < 1e3 && fabs(ps) < 1e6)) {
            diverged = 1;
            break;
        }
    }
    if (k == n_ticks && n_ticks > 0)
        k = n_ticks - 1;     /* Python's loop variable: the last tick that ran */
    st[S_TH] = th;
    st[S_PS] = ps;
    st[S_THD] = thd;
    st[S_PSD] = psd;
    st[S_THRUST1] = thrust1;
    st[S_THRUST2] = thrust2;
    st[S_SPHI] = s_phi;
    st[S_UTH] = u_th;
    st[S_UPS] = u_ps;
    st[S_U1] = u1;
    st[S_U2] = u2;
    st[S_PHI] = phi;
    st[S_THM] = th_m;
    st[S_PSM] = ps_m;
    st[S_QD_TH] = qd_th;
    st[S_QD_PS] = qd_ps;
    st[S_PREV_TH] = prev_th;
    st[S_PREV_PS] = prev_ps;
    st[S_Z_TH] = z_th;
    st[S_Z_PS] = z_ps;
    st[S_FRESH] = fresh ? 1.0 : 0.0;
    out[0] = sq_th;
    out[1] = sq_ps;
    iout[0] = saturated;
    iout[1] = k;
    iout[2] = diverged;
    iout[3] = tr_rows;
    return status;
}

/* ------------------------------------------------------------------------------------------------
 * One run of tdfh_rt/sim/batch.py's tick (the batched path of tune and study), as the numpy code
 * does it element by element: the realistic set (noise, quantization, input delay, ESC hold, rotor
 * lag), the servo, FFC or LQR, the output stage with its moving average, RK4 and the stops, the
 * reductions every `chunk` ticks (sums in tick order within a chunk, then added to the totals) and
 * the divergence test at the chunk ends, after which the run is parked (at rest, theta0, psi 0) and
 * runs on with its totals frozen (multiplied by 0.0, as the batch's alive weight).
 *   p      parameters (P_* above; P_S_* the servo, P_C_LO/P_C_HI the controller's clamp, P_LO/P_HI
 *          the saturation count's)
 *   q      the batch's own settings (Q_* below)
 *   R      per tick: theta*, psi*, theta*', psi*', theta*'', psi*'' (6 doubles)
 *   shape  per tick: the case's phi(t) (before the run's scale)
 *   uff    per tick: the feed-forward command (2 doubles)
 *   noise  per tick: 2 standard normals times noise_counts (NULL without noise)
 *   ring, a_ring  scratch of (delay + 1) * 2 and navg * 2 doubles; eta (m + 1) * 2 (pitch, yaw)
 *   res    sq_m[2], sq_t[2], effort, chatter, n_sat, tail_err[2], tail_sat, ticks, diverged,
 *          theta, psi, theta', psi' (16 doubles)
 */
enum {
    Q_STOPS, Q_THETA0, Q_PSI0, Q_ZERO_TH, Q_ZERO_PS, Q_QUANTIZE, Q_RES, Q_NOISE, Q_DELAY, Q_ESC_HOLD,
    Q_ESC_PERIOD, Q_SERVO, Q_SCALE, Q_NAVG, Q_TAIL_START, Q_CHUNK, Q_PHI_KNOWN, Q_FF_MEASURED,
    Q_N
};

static inline double np_max(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || a != a) ? a : b; }

int tdfh_batch_nq(void) { return Q_N; }

int tdfh_batch_run(const double *p, const double *q, int is_ffc, long m, const double *c1,
                   const double *c2, const double *R, const double *shape, const double *uff,
                   const double *noise, double *ring, double *a_ring, double *eta, long n_ticks,
                   double *res)
{
    const double T = p[P_T], hh = p[P_HH], h6 = p[P_H6];
    const struct plant pc = {p[P_ML2], p[P_D11], p[P_MGL], p[P_BT], p[P_BP], p[P_JP]};
    const double ktt = p[P_KTT], kpt = p[P_KPT], kpp = p[P_KPP], ktp = p[P_KTP];
    const double th_min = p[P_TH_MIN], th_max = p[P_TH_MAX], beta = p[P_BETA];
    const double sv_lo = p[P_S_MIN], sv_hi = p[P_S_MAX], sv_step = p[P_S_STEP];
    const double lo = p[P_C_LO], hi = p[P_C_HI], lo_sat = p[P_LO], hi_sat = p[P_HI];
    const int stops = q[Q_STOPS] != 0.0, quantize = q[Q_QUANTIZE] != 0.0, servo = q[Q_SERVO] != 0.0;
    const int esc_hold = q[Q_ESC_HOLD] != 0.0, phi_known = q[Q_PHI_KNOWN] != 0.0;
    const int ff_measured = q[Q_FF_MEASURED] != 0.0;
    const double theta0 = q[Q_THETA0], zero0 = q[Q_ZERO_TH], zero1 = q[Q_ZERO_PS], rsl = q[Q_RES];
    const double scale = q[Q_SCALE];
    const long delay = (long)q[Q_DELAY], esc_period = (long)q[Q_ESC_PERIOD], navg = (long)q[Q_NAVG];
    const long tail_start = (long)q[Q_TAIL_START], ch = (long)q[Q_CHUNK];
    const double a_nf = (double)navg;
    const double nct1 = -p[P_CT1], nct2 = -p[P_CT2], ht1 = p[P_HT1], ht2 = p[P_HT2];
    const double al1 = p[P_AL1], al2 = p[P_AL2];
    const double f_d11 = p[P_F_D11], f_mgL = p[P_F_MGL], f_Jp = p[P_F_JP], f_mL2 = p[P_F_ML2];
    const double la = p[P_LA], lb = p[P_LB], g1 = p[P_G1], g2 = p[P_G2];
    const double *K = p + P_K10;
    double *eta1 = eta, *eta2 = eta + (m + 1);

    double th = q[Q_THETA0], ps = q[Q_PSI0], thd = 0.0, psd = 0.0;
    if (stops) {
        if (th <= th_min) th = th_min; else if (th >= th_max) th = th_max;
    }
    double sv_phi = 0.0, thrust1 = 0.0, thrust2 = 0.0, esc1 = 0.0, esc2 = 0.0;
    double z1 = 0.0, z2 = 0.0, qd1 = 0.0, qd2 = 0.0, prev1 = 0.0, prev2 = 0.0;
    double a_sum1 = 0.0, a_sum2 = 0.0;
    long ri = 0, a_i = 0, j = 0;
    double sq_m1 = 0.0, sq_m2 = 0.0, sq_t1 = 0.0, sq_t2 = 0.0, effort = 0.0, chatter = 0.0;
    double n_sat = 0.0, tail_e1 = 0.0, tail_e2 = 0.0, tail_sat = 0.0;
    double ul1 = 0.0, ul2 = 0.0;
    double alive = 1.0;
    long ticks = n_ticks;
    int diverged = 0;
    /* the chunk's partial sums */
    double c_m1 = 0.0, c_m2 = 0.0, c_t1 = 0.0, c_t2 = 0.0, c_e1 = 0.0, c_e2 = 0.0, c_d1 = 0.0;
    double c_d2 = 0.0, c_sat = 0.0, c_tsat = 0.0, c_x1 = 0.0, c_x2 = 0.0;
    int c_tail = 0;

    for (long k = 0; k < n_ticks; k++) {
        /* sense */
        double qm1, qm2;
        if (noise) {
            double n1 = noise[2 * k], n2 = noise[2 * k + 1];
            if (quantize) {
                qm1 = zero0 + rint((th - zero0) / rsl + n1) * rsl;
                qm2 = zero1 + rint((ps - zero1) / rsl + n2) * rsl;
            } else {
                qm1 = th + n1 * rsl;
                qm2 = ps + n2 * rsl;
            }
        } else if (quantize) {
            qm1 = zero0 + rint((th - zero0) / rsl) * rsl;
            qm2 = zero1 + rint((ps - zero1) / rsl) * rsl;
        } else {
            qm1 = th;
            qm2 = ps;
        }
        const double *Rk = R + 6 * k;
        double phi = scale * shape[k];
        if (servo) {
            if (phi != phi) phi = 0.0;
            phi = np_min(np_max(phi, sv_lo), sv_hi);
            double d = phi - sv_phi;
            if (sv_step != INFINITY) d = np_min(np_max(d, -sv_step), sv_step);
            sv_phi += d;
            phi = sv_phi;
        }
        double em1 = qm1 - Rk[0], em2 = qm2 - Rk[1];
        double raw1, raw2;
        if (is_ffc) {
            double top1 = eta1[m], top2 = eta2[m];
            double ev1 = nct1 * em1, ev2 = nct2 * em2;
            ev1 += ht1 * top1;
            ev2 += ht2 * top2;
            for (long jj = 0; jj < m; jj++) {
                ev1 -= c1[jj] * eta1[jj];
                ev2 -= c2[jj] * eta2[jj];
            }
            for (long jj = 0; jj < m; jj++) {
                eta1[jj] += T * eta1[jj + 1];
                eta2[jj] += T * eta2[jj + 1];
            }
            eta1[m] = top1 + T * (em1 - al1 * top1);
            eta2[m] = top2 + T * (em2 - al2 * top2);
            double v1 = Rk[4] + ev1, v2 = Rk[5] + ev2;
            double c = cos(qm1);
            double w1 = f_d11 * v1 + f_mgL * c;
            double w2 = (f_Jp + f_mL2 * c * c) * v2;
            invert(p, phi_known, phi, w1, w2, &raw1, &raw2);
        } else {
            if (k == 0) {
                prev1 = qm1;
                prev2 = qm2;
            }
            qd1 *= la;
            qd2 *= la;
            qd1 += (qm1 - prev1) * lb;
            qd2 += (qm2 - prev2) * lb;
            prev1 = qm1;
            prev2 = qm2;
            double ed1 = qd1 - Rk[2], ed2 = qd2 - Rk[3];
            double acc1 = K[0] * em1, acc2 = K[6] * em1;
            acc1 += K[1] * em2;
            acc2 += K[7] * em2;
            acc1 += K[2] * ed1;
            acc2 += K[8] * ed1;
            acc1 += K[3] * ed2;
            acc2 += K[9] * ed2;
            acc1 += K[4] * z1;
            acc2 += K[10] * z1;
            acc1 += K[5] * z2;
            acc2 += K[11] * z2;
            double c = ff_measured ? cos(qm1) : 1.0;
            raw1 = g1 * c - acc1;
            raw2 = g2 * c - acc2;
            z1 += T * em1;
            z2 += T * em2;
        }
        /* the output stage: infinities become NaN (raw * 0 + raw), clamp, moving average */
        double f1 = raw1 * 0.0, f2 = raw2 * 0.0;
        f1 += raw1;
        f2 += raw2;
        double u1, u2;
        if (navg == 1) {
            u1 = np_min(np_max(f1, lo), hi);
            u2 = np_min(np_max(f2, lo), hi);
        } else {
            double s1 = np_min(np_max(f1, lo), hi), s2 = np_min(np_max(f2, lo), hi);
            a_sum1 += s1 - a_ring[2 * a_i];
            a_sum2 += s2 - a_ring[2 * a_i + 1];
            a_ring[2 * a_i] = s1;
            a_ring[2 * a_i + 1] = s2;
            a_i += 1;
            if (a_i == navg) {
                a_i = 0;
                a_sum1 = 0.0;
                a_sum2 = 0.0;
                for (long jj = 0; jj < navg; jj++) {
                    a_sum1 += a_ring[2 * jj];
                    a_sum2 += a_ring[2 * jj + 1];
                }
            }
            u1 = np_min(np_max(a_sum1 / a_nf, lo), hi);
            u2 = np_min(np_max(a_sum2 / a_nf, lo), hi);
        }
        double et1 = th - Rk[0], et2 = ps - Rk[1];
        /* record into the chunk's sums */
        c_m1 += em1 * em1;
        c_m2 += em2 * em2;
        c_t1 += et1 * et1;
        c_t2 += et2 * et2;
        double dv1 = u1 - uff[2 * k], dv2 = u2 - uff[2 * k + 1];
        c_e1 += dv1 * dv1;
        c_e2 += dv2 * dv2;
        double du1 = (u1 - ul1) / T, du2 = (u2 - ul2) / T;
        if (k == 0) {
            du1 = (u1 - u1) / T;
            du2 = (u2 - u2) / T;
        }
        c_d1 += du1 * du1;
        c_d2 += du2 * du2;
        ul1 = u1;
        ul2 = u2;
        int sat = !((lo_sat < raw1) && (raw1 < hi_sat) && (lo_sat < raw2) && (raw2 < hi_sat));
        c_sat += sat;
        if (k >= tail_start) {
            double a1 = fabs(et1), a2 = fabs(et2);
            c_x1 = c_tail ? np_max(c_x1, a1) : a1;      /* numpy's max: NaN wins */
            c_x2 = c_tail ? np_max(c_x2, a2) : a2;
            c_tail = 1;
            c_tsat += sat;
        }
        /* actuate */
        double cmd1 = u1, cmd2 = u2;
        if (delay) {
            ring[2 * ri] = u1;
            ring[2 * ri + 1] = u2;
            ri += 1;
            if (ri > delay) ri = 0;
            cmd1 = ring[2 * ri];
            cmd2 = ring[2 * ri + 1];
        }
        if (esc_hold) {
            if (k % esc_period == 0) {
                double pw1 = cmd1 > 0.0 ? np_min(cmd1, 6.0) : 0.0;
                double pw2 = cmd2 > 0.0 ? np_min(cmd2, 6.0) : 0.0;
                pw1 = rint(pw1 * 200.0 + 800.0) - 800.0;
                pw2 = rint(pw2 * 200.0 + 800.0) - 800.0;
                esc1 = pw1 / 200.0;
                esc2 = pw2 / 200.0;
            }
        } else {
            esc1 = cmd1;
            esc2 = cmd2;
        }
        thrust1 += (esc1 - thrust1) * beta;
        thrust2 += (esc2 - thrust2) * beta;
        /* plant */
        double sp = sin(phi), cp = cos(phi);
        double t1 = ktt * thrust1 + (kpp * sp + ktp * cp) * thrust2;
        double t2 = kpt * thrust1 + (kpp * cp + ktp * sp) * thrust2;
        double a1, b1, a2, b2, a3, b3, a4, b4;
        accel(&pc, t1, t2, th, thd, psd, &a1, &b1);
        double th2 = th + hh * thd, thd2 = thd + hh * a1, psd2 = psd + hh * b1;
        accel(&pc, t1, t2, th2, thd2, psd2, &a2, &b2);
        double th3 = th + hh * thd2, thd3 = thd + hh * a2, psd3 = psd + hh * b2;
        accel(&pc, t1, t2, th3, thd3, psd3, &a3, &b3);
        double th4 = th + T * thd3, thd4 = thd + T * a3, psd4 = psd + T * b3;
        accel(&pc, t1, t2, th4, thd4, psd4, &a4, &b4);
        th = th + h6 * (thd + thd2 * 2.0 + thd3 * 2.0 + thd4);
        ps = ps + h6 * (psd + psd2 * 2.0 + psd3 * 2.0 + psd4);
        thd = thd + h6 * (a1 + a2 * 2.0 + a3 * 2.0 + a4);
        psd = psd + h6 * (b1 + b2 * 2.0 + b3 * 2.0 + b4);
        if (stops) {
            int low = th <= th_min, high = th >= th_max;
            if (low && thd < 0.0) thd = 0.0;
            if (high && thd > 0.0) thd = 0.0;
            if (low) th = th_min;
            if (high) th = th_max;
        }
        /* reductions */
        j += 1;
        if (j == ch || k == n_ticks - 1) {
            sq_m1 += c_m1 * alive;
            sq_m2 += c_m2 * alive;
            sq_t1 += c_t1 * alive;
            sq_t2 += c_t2 * alive;
            effort += (c_e1 + c_e2) * alive;
            chatter += (c_d1 + c_d2) * alive;
            n_sat += c_sat * alive;
            if (c_tail) {
                if (alive != 0.0) {
                    tail_e1 = np_max(tail_e1, c_x1);
                    tail_e2 = np_max(tail_e2, c_x2);
                }
                tail_sat += c_tsat * alive;
            }
            c_m1 = c_m2 = c_t1 = c_t2 = c_e1 = c_e2 = c_d1 = c_d2 = c_sat = c_tsat = 0.0;
            c_tail = 0;
            if (alive != 0.0 && !(fabs(th) < 1e3 && fabs(ps) < 1e6)) {
                diverged = 1;
                ticks = k + 1;
                alive = 0.0;
                th = theta0;
                ps = psd = thd = 0.0;
                thrust1 = thrust2 = esc1 = esc2 = 0.0;
                for (long jj = 0; jj < 2 * (delay + 1); jj++) ring[jj] = 0.0;
                if (navg > 1) {
                    for (long jj = 0; jj < 2 * navg; jj++) a_ring[jj] = 0.0;
                    a_sum1 = a_sum2 = 0.0;
                }
                if (is_ffc) {
                    for (long jj = 0; jj < 2 * (m + 1); jj++) eta[jj] = 0.0;
                } else {
                    z1 = z2 = qd1 = qd2 = 0.0;
                }
            }
            j = 0;
        }
    }
    res[0] = sq_m1; res[1] = sq_m2; res[2] = sq_t1; res[3] = sq_t2; res[4] = effort;
    res[5] = chatter; res[6] = n_sat; res[7] = tail_e1; res[8] = tail_e2; res[9] = tail_sat;
    res[10] = (double)ticks; res[11] = diverged; res[12] = th; res[13] = ps; res[14] = thd;
    res[15] = psd;
    return 0;
}

/* ------------------------------------------------------------------------------------------------
 * The daemon's lockstep tick in C (tdfh_rt/sim/burst.py): up to n_ticks of tdfh_rt/rt/loop.py's
 * ACTIVE tick over sim:// on the ideal bench, each with its record packed into the record ring, as
 * Loop._run, SimBackend, Supervisor.check_sample/check_output, FFC or LQR (output average 1), Servo
 * and pulse_us do it, the same operations in the same order. A tick that would do anything else
 * (a sensor trigger, a broken output) is not run: the burst stops before it, leaving every state
 * as it was, and the Python loop runs it. Offline only (lockstep has no deadline).
 *   p     parameters (P_* above)
 *   b     the loop's own (B_* below)
 *   st    state (S_* above, then the BS_* below), read and written back
 *   ls    loop integers (L_* below), read and written back
 *   ring  the ring's first slot; mask its capacity - 1; wcount the shared write count
 *   hist  three LatencyHist (compute, completion, sample age): HIST_LEN each, bins then max,
 *         over_1ms and count
 * Returns the ticks run (0 .. n_ticks).
 */
#define BURST_RECORD_FORMAT "<QddBBHddddddddddddddHHHdddddddddqqqqI"
#define BURST_RECORD_SIZE 254
#define ETA_MAX 16
#define N_FINE 1000
#define HIST_BINS (N_FINE + 9900 + 1)
#define HIST_LEN (HIST_BINS + 3)

enum {
    B_CENTER_US, B_US_PER_RAD, B_SUP_TH_MIN, B_SUP_TH_MAX, B_RATE_TH_MAX, B_RATE_PS_MAX, B_SUP_A,
    B_SUP_B, B_STATE, B_MODE,
    B_N
};
enum { BS_RATE_TH = S_N, BS_RATE_PS, BS_PREV_TH, BS_PREV_PS, BS_SQ_TH, BS_SQ_PS, BS_SQ_TH_TRUE,
       BS_SQ_PS_TRUE, BS_N };
enum { L_K, L_K_ACTIVE, L_SEQ, L_SATURATED, L_W, L_I1, L_I2, L_N };

const char *tdfh_record_format(void) { return BURST_RECORD_FORMAT; }
int tdfh_burst_sizes(long *out) { out[0] = B_N; out[1] = BS_N; out[2] = L_N; out[3] = HIST_LEN;
                                  out[4] = ETA_MAX; return BURST_RECORD_SIZE; }

static inline int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* LatencyHist.add */
static inline void hist_add(long long *h, long long v)
{
    if (v < 0)
        v = 0;
    if (v < 100000)
        h[v / 100] += 1;
    else if (v < 10000000)
        h[N_FINE + (v - 100000) / 1000] += 1;
    else
        h[HIST_BINS - 1] += 1;
    if (v > h[HIST_BINS])
        h[HIST_BINS] = v;
    if (v > 1000000)
        h[HIST_BINS + 1] += 1;
    h[HIST_BINS + 2] += 1;
}

/* pulse_us: NaN and U <= 0 give 800; round half to even as Python's round */
static inline unsigned pulse_of(double u)
{
    if (!(u > 0.0))
        return 800;
    if (u > 6.0)
        u = 6.0;
    return (unsigned)nearbyint(800.0 + 200.0 * u);
}

#define PUT(type, v) do { type x_ = (type)(v); memcpy(o, &x_, sizeof x_); o += sizeof x_; } while (0)

long tdfh_burst(const double *p, const double *b, double *st, long *ls,
                double *eta1, double *eta2, long m1, long m2, const double *c1, const double *c2,
                const double *seg1, const double *hold1, long n1,
                const double *seg2, const double *hold2, long n2,
                int which, const double *steps, long nsteps, int flags,
                unsigned char *ring, long mask, uint64_t *wcount, long long *hist, long n_ticks)
{
    const struct stepper S = stepper_of(p);
    const double T = p[P_T], beta = p[P_BETA];
    const double s_min = p[P_S_MIN], s_max = p[P_S_MAX], s_step = p[P_S_STEP];
    const double c_lo = p[P_C_LO], c_hi = p[P_C_HI], lo = p[P_LO], hi = p[P_HI];
    const double lT = p[P_LT];
    const double center = b[B_CENTER_US], us_per_rad = b[B_US_PER_RAD];
    const double sup_lo = b[B_SUP_TH_MIN], sup_hi = b[B_SUP_TH_MAX];
    const double rate_th_max = b[B_RATE_TH_MAX], rate_ps_max = b[B_RATE_PS_MAX];
    const double sa = b[B_SUP_A], sb = b[B_SUP_B];
    const unsigned char state = (unsigned char)b[B_STATE], mode = (unsigned char)b[B_MODE];
    const int stops = (flags & F_STOPS) != 0;
    const int is_ffc = (flags & F_FFC) != 0;
    const int phi_known = (flags & F_PHI_KNOWN) != 0;
    const int ff_measured = (flags & F_FF_MEASURED) != 0;
    long long *h_comp = hist, *h_done = hist + HIST_LEN, *h_age = hist + 2 * HIST_LEN;

    double th = st[S_TH], ps = st[S_PS], thd = st[S_THD], psd = st[S_PSD];
    double thrust1 = st[S_THRUST1], thrust2 = st[S_THRUST2], s_phi = st[S_SPHI];
    double u_th = st[S_UTH], u_ps = st[S_UPS], u1 = st[S_U1], u2 = st[S_U2], phi = st[S_PHI];
    double qd_th = st[S_QD_TH], qd_ps = st[S_QD_PS], prev_th = st[S_PREV_TH];
    double prev_ps = st[S_PREV_PS], z_th = st[S_Z_TH], z_ps = st[S_Z_PS];
    int fresh = st[S_FRESH] != 0.0;
    double rate_th = st[BS_RATE_TH], rate_ps = st[BS_RATE_PS];
    double sprev_th = st[BS_PREV_TH], sprev_ps = st[BS_PREV_PS];
    double sq_th = st[BS_SQ_TH], sq_ps = st[BS_SQ_PS];
    double sq_tht = st[BS_SQ_TH_TRUE], sq_pst = st[BS_SQ_PS_TRUE];
    long k = ls[L_K], k_active = ls[L_K_ACTIVE], seq = ls[L_SEQ], saturated = ls[L_SATURATED];
    uint64_t w = (uint64_t)ls[L_W];
    long i1 = ls[L_I1], i2 = ls[L_I2];
    double save1[ETA_MAX], save2[ETA_MAX];
    long done = 0;
    if (m1 + 1 > ETA_MAX || m2 + 1 > ETA_MAX)
        n_ticks = 0;

    for (; done < n_ticks; done++) {
        int64_t t0 = now_ns();
        /* read: the ideal bench senses the true angles */
        double theta = th, psi = ps;
        /* Supervisor.check_sample: the rate estimate, then the triggers (ACTIVE) */
        if (!(theta == theta && psi == psi && fabs(theta) < 1e9 && fabs(psi) < 1e9))
            break;
        double n_rate_th = sa * rate_th + sb * (theta - sprev_th);
        double n_rate_ps = sa * rate_ps + sb * (psi - sprev_ps);
        if (theta < sup_lo || theta > sup_hi || fabs(n_rate_th) > rate_th_max ||
            fabs(n_rate_ps) > rate_ps_max)
            break;
        /* control */
        double t = (double)k_active * T;
        double r1, r1d, r1dd, r2, r2d, r2dd;
        long j1 = i1, j2 = i2;
        ref_at(t, seg1, hold1, n1, &j1, &r1, &r1d, &r1dd);
        ref_at(t, seg2, hold2, n2, &j2, &r2, &r2d, &r2dd);
        double n_phi = servo_step(phi_of(which, t, steps, nsteps), s_phi, s_min, s_max, s_step);
        double e1 = theta - r1, e2 = psi - r2;
        double v_u1, v_u2;
        double n_qd_th = qd_th, n_qd_ps = qd_ps;
        int ok = 1;
        if (is_ffc) {
            memcpy(save1, eta1, (size_t)(m1 + 1) * sizeof(double));
            memcpy(save2, eta2, (size_t)(m2 + 1) * sizeof(double));
            ok = ffc_u(p, eta1, m1, c1, eta2, m2, c2, phi_known, n_phi, theta, e1, e2, r1dd, r2dd,
                       &v_u1, &v_u2) != 0.0;
        } else {
            lqr_u(p, ff_measured, theta, psi, e1, e2, r1d, r2d, qd_th, qd_ps,
                  fresh ? theta : prev_th, fresh ? psi : prev_ps, z_th, z_ps, &n_qd_th, &n_qd_ps,
                  &v_u1, &v_u2);
        }
        double o1 = clamp_out(v_u1, c_lo, c_hi), o2 = clamp_out(v_u2, c_lo, c_hi);
        /* Supervisor.check_output (or where Python raises ZeroDivisionError): the loop's tick */
        if (!ok || !(o1 - o1 == 0.0 && o2 - o2 == 0.0)) {
            if (is_ffc) {
                memcpy(eta1, save1, (size_t)(m1 + 1) * sizeof(double));
                memcpy(eta2, save2, (size_t)(m2 + 1) * sizeof(double));
            }
            break;
        }
        /* the tick runs: commit */
        rate_th = n_rate_th;
        rate_ps = n_rate_ps;
        sprev_th = theta;
        sprev_ps = psi;
        i1 = j1;
        i2 = j2;
        s_phi = n_phi;
        phi = n_phi;
        if (!is_ffc) {
            qd_th = n_qd_th;
            qd_ps = n_qd_ps;
            prev_th = theta;
            prev_ps = psi;
            z_th = z_th + lT * e1;
            z_ps = z_ps + lT * e2;
            fresh = 0;
        }
        u1 = v_u1;
        u2 = v_u2;
        u_th = o1;
        u_ps = o2;
        unsigned pulse_mr = pulse_of(u_th), pulse_tr = pulse_of(u_ps);
        unsigned pulse_servo = (unsigned)nearbyint(center + phi * us_per_rad);
        int64_t t_comp = now_ns();
        /* write: SimBackend.write -> SimBench.actuate, advance (model.Plant.step) */
        thrust1 += beta * (u_th - thrust1);
        thrust2 += beta * (u_ps - thrust2);
        double th0 = th, ps0 = ps;
        plant_step(&S, stops, thrust1, thrust2, phi, &th, &ps, &thd, &psd);
        int64_t t_done = now_ns();
        long long compute_ns = t_comp - t0, completion_ns = t_done - t0, age_ns = t_done - t0;
        hist_add(h_comp, compute_ns);
        hist_add(h_done, completion_ns);
        hist_add(h_age, age_ns);
        /* figures (adv = 1) */
        sq_th += e1 * e1 * 1.0;
        sq_ps += e2 * e2 * 1.0;
        double et1 = th0 - r1, et2 = ps0 - r2;
        sq_tht += et1 * et1 * 1.0;
        sq_pst += et2 * et2 * 1.0;
        unsigned flags_rec = (lo < u1 && u1 < hi ? 0u : 16u) | (lo < u2 && u2 < hi ? 0u : 32u);
        if (flags_rec)
            saturated += 1;
        /* the record */
        unsigned char *o = ring + (size_t)(w & (uint64_t)mask) * BURST_RECORD_SIZE;
        double x[6];
        if (is_ffc) {
            x[0] = eta1[0];
            x[1] = eta1[1];
            x[2] = m1 > 1 ? eta1[2] : 0.0;
            x[3] = eta2[0];
            x[4] = eta2[1];
            x[5] = m2 > 1 ? eta2[2] : 0.0;
        } else {
            x[0] = z_th;
            x[1] = z_ps;
            x[2] = qd_th;
            x[3] = qd_ps;
            x[4] = 0.0;
            x[5] = 0.0;
        }
        PUT(uint64_t, k);
        PUT(double, (double)k * T);
        PUT(double, t);
        PUT(uint8_t, state);
        PUT(uint8_t, mode);
        PUT(uint16_t, flags_rec);
        PUT(double, theta);
        PUT(double, psi);
        PUT(double, r1);
        PUT(double, r1d);
        PUT(double, r1dd);
        PUT(double, r2);
        PUT(double, r2d);
        PUT(double, r2dd);
        PUT(double, e1);
        PUT(double, e2);
        PUT(double, u_th);
        PUT(double, u_ps);
        PUT(double, u1);
        PUT(double, u2);
        PUT(uint16_t, pulse_mr);
        PUT(uint16_t, pulse_tr);
        PUT(uint16_t, pulse_servo);
        PUT(double, phi);
        for (int j = 0; j < 6; j++)
            PUT(double, x[j]);
        PUT(double, th0);
        PUT(double, ps0);
        PUT(int64_t, 0);
        PUT(int64_t, compute_ns);
        PUT(int64_t, completion_ns);
        PUT(int64_t, age_ns);
        PUT(uint32_t, (uint64_t)seq & 0xFFFFFFFFu);
        w += 1;
        __atomic_store_n(wcount, w, __ATOMIC_RELEASE);   /* publish after the slot is written */
        k += 1;
        k_active += 1;
        seq += 1;
    }
    st[S_TH] = th;
    st[S_PS] = ps;
    st[S_THD] = thd;
    st[S_PSD] = psd;
    st[S_THRUST1] = thrust1;
    st[S_THRUST2] = thrust2;
    st[S_SPHI] = s_phi;
    st[S_UTH] = u_th;
    st[S_UPS] = u_ps;
    st[S_U1] = u1;
    st[S_U2] = u2;
    st[S_PHI] = phi;
    st[S_QD_TH] = qd_th;
    st[S_QD_PS] = qd_ps;
    st[S_PREV_TH] = prev_th;
    st[S_PREV_PS] = prev_ps;
    st[S_Z_TH] = z_th;
    st[S_Z_PS] = z_ps;
    st[S_FRESH] = fresh ? 1.0 : 0.0;
    st[BS_RATE_TH] = rate_th;
    st[BS_RATE_PS] = rate_ps;
    st[BS_PREV_TH] = sprev_th;
    st[BS_PREV_PS] = sprev_ps;
    st[BS_SQ_TH] = sq_th;
    st[BS_SQ_PS] = sq_ps;
    st[BS_SQ_TH_TRUE] = sq_tht;
    st[BS_SQ_PS_TRUE] = sq_pst;
    ls[L_K] = k;
    ls[L_K_ACTIVE] = k_active;
    ls[L_SEQ] = seq;
    ls[L_SATURATED] = saturated;
    ls[L_W] = (long)w;
    ls[L_I1] = i1;
    ls[L_I2] = i2;
    return done;
}
