/* The daemon's Kalman filter step (mavguide.control.estimation.StateEstimator) in C.
 *
 * The same filter as the pure-Python form beside it, which stays the fallback without a C
 * compiler: the model (3) in ENU/FLU, state x = [x, y, z, psi, u, v, w, r] (8), with the
 * disturbance states [d (4), w (3)] after it (n = 15).  Every function works in place on the
 * caller's buffers (x (n), P (n x n, row-major)), allocates nothing, and reads no clock.
 *
 * - ekf_predict: RK4 of (3) over the spans of a piecewise-constant command, sub-steps of at most
 *   max_step_s; the operations in the order of estimation._rk4 (floating-point contraction off,
 *   so the states are bit for bit the Python floats' on every target);
 * - ekf_propagate: P <- Phi P Phi^T + diag(q) dt, Phi = I + dt A + dt^2/2 A^2 linearised at x
 *   (estimation._transition's entries);
 * - ekf_update: the full-state update with the optimal gain, P <- P - C S^-1 C^T (C = P H^T; its
 *   upper triangle, mirrored: P stays exactly symmetric), S inverted by Cholesky; H = [I 0], with
 *   the disturbance states plus R^T(psi) w on the velocity rows (the telemetry's velocity is over
 *   ground: v + R^T(psi) w, heading-frame FLU; w ENU); returns 1 (no change) when the innovation's
 *   squared Mahalanobis length exceeds gate2 (the caller resets), 2 when S is not positive
 *   definite or the result is not finite (the caller redoes the update in numpy);
 * - ekf_update_heading: the psi, r update (H the rows 3 and 7); returns 1 (no change) beyond gate2.
 *
 * The covariance sums run in another order than numpy's BLAS, so P (and the state after an
 * update) agree with the numpy form to rounding, not bit for bit (tests/unit/test_estimation_c.py).
 */
#include <math.h>

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#define EKF_NX 8
#define EKF_NMAX 15
#define EKF_TWO_PI 6.283185307179586

static void ekf_f(const double *sd, const double *fu, double p, double a, double b, double w,
                  double r, double *k) {
    double c = cos(p), s = sin(p);
    k[0] = c * a - s * b;
    k[1] = s * a + c * b;
    k[2] = w;
    k[3] = r;
    k[4] = sd[0] * a + fu[0];
    k[5] = sd[1] * b + fu[1];
    k[6] = sd[2] * w + fu[2];
    k[7] = sd[3] * r + fu[3];
}

static void ekf_rk4(double *x, const double *u, const double *sd, const double *fd, double h) {
    double fu[4], k1[8], k2[8], k3[8], k4[8];
    int i;
    for (i = 0; i < 4; i++) fu[i] = fd[i] * u[i];
    ekf_f(sd, fu, x[3], x[4], x[5], x[6], x[7], k1);
    double hh = 0.5 * h;
    ekf_f(sd, fu, x[3] + hh * k1[3], x[4] + hh * k1[4], x[5] + hh * k1[5], x[6] + hh * k1[6],
          x[7] + hh * k1[7], k2);
    ekf_f(sd, fu, x[3] + hh * k2[3], x[4] + hh * k2[4], x[5] + hh * k2[5], x[6] + hh * k2[6],
          x[7] + hh * k2[7], k3);
    ekf_f(sd, fu, x[3] + h * k3[3], x[4] + h * k3[4], x[5] + h * k3[5], x[6] + h * k3[6],
          x[7] + h * k3[7], k4);
    double h6 = h / 6.0;
    for (i = 0; i < 8; i++) x[i] = x[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}

/* x (8) from edges[0] to edges[nseg] under us[4 s .. 4 s + 3] on (edges[s], edges[s + 1]), plus
 * the input disturbance d (4) when not NULL (the vehicle answers K (u + d)), then the position
 * drift w (3) times the whole span when not NULL (estimation._predict_floats). */
void ekf_predict(double *x, int nseg, const double *edges, const double *us, const double *d,
                 const double *drift, const double *sd, const double *fd, double max_step_s) {
    int s, k, i;
    double u[4];
    for (s = 0; s < nseg; s++) {
        double a = edges[s], b = edges[s + 1];
        double m = ceil((b - a) / max_step_s - 1e-9);
        int n = m < 1.0 ? 1 : (int)m;
        double h = (b - a) / n;
        for (i = 0; i < 4; i++) u[i] = d ? us[4 * s + i] + d[i] : us[4 * s + i];
        for (k = 0; k < n; k++) ekf_rk4(x, u, sd, fd, h);
    }
    if (drift) {
        double span = edges[nseg] - edges[0];
        for (i = 0; i < 3; i++) x[i] = x[i] + drift[i] * span;
    }
}

/* P (n x n) <- Phi P Phi^T + diag(q) dt, Phi linearised at the state x0 (n) before the prediction. */
void ekf_propagate(int n, const double *x0, double *p, const double *q, const double *sd,
                   const double *fd, double dt) {
    double phi[EKF_NMAX * EKF_NMAX], t[EKF_NMAX * EKF_NMAX];
    int i, j, k;
    if (n < EKF_NX || n > EKF_NMAX) return;
    for (i = 0; i < n * n; i++) phi[i] = 0.0;
    for (i = 0; i < n; i++) phi[i * n + i] = 1.0;
    double c = cos(x0[3]), s = sin(x0[3]), u = x0[4], v = x0[5];
    double s0 = sd[0], s1 = sd[1], s2 = sd[2], s3 = sd[3];
    double c2 = 0.5 * dt * dt;
    double a_xp = -s * u - c * v, a_yp = c * u - s * v;
#define PHI(r, cc) phi[(r) * n + (cc)]
    PHI(0, 3) = dt * a_xp; PHI(0, 7) = c2 * a_xp;
    PHI(0, 4) = dt * c + c2 * (c * s0); PHI(0, 5) = dt * -s + c2 * (-s * s1);
    PHI(1, 3) = dt * a_yp; PHI(1, 7) = c2 * a_yp;
    PHI(1, 4) = dt * s + c2 * (s * s0); PHI(1, 5) = dt * c + c2 * (c * s1);
    PHI(2, 6) = dt + c2 * s2;
    PHI(3, 7) = dt + c2 * s3;
    PHI(4, 4) = 1.0 + dt * s0 + c2 * (s0 * s0);
    PHI(5, 5) = 1.0 + dt * s1 + c2 * (s1 * s1);
    PHI(6, 6) = 1.0 + dt * s2 + c2 * (s2 * s2);
    PHI(7, 7) = 1.0 + dt * s3 + c2 * (s3 * s3);
    if (n > EKF_NX) {
        double f0 = fd[0], f1 = fd[1], f2 = fd[2], f3 = fd[3];
        PHI(0, 8) = c2 * (c * f0); PHI(0, 9) = c2 * (-s * f1);
        PHI(1, 8) = c2 * (s * f0); PHI(1, 9) = c2 * (c * f1);
        PHI(2, 10) = c2 * f2;
        PHI(3, 11) = c2 * f3;
        PHI(4, 8) = dt * f0 + c2 * (s0 * f0);
        PHI(5, 9) = dt * f1 + c2 * (s1 * f1);
        PHI(6, 10) = dt * f2 + c2 * (s2 * f2);
        PHI(7, 11) = dt * f3 + c2 * (s3 * f3);
        PHI(0, 12) = dt; PHI(1, 13) = dt; PHI(2, 14) = dt;
    }
#undef PHI
    /* t = Phi P, skipping Phi's zeros (most of it) */
    for (i = 0; i < n; i++) {
        for (j = 0; j < n; j++) t[i * n + j] = 0.0;
        for (k = 0; k < n; k++) {
            double a = phi[i * n + k];
            if (a == 0.0) continue;
            for (j = 0; j < n; j++) t[i * n + j] += a * p[k * n + j];
        }
    }
    /* P = t Phi^T + diag(q) dt, symmetric: the upper triangle, mirrored */
    for (i = 0; i < n; i++) {
        for (j = i; j < n; j++) {
            double acc = 0.0;
            for (k = 0; k < n; k++) {
                double b = phi[j * n + k];
                if (b != 0.0) acc += t[i * n + k] * b;
            }
            p[i * n + j] = acc;
        }
    }
    for (i = 0; i < n; i++) {
        p[i * n + i] += q[i] * dt;
        for (j = 0; j < i; j++) p[i * n + j] = p[j * n + i];
    }
}

/* S^-1 (8 x 8) of the symmetric positive definite S by Cholesky; 0, or 2 if S is not positive definite. */
static int ekf_inv_spd(const double *s, double *inv) {
    double l[EKF_NX * EKF_NX], li[EKF_NX * EKF_NX];
    int i, j, k;
    for (i = 0; i < EKF_NX; i++) {
        for (j = 0; j <= i; j++) {
            double acc = s[i * EKF_NX + j];
            for (k = 0; k < j; k++) acc -= l[i * EKF_NX + k] * l[j * EKF_NX + k];
            if (i == j) {
                if (!(acc > 0.0)) return 2;
                l[i * EKF_NX + i] = sqrt(acc);
            } else {
                l[i * EKF_NX + j] = acc / l[j * EKF_NX + j];
            }
        }
        for (j = i + 1; j < EKF_NX; j++) l[i * EKF_NX + j] = 0.0;
    }
    /* li = L^-1 (lower triangular) */
    for (j = 0; j < EKF_NX; j++) {
        for (i = 0; i < EKF_NX; i++) li[i * EKF_NX + j] = 0.0;
        li[j * EKF_NX + j] = 1.0 / l[j * EKF_NX + j];
        for (i = j + 1; i < EKF_NX; i++) {
            double acc = 0.0;
            for (k = j; k < i; k++) acc -= l[i * EKF_NX + k] * li[k * EKF_NX + j];
            li[i * EKF_NX + j] = acc / l[i * EKF_NX + i];
        }
    }
    /* S^-1 = L^-T L^-1 */
    for (i = 0; i < EKF_NX; i++) {
        for (j = 0; j <= i; j++) {
            double acc = 0.0;
            for (k = i; k < EKF_NX; k++) acc += li[k * EKF_NX + i] * li[k * EKF_NX + j];
            inv[i * EKF_NX + j] = acc;
            inv[j * EKF_NX + i] = acc;
        }
    }
    return 0;
}

/* The full-state update at the measurement z (8), R = diag(r) (8).  h(x) = x[0..7], except with
 * the disturbance states (n = 15): the measured velocity is over ground, so its heading-frame FLU
 * rows measure v + R^T(psi) w (w = x[12..14], ENU m/s), and H gains R^T(psi) on the w columns and
 * d(R^T(psi) w)/dpsi on the psi column of rows 4..6 (estimation.StateEstimator._correct). */
int ekf_update(int n, double *x, double *p, const double *z, const double *r, double gate2) {
    double nu[EKF_NX], s[EKF_NX * EKF_NX], si[EKF_NX * EKF_NX], w[EKF_NX];
    double cm[EKF_NMAX * EKF_NX], kg[EKF_NMAX * EKF_NX], xn[EKF_NMAX], pn[EKF_NMAX * EKF_NMAX];
    double rt[9] = {1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0}, hpsi[3] = {0.0, 0.0, 0.0};
    int i, j, k;
    if (n < EKF_NX || n > EKF_NMAX) return 2;
    int aug = n > EKF_NX;
    for (i = 0; i < EKF_NX; i++) nu[i] = z[i] - x[i];
    nu[3] = remainder(nu[3], EKF_TWO_PI);
    if (aug) {
        double c = cos(x[3]), sn = sin(x[3]), wx = x[12], wy = x[13];
        rt[0] = c; rt[1] = sn; rt[3] = -sn; rt[4] = c;
        hpsi[0] = -sn * wx + c * wy;
        hpsi[1] = -c * wx - sn * wy;
        for (i = 0; i < 3; i++) nu[4 + i] -= rt[3 * i] * x[12] + rt[3 * i + 1] * x[13] + rt[3 * i + 2] * x[14];
    }
    /* C = P H^T (n x 8) */
    for (i = 0; i < n; i++) {
        for (j = 0; j < EKF_NX; j++) cm[i * EKF_NX + j] = p[i * n + j];
        if (aug) {
            for (j = 0; j < 3; j++) {
                double a = hpsi[j] * p[i * n + 3];
                for (k = 0; k < 3; k++) a += p[i * n + 12 + k] * rt[3 * j + k];
                cm[i * EKF_NX + 4 + j] += a;
            }
        }
    }
    /* S = H C + R */
    for (i = 0; i < EKF_NX; i++)
        for (j = 0; j < EKF_NX; j++) s[i * EKF_NX + j] = cm[i * EKF_NX + j];
    if (aug) {
        for (i = 0; i < 3; i++) {
            for (j = 0; j < EKF_NX; j++) {
                double a = hpsi[i] * cm[3 * EKF_NX + j];
                for (k = 0; k < 3; k++) a += rt[3 * i + k] * cm[(12 + k) * EKF_NX + j];
                s[(4 + i) * EKF_NX + j] += a;
            }
        }
        /* H C is symmetric in exact arithmetic: its upper triangle, mirrored (Cholesky reads the lower) */
        for (i = 0; i < EKF_NX; i++)
            for (j = 0; j < i; j++) s[i * EKF_NX + j] = s[j * EKF_NX + i];
    }
    for (i = 0; i < EKF_NX; i++) s[i * EKF_NX + i] += r[i];
    if (ekf_inv_spd(s, si)) return 2;
    double d2 = 0.0;
    for (i = 0; i < EKF_NX; i++) {
        double acc = 0.0;
        for (j = 0; j < EKF_NX; j++) acc += si[i * EKF_NX + j] * nu[j];
        w[i] = acc;
        d2 += nu[i] * acc;
    }
    if (!isfinite(d2)) return 2;
    if (d2 > gate2) return 1;
    /* K = C S^-1 (n x 8) */
    for (i = 0; i < n; i++) {
        double acc = 0.0;
        for (j = 0; j < EKF_NX; j++) acc += cm[i * EKF_NX + j] * w[j];
        xn[i] = x[i] + acc;
        for (j = 0; j < EKF_NX; j++) {
            double a = 0.0;
            for (k = 0; k < EKF_NX; k++) a += cm[i * EKF_NX + k] * si[k * EKF_NX + j];
            kg[i * EKF_NX + j] = a;
        }
    }
    xn[3] = remainder(xn[3], EKF_TWO_PI);
    /* P - K C^T (K C^T = C S^-1 C^T and P are symmetric): its upper triangle, mirrored */
    for (i = 0; i < n; i++) {
        for (j = i; j < n; j++) {
            double a = 0.0;
            for (k = 0; k < EKF_NX; k++) a += kg[i * EKF_NX + k] * cm[j * EKF_NX + k];
            double v = p[i * n + j] - a;
            if (!isfinite(v)) return 2;
            pn[i * n + j] = v;
        }
        if (!isfinite(xn[i])) return 2;
    }
    for (i = 0; i < n; i++) {
        x[i] = xn[i];
        for (j = i; j < n; j++) p[i * n + j] = p[j * n + i] = pn[i * n + j];
    }
    return 0;
}

/* The heading update: psi (rad, ENU) and r (rad/s), R = diag(r_psi, r_r). */
int ekf_update_heading(int n, double *x, double *p, double psi, double rate, double r_psi,
                       double r_r, double gate2) {
    double pc0[EKF_NMAX], pc1[EKF_NMAX], pn[EKF_NMAX * EKF_NMAX];
    int i, j;
    if (n < EKF_NX || n > EKF_NMAX) return 2;
    double n0 = remainder(psi - x[3], EKF_TWO_PI);
    double n1 = rate - x[7];
    double a = p[3 * n + 3] + r_psi, b = p[3 * n + 7];
    double c = p[7 * n + 3], d = p[7 * n + 7] + r_r;
    double det = a * d - b * c;
    double i00 = d / det, i01 = -b / det, i10 = -c / det, i11 = a / det;
    double w0 = i00 * n0 + i01 * n1, w1 = i10 * n0 + i11 * n1;
    if (n0 * w0 + n1 * w1 > gate2) return 1;
    for (i = 0; i < n; i++) {
        pc0[i] = p[i * n + 3];
        pc1[i] = p[i * n + 7];
    }
    for (i = 0; i < n; i++) x[i] = x[i] + (pc0[i] * w0 + pc1[i] * w1);
    x[3] = remainder(x[3], EKF_TWO_PI);
    for (i = 0; i < n; i++) {
        double k0 = pc0[i] * i00 + pc1[i] * i10, k1 = pc0[i] * i01 + pc1[i] * i11;
        for (j = 0; j < n; j++) pn[i * n + j] = p[i * n + j] - (k0 * pc0[j] + k1 * pc1[j]);
    }
    for (i = 0; i < n; i++)
        for (j = 0; j < n; j++) p[i * n + j] = 0.5 * (pn[i * n + j] + pn[j * n + i]);
    return 0;
}
