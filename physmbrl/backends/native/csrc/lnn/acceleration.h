// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "config.h"

namespace {

// ---------------------------------------------------------------------------------------
// The acceleration q'' = M^{-1}(tau + d(T - V)/dq - Mdot v) and its adjoint, on B samples
// ---------------------------------------------------------------------------------------
template <typename T>
class Acceleration {
 public:
  // One forward's intermediates, read by its backward: per-sample arrays, then per-layer blocks
  // (layer l's array at an offset, see the accessors)
  struct Saved {
    T *v, *cos_q, *sin_q, *dlag_dx_cos, *dlag_dx_sin, *l_out_dot, *sigmoid_out, *dlvec_dout, *dkin_dlvec,
        *dkin_dout, *L, *L_dot, *LT_v, *LdotT_v, *qdd;
    T *l_h_both, *l_sigmoid, *l_z_dot, *l_grad_h, *v_h, *v_sigmoid, *v_grad_h;
  };
  // Temporaries of a forward or a backward
  struct Scratch {
    T *Z, *l_out_both, *Mdot_v, *gz, *dkin_dx, *dV_dx;  // forward (gz also backward)
    T *L_bar, *dlag_dx_bar, *cos_q_bar, *sin_q_bar, *g0, *g1, *z_bar, *v_sigmoid_bar, *l_sigmoid_bar, *x_bar,
        *dkin_dout_bar, *l_out_both_bar, *hb0, *hb1, *z_both_bar;
  };

  Acceleration(const Config& c, const std::vector<Tensor>& prm, at::ScalarType st)
      : c_(c), n(c.n), np_(c.n_p), nr(c.n_r), K(c.n_hidden), NP(c.n_tril), nin(c.n_p + 2 * c.n_r) {
    TORCH_CHECK(n <= 16, "the native LNN kernel supports at most 16 joints");
    TORCH_CHECK((int64_t)prm.size() == 4 * (K + 1), "expected the L-net and V-net parameters");
    l_ = dense_layers<T>(prm, 0, K + 1, nin, NP, st, "L-net");
    v_ = dense_layers<T>(prm, 2 * (K + 1), K + 1, nin, 1, st, "V-net");
    wmax_ = std::max(nin, NP);
    for (int64_t i = 0; i <= K; ++i) {
      l_in_off_.push_back(l_in_total_);
      l_in_total_ += l_[i].in;
      if (i >= 1) {
        v_in_off_.push_back(v_in_total_);  // v_h(0) is x itself
        v_in_total_ += v_[i].in;
      } else {
        v_in_off_.push_back(0);
      }
      if (i < K) {
        l_hid_off_.push_back(l_hid_total_);
        l_hid_total_ += l_[i].out;
        v_hid_off_.push_back(v_hid_total_);
        v_hid_total_ += v_[i].out;
      }
      wmax_ = std::max({wmax_, l_[i].in, l_[i].out, v_[i].in, v_[i].out});
    }
  }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.v = cv.take(B * n);
    s.cos_q = cv.take(B * nr);
    s.sin_q = cv.take(B * nr);
    s.dlag_dx_cos = cv.take(B * nr);
    s.dlag_dx_sin = cv.take(B * nr);
    for (T** p : {&s.l_out_dot, &s.sigmoid_out, &s.dlvec_dout, &s.dkin_dlvec, &s.dkin_dout}) *p = cv.take(B * NP);
    s.L = cv.take(B * n * n);
    s.L_dot = cv.take(B * n * n);
    s.LT_v = cv.take(B * n);
    s.LdotT_v = cv.take(B * n);
    s.qdd = cv.take(B * n);
    s.l_h_both = cv.take(2 * B * l_in_total_);
    s.l_sigmoid = cv.take(B * l_hid_total_);
    s.l_z_dot = cv.take(B * l_hid_total_);
    s.l_grad_h = cv.take(B * l_hid_total_);
    s.v_h = cv.take(B * v_in_total_);
    s.v_sigmoid = cv.take(B * v_hid_total_);
    s.v_grad_h = cv.take(B * v_hid_total_);
  }

  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    w.Z = cv.take(2 * B * wmax_);
    w.l_out_both = cv.take(2 * B * NP);
    w.Mdot_v = cv.take(B * n);
    w.gz = cv.take(B * wmax_);
    w.dkin_dx = cv.take(B * nin);
    w.dV_dx = cv.take(B * nin);
    w.L_bar = cv.take(B * n * n);
    w.dlag_dx_bar = cv.take(B * nin);
    w.cos_q_bar = cv.take(B * nr);
    w.sin_q_bar = cv.take(B * nr);
    w.g0 = cv.take(B * wmax_);
    w.g1 = cv.take(B * wmax_);
    w.z_bar = cv.take(B * wmax_);
    w.v_sigmoid_bar = cv.take(B * v_hid_total_);
    w.l_sigmoid_bar = cv.take(B * l_hid_total_);
    w.x_bar = cv.take(B * nin);
    w.dkin_dout_bar = cv.take(B * NP);
    w.l_out_both_bar = cv.take(2 * B * NP);
    w.hb0 = cv.take(2 * B * wmax_);
    w.hb1 = cv.take(2 * B * wmax_);
    w.z_both_bar = cv.take(2 * B * wmax_);
  }

  // q'' into s.qdd from q, tau (B, n) and v (B, n) with row stride ldv
  void forward(int64_t B, const T* q, const T* v, int64_t ldv, const T* tau, const Saved& s,
               const Scratch& w) const {
    // x = [q_p, cos q_r, sin q_r], x_dot = [v_p, -sin q_r v_r, cos q_r v_r], stacked (2B, nin)
    T* x = l_h_both(s, B, 0);
    T* dx = x + B * nin;
    for (int64_t b = 0; b < B; ++b) {
      T* vb = s.v + b * n;
      for (int64_t i = 0; i < n; ++i) vb[i] = v[b * ldv + i];
      for (int64_t i = 0; i < np_; ++i) {
        x[b * nin + i] = q[b * n + c_.prismatic[i]];
        dx[b * nin + i] = vb[c_.prismatic[i]];
      }
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r];
        const T co = std::cos(q[b * n + j]), si = std::sin(q[b * n + j]), vj = vb[j];
        x[b * nin + np_ + r] = co;
        x[b * nin + np_ + nr + r] = si;
        dx[b * nin + np_ + r] = -si * vj;
        dx[b * nin + np_ + nr + r] = co * vj;
        s.cos_q[b * nr + r] = co;
        s.sin_q[b * nr + r] = si;
      }
    }
    // L-net hidden layers on [h; h_dot]: z = h W^T + b, z_dot = h_dot W^T, sg = sigmoid(z),
    // h' = softplus(z), h_dot' = sg z_dot
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = l_[l];
      const int64_t H = d.out;
      mm_nt<T>(2 * B, H, d.in, l_h_both(s, B, l), d.W, 0, w.Z);
      T *sg = l_sigmoid(s, B, l), *nxt = l_h_both(s, B, l + 1), *zd = l_z_dot(s, B, l);
      sigmoid_softplus(B, H, w.Z, d.b, sg, nxt);
      const T* Zd = w.Z + B * H;
      for (int64_t i = 0; i < B * H; ++i) {
        zd[i] = Zd[i];
        nxt[B * H + i] = sg[i] * Zd[i];
      }
    }
    // Output layer -> (l_vec, l_vec_dot) -> L, L_dot; LT_v = L^T v, LdotT_v = L_dot^T v,
    // Mdot_v = L_dot LT_v + L LdotT_v, dkin_dlvec_p = v_i (LT_v)_j at entry p = (i, j),
    // dkin_dout = dlvec_dout * dkin_dlvec
    mm_nt<T>(2 * B, NP, l_[K].in, l_h_both(s, B, K), l_[K].W, 0, w.l_out_both);
    std::fill(s.L, s.L + B * n * n, T(0));
    std::fill(s.L_dot, s.L_dot + B * n * n, T(0));
    {
      const T *od = w.l_out_both, *dod = od + B * NP, *bias = l_[K].b;
      const T eps = T(c_.eps);
      for (int64_t b = 0; b < B; ++b) {
        T *Lb = s.L + b * n * n, *Ldb = s.L_dot + b * n * n;
        const T* vb = s.v + b * n;
        for (int64_t p = 0; p < NP; ++p) {
          const int64_t i = b * NP + p;
          const T ov = od[i] + bias[p];
          T lp, gg;  // l_vec and dlvec_dout of entry p
          if (p < n) {
            const T sgv = sigm(ov);
            s.sigmoid_out[i] = sgv;
            lp = softplus(ov) + eps;
            gg = sgv;
          } else {
            s.sigmoid_out[i] = 0;
            lp = ov;
            gg = T(1);
          }
          s.l_out_dot[i] = dod[i];
          s.dlvec_dout[i] = gg;
          Lb[c_.tril_flat[p]] = lp;
          Ldb[c_.tril_flat[p]] = gg * dod[i];
        }
        T *ub = s.LT_v + b * n, *wb = s.LdotT_v + b * n;
        for (int64_t i = 0; i < n; ++i) {
          T su = 0, sw = 0;
          for (int64_t k = i; k < n; ++k) {
            su += Lb[k * n + i] * vb[k];
            sw += Ldb[k * n + i] * vb[k];
          }
          ub[i] = su;
          wb[i] = sw;
        }
        for (int64_t i = 0; i < n; ++i) {
          T acc = 0;
          for (int64_t k = 0; k <= i; ++k) acc += Ldb[i * n + k] * ub[k] + Lb[i * n + k] * wb[k];
          w.Mdot_v[b * n + i] = acc;
        }
        for (int64_t p = 0; p < NP; ++p) {
          const int64_t i = b * NP + p;
          s.dkin_dlvec[i] = vb[c_.tril_row[p]] * ub[c_.tril_col[p]];
          s.dkin_dout[i] = s.dlvec_dout[i] * s.dkin_dlvec[i];
        }
      }
    }
    // L-net reverse pass with cotangent dkin_dout: grad_h_K = dkin_dout W_K, grad_z_l = grad_h_l * sig_l,
    // grad_h_{l-1} = grad_z_l W_l (grad_h_{-1} = dkin_dx)
    mm_nn<T>(B, l_[K].in, NP, s.dkin_dout, l_[K].W, 0, K > 0 ? l_grad_h(s, B, K - 1) : w.dkin_dx);
    for (int64_t l = K - 1; l >= 0; --l) {
      const int64_t H = l_[l].out;
      const T *gh = l_grad_h(s, B, l), *sg = l_sigmoid(s, B, l);
      for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
      mm_nn<T>(B, l_[l].in, H, w.gz, l_[l].W, 0, l > 0 ? l_grad_h(s, B, l - 1) : w.dkin_dx);
    }
    // V-net hidden layers (V itself is not needed) and reverse pass with cotangent 1 (from W_K)
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = v_[l];
      mm_nt<T>(B, d.out, d.in, v_h(s, B, l), d.W, 0, w.Z);
      sigmoid_softplus(B, d.out, w.Z, d.b, v_sigmoid(s, B, l), l < K - 1 ? v_h(s, B, l + 1) : nullptr);
    }
    {
      T* g = K > 0 ? v_grad_h(s, B, K - 1) : w.dV_dx;
      for (int64_t b = 0; b < B; ++b) std::memcpy(g + b * v_[K].in, v_[K].W, v_[K].in * sizeof(T));
    }
    for (int64_t l = K - 1; l >= 0; --l) {
      const int64_t H = v_[l].out;
      const T *gh = v_grad_h(s, B, l), *sg = v_sigmoid(s, B, l);
      for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
      mm_nn<T>(B, v_[l].in, H, w.gz, v_[l].W, 0, l > 0 ? v_grad_h(s, B, l - 1) : w.dV_dx);
    }
    // dlag_dq = d(v^T M v / 2 - V)/dq via x(q); rhs = tau + dlag_dq - Mdot_v; q'' = (L L^T)^{-1} rhs
    {
      const T *gL = w.dkin_dx, *gV = w.dV_dx;
      T rhs[16];
      for (int64_t b = 0; b < B; ++b) {
        for (int64_t i = 0; i < np_; ++i) rhs[c_.prismatic[i]] = gL[b * nin + i] - gV[b * nin + i];
        for (int64_t r = 0; r < nr; ++r) {
          const int64_t ic = b * nin + np_ + r, is = ic + nr, k = b * nr + r;
          const T gc = gL[ic] - gV[ic], gs = gL[is] - gV[is];
          s.dlag_dx_cos[k] = gc;
          s.dlag_dx_sin[k] = gs;
          rhs[c_.revolute[r]] = s.cos_q[k] * gs - s.sin_q[k] * gc;
        }
        for (int64_t i = 0; i < n; ++i) rhs[i] += tau[b * n + i] - w.Mdot_v[b * n + i];
        chol_solve(s.L + b * n * n, rhs, s.qdd + b * n, n);
      }
    }
  }

  // The reverse chain of a softplus net's input-gradient chain (the V-net's dV/dx, the L-net's
  // d(l_out)/dx): from g (B, in), for l = 0..K-1: z_bar = g W_l^T, sigmoid_bar_l = z_bar * grad_h_l,
  // g <- z_bar * sg_l; with gradients, W_l's += (grad_h_l * sg_l)^T g (beta0 for its first term).
  // Returns the last g (in w.g0 or w.g1; the first g may be either or neither).
  template <typename WGrad, typename GradH, typename Sig, typename SigBar>
  const T* reverse_chain(const std::vector<Dense<T>>& net, int64_t B, const T* g, const Scratch& w, bool with_grads,
                         T beta0, WGrad wgrad, GradH grad_h, Sig sigmoid, SigBar sigmoid_bar) const {
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = net[l];
      const int64_t H = d.out;
      const T *gh = grad_h(l), *sg = sigmoid(l);
      if (with_grads) {  // grad_z_l^T g
        for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
        mm_tn<T>(H, d.in, B, w.gz, g, beta0, wgrad(l));
      }
      mm_nt<T>(B, H, d.in, g, d.W, 0, w.z_bar);
      T* nxt = g == w.g0 ? w.g1 : w.g0;
      T* sb = sigmoid_bar(l);
      for (int64_t i = 0; i < B * H; ++i) {
        sb[i] = w.z_bar[i] * gh[i];
        nxt[i] = w.z_bar[i] * sg[i];
      }
      g = nxt;
    }
    return g;
  }

  // Adjoint of forward: q_bar, v_bar, tau_bar (B, n) from qdd_bar (B, n).  grads: null, or the
  // parameters' gradients in step_params order (the V-net's output bias gets none, may be
  // null), written or, with accumulate, added to.
  void backward(int64_t B, const T* qdd_bar, const Saved& s, const Scratch& w, T* q_bar, T* v_bar, T* tau_bar,
                T* const* grads, bool accumulate) const {
    const T beta0 = accumulate ? T(1) : T(0);  // for a gradient's first term
    auto lWg = [&](int64_t l) { return grads[2 * l]; };
    auto lbg = [&](int64_t l) { return grads[2 * l + 1]; };
    auto vWg = [&](int64_t l) { return grads[2 * (K + 1) + 2 * l]; };
    auto vbg = [&](int64_t l) { return grads[2 * (K + 1) + 2 * l + 1]; };
    // tau_bar = rhs_bar = M^{-1} qdd_bar; L_bar = ((A + A^T) L), A = -rhs_bar qdd^T; dlag_dx_bar
    // (of dkin_dx - dV_dx); cos_q_bar, sin_q_bar
    for (int64_t b = 0; b < B; ++b) {
      T* rr = tau_bar + b * n;
      const T *Lb = s.L + b * n * n, *qb = s.qdd + b * n;
      chol_solve(Lb, qdd_bar + b * n, rr, n);
      T* Lo = w.L_bar + b * n * n;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < n; ++j) {
          T acc = 0;
          for (int64_t k = j; k < n; ++k) acc += -(rr[i] * qb[k] + rr[k] * qb[i]) * Lb[k * n + j];
          Lo[i * n + j] = acc;
        }
      T* gx = w.dlag_dx_bar + b * nin;
      for (int64_t i = 0; i < np_; ++i) gx[i] = rr[c_.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t k = b * nr + r;
        const T gqr = rr[c_.revolute[r]];
        gx[np_ + r] = -s.sin_q[k] * gqr;
        gx[np_ + nr + r] = s.cos_q[k] * gqr;
        w.cos_q_bar[k] = s.dlag_dx_sin[k] * gqr;
        w.sin_q_bar[k] = -s.dlag_dx_cos[k] * gqr;
      }
    }
    // V-net reverse chain adjoint (g = -dlag_dx_bar): grad_z_bar = g W_l^T,
    // v_sigmoid_bar_l = grad_z_bar * grad_h_l, g = grad_z_bar * sig_l
    for (int64_t i = 0; i < B * nin; ++i) w.g0[i] = -w.dlag_dx_bar[i];
    const T* g = reverse_chain(
        v_, B, w.g0, w, grads != nullptr, beta0, vWg, [&](int64_t l) { return v_grad_h(s, B, l); },
        [&](int64_t l) { return v_sigmoid(s, B, l); }, [&](int64_t l) { return v_sigmoid_bar(w, B, l); });
    if (grads) sum_rows(B, v_[K].in, g, vWg(K), accumulate);
    // V-net forward chain adjoint: z_bar = v_sigmoid_bar sg (1 - sg) + h_bar sg, h_bar = z_bar W_l
    // (-> x_bar, the V-net's part of the gradient of x)
    const T* h_bar = nullptr;
    for (int64_t l = K - 1; l >= 0; --l) {
      const Dense<T>& d = v_[l];
      const int64_t H = d.out;
      const T *sg = v_sigmoid(s, B, l), *vsb = v_sigmoid_bar(w, B, l);
      T* zb = w.z_bar;
      for (int64_t i = 0; i < B * H; ++i) zb[i] = vsb[i] * sg[i] * (T(1) - sg[i]);
      if (h_bar)
        for (int64_t i = 0; i < B * H; ++i) zb[i] += h_bar[i] * sg[i];
      if (grads) {
        mm_tn<T>(H, d.in, B, zb, v_h(s, B, l), 1, vWg(l));
        sum_rows(B, H, zb, vbg(l), accumulate);
      }
      T* dst = l > 0 ? (h_bar == w.g0 ? w.g1 : w.g0) : w.x_bar;
      mm_nn<T>(B, d.in, H, zb, d.W, 0, dst);
      h_bar = dst;
    }
    if (K == 0) std::fill(w.x_bar, w.x_bar + B * nin, T(0));  // a linear V: dV/dx is constant
    // L-net reverse chain adjoint (g = dlag_dx_bar), then dkin_dout_bar = g W_K^T
    g = reverse_chain(
        l_, B, w.dlag_dx_bar, w, grads != nullptr, beta0, lWg, [&](int64_t l) { return l_grad_h(s, B, l); },
        [&](int64_t l) { return l_sigmoid(s, B, l); }, [&](int64_t l) { return l_sigmoid_bar(w, B, l); });
    if (grads) mm_tn<T>(NP, l_[K].in, B, s.dkin_dout, g, beta0, lWg(K));
    mm_nt<T>(B, NP, l_[K].in, g, l_[K].W, 0, w.dkin_dout_bar);
    // n x n algebra: back through dkin_dout = dlvec_dout * dkin_dlvec, Mdot_v = L_dot LT_v + L LdotT_v,
    // LT_v = L^T v, LdotT_v = L_dot^T v, L = mat(l_vec), L_dot = mat(l_vec_dot), and l_vec, dlvec_dout,
    // l_vec_dot from l_out, l_out_dot -> l_out_both_bar = [l_out_bar; l_out_dot_bar]; v_bar's first terms
    {
      const T* cbp = w.dkin_dout_bar;
      T *ob = w.l_out_both_bar, *dob = ob + B * NP;
      T v_LTv_bar[256], L_dot_bar[256], LT_v_bar[16], LdotT_v_bar[16], Mdot_v_bar[16];
      for (int64_t b = 0; b < B; ++b) {
        const T *vb = s.v + b * n, *LT_v = s.LT_v + b * n, *LdotT_v = s.LdotT_v + b * n, *Lb = s.L + b * n * n,
                *Ldm = s.L_dot + b * n * n;
        T* Lo = w.L_bar + b * n * n;
        T* vo = v_bar + b * n;
        std::fill(v_LTv_bar, v_LTv_bar + n * n, T(0));
        for (int64_t p = 0; p < NP; ++p) v_LTv_bar[c_.tril_flat[p]] = cbp[b * NP + p] * s.dlvec_dout[b * NP + p];
        for (int64_t i = 0; i < n; ++i) Mdot_v_bar[i] = -tau_bar[b * n + i];
        for (int64_t i = 0; i < n; ++i) {
          T a = 0, ubv = 0, wbv = 0;
          for (int64_t j = 0; j < n; ++j) {
            a += v_LTv_bar[i * n + j] * LT_v[j];
            ubv += v_LTv_bar[j * n + i] * vb[j] + Ldm[j * n + i] * Mdot_v_bar[j];
            wbv += Lb[j * n + i] * Mdot_v_bar[j];
          }
          vo[i] = a;
          LT_v_bar[i] = ubv;
          LdotT_v_bar[i] = wbv;
        }
        for (int64_t i = 0; i < n; ++i) {
          T a = 0;
          for (int64_t j = 0; j < n; ++j) {
            Lo[i * n + j] += Mdot_v_bar[i] * LdotT_v[j] + vb[i] * LT_v_bar[j];
            L_dot_bar[i * n + j] = Mdot_v_bar[i] * LT_v[j] + vb[i] * LdotT_v_bar[j];
            a += Lb[i * n + j] * LT_v_bar[j] + Ldm[i * n + j] * LdotT_v_bar[j];
          }
          vo[i] += a;
        }
        for (int64_t p = 0; p < NP; ++p) {
          const int64_t i = b * NP + p;
          const T l_vec_bar = Lo[c_.tril_flat[p]], l_vec_dot_bar = L_dot_bar[c_.tril_flat[p]];
          const T dlvec_dout_bar = cbp[i] * s.dkin_dlvec[i] + l_vec_dot_bar * s.l_out_dot[i];
          const T so = s.sigmoid_out[i];
          dob[i] = l_vec_dot_bar * s.dlvec_dout[i];
          ob[i] = p < n ? (l_vec_bar + dlvec_dout_bar * (T(1) - so)) * so : l_vec_bar;
        }
      }
    }
    // output layer and hidden layers of the L-net, on stacked [z_bar; z_dot_bar]
    if (grads) {
      mm_tn<T>(NP, l_[K].in, 2 * B, w.l_out_both_bar, l_h_both(s, B, K), 1, lWg(K));
      sum_rows(B, NP, w.l_out_both_bar, lbg(K), accumulate);
    }
    T* hb = w.hb0;  // [h_bar; h_dot_bar]
    mm_nn<T>(2 * B, l_[K].in, NP, w.l_out_both_bar, l_[K].W, 0, hb);
    for (int64_t l = K - 1; l >= 0; --l) {
      const Dense<T>& d = l_[l];
      const int64_t H = d.out;
      const T *sg = l_sigmoid(s, B, l), *e = l_z_dot(s, B, l), *sb = l_sigmoid_bar(w, B, l), *db = hb + B * H;
      T *zb = w.z_both_bar, *eb = zb + B * H;
      for (int64_t i = 0; i < B * H; ++i) {
        const T sgv = sg[i];
        const T sbv = sb[i] + db[i] * e[i];
        eb[i] = db[i] * sgv;
        zb[i] = hb[i] * sgv + sbv * sgv * (T(1) - sgv);
      }
      if (grads) {
        mm_tn<T>(H, d.in, 2 * B, zb, l_h_both(s, B, l), 1, lWg(l));
        sum_rows(B, H, zb, lbg(l), accumulate);
      }
      T* nxt = hb == w.hb0 ? w.hb1 : w.hb0;
      mm_nn<T>(2 * B, d.in, H, zb, d.W, 0, nxt);
      hb = nxt;
    }
    // back through x(q), x_dot(q, v)
    const T *xb = w.x_bar, *db = hb + B * nin;
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) {
        const int64_t j = c_.prismatic[i], k = b * nin + i;
        q_bar[b * n + j] = xb[k] + hb[k];
        v_bar[b * n + j] += db[k];
      }
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r], k = b * nr + r, ic = b * nin + np_ + r, is = ic + nr;
        const T vr = s.v[b * n + j], co = s.cos_q[k], si = s.sin_q[k];
        const T xc = xb[ic] + hb[ic], xs = xb[is] + hb[is], dc = db[ic], ds = db[is];
        const T cbar = w.cos_q_bar[k] + xc + ds * vr, sbar = w.sin_q_bar[k] + xs - dc * vr;
        q_bar[b * n + j] = co * sbar - si * cbar;
        v_bar[b * n + j] += co * ds - si * dc;
      }
    }
  }

 private:
  // layer l's array in a per-layer block
  T* l_h_both(const Saved& s, int64_t B, int64_t l) const { return s.l_h_both + 2 * B * l_in_off_[l]; }
  T* l_sigmoid(const Saved& s, int64_t B, int64_t l) const { return s.l_sigmoid + B * l_hid_off_[l]; }
  T* l_z_dot(const Saved& s, int64_t B, int64_t l) const { return s.l_z_dot + B * l_hid_off_[l]; }
  T* l_grad_h(const Saved& s, int64_t B, int64_t l) const { return s.l_grad_h + B * l_hid_off_[l]; }
  T* v_h(const Saved& s, int64_t B, int64_t l) const { return l == 0 ? s.l_h_both : s.v_h + B * v_in_off_[l]; }
  T* v_sigmoid(const Saved& s, int64_t B, int64_t l) const { return s.v_sigmoid + B * v_hid_off_[l]; }
  T* v_grad_h(const Saved& s, int64_t B, int64_t l) const { return s.v_grad_h + B * v_hid_off_[l]; }
  T* v_sigmoid_bar(const Scratch& w, int64_t B, int64_t l) const { return w.v_sigmoid_bar + B * v_hid_off_[l]; }
  T* l_sigmoid_bar(const Scratch& w, int64_t B, int64_t l) const { return w.l_sigmoid_bar + B * l_hid_off_[l]; }

  const Config& c_;
  const int64_t n, np_, nr, K, NP, nin;
  std::vector<Dense<T>> l_, v_;  // L-net, V-net: K hidden layers and the output layer each
  std::vector<int64_t> l_in_off_, l_hid_off_, v_in_off_, v_hid_off_;  // offsets of a layer's array in its block
  int64_t l_in_total_ = 0, l_hid_total_ = 0, v_in_total_ = 0, v_hid_total_ = 0, wmax_;
};

}  // namespace
