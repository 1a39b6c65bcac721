/* fastrti's QP: a Riccati recursion inside a primal-dual active-set loop (see
 * mavguide/control/fastrti_qp.py for the method, its references and the status codes).
 *
 * Not compiled on its own: mavguide.control.fastrti completes it with the CasADi-generated stage
 * functions (fr_s0, fr_sg, fr_tm, fr_c0, fr_cg, fr_ct, fr_ex, fr_cb, fr_q, fr_con, fr_f1) and the
 * #defines of the problem (FR_NP, FR_NX, FR_NU, FR_NS, FR_HAS_ROW, FR_SLACK_AT, FR_ULO, FR_UHI, ...),
 * placed before this file, then compiles the whole with the system C compiler.  Shipped as
 * package data.
 */
#include <math.h>
#include <string.h>
#ifdef FR_DEBUG
#include <stdio.h>
#endif

#define NXS FR_NX  /* 8 states and 4 inputs; progress timing: 9 and 5 */
#define NUS FR_NU
/* stage block of the linearisation output L (column-major matrices) */
#define O_HXX 0
#define O_HXU (NXS * NXS)
#define O_HUU (O_HXU + NXS * NUS)
#define O_GX (O_HUU + NUS * NUS)
#define O_GU (O_GX + NXS)
#define O_A (O_GU + NUS)
#define O_B (O_A + NXS * NXS)
#define O_D (O_B + NXS * NUS)
#define SL (O_D + NXS)
#define O_TERM (n * SL)
#define O_ROW (O_TERM + NXS * NXS + NXS)
#define NROW (NUS + 2)
#define NL (O_ROW + NROW)

/* the input box, per input: ±u_max, and [0, s_cap] for the progress rate: its top is the
 * parameter vector's entry FR_CAP_AT (the run-time cap, set at the start of every solve; per
 * thread), or the compiled FR_UHI without one (FR_CAP_AT < 0) */
static const double ULO[NUS] = FR_ULO;
static _Thread_local double UHI[NUS] = FR_UHI;

static int x_at(int i) { /* layout of w: nmpc.Layout */
    return i == 0 ? 0 : NXS + NUS + FR_NS + (i - 1) * (NXS + NUS); }
static int u_at(int i) { return x_at(i) + NXS; }

/* The dense kernels below (Cholesky, the stage-0 QP, the Riccati pass: 35-45 % of a tick's C time)
 * are compiled with their loops unrolled (GCC; the sizes are compile-time constants).  Unrolling
 * does not reorder floating-point operations, so the results are bit for bit those of -O2 alone
 * (tests/unit/test_fastrti_cache.py replays recorded ticks); a recorded progress tick with a sphere
 * (9 states, 5 inputs, N = 20) takes 60 instead of 84 us, a clock tick 37 instead of 48 us. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("unroll-loops")
#endif

/* Cholesky of an NUS x NUS SPD matrix (column-major, in place, lower); 0 on success */
static int chol4(double *m) {
    for (int j = 0; j < NUS; ++j) {
        double s = m[j + j * NUS];
        for (int k = 0; k < j; ++k) s -= m[j + k * NUS] * m[j + k * NUS];
        if (!(s > 1e-300)) return 1;
        s = sqrt(s);
        m[j + j * NUS] = s;
        for (int i = j + 1; i < NUS; ++i) {
            double t = m[i + j * NUS];
            for (int k = 0; k < j; ++k) t -= m[i + k * NUS] * m[j + k * NUS];
            m[i + j * NUS] = t / s;
        }
    }
    return 0;
}

static void cholsolve4(const double *l, double *v) {
    for (int i = 0; i < NUS; ++i) {
        double t = v[i];
        for (int k = 0; k < i; ++k) t -= l[i + k * NUS] * v[k];
        v[i] = t / l[i + i * NUS];
    }
    for (int i = NUS - 1; i >= 0; --i) {
        double t = v[i];
        for (int k = i + 1; k < NUS; ++k) t -= l[k + i * NUS] * v[k];
        v[i] = t / l[i + i * NUS];
    }
}

/* workspace (doubles) */
#define NW_ (n * (NXS + NUS) + NXS + FR_NS)
#define NX2 (NXS * NXS)
#define NU2 (NUS * NUS)
#define NUX (NUS * NXS)
#define W_P 0                                   /* P_i, (N+1) x nx² */
#define W_PV (W_P + (n + 1) * NX2)              /* p_i, (N+1) x nx */
#define W_K (W_PV + (n + 1) * NXS)              /* K_i, N x nu·nx */
#define W_KV (W_K + n * NUX)                    /* k_i, N x nu */
#define W_HUU (W_KV + n * NUS)                  /* reduced-stage H_uu, N x nu² */
#define W_HUX (W_HUU + n * NU2)                 /* H_ux, N x nu·nx */
#define W_HU (W_HUX + n * NUX)                  /* h_u, N x nu */
#define W_C (W_HU + n * NUS)                    /* fixed values, N x nu */
#define W_DX (W_C + n * NUS)                    /* Δx, (N+1) x nx */
#define W_DU (W_DX + (n + 1) * NXS)             /* Δu, N x nu */
#define W_UB (W_DU + n * NUS)                   /* ū clipped to the box, N x nu */
#define W_L (W_UB + n * NUS)                    /* the linearisation, NL */
#define W_W (W_L + NL)                          /* w* */
#define W_CAS (W_W + NW_)                       /* CasADi work */

int fr_ndwork(int n) { return W_CAS + FR_CAS_W; }
int fr_niwork(void) { return FR_CAS_IW; }
int fr_nws(int n) { return n * NUS + 1; }
int fr_nin(int n) { return NXS + FR_NP + NW_ + 1; }
int fr_nout(int n) { return NW_ + FR_NOUT + 7; }

/* The stage-0 QP in δ = Δu₀ for the cost-to-go of the current working set of stages ≥ 1:
     min ½δᵀHδ + gᵀδ (+ W·max(0, aᵀδ − b) with the slack)  s.t.  lo ≤ δ ≤ hi,  aᵀδ ≤ b (hard).
   A candidate is a face: each input free or at a bound, the row inactive (0), at equality (1) or
   saturated (2, slack only).  The warm face (ws0, *rs) is accepted if it satisfies the KKT
   conditions; otherwise every face is enumerated (3⁴·3) and the feasible candidate of least
   cost is the optimum (the optimum is the minimiser over the affine hull of its own face, and
   every feasible candidate costs at least as much).  Returns 0, or 2 if no face is feasible. */
static double qp0_cost(const double *H, const double *g, const double *a, double b, const double *x) {
    double c = 0.0, ax = 0.0;
    for (int r = 0; r < NUS; ++r) {
        double hx = 0.0;
        for (int k = 0; k < NUS; ++k) hx += H[r + k * NUS] * x[k];
        c += x[r] * (0.5 * hx + g[r]);
        ax += a[r] * x[r];
    }
#if FR_NS
    if (ax > b) c += FR_SLACKW * (ax - b);
#else
    (void)b;
#endif
    return c;
}

/* candidate of face (fix, rs): 0 feasible (x, mu set), 1 infeasible/degenerate */
static int qp0_face(const double *H, const double *g, const double *a, double b, const double *lo,
                    const double *hi, const int *fix, int rs, double *x, double *mu, int check_kkt) {
    const double tol = 1e-9;
    double Lc[NU2], y[NUS], z[NUS], af[NUS], bp = b;
    for (int j = 0; j < NUS; ++j) x[j] = fix[j] > 0 ? hi[j] : (fix[j] < 0 ? lo[j] : 0.0);
    for (int c = 0; c < NUS; ++c)
        for (int r = 0; r < NUS; ++r)
            Lc[r + c * NUS] = (fix[r] || fix[c]) ? (r == c ? 1.0 : 0.0) : H[r + c * NUS];
    if (chol4(Lc)) return 1;
    for (int r = 0; r < NUS; ++r) {
        double t = g[r] + (rs == 2 ? FR_SLACKW * a[r] : 0.0);
        for (int k = 0; k < NUS; ++k) t += H[r + k * NUS] * x[k];
        y[r] = fix[r] ? 0.0 : -t;
        af[r] = fix[r] ? 0.0 : a[r];
        if (fix[r]) bp -= a[r] * x[r];
    }
    cholsolve4(Lc, y);
    *mu = rs == 2 ? FR_SLACKW : 0.0;
    if (rs == 1) {
        memcpy(z, af, sizeof z);
        cholsolve4(Lc, z);
        double az = 0.0, ay = 0.0;
        for (int r = 0; r < NUS; ++r) { az += af[r] * z[r]; ay += af[r] * y[r]; }
        if (az > 1e-12) {
            *mu = (ay - bp) / az;
            for (int r = 0; r < NUS; ++r) y[r] -= *mu * z[r];
        } else if (fabs(ay - bp) > tol) {
            return 1;
        }
    }
    for (int r = 0; r < NUS; ++r)
        if (!fix[r]) {
            x[r] = y[r];
            if (x[r] > hi[r] + tol || x[r] < lo[r] - tol) return 1;
        }
    double ax = 0.0;
    for (int r = 0; r < NUS; ++r) ax += a[r] * x[r];
    if (rs == 0 && ax > b + tol) return 1;
    if (rs == 2 && ax < b - tol) return 1;
    if (check_kkt) {
        if (rs == 1 && (*mu < -tol
#if FR_NS
                        || *mu > FR_SLACKW + tol
#endif
                        )) return 1;
        for (int j = 0; j < NUS; ++j)
            if (fix[j]) {
                double gr = g[j] + *mu * a[j];
                for (int k = 0; k < NUS; ++k) gr += H[j + k * NUS] * x[k];
                if ((fix[j] > 0 && gr > tol) || (fix[j] < 0 && gr < -tol)) return 1;
            }
    }
    return 0;
}

static int qp0(const double *H, const double *g, const double *a, double b, const double *lo,
               const double *hi, int *fix, int *rs, double *x, double *mu) {
    if (!qp0_face(H, g, a, b, lo, hi, fix, *rs, x, mu, 1)) return 0;
    double best = INFINITY, xc[NUS], muc;
    int bestcode = -1;
    int nrs = FR_HAS_ROW ? (FR_NS ? 3 : 2) : 1;
    int nface = 1;
    for (int j = 0; j < NUS; ++j) nface *= 3;
    for (int code = 0; code < nface; ++code) {
        int f[NUS], c = code;
        for (int j = 0; j < NUS; ++j) { f[j] = c % 3 - 1; c /= 3; }
        for (int r = 0; r < nrs; ++r) {
            if (qp0_face(H, g, a, b, lo, hi, f, r, xc, &muc, 0)) continue;
            double v = qp0_cost(H, g, a, b, xc);
            if (v < best) {
                best = v;
                bestcode = code * 3 + r;
                memcpy(x, xc, sizeof xc);
                *mu = muc;
            }
        }
    }
    if (bestcode < 0) return 2;
    *rs = bestcode % 3;
    int c = bestcode / 3;
    for (int j = 0; j < NUS; ++j) { fix[j] = c % 3 - 1; c /= 3; }
    return 0;
}

/* One Riccati pass (stages top, top − 1, ..., 0; top ≥ n − 1: all, from the terminal cost) + rollout
   for the working set ws; returns 0 or a status. */
static int riccati(int n, int top, const double *L, const double *ubar, int *ws, double *d, double *mu_out,
                   double *s_out) {
    double *P = d + W_P, *PV = d + W_PV;
    const double eps = FR_EPS;
    if (top >= n - 1) {
        memcpy(P + n * NX2, L + O_TERM, NX2 * sizeof(double));
        for (int r = 0; r < NXS; ++r) P[n * NX2 + r + r * NXS] += eps;
        memcpy(PV + n * NXS, L + O_TERM + NX2, NXS * sizeof(double));
        top = n - 1;
    }
    double PA[NX2], PB[NUX], t[NXS], Huu[NU2], Hux[NUX], Hxx[NX2], hu[NUS], hx[NXS], Lc[NU2], g[NUS];
    for (int i = top; i >= 0; --i) {
        const double *Li = L + i * SL, *A = Li + O_A, *B = Li + O_B, *dd = Li + O_D;
        const double *Pn = P + (i + 1) * NX2, *pn = PV + (i + 1) * NXS;
        /* PA = Pn A, PB = Pn B */
        for (int c = 0; c < NXS; ++c)
            for (int r = 0; r < NXS; ++r) {
                double s = 0.0;
                for (int k = 0; k < NXS; ++k) s += Pn[r + k * NXS] * A[k + c * NXS];
                PA[r + c * NXS] = s;
            }
        for (int c = 0; c < NUS; ++c)
            for (int r = 0; r < NXS; ++r) {
                double s = 0.0;
                for (int k = 0; k < NXS; ++k) s += Pn[r + k * NXS] * B[k + c * NXS];
                PB[r + c * NXS] = s;
            }
        for (int r = 0; r < NXS; ++r) {
            double s = pn[r];
            for (int k = 0; k < NXS; ++k) s += Pn[r + k * NXS] * dd[k];
            t[r] = s;
        }
        /* Huu = HUU + Bᵀ P B, Hux = HXUᵀ + Bᵀ P A, hu = GU + Bᵀ t */
        for (int c = 0; c < NUS; ++c)
            for (int r = 0; r < NUS; ++r) {
                double s = Li[O_HUU + r + c * NUS];
                for (int k = 0; k < NXS; ++k) s += B[k + r * NXS] * PB[k + c * NXS];
                Huu[r + c * NUS] = s;
            }
        for (int r = 0; r < NUS; ++r) Huu[r + r * NUS] += eps;
        for (int c = 0; c < NXS; ++c)
            for (int r = 0; r < NUS; ++r) {
                double s = Li[O_HXU + c + r * NXS];
                for (int k = 0; k < NXS; ++k) s += B[k + r * NXS] * PA[k + c * NXS];
                Hux[r + c * NUS] = s;
            }
        for (int r = 0; r < NUS; ++r) {
            double s = Li[O_GU + r];
            for (int k = 0; k < NXS; ++k) s += B[k + r * NXS] * t[k];
            hu[r] = s;
        }
        memcpy(d + W_HUU + i * NU2, Huu, sizeof Huu);
        memcpy(d + W_HUX + i * NUX, Hux, sizeof Hux);
        memcpy(d + W_HU + i * NUS, hu, sizeof hu);
        /* fixed inputs: c_j = bound − ū_j */
        double *cv = d + W_C + i * NUS;
        int fixed[NUS];
        for (int j = 0; j < NUS; ++j) {
            int s = ws[i * NUS + j];
            fixed[j] = s != 0;
            cv[j] = s > 0 ? UHI[j] - ubar[i * NUS + j] : (s < 0 ? ULO[j] - ubar[i * NUS + j] : 0.0);
        }
        /* reduced Hessian (fixed rows/cols -> identity) and gradient */
        for (int c = 0; c < NUS; ++c)
            for (int r = 0; r < NUS; ++r)
                Lc[r + c * NUS] = (fixed[r] || fixed[c]) ? (r == c ? 1.0 : 0.0) : Huu[r + c * NUS];
        for (int r = 0; r < NUS; ++r) {
            double s = hu[r];
            for (int c = 0; c < NUS; ++c) s += Huu[r + c * NUS] * cv[c];
            g[r] = fixed[r] ? 0.0 : s;
        }
        if (chol4(Lc)) return 2;
        double *K = d + W_K + i * NUX, *kv = d + W_KV + i * NUS;
        for (int c = 0; c < NXS; ++c) {
            double col[NUS];
            for (int r = 0; r < NUS; ++r) col[r] = fixed[r] ? 0.0 : -Hux[r + c * NUS];
            cholsolve4(Lc, col);
            for (int r = 0; r < NUS; ++r) K[r + c * NUS] = col[r];
        }
        for (int r = 0; r < NUS; ++r) kv[r] = -g[r];
        cholsolve4(Lc, kv);
        if (i == 0) {
            /* stage 0 exactly: the small QP with the box and the row (Δx₀ = 0) */
            double lo[NUS], hi[NUS], a[NUS] = {0.0}, b = 0.0, x[NUS], mu = 0.0;
            for (int j = 0; j < NUS; ++j) {
                lo[j] = ULO[j] - ubar[j];
                hi[j] = UHI[j] - ubar[j];
            }
#if FR_HAS_ROW
            memcpy(a, L + O_ROW, sizeof a);
            b = -L[O_ROW + NUS];
#endif
            if (qp0(Huu, hu, a, b, lo, hi, ws, ws + n * NUS, x, &mu)) return 2;
            for (int j = 0; j < NUS; ++j) { kv[j] = x[j]; cv[j] = 0.0; }
            *mu_out = mu;
            *s_out = 0.0;
            if (ws[n * NUS] == 2) {
                double ax = 0.0;
                for (int j = 0; j < NUS; ++j) ax += a[j] * x[j];
                *s_out = ax - b;
            }
        } else {
            /* P_i = Hxx + Huxᵀ K, p_i = GX + Aᵀ t + Huxᵀ (k + c) */
            double *Pi = P + i * NX2, *pi = PV + i * NXS;
            for (int c = 0; c < NXS; ++c)
                for (int r = 0; r < NXS; ++r) {
                    double s = Li[O_HXX + r + c * NXS];
                    for (int k = 0; k < NXS; ++k) s += A[k + r * NXS] * PA[k + c * NXS];
                    Hxx[r + c * NXS] = s;
                }
            for (int r = 0; r < NXS; ++r) Hxx[r + r * NXS] += eps;
            for (int r = 0; r < NXS; ++r) {
                double s = Li[O_GX + r];
                for (int k = 0; k < NXS; ++k) s += A[k + r * NXS] * t[k];
                hx[r] = s;
            }
            for (int c = 0; c < NXS; ++c)
                for (int r = 0; r < NXS; ++r) {
                    double s = Hxx[r + c * NXS];
                    for (int k = 0; k < NUS; ++k) s += Hux[k + r * NUS] * K[k + c * NUS];
                    Pi[r + c * NXS] = s;
                }
            for (int c = 0; c < NXS; ++c)
                for (int r = 0; r < c; ++r) {
                    double s = 0.5 * (Pi[r + c * NXS] + Pi[c + r * NXS]);
                    Pi[r + c * NXS] = s;
                    Pi[c + r * NXS] = s;
                }
            for (int r = 0; r < NXS; ++r) {
                double s = hx[r];
                for (int k = 0; k < NUS; ++k) s += Hux[k + r * NUS] * (kv[k] + cv[k]);
                pi[r] = s;
            }
        }
    }
    /* forward rollout */
    double *dx = d + W_DX, *du = d + W_DU;
    memset(dx, 0, NXS * sizeof(double));
    for (int i = 0; i < n; ++i) {
        const double *Li = L + i * SL, *A = Li + O_A, *B = Li + O_B, *dd = Li + O_D;
        const double *K = d + W_K + i * NUX, *kv = d + W_KV + i * NUS, *cv = d + W_C + i * NUS;
        double *x = dx + i * NXS, *u = du + i * NUS, *xn = dx + (i + 1) * NXS;
        for (int r = 0; r < NUS; ++r) {
            double s = kv[r] + cv[r];
            if (i > 0)
                for (int k = 0; k < NXS; ++k) s += K[r + k * NUS] * x[k];
            u[r] = s;
        }
        for (int r = 0; r < NXS; ++r) {
            double s = dd[r];
            for (int k = 0; k < NXS; ++k) s += A[r + k * NXS] * x[k];
            for (int k = 0; k < NUS; ++k) s += B[r + k * NXS] * u[k];
            xn[r] = s;
        }
    }
    return 0;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif

/* CasADi-generated stage functions (see fastrti.py):
   fr_s0([x0 u0 s0 x1], p, λ)   -> stage-0 block (SL) ++ [a (nu), row value, ∂f/∂s]; H_uu includes
                                   λ·∇²row (the certificate's curvature, "discrete" only)
   fr_sg([x_i u_i x_i+1], t, p) -> stage block (SL) of a stage 1 ≤ i < N at t = t_k + iδ
   fr_tm(x_N, t, p)             -> [H_xx (nx²), g_x (nx)] of the terminal stage
   fr_c0([x0 u0 s0], p), fr_cg([x u], t, p), fr_ct(x, t, p) -> that stage's share of f
   fr_ex(x0, u0, p)             -> the extras (reference at t_k, t_k + δ, ...; progress: at τ̂₀ and
                                   τ̂₀ + δŝ₀ advancing at ŝ₀ of the solution) */
int fr_s0(const double **arg, double **res, int *iw, double *w, int mem);
int fr_sg(const double **arg, double **res, int *iw, double *w, int mem);
int fr_tm(const double **arg, double **res, int *iw, double *w, int mem);
int fr_c0(const double **arg, double **res, int *iw, double *w, int mem);
int fr_cg(const double **arg, double **res, int *iw, double *w, int mem);
int fr_ct(const double **arg, double **res, int *iw, double *w, int mem);
int fr_ex(const double **arg, double **res, int *iw, double *w, int mem);

static int linearise(int n, const double *w0, const double *p, const double *lam, double *L, int *iw,
                     double *cw) {
    const double *arg[FR_CAS_ARG];
    double *res[FR_CAS_RES];
    double t;
    arg[0] = w0; arg[1] = p; arg[2] = lam; res[0] = L;
    double tmp[SL + NROW];
    res[0] = tmp;
    if (fr_s0(arg, res, iw, cw, 0)) return 1;
    memcpy(L, tmp, SL * sizeof(double));
    memcpy(L + O_ROW, tmp + SL, NROW * sizeof(double));
    for (int i = 1; i < n; ++i) {
        t = p[0] + i * FR_DT;
        arg[0] = w0 + x_at(i); arg[1] = &t; arg[2] = p; res[0] = L + i * SL;
        if (fr_sg(arg, res, iw, cw, 0)) return 1;
    }
    t = p[0] + n * FR_DT;
    arg[0] = w0 + x_at(n); arg[1] = &t; arg[2] = p; res[0] = L + O_TERM;
    return fr_tm(arg, res, iw, cw, 0);
}

static int finish(int n, const double *w, const double *p, double *out, int *iw, double *cw) {
    const double *arg[FR_CAS_ARG];
    double *res[FR_CAS_RES];
    double t, c, f = 0.0;
    arg[0] = w; arg[1] = p; res[0] = &c;
    if (fr_c0(arg, res, iw, cw, 0)) return 1;
    f += c;
    for (int i = 1; i < n; ++i) {
        t = p[0] + i * FR_DT;
        arg[0] = w + x_at(i); arg[1] = &t; arg[2] = p;
        if (fr_cg(arg, res, iw, cw, 0)) return 1;
        f += c;
    }
    t = p[0] + n * FR_DT;
    arg[0] = w + x_at(n); arg[1] = &t; arg[2] = p;
    if (fr_ct(arg, res, iw, cw, 0)) return 1;
    f += c;
    out[0] = f;
    arg[0] = w; arg[1] = w + u_at(0); arg[2] = p; res[0] = out + 1;
    return fr_ex(arg, res, iw, cw, 0);
}

/* The tick's certificate and contraction for the first input (generated from the same formulas as
   mavguide.control.backstepping):
   fr_cb(x0, u, p) -> [bound, V0, V1h, sat h(x0) (4), and the rate of u (progress)]: the reference
                      at the tick advancing at u's rate (clock: u is not read)
   fr_q(x0, u, p)  -> V(F_δ(x0, u)) against x_r(t_k + δ)
   fr_con(x0, u, p) -> the (7e) left side z2ᵀ[μ − R(S v_b + F u)]
   fr_f1(x0, u, p) -> F_δ(x0, u) */
int fr_cb(const double **arg, double **res, int *iw, double *w, int mem);
int fr_q(const double **arg, double **res, int *iw, double *w, int mem);
int fr_con(const double **arg, double **res, int *iw, double *w, int mem);
int fr_f1(const double **arg, double **res, int *iw, double *w, int mem);

static double q_at(const double *x0, const double *uh, const double *u, double sc, const double *p,
                   int *iw, double *cw) {
    const double *arg[FR_CAS_ARG];
    double *res[FR_CAS_RES];
    double us[NUS], v = NAN;
    for (int j = 0; j < NUS; ++j) us[j] = uh[j] + sc * (u[j] - uh[j]);
    arg[0] = x0; arg[1] = us; arg[2] = p; res[0] = &v;
    if (fr_q(arg, res, iw, cw, 0)) return NAN;
    return v;
}

/* post = [contraction, bound, v1, v0, v1h, scale] for the first input of w; with FR_PROJECT the
   input is moved toward sat h to the largest admissible point and x̂₁ follows (the algorithm of
   backstepping.certify: closed form from q(0), q(½), q(1), then a check and bisection); without,
   scale is NaN and v1 is V after the plan's own input. */
static int certify(int n, const double *x0, const double *p, double *w, double *post, int *iw, double *cw) {
    const double *arg[FR_CAS_ARG];
    double *res[FR_CAS_RES];
    double cb[3 + NUS], *u = w + u_at(0), *uh = cb + 3;
    arg[0] = x0; arg[1] = u; arg[2] = p; res[0] = cb;
    if (fr_cb(arg, res, iw, cw, 0)) return 1;
    double bound = cb[0], q1 = q_at(x0, uh, u, 1.0, p, iw, cw), scale = 1.0;
    double tol = 1e-12 * (1.0 + fabs(bound));
#if FR_PROJECT
    if (q1 > bound + tol) {
        double q0 = q_at(x0, uh, u, 0.0, p, iw, cw), qh = q_at(x0, uh, u, 0.5, p, iw, cw);
        double a = 2.0 * (q1 - 2.0 * qh + q0), b = q1 - q0 - a, rhs = bound - q0 > 0.0 ? bound - q0 : 0.0;
        if (a > 1e-15) {
            double disc = b * b + 4.0 * a * rhs;
            scale = (-b + sqrt(disc > 0.0 ? disc : 0.0)) / (2.0 * a);
        } else if (b > 1e-15) {
            scale = rhs / b;
        } else {
            scale = 0.0;
        }
        scale = scale < 0.0 ? 0.0 : (scale > 1.0 ? 1.0 : scale);
        if (q_at(x0, uh, u, scale, p, iw, cw) > bound + tol) {
            double lo = 0.0, hi = scale;
            for (int k = 0; k < 40; ++k) {
                double mid = 0.5 * (lo + hi);
                if (q_at(x0, uh, u, mid, p, iw, cw) <= bound + tol) lo = mid; else hi = mid;
            }
            scale = lo;
        }
        q1 = q_at(x0, uh, u, scale, p, iw, cw);
        for (int j = 0; j < NUS; ++j) u[j] = uh[j] + scale * (u[j] - uh[j]);
        arg[0] = x0; arg[1] = u; arg[2] = p; res[0] = w + x_at(1);
        if (fr_f1(arg, res, iw, cw, 0)) return 1;
    }
#else
    scale = NAN;
#endif
    double con = NAN;
    arg[0] = x0; arg[1] = u; arg[2] = p; res[0] = &con;
    if (fr_con(arg, res, iw, cw, 0)) return 1;
    post[0] = con; post[1] = bound; post[2] = q1; post[3] = cb[1]; post[4] = cb[2]; post[5] = scale;
    (void)n;
    return 0;
}

#define PIV_MAX 10

/* the state input (i, j) should have after this iteration's solve: −1/0/1 (at −u_max, free, at u_max) */
static int proposed(int n, const double *d, const double *ubar, const int *ws, int i, int j,
                    double tol_p, double tol_d) {
    const double *dx = d + W_DX, *du = d + W_DU;
    const double *Huu = d + W_HUU + i * NU2, *Hux = d + W_HUX + i * NUX, *hu = d + W_HU + i * NUS;
    int sj = ws[i * NUS + j];
    if (sj == 0) {
        double u = ubar[i * NUS + j] + du[i * NUS + j];
        return u > UHI[j] + tol_p ? 1 : (u < ULO[j] - tol_p ? -1 : 0);
    }
    double gr = hu[j];
    for (int k = 0; k < NUS; ++k) gr += Huu[j + k * NUS] * du[i * NUS + k];
    for (int k = 0; k < NXS; ++k) gr += Hux[j + k * NUS] * dx[i * NXS + k];
    if ((sj > 0 && gr > tol_d) || (sj < 0 && gr < -tol_d)) return 0;
    return sj;
}

/* in = [x0 (nx), p (NP), w0 (NW), λ (the row's multiplier of the previous tick)];
   out = [w* (NW), f(w*), extras (FR_NOUT − 1), post (6), this QP's row multiplier μ].
   ws: working set (N·nu box states in {−1, 0, 1}, row state in {0, 1, 2}), kept between calls;
   shift: stages to shift ws by (≥ N or < 0: reset).  info = [status, iterations]. */
int fr_solve(int n, double *in, double *out, int *ws, int shift, double *d, int *iw, int *info) {
    const double *x0 = in, *p = in + NXS;
    double *w0 = in + NXS + FR_NP;
    double *L = d + W_L, *ws_w = d + W_W, *ubar = d + W_UB;
    info[0] = 0;
    info[1] = 0;
    memcpy(w0, x0, NXS * sizeof(double)); /* (8c): x̂₀ pinned */
    for (int k = 0; k < NXS + FR_NP + NW_ + 1; ++k)
        if (!isfinite(in[k])) { info[0] = 3; return 3; }
#if FR_CAP_AT >= 0
    {
        static const double top[NUS] = FR_UHI;
        double cap = p[FR_CAP_AT];
        UHI[NUS - 1] = cap < top[NUS - 1] ? (cap > 0.0 ? cap : 0.0) : top[NUS - 1];
    }
#endif
    if (shift < 0 || shift >= n) {
        for (int k = 0; k < n * NUS + 1; ++k) ws[k] = 0;
    } else if (shift > 0) {
        memmove(ws, ws + shift * NUS, (n - shift) * NUS * sizeof(int));
        for (int i = n - shift; i < n; ++i)
            for (int j = 0; j < NUS; ++j) ws[i * NUS + j] = ws[(n - shift - 1) * NUS + j];
    }
    const double *lam = in + NXS + FR_NP + NW_;
    if (linearise(n, w0, p, lam, L, iw, d + W_CAS)) { info[0] = 4; return 4; }
    for (int k = 0; k < NL; ++k)
        if (!isfinite(L[k])) { info[0] = 3; return 3; }
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < NUS; ++j) {
            double v = w0[u_at(i) + j];
            /* the guess is in the box up to round-off: the QP's bounds stay consistent */
            ubar[i * NUS + j] = v > UHI[j] ? UHI[j] : (v < ULO[j] ? ULO[j] : v);
        }
    /* a free input outside the box by less than this, or a multiplier of the wrong sign by
       less than this, does not change the working set (round-off of the Riccati solve) */
    const double tol_p = 1e-9, tol_d = 1e-9;
    double mu = 0.0, s = 0.0;
    int it = 0, status = 1, best_inf = n * NUS + 1, piv = PIV_MAX;
    /* the backward pass starts at stage top: the stages above it kept their working set since the
       last pass, and a stage's step depends only on its own data, its working set and the stages
       after it, so their results in the workspace are those a full pass would compute again */
    int top = n - 1;
    while (it < FR_MAXIT) {
        ++it;
        int st = riccati(n, top, L, ubar, ws, d, &mu, &s);
        top = 0;
        if (st) { status = st; break; }
        /* the infeasible indices of the working set: a free input outside the box, a fixed one
           whose multiplier has the wrong sign; block pivoting changes all of them, and when their
           number has not dropped for PIV_MAX iterations only the last one (Murty's least-index
           rule, Júdice & Pires 1994), which cannot cycle */
        int n_inf = 0, last = -1;
        for (int pass = 0; pass < 2; ++pass) {
            int single = pass == 1 && n_inf >= best_inf && piv == 0;
            if (pass == 1) {
                if (n_inf == 0) break;
                if (n_inf < best_inf) { best_inf = n_inf; piv = PIV_MAX; }
                else if (piv > 0) --piv;
            }
            for (int idx = NUS; idx < n * NUS; ++idx) { /* stage 0 is solved exactly inside riccati() */
                int i = idx / NUS, j = idx % NUS;
                int st = proposed(n, d, ubar, ws, i, j, tol_p, tol_d);
                if (st == ws[idx]) continue;
                if (pass == 0) { ++n_inf; last = idx; }
                else if (!single || idx == last) {
                    ws[idx] = st;
                    if (i > top) top = i;
                }
            }
        }
        int changed = n_inf > 0;
#ifdef FR_DEBUG
        fprintf(stderr, "it %d n_inf %d last %d row %d mu %g ws0 %d %d %d %d\n", it, n_inf, last,
                ws[n * NUS], mu, ws[0], ws[1], ws[2], ws[3]);
#endif
        if (!changed) { status = 0; break; }
    }
    info[1] = it;
#if FR_HAS_ROW
    if (!status) {
        /* the set settled; the row must hold (it cannot when every input it involves is fixed) */
        double lhs = 0.0, b = -L[O_ROW + NUS];
        const double *du0 = d + W_DU;
        for (int j = 0; j < NUS; ++j) lhs += L[O_ROW + j] * du0[j];
        if (lhs - s > b + 1e-7 * (1.0 + fabs(b))) status = 1;
    }
#endif
    if (status) { info[0] = status; return status; }
    /* w* = w0 + Δw, fixed inputs exactly on their bound */
    memcpy(ws_w, w0, NW_ * sizeof(double));
    const double *dx = d + W_DX, *du = d + W_DU;
    for (int i = 1; i <= n; ++i)
        for (int r = 0; r < NXS; ++r) ws_w[x_at(i) + r] += dx[i * NXS + r];
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < NUS; ++j) {
            int sj = ws[i * NUS + j];
            ws_w[u_at(i) + j] = sj > 0 ? UHI[j] : (sj < 0 ? ULO[j] : ubar[i * NUS + j] + du[i * NUS + j]);
        }
#if FR_NS
    ws_w[FR_SLACK_AT] = s > 0.0 ? s : 0.0;
#endif
    memcpy(out, ws_w, NW_ * sizeof(double));
    if (finish(n, ws_w, p, out + NW_, iw, d + W_CAS)) { info[0] = 4; return 4; }
    if (certify(n, x0, p, ws_w, out + NW_ + FR_NOUT, iw, d + W_CAS)) { info[0] = 4; return 4; }
    memcpy(out, ws_w, NW_ * sizeof(double));
    out[NW_ + FR_NOUT + 6] = mu;
    for (int k = 0; k < NW_ + FR_NOUT + 7; ++k) /* scale may be NaN (no projection) */
        if (k != NW_ + FR_NOUT + 5 && !isfinite(out[k])) { info[0] = 3; return 3; }
    return 0;
}
