// Native kernel of the LNN's closed-form acceleration and its hand-derived adjoint.
//
// Why: at the agent's batch of 64 with 64-wide networks, the pure-torch fast path
// (physmbrl/models/lnn.py, _fast_forward / _fast_backward) spends about two thirds of its
// time in per-op overhead of ~300 small tensor ops.  This file computes exactly the same
// quantities, line for line, with the matrix products on torch's BLAS (at::mm) and every
// elementwise and n x n step fused into plain loops, so that one acceleration costs a
// dozen BLAS calls and a handful of passes over the data.
//
// Two things differ from the Python version only in layout, not in math:
//  - the L-net's forward pass and its JVP share each matrix product: the rows [h; dh] are
//    stacked into one (2B, H) matrix, and so are their adjoints [zbar; ebar];
//  - M^{-1} r is a forward/back substitution on L per sample (n is small).
//
// Parameters arrive in the order of LNN.l_net.parameters() then LNN.v_net.parameters():
// W_0, b_0, ..., W_K, b_K of each net (W as (out, in)).
#include <torch/extension.h>

#include <cmath>
#include <vector>

namespace {

using at::Tensor;

struct Config {
  int64_t n, n_p, n_r, K, P;
  double eps;
  std::vector<int64_t> pri, rev, flat, prow, pcol;  // flat[p] = prow[p] * n + pcol[p]

  Config(int64_t n_, std::vector<int64_t> pri_, std::vector<int64_t> rev_, int64_t K_, double eps_,
         std::vector<int64_t> prow_, std::vector<int64_t> pcol_)
      : n(n_), n_p((int64_t)pri_.size()), n_r((int64_t)rev_.size()), K(K_),
        P((int64_t)prow_.size()), eps(eps_), pri(std::move(pri_)), rev(std::move(rev_)),
        prow(std::move(prow_)), pcol(std::move(pcol_)) {
    TORCH_CHECK(prow.size() == pcol.size(), "prow/pcol length mismatch");
    TORCH_CHECK(P == n * (n + 1) / 2, "expected n(n+1)/2 Cholesky entries");
    for (int64_t p = 0; p < P; ++p) {
      TORCH_CHECK((p < n) == (prow[p] == pcol[p]), "Cholesky entries must list the diagonal first");
      flat.push_back(prow[p] * n + pcol[p]);
    }
  }
};

// Intermediate tensors of one forward, kept on the C++ side until its backward: handing
// ~90 tensors to Python (save_for_backward) and back cost more than the arithmetic.
struct SavedTensors {
  std::vector<Tensor> t;
};

template <typename T>
inline T sigm(T z) { return T(1) / (T(1) + std::exp(-z)); }
template <typename T>
inline T softplus(T z) { return z > T(20) ? z : std::log1p(std::exp(z)); }  // torch's beta=1, threshold=20

// Saved-tensor layout (forward output after q''):
enum Saved { V = 0, CS, GCS, OUT, DOUT, SO, GD, GATH, COT, LMAT, LDMAT, U, W, QDD, FIXED };
// then hd[0..K] (K+1), sig[K], es[K], gl[K], al[K], hVs[K], sigV[K], gVl[K], aVl[K]

// Solve (L L^T) x = r for one sample; L row-major n x n lower triangular.
template <typename T>
inline void chol_solve(const T* L, const T* r, T* x, int64_t n) {
  T y[16];
  for (int64_t i = 0; i < n; ++i) {
    T acc = r[i];
    for (int64_t j = 0; j < i; ++j) acc -= L[i * n + j] * y[j];
    y[i] = acc / L[i * n + i];
  }
  for (int64_t i = n - 1; i >= 0; --i) {
    T acc = y[i];
    for (int64_t j = i + 1; j < n; ++j) acc -= L[j * n + i] * x[j];
    x[i] = acc / L[i * n + i];
  }
}

template <typename T>
std::vector<Tensor> forward_impl(const Config& c, const Tensor& q_, const Tensor& v_, const Tensor& tau_,
                                 const std::vector<Tensor>& prm) {
  const int64_t B = q_.size(0), n = c.n, np_ = c.n_p, nr = c.n_r, K = c.K, NP = c.P;
  const int64_t nin = np_ + 2 * nr;
  TORCH_CHECK(n <= 16, "the native LNN kernel supports at most 16 joints");
  Tensor q = q_.contiguous(), v = v_.contiguous(), tau = tau_.contiguous();
  auto opt = q.options();
  auto lW = [&](int64_t l) -> const Tensor& { return prm[2 * l]; };
  auto lb = [&](int64_t l) -> const Tensor& { return prm[2 * l + 1]; };
  auto vW = [&](int64_t l) -> const Tensor& { return prm[2 * (K + 1) + 2 * l]; };
  auto vb = [&](int64_t l) -> const Tensor& { return prm[2 * (K + 1) + 2 * l + 1]; };
  const T* qp = q.data_ptr<T>();
  const T* vp = v.data_ptr<T>();
  const T* tp = tau.data_ptr<T>();

  // x = [q_p, cos q_r, sin q_r], dx = [v_p, -sin q_r v_r, cos q_r v_r], stacked (2B, nin)
  Tensor hd0 = at::empty({2 * B, nin}, opt);
  Tensor cs = at::empty({2, B, nr}, opt);
  {
    T *x = hd0.data_ptr<T>(), *dx = x + B * nin, *cc = cs.data_ptr<T>(), *ss = cc + B * nr;
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) {
        x[b * nin + i] = qp[b * n + c.pri[i]];
        dx[b * nin + i] = vp[b * n + c.pri[i]];
      }
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c.rev[r];
        const T co = std::cos(qp[b * n + j]), si = std::sin(qp[b * n + j]), vj = vp[b * n + j];
        x[b * nin + np_ + r] = co;
        x[b * nin + np_ + nr + r] = si;
        dx[b * nin + np_ + r] = -si * vj;
        dx[b * nin + np_ + nr + r] = co * vj;
        cc[b * nr + r] = co;
        ss[b * nr + r] = si;
      }
    }
  }
  // L-net hidden layers on [h; dh]: z = h W^T + b, e = dh W^T, sg = sig(z), h' = sp(z), dh' = sg e
  std::vector<Tensor> hd{hd0}, sig, es;
  // (the transcendental functions on torch's vectorised kernels, the rest fused)
  for (int64_t l = 0; l < K; ++l) {
    Tensor Z = at::mm(hd.back(), lW(l).t());
    const int64_t H = Z.size(1);
    Tensor zt = at::add(Z.narrow(0, 0, B), lb(l));
    Tensor sg = at::sigmoid(zt);
    Tensor nxt = at::empty({2 * B, H}, opt);
    Tensor top = nxt.narrow(0, 0, B), bot = nxt.narrow(0, B, B);
    at::softplus_out(top, zt, 1, 20);
    at::mul_out(bot, sg, Z.narrow(0, B, B));
    es.push_back(Z.narrow(0, B, B));
    sig.push_back(sg);
    hd.push_back(nxt);
  }
  // Output layer -> (lp, ldot) -> L, Ldot; u = L^T v, w = Ldot^T v, Mdv = Ldot u + L w,
  // gath_p = v_i u_j at entry p = (i, j), cot = gd * gath
  Tensor OD = at::mm(hd.back(), lW(K).t());
  Tensor out = at::empty({B, NP}, opt), so = at::zeros({B, NP}, opt), gd = at::empty({B, NP}, opt);
  Tensor gath = at::empty({B, NP}, opt), cot = at::empty({B, NP}, opt);
  Tensor Lm = at::zeros({B, n, n}, opt), Ldm = at::zeros({B, n, n}, opt);
  Tensor u = at::empty({B, n}, opt), w = at::empty({B, n}, opt), qdd = at::empty({B, n}, opt);
  Tensor Mdv = at::empty({B, n}, opt);
  {
    const T *od = OD.data_ptr<T>(), *dod = od + B * NP, *bias = lb(K).template data_ptr<T>();
    T *o = out.data_ptr<T>(), *sp = so.data_ptr<T>(), *g = gd.data_ptr<T>(), *ga = gath.data_ptr<T>(),
      *ct = cot.data_ptr<T>(), *L = Lm.data_ptr<T>(), *Ld = Ldm.data_ptr<T>(), *up = u.data_ptr<T>(),
      *wp = w.data_ptr<T>(), *mp = Mdv.data_ptr<T>();
    const T eps = (T)c.eps;
    for (int64_t b = 0; b < B; ++b) {
      T* Lb = L + b * n * n;
      T* Ldb = Ld + b * n * n;
      const T* vb_ = vp + b * n;
      for (int64_t p = 0; p < NP; ++p) {
        const int64_t i = b * NP + p;
        const T ov = od[i] + bias[p];
        o[i] = ov;
        T lp, gg;
        if (p < n) {
          const T s = sigm(ov);
          sp[i] = s;
          lp = softplus(ov) + eps;
          gg = s;
        } else {
          lp = ov;
          gg = T(1);
        }
        g[i] = gg;
        Lb[c.flat[p]] = lp;
        Ldb[c.flat[p]] = gg * dod[i];
      }
      T* ub = up + b * n;
      T* wb = wp + b * n;
      for (int64_t i = 0; i < n; ++i) {
        T su = 0, sw = 0;
        for (int64_t k = i; k < n; ++k) {
          su += Lb[k * n + i] * vb_[k];
          sw += Ldb[k * n + i] * vb_[k];
        }
        ub[i] = su;
        wb[i] = sw;
      }
      for (int64_t i = 0; i < n; ++i) {
        T acc = 0;
        for (int64_t k = 0; k <= i; ++k) acc += Ldb[i * n + k] * ub[k] + Lb[i * n + k] * wb[k];
        mp[b * n + i] = acc;
      }
      for (int64_t p = 0; p < NP; ++p) {
        const int64_t i = b * NP + p;
        ga[i] = vb_[c.prow[p]] * ub[c.pcol[p]];
        ct[i] = g[i] * ga[i];
      }
    }
  }
  // L-net reverse pass with cotangent cot: g_K = cot W_K, a_l = g_l * sig_l, g_{l-1} = a_l W_l
  std::vector<Tensor> gl(K), al(K);
  Tensor g = at::mm(cot, lW(K));
  for (int64_t l = K - 1; l >= 0; --l) {
    gl[l] = g;
    al[l] = g * sig[l];
    g = at::mm(al[l], lW(l));
  }
  Tensor gxL = g;
  // V-net hidden layers (V itself is not needed) and reverse pass with cotangent W_K
  std::vector<Tensor> hVs{hd0.narrow(0, 0, B)}, sigV, gVl(K), aVl(K);
  for (int64_t l = 0; l < K; ++l) {
    Tensor Z = at::addmm(vb(l), hVs.back(), vW(l).t());
    sigV.push_back(at::sigmoid(Z));
    if (l < K - 1) hVs.push_back(at::softplus(Z, 1, 20));
  }
  g = vW(K).expand({B, vW(K).size(1)}).contiguous();
  for (int64_t l = K - 1; l >= 0; --l) {
    gVl[l] = g;
    aVl[l] = g * sigV[l];
    g = at::mm(aVl[l], vW(l));
  }
  // gq = d(v^T M v / 2 - V)/dq via x(q); rhs = tau + gq - Mdv; q'' = (L L^T)^{-1} rhs
  Tensor gcs = at::empty({2, B, nr}, opt);
  {
    const T *gL = gxL.data_ptr<T>(), *gV = g.data_ptr<T>(), *cc = cs.data_ptr<T>(), *ss = cc + B * nr,
            *L = Lm.data_ptr<T>(), *mp = Mdv.data_ptr<T>();
    T *gc = gcs.data_ptr<T>(), *gs = gc + B * nr, *qd = qdd.data_ptr<T>();
    T rhs[16];
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) rhs[c.pri[i]] = gL[b * nin + i] - gV[b * nin + i];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t ic = b * nin + np_ + r, is = ic + nr, k = b * nr + r;
        gc[k] = gL[ic] - gV[ic];
        gs[k] = gL[is] - gV[is];
        rhs[c.rev[r]] = cc[k] * gs[k] - ss[k] * gc[k];
      }
      for (int64_t i = 0; i < n; ++i) rhs[i] += tp[b * n + i] - mp[b * n + i];
      chol_solve(L + b * n * n, rhs, qd + b * n, n);
    }
  }
  std::vector<Tensor> res{qdd, v, cs, gcs, out, OD.narrow(0, B, B), so, gd, gath, cot, Lm, Ldm, u, w, qdd};
  for (auto* vec : {&hd, &sig, &es, &gl, &al, &hVs, &sigV, &gVl, &aVl})
    for (auto& t : *vec) res.push_back(t);
  return res;
}

template <typename T>
std::vector<Tensor> backward_impl(const Config& c, const Tensor& gbar_, const std::vector<Tensor>& sv,
                                  const std::vector<Tensor>& prm, bool wgrad) {
  const int64_t n = c.n, np_ = c.n_p, nr = c.n_r, K = c.K, NP = c.P, nin = np_ + 2 * nr;
  const Tensor& v = sv[V];
  const int64_t B = v.size(0);
  auto opt = v.options();
  Tensor gbar = gbar_.contiguous();
  auto lW = [&](int64_t l) -> const Tensor& { return prm[2 * l]; };
  auto vW = [&](int64_t l) -> const Tensor& { return prm[2 * (K + 1) + 2 * l]; };
  const int64_t o0 = FIXED;
  auto hd = [&](int64_t l) -> const Tensor& { return sv[o0 + l]; };
  auto sig = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + l]; };
  auto es = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + K + l]; };
  auto gl = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 2 * K + l]; };
  auto al = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 3 * K + l]; };
  auto hVs = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 4 * K + l]; };
  auto sigV = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 5 * K + l]; };
  auto gVl = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 6 * K + l]; };
  auto aVl = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 7 * K + l]; };
  const T *vp = v.data_ptr<T>(), *cc = sv[CS].data_ptr<T>(), *ss = cc + B * nr, *gc = sv[GCS].data_ptr<T>(),
          *gs = gc + B * nr, *L = sv[LMAT].data_ptr<T>(), *Ld = sv[LDMAT].data_ptr<T>(),
          *qd = sv[QDD].data_ptr<T>(), *gp = gbar.data_ptr<T>();

  // rhs-bar = M^{-1} gbar; Lbar = ((A + A^T) L), A = -rb qdd^T; gx = d/dx of (gxL - gV)
  Tensor rb = at::empty({B, n}, opt), Lbar = at::empty({B, n, n}, opt), gx = at::empty({B, nin}, opt);
  Tensor csbar = at::empty({2, B, nr}, opt);
  {
    T *r = rb.data_ptr<T>(), *Lbp = Lbar.data_ptr<T>(), *gxp = gx.data_ptr<T>(), *cb = csbar.data_ptr<T>(),
      *sb = cb + B * nr;
    for (int64_t b = 0; b < B; ++b) {
      T* rr = r + b * n;
      const T* Lb = L + b * n * n;
      const T* qb = qd + b * n;
      chol_solve(Lb, gp + b * n, rr, n);
      T* Lo = Lbp + b * n * n;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < n; ++j) {
          T acc = 0;
          for (int64_t k = j; k < n; ++k) acc += -(rr[i] * qb[k] + rr[k] * qb[i]) * Lb[k * n + j];
          Lo[i * n + j] = acc;
        }
      for (int64_t i = 0; i < np_; ++i) gxp[b * nin + i] = rr[c.pri[i]];
      for (int64_t q = 0; q < nr; ++q) {
        const int64_t k = b * nr + q;
        const T gqr = rr[c.rev[q]];
        gxp[b * nin + np_ + q] = -ss[k] * gqr;
        gxp[b * nin + np_ + nr + q] = cc[k] * gqr;
        cb[k] = gs[k] * gqr;
        sb[k] = -gc[k] * gqr;
      }
    }
  }
  std::vector<Tensor> gW(2 * (K + 1)), gVW(2 * (K + 1));
  // V-net reverse chain adjoint (g = -gx), then its forward chain
  std::vector<Tensor> sigVbar(K);
  Tensor g = -gx;
  for (int64_t l = 0; l < K; ++l) {
    if (wgrad) gVW[2 * l] = at::mm(aVl(l).t(), g);
    Tensor abar = at::mm(g, vW(l).t());
    sigVbar[l] = abar * gVl(l);
    g = abar * sigV(l);
  }
  if (wgrad) gVW[2 * K] = g.sum(0, true);
  Tensor hbar;
  for (int64_t l = K - 1; l >= 0; --l) {
    const Tensor& sgt = sigV(l);
    const int64_t H = sgt.size(1);
    Tensor zbar = at::empty({B, H}, opt);
    const T *s = sgt.data_ptr<T>(), *sb = sigVbar[l].data_ptr<T>(), *hb = hbar.defined() ? hbar.data_ptr<T>() : nullptr;
    T* zb = zbar.data_ptr<T>();
    for (int64_t i = 0; i < B * H; ++i) {
      T val = sb[i] * s[i] * (T(1) - s[i]);
      if (hb) val += hb[i] * s[i];
      zb[i] = val;
    }
    if (wgrad) {
      gVW[2 * l] = gVW[2 * l] + at::mm(zbar.t(), hVs(l));
      gVW[2 * l + 1] = zbar.sum(0);
    }
    hbar = at::mm(zbar, vW(l));
  }
  Tensor xbar = hbar;
  // L-net reverse chain adjoint (g = gx)
  std::vector<Tensor> sigbar(K);
  g = gx;
  for (int64_t l = 0; l < K; ++l) {
    if (wgrad) gW[2 * l] = at::mm(al(l).t(), g);
    Tensor abar = at::mm(g, lW(l).t());
    sigbar[l] = abar * gl(l);
    g = abar * sig(l);
  }
  if (wgrad) gW[2 * K] = at::mm(sv[COT].t(), g);
  Tensor cotbar = at::mm(g, lW(K).t());
  // n x n algebra: back through cot = gd * gath, Mdv = Ld u + L w, u = L^T v, w = Ld^T v,
  // L = mat(lp), Ld = mat(ldot), lp/gd/ldot from out/dout -> OB = [outbar; doutbar]
  Tensor OB = at::empty({2 * B, NP}, opt), vbar = at::empty({B, n}, opt);
  {
    const T *cbp = cotbar.data_ptr<T>(), *ga = sv[GATH].data_ptr<T>(), *gd = sv[GD].data_ptr<T>(),
            *up = sv[U].data_ptr<T>(), *wp = sv[W].data_ptr<T>(), *dout = sv[DOUT].data_ptr<T>(),
            *so = sv[SO].data_ptr<T>(), *r = rb.data_ptr<T>();
    T *ob = OB.data_ptr<T>(), *dob = ob + B * NP, *vbp = vbar.data_ptr<T>(), *Lbp = Lbar.data_ptr<T>();
    T Nb[256], Ldb[256], ub[16], wb[16], Mb[16];
    for (int64_t b = 0; b < B; ++b) {
      const T *vb_ = vp + b * n, *u = up + b * n, *w = wp + b * n, *Lb = L + b * n * n, *Ldm = Ld + b * n * n;
      T* Lo = Lbp + b * n * n;
      T* vo = vbp + b * n;
      for (int64_t k = 0; k < n * n; ++k) Nb[k] = 0;
      for (int64_t p = 0; p < NP; ++p) Nb[c.flat[p]] = cbp[b * NP + p] * gd[b * NP + p];
      for (int64_t i = 0; i < n; ++i) Mb[i] = -r[b * n + i];
      for (int64_t i = 0; i < n; ++i) {
        T a = 0, ubv = 0, wbv = 0;
        for (int64_t j = 0; j < n; ++j) {
          a += Nb[i * n + j] * u[j];
          ubv += Nb[j * n + i] * vb_[j] + Ldm[j * n + i] * Mb[j];
          wbv += Lb[j * n + i] * Mb[j];
        }
        vo[i] = a;
        ub[i] = ubv;
        wb[i] = wbv;
      }
      for (int64_t i = 0; i < n; ++i) {
        T a = 0;
        for (int64_t j = 0; j < n; ++j) {
          Lo[i * n + j] += Mb[i] * w[j] + vb_[i] * ub[j];
          Ldb[i * n + j] = Mb[i] * u[j] + vb_[i] * wb[j];
          a += Lb[i * n + j] * ub[j] + Ldm[i * n + j] * wb[j];
        }
        vo[i] += a;
      }
      for (int64_t p = 0; p < NP; ++p) {
        const int64_t i = b * NP + p;
        const T lpbar = Lo[c.flat[p]], ldbar = Ldb[c.flat[p]];
        const T gdbar = cbp[i] * ga[i] + ldbar * dout[i];
        dob[i] = ldbar * gd[i];
        ob[i] = p < n ? (lpbar + gdbar * (T(1) - so[i])) * so[i] : lpbar;
      }
    }
  }
  // output layer and hidden layers of the L-net, on stacked [zbar; ebar]
  if (wgrad) {
    gW[2 * K] = gW[2 * K] + at::mm(OB.t(), hd(K));
    gW[2 * K + 1] = OB.narrow(0, 0, B).sum(0);
  }
  Tensor HD = at::mm(OB, lW(K));
  for (int64_t l = K - 1; l >= 0; --l) {
    const int64_t H = sig(l).size(1);
    Tensor ZE = at::empty({2 * B, H}, opt);
    const T *s = sig(l).template data_ptr<T>(), *e = es(l).template data_ptr<T>(), *sb = sigbar[l].data_ptr<T>(),
            *hb = HD.data_ptr<T>(), *db = hb + B * H;
    T *zb = ZE.data_ptr<T>(), *eb = zb + B * H;
    for (int64_t i = 0; i < B * H; ++i) {
      const T sgv = s[i];
      const T sbv = sb[i] + db[i] * e[i];
      eb[i] = db[i] * sgv;
      zb[i] = hb[i] * sgv + sbv * sgv * (T(1) - sgv);
    }
    if (wgrad) {
      gW[2 * l] = gW[2 * l] + at::mm(ZE.t(), hd(l));
      gW[2 * l + 1] = ZE.narrow(0, 0, B).sum(0);
    }
    HD = at::mm(ZE, lW(l));
  }
  // back through x(q), dx(q, v)
  Tensor qbar = at::empty({B, n}, opt);
  {
    const T *xb = xbar.data_ptr<T>(), *hb = HD.data_ptr<T>(), *db = hb + B * nin, *cb = csbar.data_ptr<T>(),
            *sb = cb + B * nr;
    T *qb = qbar.data_ptr<T>(), *vb_ = vbar.data_ptr<T>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) {
        const int64_t j = c.pri[i], k = b * nin + i;
        qb[b * n + j] = xb[k] + hb[k];
        vb_[b * n + j] += db[k];
      }
      for (int64_t q = 0; q < nr; ++q) {
        const int64_t j = c.rev[q], k = b * nr + q, ic = b * nin + np_ + q, is = ic + nr;
        const T vr = vp[b * n + j], co = cc[k], si = ss[k];
        const T xc = xb[ic] + hb[ic], xs = xb[is] + hb[is], dc = db[ic], ds = db[is];
        const T cbar = cb[k] + xc + ds * vr, sbar = sb[k] + xs - dc * vr;
        qb[b * n + j] = co * sbar - si * cbar;
        vb_[b * n + j] += co * ds - si * dc;
      }
    }
  }
  std::vector<Tensor> res{qbar, vbar, rb};
  for (int64_t l = 0; l <= K; ++l) {
    res.push_back(wgrad ? gW[2 * l] : Tensor());
    res.push_back(wgrad ? gW[2 * l + 1] : Tensor());
  }
  for (int64_t l = 0; l <= K; ++l) {
    res.push_back(wgrad ? gVW[2 * l] : Tensor());
    res.push_back(Tensor());
  }
  if (wgrad)
    for (int64_t l = 0; l < K; ++l) res[3 + 2 * (K + 1) + 2 * l + 1] = gVW[2 * l + 1];
  return res;
}

void check_inputs(const Config& c, const Tensor& q, const std::vector<Tensor>& prm) {
  TORCH_CHECK(q.device().is_cpu(), "the native LNN kernel runs on CPU tensors only");
  TORCH_CHECK(q.dim() == 2 && q.size(1) == c.n, "q must be (B, n)");
  TORCH_CHECK(q.scalar_type() == at::kDouble || q.scalar_type() == at::kFloat, "float32 or float64 only");
  TORCH_CHECK((int64_t)prm.size() == 4 * (c.K + 1), "expected the L-net and V-net parameters");
  for (const auto& p : prm) TORCH_CHECK(p.is_contiguous() && p.scalar_type() == q.scalar_type(), "parameters must be contiguous and of q's dtype");
}

std::vector<Tensor> forward(const Config& c, const Tensor& q, const Tensor& v, const Tensor& tau,
                            const std::vector<Tensor>& prm) {
  check_inputs(c, q, prm);
  at::NoGradGuard ng;
  if (q.scalar_type() == at::kDouble) return forward_impl<double>(c, q, v, tau, prm);
  return forward_impl<float>(c, q, v, tau, prm);
}

std::vector<Tensor> backward(const Config& c, const Tensor& gbar, const std::vector<Tensor>& saved,
                             const std::vector<Tensor>& prm, bool wgrad) {
  at::NoGradGuard ng;
  if (gbar.scalar_type() == at::kDouble) return backward_impl<double>(c, gbar, saved, prm, wgrad);
  return backward_impl<float>(c, gbar, saved, prm, wgrad);
}


// ---------------------------------------------------------------------------------------
// One Ralston RK2 step in observation space (LNN.forward): obs, action -> next obs.
// obs = [q_prismatic, (cos q_r, sin q_r) interleaved, v]; tau = clip(a, -1, 1) B^T.
// ---------------------------------------------------------------------------------------
constexpr double RALSTON_ALPHA = 2.0 / 3.0;

std::vector<Tensor> step_forward(const Config& c, const Tensor& obs_, const Tensor& action_, const Tensor& BT,
                                 double dt, const std::vector<Tensor>& prm) {
  at::NoGradGuard ng;
  Tensor obs = obs_.contiguous(), action = action_.contiguous();
  const int64_t B = obs.size(0), n = c.n, np_ = c.n_p, nr = c.n_r, od = np_ + 2 * nr + n;
  TORCH_CHECK(obs.device().is_cpu() && action.device().is_cpu(), "the native LNN kernel runs on CPU tensors only");
  TORCH_CHECK(obs.dim() == 2 && obs.size(1) == od, "obs must be (B, ", od, ")");
  TORCH_CHECK(action.dim() == 2 && action.size(0) == B && action.size(1) == BT.size(0),
              "action must be (B, ", BT.size(0), ")");
  TORCH_CHECK(action.scalar_type() == obs.scalar_type(), "obs and action must have the same dtype");
  // q, v from the observation; tau from the clipped action
  Tensor q = at::empty({B, n}, obs.options()), v = obs.narrow(1, np_ + 2 * nr, n).contiguous();
  Tensor tau = at::matmul(action.clamp(-1.0, 1.0), BT);
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_q", [&] {
    const scalar_t* o = obs.data_ptr<scalar_t>();
    scalar_t* qp = q.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) qp[b * n + c.pri[i]] = o[b * od + i];
      for (int64_t r = 0; r < nr; ++r)
        qp[b * n + c.rev[r]] = std::atan2(o[b * od + np_ + 2 * r + 1], o[b * od + np_ + 2 * r]);
    }
  });
  const double al = RALSTON_ALPHA, w2 = 1.0 / (2.0 * al), w1 = 1.0 - w2;
  std::vector<Tensor> f1 = forward(c, q, v, tau, prm);  // checks the parameters
  Tensor a1 = f1[0];
  Tensor q2 = q + (al * dt) * v, v2 = v + (al * dt) * a1;
  std::vector<Tensor> f2 = forward(c, q2, v2, tau, prm);
  Tensor a2 = f2[0];
  Tensor qn = q + dt * (w1 * v + w2 * v2);
  Tensor vn = v + dt * (w1 * a1 + w2 * a2);
  Tensor out = at::empty({B, od}, obs.options());
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_obs", [&] {
    const scalar_t *qp = qn.data_ptr<scalar_t>(), *vp = vn.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) o[b * od + i] = qp[b * n + c.pri[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const scalar_t a = qp[b * n + c.rev[r]];
        o[b * od + np_ + 2 * r] = std::cos(a);
        o[b * od + np_ + 2 * r + 1] = std::sin(a);
      }
      for (int64_t i = 0; i < n; ++i) o[b * od + np_ + 2 * nr + i] = vp[b * n + i];
    }
  });
  // [out, obs, action, qn, n1, *saved1, *saved2]
  std::vector<Tensor> res{out, obs, action, qn, at::empty({(int64_t)f1.size() - 1}, at::kLong)};
  res.insert(res.end(), f1.begin() + 1, f1.end());
  res.insert(res.end(), f2.begin() + 1, f2.end());
  return res;
}

// Gradients of (obs, action, *params) from the next observation's gradient.
std::vector<Tensor> step_backward(const Config& c, const Tensor& gout_, const std::vector<Tensor>& sv,
                                  const Tensor& BT, double dt, const std::vector<Tensor>& prm, bool wgrad) {
  at::NoGradGuard ng;
  Tensor gout = gout_.contiguous();
  const Tensor &obs = sv[0], &action = sv[1], &qn = sv[2];
  const int64_t ns = sv[3].size(0);
  std::vector<Tensor> s1(sv.begin() + 4, sv.begin() + 4 + ns), s2(sv.begin() + 4 + ns, sv.end());
  const int64_t B = obs.size(0), n = c.n, np_ = c.n_p, nr = c.n_r, od = np_ + 2 * nr + n;
  const double al = RALSTON_ALPHA, w2 = 1.0 / (2.0 * al), w1 = 1.0 - w2;
  Tensor qnbar = at::empty({B, n}, obs.options());
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_qnbar", [&] {
    const scalar_t *g = gout.data_ptr<scalar_t>(), *qp = qn.data_ptr<scalar_t>();
    scalar_t* qb = qnbar.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) qb[b * n + c.pri[i]] = g[b * od + i];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c.rev[r];
        const scalar_t a = qp[b * n + j];
        qb[b * n + j] = -std::sin(a) * g[b * od + np_ + 2 * r] + std::cos(a) * g[b * od + np_ + 2 * r + 1];
      }
    }
  });
  Tensor vnbar = gout.narrow(1, np_ + 2 * nr, n);
  // q' = q + h (w1 v + w2 v2), v' = v + h (w1 a1 + w2 a2); q2 = q + al h v, v2 = v + al h a1
  Tensor a2bar = (dt * w2) * vnbar;
  std::vector<Tensor> g2 = backward(c, a2bar, s2, prm, wgrad);
  Tensor qbar = qnbar + g2[0];
  Tensor v2bar = (dt * w2) * qnbar + g2[1];
  Tensor vbar = vnbar + (dt * w1) * qnbar + (al * dt) * g2[0] + v2bar;
  Tensor a1bar = (dt * w1) * vnbar + (al * dt) * v2bar;
  std::vector<Tensor> g1 = backward(c, a1bar, s1, prm, wgrad);
  qbar = qbar + g1[0];
  vbar = vbar + g1[1];
  Tensor taubar = g1[2] + g2[2];
  Tensor abar = at::matmul(taubar, BT.t()) * at::logical_and(action >= -1.0, action <= 1.0);
  Tensor obsbar = at::empty({B, od}, obs.options());
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_obsbar", [&] {
    const scalar_t *o = obs.data_ptr<scalar_t>(), *qb = qbar.data_ptr<scalar_t>();
    const Tensor vc = vbar.contiguous();
    const scalar_t* vb_ = vc.data_ptr<scalar_t>();
    scalar_t* ob = obsbar.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) ob[b * od + i] = qb[b * n + c.pri[i]];
      for (int64_t r = 0; r < nr; ++r) {  // q_r = atan2(s, c)
        const scalar_t co = o[b * od + np_ + 2 * r], si = o[b * od + np_ + 2 * r + 1];
        const scalar_t rr = co * co + si * si, g = qb[b * n + c.rev[r]];
        ob[b * od + np_ + 2 * r] = -si / rr * g;
        ob[b * od + np_ + 2 * r + 1] = co / rr * g;
      }
      for (int64_t i = 0; i < n; ++i) ob[b * od + np_ + 2 * nr + i] = vb_[b * n + i];
    }
  });
  std::vector<Tensor> res{obsbar, abar};
  for (size_t i = 3; i < g1.size(); ++i) {
    if (g1[i].defined() && g2[i].defined()) res.push_back(g1[i] + g2[i]);
    else res.push_back(Tensor());
  }
  return res;
}

// ---------------------------------------------------------------------------------------
// A whole imagined rollout of behaviour learning: the tanh-Gaussian actor (a ReLU MLP) and
// the LNN step, T times, forward and adjoint (actor weights only; the LNN is frozen there).
// Same expressions as physmbrl.agents.mbrl.Actor.sample and MBRLAgent.imagine.
// ---------------------------------------------------------------------------------------
constexpr double LOG_SQRT_2PI = 0.91893853320467274178;  // 0.5 * log(2 pi)

struct ImagineSaved {
  std::vector<Tensor> S;                      // s_0 .. s_T
  std::vector<std::vector<Tensor>> act;       // per step: h_1..h_{K-1}, raw, std, a, one_m, c
  std::vector<SavedTensors> dyn;              // per step: the LNN step's intermediates
};

std::tuple<Tensor, Tensor, ImagineSaved> imagine_forward(const Config& c, const Tensor& s0, const Tensor& eps,
                                                         const Tensor& BT, double dt, const std::vector<Tensor>& aprm,
                                                         const std::vector<Tensor>& lprm, double lo, double hi) {
  at::NoGradGuard ng;
  const int64_t T = eps.size(0), m = eps.size(2), KA = (int64_t)aprm.size() / 2;
  ImagineSaved sv;
  sv.S.push_back(s0.contiguous());
  std::vector<Tensor> logps;
  for (int64_t t = 0; t < T; ++t) {
    const Tensor& s = sv.S.back();
    const Tensor e = eps[t];
    std::vector<Tensor> st;
    Tensor h = s;
    for (int64_t l = 0; l < KA - 1; ++l) {
      h = at::addmm(aprm[2 * l + 1], h, aprm[2 * l].t()).relu_();
      st.push_back(h);
    }
    Tensor out = at::addmm(aprm[2 * KA - 1], h, aprm[2 * KA - 2].t());
    Tensor mu = out.narrow(1, 0, m), raw = out.narrow(1, m, m);
    Tensor log_std = raw.clamp(lo, hi);
    Tensor stdv = log_std.exp();
    Tensor a = at::tanh(at::addcmul(mu, stdv, e));
    Tensor one_m = 1.0 - a.square();
    Tensor cl = one_m.clamp_min(1e-6);
    Tensor logp = (-0.5 * e.square() - log_std - LOG_SQRT_2PI).sum(-1) - at::log(cl).sum(-1);
    st.insert(st.end(), {raw, stdv, a, one_m, cl});
    std::vector<Tensor> r = step_forward(c, s, a, BT, dt, lprm);
    sv.S.push_back(r[0]);
    sv.dyn.push_back(SavedTensors{std::vector<Tensor>(r.begin() + 1, r.end())});
    sv.act.push_back(std::move(st));
    logps.push_back(logp);
  }
  Tensor S = at::stack(sv.S), L = at::stack(logps);
  return {S, L, std::move(sv)};
}

// Gradients of the actor's parameters from those of S (T+1, B, obs) and log pi (T, B).
std::vector<Tensor> imagine_backward(const Config& c, const Tensor& gS_, const Tensor& glogp_, const ImagineSaved& sv,
                                     const Tensor& eps, const Tensor& BT, double dt, const std::vector<Tensor>& aprm,
                                     const std::vector<Tensor>& lprm, double lo, double hi) {
  at::NoGradGuard ng;
  const int64_t T = eps.size(0), KA = (int64_t)aprm.size() / 2;
  const bool have_gS = gS_.defined(), have_gl = glogp_.defined();
  std::vector<Tensor> grads(aprm.size());
  for (size_t i = 0; i < aprm.size(); ++i) grads[i] = at::zeros_like(aprm[i]);
  Tensor g = have_gS ? gS_[T].clone() : at::zeros_like(sv.S[T]);
  for (int64_t t = T - 1; t >= 0; --t) {
    // s_{t+1} = LNN(s_t, a_t)
    std::vector<Tensor> gl = step_backward(c, g, sv.dyn[t].t, BT, dt, lprm, false);
    Tensor gs = gl[0], ga = gl[1];
    // a_t, logp_t = actor(s_t, eps_t)
    const std::vector<Tensor>& st = sv.act[t];
    const Tensor &raw = st[KA - 1], &stdv = st[KA], &a = st[KA + 1], &one_m = st[KA + 2], &cl = st[KA + 3];
    Tensor gla = have_gl ? glogp_[t].unsqueeze(-1) : at::zeros_like(a.narrow(1, 0, 1));
    Tensor ga_tot = ga + gla * (2.0 * a / cl) * (one_m >= 1e-6);
    Tensor gx = ga_tot * one_m;
    Tensor g_raw = (gx * eps[t] * stdv - gla) * at::logical_and(raw >= lo, raw <= hi);
    Tensor go = at::cat({gx, g_raw}, 1);
    for (int64_t l = KA - 1; l >= 0; --l) {
      const Tensor& inp = l > 0 ? st[l - 1] : sv.S[t];
      grads[2 * l].addmm_(go.t(), inp);
      grads[2 * l + 1].add_(go.sum(0));
      if (l > 0) go = at::mm(go, aprm[2 * l]).mul_(st[l - 1] > 0);
      else if (t > 0) go = at::mm(go, aprm[0]);  // s_0 comes from the replay: no gradient
    }
    if (t == 0) break;
    g = gs + go;
    if (have_gS) g = g + gS_[t];
  }
  return grads;
}

std::tuple<Tensor, SavedTensors> forward_py(const Config& c, const Tensor& q, const Tensor& v, const Tensor& tau,
                                            const std::vector<Tensor>& prm) {
  std::vector<Tensor> r = forward(c, q, v, tau, prm);
  Tensor out = r[0];
  return {out, SavedTensors{std::vector<Tensor>(r.begin() + 1, r.end())}};
}

std::vector<Tensor> backward_py(const Config& c, const Tensor& gbar, const SavedTensors& sv,
                                const std::vector<Tensor>& prm, bool wgrad) {
  return backward(c, gbar, sv.t, prm, wgrad);
}

std::tuple<Tensor, SavedTensors> step_forward_py(const Config& c, const Tensor& obs, const Tensor& action,
                                                 const Tensor& BT, double dt, const std::vector<Tensor>& prm) {
  std::vector<Tensor> r = step_forward(c, obs, action, BT, dt, prm);
  Tensor out = r[0];
  return {out, SavedTensors{std::vector<Tensor>(r.begin() + 1, r.end())}};
}

std::vector<Tensor> step_backward_py(const Config& c, const Tensor& gout, const SavedTensors& sv, const Tensor& BT,
                                     double dt, const std::vector<Tensor>& prm, bool wgrad) {
  return step_backward(c, gout, sv.t, BT, dt, prm, wgrad);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "physmbrl: native LNN acceleration (closed form) and its adjoint";
  pybind11::class_<Config>(m, "Config")
      .def(pybind11::init<int64_t, std::vector<int64_t>, std::vector<int64_t>, int64_t, double,
                          std::vector<int64_t>, std::vector<int64_t>>(),
           pybind11::arg("n"), pybind11::arg("pri"), pybind11::arg("rev"), pybind11::arg("K"),
           pybind11::arg("eps"), pybind11::arg("prow"), pybind11::arg("pcol"));
  pybind11::class_<SavedTensors>(m, "SavedTensors");
  m.def("forward", &forward_py, "q'' and the intermediates its backward needs");
  m.def("backward", &backward_py, "gradients of (q, v, tau, *params)");
  m.def("step_forward", &step_forward_py, "next observation (Ralston RK2) and the intermediates its backward needs");
  m.def("step_backward", &step_backward_py, "gradients of (obs, action, *params)");
  pybind11::class_<ImagineSaved>(m, "ImagineSaved");
  m.def("imagine_forward", &imagine_forward, "states (T+1, B, obs), log pi (T, B) of an imagined rollout");
  m.def("imagine_backward", &imagine_backward, "gradients of the actor's parameters");
}
