// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "dissipation.h"

namespace {

// ---------------------------------------------------------------------------------------
// One Ralston RK2 step in observation space (LNN.forward): obs, action -> next obs.
// obs = [q_prismatic, (cos q_r, sin q_r) interleaved, v]; tau = clip(a, -1, 1) @ action_to_torque (m, n).
// ---------------------------------------------------------------------------------------
constexpr double RALSTON_ALPHA = 2.0 / 3.0;

template <typename T>
class LnnStep {
 public:
  struct Saved {
    const T* obs;     // the step's inputs (set by the caller)
    const T* action;
    T* qn;            // q of the next observation
    typename Acceleration<T>::Saved a1, a2;
    typename Dissipation<T>::Saved d1, d2;  // the DLNN's (nothing for the LNN)
  };
  struct Scratch {
    typename Acceleration<T>::Scratch acc;
    typename Dissipation<T>::Scratch dis;
    T *q, *tau, *q2, *v2, *vn, *tau1, *tau2;  // forward (tau1, tau2: each stage's tau + tau_D, the DLNN's)
    T *qn_bar, *vn_bar, *a2_bar, *q2_bar, *v2_acc_bar, *tau2_bar, *v2_bar, *q_bar, *v_bar, *a1_bar, *q1_bar,
        *v1_bar, *tau1_bar;                                                       // backward
  };

  LnnStep(const Config& c, const Tensor& action_to_torque, double dt, const std::vector<Tensor>& prm,
          at::ScalarType st)
      : c_(c), acc_(c, lagrangian(c, prm), st), dis_(c, prm, 4 * (c.n_hidden + 1), st), n(c.n), np_(c.n_p),
        nr(c.n_r), nin(c.n_p + 2 * c.n_r), od(c.n_p + 2 * c.n_r + c.n), dt_(dt) {
    TORCH_CHECK(action_to_torque.dim() == 2 && action_to_torque.size(1) == n, "action_to_torque must be (m, ", n,
                ")");
    m = action_to_torque.size(0);
    a2t_tensor_ = checked(action_to_torque, {m, n}, st, "action_to_torque");
    a2t_ = a2t_tensor_.data_ptr<T>();
  }

  int64_t obs_dim() const { return od; }
  int64_t action_dim() const { return m; }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.qn = cv.take(B * n);
    acc_.carve(cv, B, s.a1);
    acc_.carve(cv, B, s.a2);
    dis_.carve(cv, B, s.d1);
    dis_.carve(cv, B, s.d2);
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    acc_.carve(cv, B, w.acc);
    dis_.carve(cv, B, w.dis);
    for (T** p : {&w.q, &w.tau, &w.q2, &w.v2, &w.vn, &w.qn_bar, &w.vn_bar, &w.a2_bar, &w.q2_bar, &w.v2_acc_bar,
                  &w.tau2_bar, &w.v2_bar, &w.q_bar, &w.v_bar, &w.a1_bar, &w.q1_bar, &w.v1_bar, &w.tau1_bar})
      *p = cv.take(B * n);
    w.tau1 = w.tau2 = w.tau;  // the LNN: both stages at tau
    if (dis_.active()) {
      w.tau1 = cv.take(B * n);
      w.tau2 = cv.take(B * n);
    }
  }

  // out (B, od): the next observation of s.obs, s.action
  void forward(int64_t B, const Saved& s, const Scratch& w, T* out) const {
    const T al = T(RALSTON_ALPHA * dt_), h = T(dt_), w2 = T(1.0 / (2.0 * RALSTON_ALPHA)),
            w1 = T(1.0 - 1.0 / (2.0 * RALSTON_ALPHA));
    // q from the observation (atan2), v its velocities, tau = clip(a) @ action_to_torque
    for (int64_t b = 0; b < B; ++b) {
      const T* o = s.obs + b * od;
      T* qb = w.q + b * n;
      for (int64_t i = 0; i < np_; ++i) qb[c_.prismatic[i]] = o[i];
      for (int64_t r = 0; r < nr; ++r) qb[c_.revolute[r]] = std::atan2(o[np_ + 2 * r + 1], o[np_ + 2 * r]);
      for (int64_t j = 0; j < n; ++j) {
        T acc = 0;
        for (int64_t i = 0; i < m; ++i) acc += clamp(s.action[b * m + i], T(-1), T(1)) * a2t_[i * n + j];
        w.tau[b * n + j] = acc;
      }
    }
    // a1 = q''(q, v); q2 = q + al h v, v2 = v + al h a1; a2 = q''(q2, v2)
    if (dis_.active()) dis_.forward(B, w.q, s.obs + nin, od, w.tau, s.d1, w.dis, w.tau1);
    acc_.forward(B, w.q, s.obs + nin, od, w.tau1, s.a1, w.acc);
    const T *v = s.a1.v, *a1 = s.a1.qdd;
    for (int64_t i = 0; i < B * n; ++i) {
      w.q2[i] = w.q[i] + al * v[i];
      w.v2[i] = v[i] + al * a1[i];
    }
    if (dis_.active()) dis_.forward(B, w.q2, w.v2, n, w.tau, s.d2, w.dis, w.tau2);
    acc_.forward(B, w.q2, w.v2, n, w.tau2, s.a2, w.acc);
    // q' = q + h (w1 v + w2 v2), v' = v + h (w1 a1 + w2 a2), as an observation
    const T* a2 = s.a2.qdd;
    for (int64_t i = 0; i < B * n; ++i) {
      s.qn[i] = w.q[i] + h * (w1 * v[i] + w2 * w.v2[i]);
      w.vn[i] = v[i] + h * (w1 * a1[i] + w2 * a2[i]);
    }
    for (int64_t b = 0; b < B; ++b) {
      T* o = out + b * od;
      const T* qb = s.qn + b * n;
      for (int64_t i = 0; i < np_; ++i) o[i] = qb[c_.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const T a = qb[c_.revolute[r]];
        o[np_ + 2 * r] = std::cos(a);
        o[np_ + 2 * r + 1] = std::sin(a);
      }
      for (int64_t i = 0; i < n; ++i) o[nin + i] = w.vn[b * n + i];
    }
  }

  // obs_bar (B, od) and action_bar (B, m) from the next observation's gradient gout (B, od);
  // grads: null, or the parameters' gradients (written), as Acceleration::backward
  void backward(int64_t B, const T* gout, const Saved& s, const Scratch& w, T* obs_bar, T* action_bar,
                T* const* grads = nullptr) const {
    const T al = T(RALSTON_ALPHA * dt_), hw2 = T(dt_ * (1.0 / (2.0 * RALSTON_ALPHA))),
            hw1 = T(dt_ * (1.0 - 1.0 / (2.0 * RALSTON_ALPHA)));
    // qn_bar through (cos, sin) of qn; vn_bar
    for (int64_t b = 0; b < B; ++b) {
      const T* g = gout + b * od;
      T* qb = w.qn_bar + b * n;
      for (int64_t i = 0; i < np_; ++i) qb[c_.prismatic[i]] = g[i];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r];
        const T a = s.qn[b * n + j];
        qb[j] = -std::sin(a) * g[np_ + 2 * r] + std::cos(a) * g[np_ + 2 * r + 1];
      }
      for (int64_t i = 0; i < n; ++i) w.vn_bar[b * n + i] = g[nin + i];
    }
    // q' = q + h (w1 v + w2 v2), v' = v + h (w1 a1 + w2 a2); q2 = q + al h v, v2 = v + al h a1
    for (int64_t i = 0; i < B * n; ++i) w.a2_bar[i] = hw2 * w.vn_bar[i];
    acc_.backward(B, w.a2_bar, s.a2, w.acc, w.q2_bar, w.v2_acc_bar, w.tau2_bar, grads, false);
    T* const* dgrads = grads ? grads + 4 * (c_.n_hidden + 1) : nullptr;  // the dissipation's parameters
    if (dis_.active()) dis_.backward(B, w.tau2_bar, s.d2, w.dis, w.q2_bar, w.v2_acc_bar, dgrads, false);
    for (int64_t i = 0; i < B * n; ++i) {
      w.q_bar[i] = w.qn_bar[i] + w.q2_bar[i];
      w.v2_bar[i] = hw2 * w.qn_bar[i] + w.v2_acc_bar[i];
      w.v_bar[i] = w.vn_bar[i] + hw1 * w.qn_bar[i] + al * w.q2_bar[i] + w.v2_bar[i];
      w.a1_bar[i] = hw1 * w.vn_bar[i] + al * w.v2_bar[i];
    }
    acc_.backward(B, w.a1_bar, s.a1, w.acc, w.q1_bar, w.v1_bar, w.tau1_bar, grads, true);
    if (dis_.active()) dis_.backward(B, w.tau1_bar, s.d1, w.dis, w.q1_bar, w.v1_bar, dgrads, true);
    // tau = clip(a) @ action_to_torque: action_bar = (tau_bar action_to_torque^T) * [-1 <= a <= 1]
    for (int64_t b = 0; b < B; ++b)
      for (int64_t i = 0; i < m; ++i) {
        T acc = 0;
        for (int64_t j = 0; j < n; ++j) acc += (w.tau1_bar[b * n + j] + w.tau2_bar[b * n + j]) * a2t_[i * n + j];
        action_bar[b * m + i] = acc * inside(s.action[b * m + i], T(-1), T(1));
      }
    // obs_bar: q_r = atan2(s, c), v
    for (int64_t b = 0; b < B; ++b) {
      const T* o = s.obs + b * od;
      T* ob = obs_bar + b * od;
      const T *qb = w.q_bar + b * n, *q1 = w.q1_bar + b * n;
      for (int64_t i = 0; i < np_; ++i) ob[i] = qb[c_.prismatic[i]] + q1[c_.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r];
        const T co = o[np_ + 2 * r], si = o[np_ + 2 * r + 1];
        const T rr = co * co + si * si, g = qb[j] + q1[j];
        ob[np_ + 2 * r] = -si / rr * g;
        ob[np_ + 2 * r + 1] = co / rr * g;
      }
      for (int64_t i = 0; i < n; ++i) ob[nin + i] = w.v_bar[b * n + i] + w.v1_bar[b * n + i];
    }
  }

 private:
  // The L-net's and V-net's parameters, the acceleration's (the DLNN's dissipation parameters follow)
  static std::vector<Tensor> lagrangian(const Config& c, const std::vector<Tensor>& prm) {
    const size_t k = 4 * (c.n_hidden + 1);
    TORCH_CHECK(prm.size() >= k, "expected the L-net and V-net parameters");
    return std::vector<Tensor>(prm.begin(), prm.begin() + k);
  }

  const Config& c_;
  Acceleration<T> acc_;
  Dissipation<T> dis_;
  const int64_t n, np_, nr, nin, od;
  int64_t m;
  double dt_;
  Tensor a2t_tensor_;  // keeps a2t_ alive if action_to_torque had to be made contiguous
  const T* a2t_;
};

}  // namespace
