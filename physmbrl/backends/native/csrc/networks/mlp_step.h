// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "actor.h"

namespace {

// ---------------------------------------------------------------------------------------
// A ReLU-MLP dynamics model's step (the DNN: physmbrl.models.dnn):
// next obs = net([obs, clip(a, -1, 1) * action_scale])
// ---------------------------------------------------------------------------------------
template <typename T>
class ReluMlpStep {
 public:
  struct Saved {
    const T* obs;  // the step's inputs (set by the caller)
    const T* action;
    T *x, *hidden;  // the net's input and hidden outputs
  };
  struct Scratch {
    T *g0, *g1, *gx;
  };

  ReluMlpStep(const std::vector<Tensor>& prm, const Tensor& action_scale, int64_t obs_dim, at::ScalarType st)
      : od(obs_dim), m(action_scale.numel()),
        net_(prm, obs_dim + action_scale.numel(), obs_dim, st, "dynamics model") {
    scale_tensor_ = checked(action_scale, {m}, st, "action_scale");
    scale_ = scale_tensor_.data_ptr<T>();
  }

  int64_t obs_dim() const { return od; }
  int64_t action_dim() const { return m; }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.x = cv.take(B * (od + m));
    s.hidden = cv.take(B * net_.hidden_total());
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    w.g0 = cv.take(B * net_.widest());
    w.g1 = cv.take(B * net_.widest());
    w.gx = cv.take(B * (od + m));
  }

  void forward(int64_t B, const Saved& s, const Scratch&, T* out) const {
    for (int64_t b = 0; b < B; ++b) {
      T* xb = s.x + b * (od + m);
      std::memcpy(xb, s.obs + b * od, od * sizeof(T));
      for (int64_t i = 0; i < m; ++i) xb[od + i] = clamp(s.action[b * m + i], T(-1), T(1)) * scale_[i];
    }
    net_.forward(B, s.x, s.hidden, out);
  }

  // obs_bar (B, od), action_bar (B, m) from gout (B, od); grads (the net's, 2 per layer, written):
  // the parameters' gradients, or null for none (behaviour learning: the model is frozen)
  void backward(int64_t B, const T* gout, const Saved& s, const Scratch& w, T* obs_bar, T* action_bar,
                T* const* grads = nullptr) const {
    net_.backward(B, s.x, s.hidden, gout, w.g0, w.g1, grads, false, w.gx);
    for (int64_t b = 0; b < B; ++b) {
      const T* g = w.gx + b * (od + m);
      std::memcpy(obs_bar + b * od, g, od * sizeof(T));
      for (int64_t i = 0; i < m; ++i)
        action_bar[b * m + i] = g[od + i] * scale_[i] * inside(s.action[b * m + i], T(-1), T(1));
    }
  }

 private:
  const int64_t od, m;
  ReluMlp<T> net_;
  Tensor scale_tensor_;
  const T* scale_;
};

}  // namespace
