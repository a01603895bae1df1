// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "tensor_calls.h"

namespace {

// ---------------------------------------------------------------------------------------
// Model learning end to end: k batches of MBRLAgent.model_step in one call.  Per batch: the
// dynamics model's mean L1 loss of the next observation and its gradient, the reward model's
// mean L1 loss and gradient, each network's gradient clipped to a norm of at most max_norm, the
// batch skipped (no update) if any norm or loss is not finite, else one AdamW step of both
// networks.  The same expressions as the Python path (the tests compare the two); at batch 64
// that path spends more time between its kernels than in them.
// ---------------------------------------------------------------------------------------
struct AdamWHyper {
  double lr, beta1, beta2, eps, weight_decay, max_norm;
};

AdamWHyper adamw_hyper(const std::vector<double>& v) {
  TORCH_CHECK(v.size() == 6, "expected [lr, beta1, beta2, eps, weight_decay, max_norm]");
  TORCH_CHECK(v[0] > 0 && v[1] >= 0 && v[1] < 1 && v[2] >= 0 && v[2] < 1 && v[3] >= 0 && v[5] > 0,
              "AdamW hyperparameters out of range: lr ", v[0], ", betas ", v[1], ", ", v[2], ", eps ", v[3],
              ", max_norm ", v[5]);
  return {v[0], v[1], v[2], v[3], v[4], v[5]};
}

// One network's flat parameter buffer and its gradient and AdamW moments (torch's fused AdamW state)
template <typename T>
struct FlatAdamW {
  T *param, *grad, *exp_avg, *exp_avg_sq;
  int64_t size;

  // torch.nn.utils.clip_grad_norm_ of the physmbrl optimiser (FlatParams.clip_grad_norm_):
  // g *= min(1, max_norm / (|g| + 1e-6)), written as torch evaluates it (max_norm * 1/(|g| + 1e-6))
  T clip(double max_norm) const {
    double ss = 0;
    for (int64_t i = 0; i < size; ++i) ss += double(grad[i]) * double(grad[i]);
    const T norm = T(std::sqrt(ss));
    T scale = (T(1) / (norm + T(1e-6))) * T(max_norm);
    scale = scale > T(1) ? T(1) : scale;  // NaN stays NaN, as at::clamp
    if (!(scale == T(1)))
      for (int64_t i = 0; i < size; ++i) grad[i] *= scale;
    return norm;
  }

  // One step of torch's fused AdamW (decoupled weight decay; no amsgrad, no maximize), step >= 1
  void step(double step, const AdamWHyper& h) const {
    const double bc1 = 1 - std::pow(h.beta1, step), bc2 = 1 - std::pow(h.beta2, step);
    const T step_size = T(h.lr / bc1), bc2_sqrt = T(std::sqrt(bc2)), decay = T(1 - h.lr * h.weight_decay),
            w1 = T(1 - h.beta1), b2 = T(h.beta2), w2 = T(1 - h.beta2), eps = T(h.eps);
    const bool small = std::abs(w1) < T(0.5);
    for (int64_t i = 0; i < size; ++i) {
      const T g = grad[i], p = param[i] * decay, m0 = exp_avg[i];
      const T m = small ? m0 + w1 * (g - m0) : g - (g - m0) * (T(1) - w1);  // exp_avg.lerp_(g, 1 - beta1)
      const T v = exp_avg_sq[i] * b2 + w2 * g * g;
      exp_avg[i] = m;
      exp_avg_sq[i] = v;
      param[i] = p - step_size * m / (std::sqrt(v) / bc2_sqrt + eps);
    }
  }
};

// The update of one batch for a pair of networks trained together (dynamics and reward model; actor and
// critic): clip each network's gradient, check that the norms and losses are finite (the agent's check,
// summed in its order: norm_a + norm_b + loss_a + loss_b), then advance both step counts and take both
// AdamW steps. A non-finite batch leaves parameters, moments and step counts as they were. -> applied?
template <typename T>
bool step_pair(const FlatAdamW<T>& a, const FlatAdamW<T>& b, double& step_a, double& step_b, T loss_a, T loss_b,
               const AdamWHyper& h) {
  const T na = a.clip(h.max_norm), nb = b.clip(h.max_norm);
  if (!std::isfinite(na + nb + loss_a + loss_b)) return false;
  step_a += 1;
  step_b += 1;
  a.step(float(step_a), h);  // torch keeps the step count in float32
  b.step(float(step_b), h);
  return true;
}

// [params, grads, exp_avgs, exp_avg_sqs] of one network -> FlatAdamW, checked
template <typename T>
FlatAdamW<T> flat_adamw(const std::vector<Tensor>& t, at::ScalarType st, const char* what) {
  TORCH_CHECK(t.size() == 4, what, ": expected [param, grad, exp_avg, exp_avg_sq]");
  const int64_t size = t[0].numel();
  for (const Tensor& x : t)
    TORCH_CHECK(x.dim() == 1 && x.numel() == size && x.is_contiguous() && x.scalar_type() == st &&
                    x.device().is_cpu(),
                what, ": the flat parameter, gradient and AdamW moments must be contiguous 1-d CPU tensors of ",
                size, " elements and of the inputs' dtype");
  return {t[0].data_ptr<T>(), t[1].data_ptr<T>(), t[2].data_ptr<T>(), t[3].data_ptr<T>(), size};
}

// Per-parameter gradient pointers, each checked to lie in the network's flat gradient buffer (the
// clipping and AdamW read the gradients there); parameter `none` (if any) has none (null)
template <typename T>
std::vector<T*> gradient_pointers(const std::vector<Tensor>& prm, const std::vector<Tensor>& grads,
                                  const FlatAdamW<T>& flat, at::ScalarType st, const char* what,
                                  int64_t none = -1) {
  check_gradients(prm, grads, st, what);
  std::vector<T*> gp;
  for (size_t i = 0; i < grads.size(); ++i) {
    if ((int64_t)i == none) {
      gp.push_back(nullptr);  // whatever was passed for it
      continue;
    }
    TORCH_CHECK(grads[i].numel() > 0, what, ": parameter ", i, " has no gradient tensor");
    T* g = grads[i].data_ptr<T>();
    TORCH_CHECK(g >= flat.grad && g + grads[i].numel() <= flat.grad + flat.size, what, ": gradient ", i,
                " is not a view of the network's flat gradient buffer");
    gp.push_back(g);
  }
  return gp;
}

struct ModelBatches {  // the k batches of one call: obs, action (k, B, .), reward (k, B), next obs
  Tensor obs, action, reward, next_obs;
  int64_t k, B, od, m;
};

ModelBatches model_batches(const Tensor& O, const Tensor& A, const Tensor& R, const Tensor& O1, int64_t od,
                           int64_t m, at::ScalarType st) {
  TORCH_CHECK(O.dim() == 3 && O.size(2) == od, "obs must be (k, B, ", od, ")");
  const int64_t k = O.size(0), B = O.size(1);
  TORCH_CHECK(B >= 1, "empty model batches");
  return {checked(O, {k, B, od}, st, "obs"), checked(A, {k, B, m}, st, "action"),
          checked(R, {k, B}, st, "reward"), checked(O1, {k, B, od}, st, "next_obs"), k, B, od, m};
}

// The loop; dyn(i, grads) -> the dynamics loss of batch i, its gradients written into grads
template <typename T, typename DynamicsL1>
std::tuple<Tensor, Tensor> model_learning_loop(const ModelBatches& mb, DynamicsL1& dyn,
                                               const std::vector<Tensor>& rprm, const std::vector<Tensor>& rgrads,
                                               const FlatAdamW<T>& fd, const std::vector<Tensor>& rew_opt,
                                               Tensor dyn_step, Tensor rew_step, const AdamWHyper& h,
                                               at::ScalarType st) {
  const FlatAdamW<T> fr = flat_adamw<T>(rew_opt, st, "reward optimiser");
  const ReluMlp<T> reward(rprm, mb.od, 1, st, "reward model");
  const std::vector<T*> rgp = gradient_pointers<T>(rprm, rgrads, fr, st, "reward model");
  for (const Tensor& s : {dyn_step, rew_step})
    TORCH_CHECK(s.numel() == 1 && s.device().is_cpu(), "the AdamW steps must be one-element CPU tensors");
  double sd = dyn_step.item<double>(), sr = rew_step.item<double>();
  ReluMlpL1<T> rew_l1(reward);
  Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) { rew_l1.carve(cv, mb.B, 1); });
  Tensor losses = at::empty({mb.k, 2}, mb.obs.options());
  Tensor ok = at::empty({mb.k}, mb.obs.options().dtype(at::kBool));
  T* L = losses.data_ptr<T>();
  bool* okp = ok.data_ptr<bool>();
  const T* r = mb.reward.data_ptr<T>();
  const T* o1 = mb.next_obs.data_ptr<T>();
  for (int64_t i = 0; i < mb.k; ++i) {
    const T dl = dyn(i);
    T rl;
    {
      SequentialBlas sequential;  // products this small lose on more than one BLAS thread
      rl = rew_l1(mb.B, 1, o1 + i * mb.B * mb.od, r + i * mb.B, rgp.data());
    }
    const bool good = step_pair(fd, fr, sd, sr, dl, rl, h);
    L[2 * i] = dl;
    L[2 * i + 1] = rl;
    okp[i] = good;
  }
  dyn_step.fill_(sd);
  rew_step.fill_(sr);
  return {losses, ok};
}

// k LNN model batches: the dynamics loss is that of the Ralston RK2 step (step_forward / step_backward),
// its rows split into chunks on torch's threads as step_forward does
std::tuple<Tensor, Tensor> lnn_model_learning(const Config& c, const Tensor& action_to_torque, double dt,
                                              const std::vector<Tensor>& prm, const std::vector<Tensor>& grads,
                                              const std::vector<Tensor>& rprm, const std::vector<Tensor>& rgrads,
                                              const Tensor& O, const Tensor& A, const Tensor& R, const Tensor& O1,
                                              const std::vector<Tensor>& dyn_opt,
                                              const std::vector<Tensor>& rew_opt, Tensor dyn_step,
                                              Tensor rew_step, const std::vector<double>& hyper) {
  const AdamWHyper h = adamw_hyper(hyper);
  const at::ScalarType st = float_dtype(O, "obs");
  const int64_t od = c.n_p + 2 * c.n_r + c.n;
  const ModelBatches mb = model_batches(O, A, R, O1, od, action_to_torque.size(0), st);
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, prm, st);
    const FlatAdamW<T> fd = flat_adamw<T>(dyn_opt, st, "dynamics optimiser");
    // the V-net's output bias gets no gradient: dV/dq does not depend on it
    const std::vector<T*> gp = gradient_pointers<T>(prm, grads, fd, st, "LNN", (int64_t)v_bias_index(c));
    const int64_t B = mb.B, m = mb.m;
    const RowChunks ch = split_rows(B, chunk_count(B));
    const int64_t C = ch.count();
    std::vector<typename LnnStep<T>::Saved> s(C);
    std::vector<typename LnnStep<T>::Scratch> w(C);
    std::vector<int64_t> sizes;
    for (const Tensor& p : prm) sizes.push_back(p.numel());
    std::vector<std::vector<T*>> cgp;
    Buffer chunk_grads = chunk_gradients<T>(C, gp, sizes, cgp);
    T *y, *obs_bar, *action_bar;
    Buffer buf = carve_buffer<T>([&](Carver<T>& cv) {
      for (int64_t k = 0; k < C; ++k) {
        step.carve(cv, ch.rows[k], s[k]);
        step.carve(cv, ch.rows[k], w[k]);
      }
      y = cv.take(B * od);
      obs_bar = cv.take(B * od);
      action_bar = cv.take(B * m);
    });
    std::vector<long double> sums(C);
    const T *o = mb.obs.data_ptr<T>(), *a = mb.action.data_ptr<T>(), *o1 = mb.next_obs.data_ptr<T>();
    auto dyn = [&](int64_t i) -> T {
      const T *oi = o + i * B * od, *ai = a + i * B * m, *ti = o1 + i * B * od;
      for_each_chunk(C, [&](int64_t k) {
        const int64_t r0 = ch.first[k], Bc = ch.rows[k];
        s[k].obs = oi + r0 * od;
        s[k].action = ai + r0 * m;
        T* yk = y + r0 * od;
        step.forward(Bc, s[k], w[k], yk);
        // the chunk's share of the adjoint: sign(err) / (B od), as step_l1_loss_backward
        sums[k] = l1_adjoint(Bc * od, ti + r0 * od, yk, B * od);
        step.backward(Bc, yk, s[k], w[k], obs_bar + r0 * od, action_bar + r0 * m, cgp[k].data());
      });
      add_chunk_gradients(cgp, sizes);
      long double total = 0;
      for (int64_t k = 0; k < C; ++k) total += sums[k];
      return T(total / (B * od));
    };
    return model_learning_loop<T>(mb, dyn, rprm, rgrads, fd, rew_opt, dyn_step, rew_step, h, st);
  });
}

// k ReLU-MLP (DNN) model batches: next obs = net([obs, clip(a) * action_scale])
std::tuple<Tensor, Tensor> mlp_model_learning(const Tensor& action_scale, const std::vector<Tensor>& prm,
                                              const std::vector<Tensor>& grads, const std::vector<Tensor>& rprm,
                                              const std::vector<Tensor>& rgrads, const Tensor& O, const Tensor& A,
                                              const Tensor& R, const Tensor& O1,
                                              const std::vector<Tensor>& dyn_opt,
                                              const std::vector<Tensor>& rew_opt, Tensor dyn_step,
                                              Tensor rew_step, const std::vector<double>& hyper) {
  const AdamWHyper h = adamw_hyper(hyper);
  const at::ScalarType st = float_dtype(O, "obs");
  TORCH_CHECK(O.dim() == 3, "obs must be (k, B, obs)");
  const int64_t od = O.size(2);
  const ModelBatches mb = model_batches(O, A, R, O1, od, action_scale.numel(), st);
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    ReluMlpStep<T> step(prm, action_scale, od, st);
    const FlatAdamW<T> fd = flat_adamw<T>(dyn_opt, st, "dynamics optimiser");
    const std::vector<T*> gp = gradient_pointers<T>(prm, grads, fd, st, "dynamics model");
    const int64_t B = mb.B, m = mb.m;
    typename ReluMlpStep<T>::Saved s;
    typename ReluMlpStep<T>::Scratch w;
    T *y, *obs_bar, *action_bar;
    Buffer buf = carve_buffer<T>([&](Carver<T>& cv) {
      step.carve(cv, B, s);
      step.carve(cv, B, w);
      y = cv.take(B * od);
      obs_bar = cv.take(B * od);
      action_bar = cv.take(B * m);
    });
    const T *o = mb.obs.data_ptr<T>(), *a = mb.action.data_ptr<T>(), *o1 = mb.next_obs.data_ptr<T>();
    auto dyn = [&](int64_t i) -> T {
      SequentialBlas sequential;
      s.obs = o + i * B * od;
      s.action = a + i * B * m;
      step.forward(B, s, w, y);
      const long double sum = l1_adjoint(B * od, o1 + i * B * od, y, B * od);
      step.backward(B, y, s, w, obs_bar, action_bar, gp.data());
      return T(sum / (B * od));
    };
    return model_learning_loop<T>(mb, dyn, rprm, rgrads, fd, rew_opt, dyn_step, rew_step, h, st);
  });
}

}  // namespace
