// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "mlp.h"

namespace {

// ---------------------------------------------------------------------------------------
// The agent's tanh-Gaussian actor (Actor.sample in physmbrl.agents.mbrl.networks):
// (mu, raw) = net(s), log_std = clamp(raw), a = tanh(mu + exp(log_std) eps),
// log pi = sum(-eps^2/2 - log_std - log sqrt(2 pi)) - sum(log(clamp(1 - a^2, 1e-6)))
// ---------------------------------------------------------------------------------------
constexpr double LOG_SQRT_2PI = 0.91893853320467274178;  // 0.5 * log(2 pi)
constexpr double TANH_CLAMP = 1e-6;

template <typename T>
class TanhGaussianActor {
 public:
  struct Saved {
    T *hidden, *raw, *std, *a, *one_minus_a2, *one_minus_a2_clamped;
  };
  struct Scratch {
    T *out, *g0, *g1;
  };

  TanhGaussianActor(const std::vector<Tensor>& prm, int64_t obs_dim, int64_t action_dim, double log_std_min,
                    double log_std_max, at::ScalarType st)
      : net_(prm, obs_dim, 2 * action_dim, st, "actor"), od(obs_dim), m(action_dim), lo_(T(log_std_min)),
        hi_(T(log_std_max)) {}

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.hidden = cv.take(B * net_.hidden_total());
    for (T** p : {&s.raw, &s.std, &s.a, &s.one_minus_a2, &s.one_minus_a2_clamped}) *p = cv.take(B * m);
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    w.out = cv.take(B * 2 * m);
    w.g0 = cv.take(B * std::max(net_.widest(), 2 * m));
    w.g1 = cv.take(B * std::max(net_.widest(), 2 * m));
  }

  // s.a and logp (B) from the state x (B, od) and the noise e (B, m)
  void forward(int64_t B, const T* x, const T* e, const Saved& s, const Scratch& w, T* logp) const {
    net_.forward(B, x, s.hidden, w.out);
    for (int64_t b = 0; b < B; ++b) {
      T gauss = 0, squash = 0;
      for (int64_t i = 0; i < m; ++i) {
        const int64_t k = b * m + i;
        const T mu = w.out[b * 2 * m + i], raw = w.out[b * 2 * m + m + i], ek = e[k];
        const T log_std = clamp(raw, lo_, hi_);
        const T sd = std::exp(log_std);
        const T a = std::tanh(mu + sd * ek);
        const T one_minus_a2 = T(1) - a * a;
        const T clamped = one_minus_a2 < T(TANH_CLAMP) ? T(TANH_CLAMP) : one_minus_a2;  // NaN stays NaN
        s.raw[k] = raw;
        s.std[k] = sd;
        s.a[k] = a;
        s.one_minus_a2[k] = one_minus_a2;
        s.one_minus_a2_clamped[k] = clamped;
        gauss += T(-0.5) * (ek * ek) - log_std - T(LOG_SQRT_2PI);
        squash += std::log(clamped);
      }
      logp[b] = gauss - squash;
    }
  }

  // From a_bar (B, m) and logp_bar (B; null for none): grads += the parameters' gradients, x_bar
  // (B, od; null for none) = the state's
  void backward(int64_t B, const T* x, const T* e, const T* a_bar, const T* logp_bar, const Saved& s,
                const Scratch& w, T* const* grads, T* x_bar) const {
    for (int64_t b = 0; b < B; ++b) {
      const T gl = logp_bar ? logp_bar[b] : T(0);
      for (int64_t i = 0; i < m; ++i) {
        const int64_t k = b * m + i;
        const T a = s.a[k], oma2 = s.one_minus_a2[k];
        const T ga = a_bar[k] + gl * (T(2) * a / s.one_minus_a2_clamped[k]) * T(oma2 >= T(TANH_CLAMP));
        const T gx = ga * oma2;
        w.out[b * 2 * m + i] = gx;
        w.out[b * 2 * m + m + i] = (gx * e[k] * s.std[k] - gl) * inside(s.raw[k], lo_, hi_);
      }
    }
    net_.backward(B, x, s.hidden, w.out, w.g0, w.g1, grads, true, x_bar);
  }

 private:
  ReluMlp<T> net_;
  const int64_t od, m;
  const T lo_, hi_;
};

}  // namespace
