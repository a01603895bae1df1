// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "acceleration.h"

namespace {

// ---------------------------------------------------------------------------------------
// The DLNN's dissipation torque tau_D(q, v) = -D(q) v - f tanh(v / eps) and its adjoint, on B
// samples (DLNN.dissipation_torque, the same expressions):
//  - "full": D = L_D L_D^T; the D-net (softplus MLP on x(q), the L-net's input and output
//    layout, diagonal first) gives z; diag(L_D) = sqrt(softplus(z_p + shift)), below it z raw;
//  - "joint": D = diag(d), d = softplus(d_raw) (one parameter vector);
//  - Coulomb (optional): f = softplus(c_raw), one parameter vector after D's.
// It enters the step as a torque (tau + tau_D at each RK2 stage): the acceleration is the LNN's,
// unchanged, and the torque's adjoint from it carries the gradient to q, v and D's parameters.
// Parameters: those of Config-layout prm after the L-net's and V-net's 4 (K + 1).
// ---------------------------------------------------------------------------------------
template <typename T>
class Dissipation {
 public:
  struct Saved {
    T *x, *h, *sg, *out, *L, *u, *th, *v;  // x(q); hidden outputs, sigmoids per layer; z; L_D; L_D^T v; tanh(v/eps); v
  };
  struct Scratch {
    T *Z, *g0, *g1, *out_bar, *x_bar;
  };

  Dissipation(const Config& c, const std::vector<Tensor>& prm, size_t first, at::ScalarType st)
      : c_(c), kind_(c.dissipation), n(c.n), np_(c.n_p), nr(c.n_r), K(c.n_hidden), NP(c.n_tril),
        nin(c.n_p + 2 * c.n_r) {
    TORCH_CHECK(kind_ >= 0 && kind_ <= 2, "dissipation must be 0 (none), 1 (full) or 2 (joint)");
    TORCH_CHECK(kind_ != 0 || !c.coulomb, "Coulomb terms need a dissipation kind");
    if (kind_ == 0) {
      TORCH_CHECK(prm.size() == first, "expected the L-net and V-net parameters only");
      return;
    }
    TORCH_CHECK(c.coulomb_eps > 0, "the Coulomb smoothing must be positive");
    size_t next = first;
    if (kind_ == 1) {
      d_ = dense_layers<T>(prm, first, K + 1, nin, NP, st, "D-net");
      next += 2 * (K + 1);
      wmax_ = std::max(nin, NP);
      for (int64_t l = 0; l <= K; ++l) {
        wmax_ = std::max({wmax_, d_[l].in, d_[l].out});
        if (l < K) {
          hid_off_.push_back(hid_total_);
          hid_total_ += d_[l].out;
        }
      }
    } else {
      d_raw_ = vector_param(prm, next++, st, "d_raw", n);
    }
    if (c.coulomb) c_raw_ = vector_param(prm, next++, st, "coulomb_raw", n);
    TORCH_CHECK(prm.size() == next, "expected ", next, " LNN and dissipation parameters, got ", prm.size());
    n_params_ = next - first;
  }

  bool active() const { return kind_ != 0; }
  size_t n_params() const { return n_params_; }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    if (!active()) return;
    s.v = cv.take(B * n);
    s.th = c_.coulomb ? cv.take(B * n) : nullptr;
    if (kind_ != 1) return;
    s.x = cv.take(B * nin);
    s.h = cv.take(B * hid_total_);
    s.sg = cv.take(B * hid_total_);
    s.out = cv.take(B * NP);
    s.L = cv.take(B * n * n);
    s.u = cv.take(B * n);
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    if (kind_ != 1) return;
    w.Z = cv.take(B * wmax_);
    w.g0 = cv.take(B * wmax_);
    w.g1 = cv.take(B * wmax_);
    w.out_bar = cv.take(B * NP);
    w.x_bar = cv.take(B * nin);
  }

  // tau_out (B, n) = tau + tau_D(q, v); q, tau (B, n), v (B, n) with row stride ldv
  void forward(int64_t B, const T* q, const T* v, int64_t ldv, const T* tau, const Saved& s, const Scratch& w,
               T* tau_out) const {
    for (int64_t b = 0; b < B; ++b)
      for (int64_t i = 0; i < n; ++i) s.v[b * n + i] = v[b * ldv + i];
    if (kind_ == 1) {
      for (int64_t b = 0; b < B; ++b) {  // x = [q_p, cos q_r, sin q_r]
        T* x = s.x + b * nin;
        for (int64_t i = 0; i < np_; ++i) x[i] = q[b * n + c_.prismatic[i]];
        for (int64_t r = 0; r < nr; ++r) {
          const T a = q[b * n + c_.revolute[r]];
          x[np_ + r] = std::cos(a);
          x[np_ + nr + r] = std::sin(a);
        }
      }
      const T* h = s.x;
      for (int64_t l = 0; l < K; ++l) {  // h' = softplus(h W^T + b), sg = sigmoid(.)
        const Dense<T>& d = d_[l];
        mm_nt<T>(B, d.out, d.in, h, d.W, 0, w.Z);
        T* nxt = s.h + B * hid_off_[l];
        sigmoid_softplus(B, d.out, w.Z, d.b, s.sg + B * hid_off_[l], nxt);
        h = nxt;
      }
      const Dense<T>& o = d_[K];
      fill_rows(B, NP, o.b, s.out);
      mm_nt<T>(B, NP, o.in, h, o.W, 1, s.out);
      const T shift = T(c_.diagonal_shift);
      for (int64_t b = 0; b < B; ++b) {
        const T *z = s.out + b * NP, *vb = s.v + b * n;
        T *L = s.L + b * n * n, *u = s.u + b * n, *to = tau_out + b * n;
        std::fill(L, L + n * n, T(0));
        for (int64_t p = 0; p < NP; ++p)
          L[c_.tril_flat[p]] = p < n ? std::sqrt(softplus(z[p] + shift)) : z[p];
        for (int64_t j = 0; j < n; ++j) {  // u = L^T v
          T acc = 0;
          for (int64_t i = j; i < n; ++i) acc += L[i * n + j] * vb[i];
          u[j] = acc;
        }
        for (int64_t i = 0; i < n; ++i) {  // tau - L u
          T acc = 0;
          for (int64_t j = 0; j <= i; ++j) acc += L[i * n + j] * u[j];
          to[i] = tau[b * n + i] - acc;
        }
      }
    } else {
      for (int64_t b = 0; b < B; ++b)
        for (int64_t i = 0; i < n; ++i) tau_out[b * n + i] = tau[b * n + i] - softplus(d_raw_[i]) * s.v[b * n + i];
    }
    if (c_.coulomb) {
      const T inv_eps = T(1) / T(c_.coulomb_eps);
      for (int64_t b = 0; b < B; ++b)
        for (int64_t i = 0; i < n; ++i) {
          const T th = std::tanh(s.v[b * n + i] * inv_eps);
          s.th[b * n + i] = th;
          tau_out[b * n + i] -= softplus(c_raw_[i]) * th;
        }
    }
  }

  // From the torque's adjoint tau_bar (B, n): q_bar, v_bar (B, n) += the dissipation's share;
  // grads (null: none): D's parameters' gradients, then Coulomb's, written or added (accumulate)
  void backward(int64_t B, const T* tau_bar, const Saved& s, const Scratch& w, T* q_bar, T* v_bar,
                T* const* grads, bool accumulate) const {
    if (kind_ == 1) {
      const T shift = T(c_.diagonal_shift);
      for (int64_t b = 0; b < B; ++b) {
        const T *L = s.L + b * n * n, *u = s.u + b * n, *vb = s.v + b * n, *tb = tau_bar + b * n,
                *z = s.out + b * NP;
        T wv[16], Lb[16 * 16];
        for (int64_t j = 0; j < n; ++j) {  // wv = L^T tau_bar; tau_D = -L L^T v: v_bar -= L wv
          T acc = 0;
          for (int64_t i = j; i < n; ++i) acc += L[i * n + j] * tb[i];
          wv[j] = acc;
        }
        for (int64_t i = 0; i < n; ++i) {
          T acc = 0;
          for (int64_t j = 0; j <= i; ++j) acc += L[i * n + j] * wv[j];
          v_bar[b * n + i] -= acc;
        }
        for (int64_t i = 0; i < n; ++i)  // L_bar = -(tau_bar u^T + v wv^T), lower triangle
          for (int64_t j = 0; j <= i; ++j) Lb[i * n + j] = -(tb[i] * u[j] + vb[i] * wv[j]);
        T* ob = w.out_bar + b * NP;
        for (int64_t p = 0; p < NP; ++p) {
          const T lb = Lb[c_.tril_flat[p]];
          ob[p] = p < n ? lb * sigm(z[p] + shift) / (T(2) * L[c_.tril_flat[p]]) : lb;
        }
      }
      // back through the D-net: its parameters' gradients, the input's x_bar
      const T* go = w.out_bar;
      for (int64_t l = K; l >= 0; --l) {
        const Dense<T>& d = d_[l];
        const T* inp = l > 0 ? s.h + B * hid_off_[l - 1] : s.x;
        if (grads) {
          mm_tn<T>(d.out, d.in, B, go, inp, accumulate ? T(1) : T(0), grads[2 * l]);
          sum_rows(B, d.out, go, grads[2 * l + 1], accumulate);
        }
        T* nxt = l > 0 ? (go == w.g0 ? w.g1 : w.g0) : w.x_bar;
        mm_nn<T>(B, d.in, d.out, go, d.W, 0, nxt);
        if (l > 0) {  // through softplus: its derivative sigmoid
          const T* sg = s.sg + B * hid_off_[l - 1];
          for (int64_t i = 0; i < B * d.in; ++i) nxt[i] *= sg[i];
        }
        go = nxt;
      }
      for (int64_t b = 0; b < B; ++b) {  // x(q): q_bar
        const T *xb = w.x_bar + b * nin, *x = s.x + b * nin;
        for (int64_t i = 0; i < np_; ++i) q_bar[b * n + c_.prismatic[i]] += xb[i];
        for (int64_t r = 0; r < nr; ++r)
          q_bar[b * n + c_.revolute[r]] += -x[np_ + nr + r] * xb[np_ + r] + x[np_ + r] * xb[np_ + nr + r];
      }
    } else {
      T* g = grads ? grads[0] : nullptr;
      if (g && !accumulate) std::fill(g, g + n, T(0));
      for (int64_t i = 0; i < n; ++i) {
        const T d = softplus(d_raw_[i]), ds = sigm(d_raw_[i]);
        T acc = 0;
        for (int64_t b = 0; b < B; ++b) {
          v_bar[b * n + i] -= d * tau_bar[b * n + i];
          acc -= tau_bar[b * n + i] * s.v[b * n + i];
        }
        if (g) g[i] += acc * ds;
      }
    }
    if (c_.coulomb) {
      const T inv_eps = T(1) / T(c_.coulomb_eps);
      T* g = grads ? grads[n_params_ - 1] : nullptr;
      if (g && !accumulate) std::fill(g, g + n, T(0));
      for (int64_t i = 0; i < n; ++i) {
        const T f = softplus(c_raw_[i]), fs = sigm(c_raw_[i]);
        T acc = 0;
        for (int64_t b = 0; b < B; ++b) {
          const T th = s.th[b * n + i], tb = tau_bar[b * n + i];
          v_bar[b * n + i] -= f * (T(1) - th * th) * inv_eps * tb;
          acc -= tb * th;
        }
        if (g) g[i] += acc * fs;
      }
    }
  }

 private:
  static const T* vector_param(const std::vector<Tensor>& prm, size_t i, at::ScalarType st, const char* what,
                               int64_t n) {
    TORCH_CHECK(prm.size() > i, "missing the dissipation parameter ", what);
    const Tensor& p = prm[i];
    TORCH_CHECK(p.device().is_cpu() && p.is_contiguous() && p.scalar_type() == st && p.dim() == 1 &&
                    p.numel() == n,
                what, ": must be a contiguous 1-d CPU tensor of ", n, " elements and of the inputs' dtype");
    return p.data_ptr<T>();
  }

  const Config& c_;
  const int64_t kind_, n, np_, nr, K, NP, nin;
  std::vector<Dense<T>> d_;
  std::vector<int64_t> hid_off_;
  int64_t hid_total_ = 0, wmax_ = 0;
  const T* d_raw_ = nullptr;
  const T* c_raw_ = nullptr;
  size_t n_params_ = 0;
};

}  // namespace
