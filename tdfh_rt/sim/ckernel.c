/* The fused kernel of the offline simulation in C: tdfh_rt/sim/kernel.py's ideal-bench path, line
 * for line, the same operations in the same order on IEEE doubles, so its figures are equal bit for
 * bit to the Python kernel (and so to the daemon's loop). Built by tdfh_rt/sim/ckernel.py with
 * -O2 -ffp-contract=off (no fused multiply-add, no -ffast-math: nothing reassociated) and
 * -fno-builtin-sin/-cos (the very sin and cos of the C library that Python's math module calls).
 * Offline only: never loaded by the 1 kHz daemon. The arithmetic: docs/simulation.md.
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
#include <math.h>

#define TDFH_ABI 1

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

static inline double clamp_out(double a, double lo, double hi)
{
    if (a - a != 0.0)   /* inf or NaN: NaN, as Controller._output */
        a = NAN;
    return a < lo ? lo : (a > hi ? hi : a);
}

int tdfh_run(const double *p, double *st, double *eta1, double *eta2, long m1, long m2,
             const double *c1, const double *c2,
             const double *seg1, const double *hold1, long n1,
             const double *seg2, const double *hold2, long n2,
             int which, const double *steps, long nsteps,
             long n_ticks, int flags, double *out, long *iout,
             double *trace, long tr_every, long tr_cap)
{
    const double T = p[P_T], hh = p[P_HH], h6 = p[P_H6];
    const double mL2 = p[P_ML2], d11 = p[P_D11], mgL = p[P_MGL], Bt = p[P_BT], Bp = p[P_BP];
    const struct plant pc = {mL2, d11, mgL, Bt, Bp, p[P_JP]};
    const double ktt = p[P_KTT], kpt = p[P_KPT], kpp = p[P_KPP], ktp = p[P_KTP];
    const double th_min = p[P_TH_MIN], th_max = p[P_TH_MAX], beta = p[P_BETA];
    const double s_min = p[P_S_MIN], s_max = p[P_S_MAX], s_step = p[P_S_STEP];
    const double c_lo = p[P_C_LO], c_hi = p[P_C_HI], lo = p[P_LO], hi = p[P_HI];
    const double ct1 = p[P_CT1], ct2 = p[P_CT2], ht1 = p[P_HT1], ht2 = p[P_HT2];
    const double al1 = p[P_AL1], al2 = p[P_AL2], Ta1 = p[P_TA1], Ta2 = p[P_TA2];
    const double f_d11 = p[P_F_D11], f_mgL = p[P_F_MGL], f_Jp = p[P_F_JP], f_mL2 = p[P_F_ML2];
    const double f_ktt = p[P_F_KTT], f_kpt = p[P_F_KPT], f_kpp = p[P_F_KPP], f_ktp = p[P_F_KTP];
    const double i11 = p[P_I11], i12 = p[P_I12], i21 = p[P_I21], i22 = p[P_I22];
    const double la = p[P_LA], lb = p[P_LB];
    const double k10 = p[P_K10], k11 = p[P_K11], k12 = p[P_K12], k13 = p[P_K13], k14 = p[P_K14],
                 k15 = p[P_K15];
    const double k20 = p[P_K20], k21 = p[P_K21], k22 = p[P_K22], k23 = p[P_K23], k24 = p[P_K24],
                 k25 = p[P_K25];
    const double g1 = p[P_G1], g2 = p[P_G2], lT = p[P_LT];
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
        double target = phi_of(which, t, steps, nsteps);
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
        phi = s_phi + d;
        s_phi = phi;
        /* controller */
        double e1 = th_m - r1;
        double e2 = ps_m - r2;
        double c;
        if (is_ffc) {
            double top = eta1[m1];
            double ev = -ct1 * e1 + ht1 * top;
            for (long j = 0; j < m1; j++) {
                ev -= c1[j] * eta1[j];
                eta1[j] += Ta1 * eta1[j + 1];
            }
            eta1[m1] = top + Ta1 * (e1 - al1 * top);
            double v1 = r1dd + ev;
            top = eta2[m2];
            ev = -ct2 * e2 + ht2 * top;
            for (long j = 0; j < m2; j++) {
                ev -= c2[j] * eta2[j];
                eta2[j] += Ta2 * eta2[j + 1];
            }
            eta2[m2] = top + Ta2 * (e2 - al2 * top);
            double v2 = r2dd + ev;
            c = cos(th_m);
            double w1 = f_d11 * v1 + f_mgL * c;
            double w2 = (f_Jp + f_mL2 * c * c) * v2;
            if (phi_known) {
                double sp = sin(phi);
                double cp = cos(phi);
                double q12 = f_kpp * sp + f_ktp * cp;
                double q22 = f_kpp * cp + f_ktp * sp;
                double det = f_ktt * q22 - q12 * f_kpt;
                if (det == 0.0) {
                    status = -1;
                    break;
                }
                u1 = (q22 * w1 - q12 * w2) / det;
                u2 = (f_ktt * w2 - f_kpt * w1) / det;
            } else {
                u1 = i11 * w1 + i12 * w2;
                u2 = i21 * w1 + i22 * w2;
            }
        } else {
            if (fresh) {
                prev_th = th_m;
                prev_ps = ps_m;
                fresh = 0;
            }
            double qd1 = la * qd_th + lb * (th_m - prev_th);
            double qd2 = la * qd_ps + lb * (ps_m - prev_ps);
            qd_th = qd1;
            qd_ps = qd2;
            prev_th = th_m;
            prev_ps = ps_m;
            double ed1 = qd1 - r1d;
            double ed2 = qd2 - r2d;
            c = ff_measured ? cos(th_m) : 1.0;
            u1 = g1 * c - (k10 * e1 + k11 * e2 + k12 * ed1 + k13 * ed2 + k14 * z_th + k15 * z_ps);
            u2 = g2 * c - (k20 * e1 + k21 * e2 + k22 * ed1 + k23 * ed2 + k24 * z_th + k25 * z_ps);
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
        double sp = sin(phi);
        double cp = cos(phi);
        double t1 = ktt * thrust1 + (kpp * sp + ktp * cp) * thrust2;
        double t2 = kpt * thrust1 + (kpp * cp + ktp * sp) * thrust2;
        double a1, b1, a2, b2, a3, b3, a4, b4;
        accel(&pc, t1, t2, th, thd, psd, &a1, &b1);
        double th2 = th + hh * thd;
        double thd2 = thd + hh * a1;
        double psd2 = psd + hh * b1;
        accel(&pc, t1, t2, th2, thd2, psd2, &a2, &b2);
        double th3 = th + hh * thd2;
        double thd3 = thd + hh * a2;
        double psd3 = psd + hh * b2;
        accel(&pc, t1, t2, th3, thd3, psd3, &a3, &b3);
        double th4 = th + T * thd3;
        double thd4 = thd + T * a3;
        double psd4 = psd + T * b3;
        accel(&pc, t1, t2, th4, thd4, psd4, &a4, &b4);
        th = th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4);
        ps = ps + h6 * (psd + 2.0 * psd2 + 2.0 * psd3 + psd4);
        thd = thd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
        psd = psd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4);
        if (stops) {
            if (th <= th_min) {
                th = th_min;
                if (thd < 0.0)
                    thd = 0.0;
            } else if (th >= th_max) {
                th = th_max;
                if (thd > 0.0)
                    thd = 0.0;
            }
        }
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
