// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "rollout.h"

namespace {

// ---------------------------------------------------------------------------------------
// The module's functions (float32 and float64)
// ---------------------------------------------------------------------------------------
enum class Kind { ACCELERATION = 1, STEP = 2 };

// The intermediates of one forward / step_forward, held for its backward.
struct SavedTensors {
  Buffer buf;
  Kind kind;
  int64_t B;
  at::ScalarType dtype;
  int64_t chunks = 1;  // row chunks (RowChunks) of the forward (step_forward's; forward's: 1)
};

template <typename F>
auto dispatch(at::ScalarType st, F&& f) {
  if (st == at::kDouble) return f(double());
  return f(float());
}

void check_saved(const SavedTensors& sv, Kind kind, at::ScalarType st, const char* fn) {
  TORCH_CHECK(sv.kind == kind, fn, ": these intermediates are of another kernel function");
  TORCH_CHECK(sv.dtype == st, fn, ": the gradient's dtype differs from the forward's");
}

// The index of the V-net's output bias in the parameters: it gets no gradient (dV/dq does not
// depend on it); the DLNN's dissipation parameters come after it
size_t v_bias_index(const Config& c) { return 4 * (c.n_hidden + 1) - 1; }

// Output tensors for parameter gradients (the V-net's output bias: none); all undefined without wgrad
template <typename T>
std::vector<Tensor> gradient_tensors(const Config& c, const std::vector<Tensor>& prm, bool wgrad,
                                     std::vector<T*>& ptrs) {
  std::vector<Tensor> res(prm.size());
  ptrs.assign(prm.size(), nullptr);
  if (!wgrad) return res;
  for (size_t i = 0; i < prm.size(); ++i) {
    if (i == v_bias_index(c)) continue;
    res[i] = at::empty(prm[i].sizes(), prm[i].options());
    ptrs[i] = res[i].data_ptr<T>();
  }
  return res;
}

std::tuple<Tensor, SavedTensors> forward(const Config& c, const Tensor& q_, const Tensor& v_, const Tensor& tau_,
                                         const std::vector<Tensor>& prm) {
  const at::ScalarType st = float_dtype(q_, "q");
  TORCH_CHECK(q_.dim() == 2 && q_.size(1) == c.n, "q must be (B, n)");
  const int64_t B = q_.size(0), n = c.n;
  const Tensor q = q_.contiguous(), v = checked(v_, {B, n}, st, "v"), tau = checked(tau_, {B, n}, st, "tau");
  return dispatch(st, [&](auto zero) -> std::tuple<Tensor, SavedTensors> {
    using T = decltype(zero);
    Acceleration<T> acc(c, prm, st);
    typename Acceleration<T>::Saved s;
    typename Acceleration<T>::Scratch w;
    Buffer saved = carve_buffer<T>([&](Carver<T>& cv) { acc.carve(cv, B, s); });
    Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) { acc.carve(cv, B, w); });
    acc.forward(B, q.data_ptr<T>(), v.data_ptr<T>(), n, tau.data_ptr<T>(), s, w);
    Tensor qdd = at::empty({B, n}, q.options());
    std::memcpy(qdd.data_ptr<T>(), s.qdd, B * n * sizeof(T));
    return {qdd, SavedTensors{saved, Kind::ACCELERATION, B, st}};
  });
}

// [q_bar, v_bar, tau_bar, *param grads] (param grads undefined without wgrad; the V-net's output bias: none)
std::vector<Tensor> backward(const Config& c, const Tensor& qdd_bar_, const SavedTensors& sv,
                             const std::vector<Tensor>& prm, bool wgrad) {
  check_saved(sv, Kind::ACCELERATION, qdd_bar_.scalar_type(), "backward");
  const int64_t B = sv.B, n = c.n;
  const Tensor qdd_bar = checked(qdd_bar_, {B, n}, sv.dtype, "qdd_bar");
  return dispatch(sv.dtype, [&](auto zero) {
    using T = decltype(zero);
    Acceleration<T> acc(c, prm, sv.dtype);
    typename Acceleration<T>::Saved s;
    typename Acceleration<T>::Scratch w;
    recarve<T>(sv.buf, [&](Carver<T>& cv) { acc.carve(cv, B, s); });
    Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) { acc.carve(cv, B, w); });
    std::vector<Tensor> res;
    for (int i = 0; i < 3; ++i) res.push_back(at::empty({B, n}, qdd_bar.options()));
    std::vector<T*> gp;
    std::vector<Tensor> grads = gradient_tensors<T>(c, prm, wgrad, gp);
    acc.backward(B, qdd_bar.data_ptr<T>(), s, w, res[0].data_ptr<T>(), res[1].data_ptr<T>(), res[2].data_ptr<T>(),
                 wgrad ? gp.data() : nullptr, false);
    res.insert(res.end(), grads.begin(), grads.end());
    return res;
  });
}

// The saved buffer of step_forward: its own copies of obs and action (returned), then LnnStep::Saved
template <typename T>
std::pair<T*, T*> carve_step(Carver<T>& cv, const LnnStep<T>& step, int64_t B, typename LnnStep<T>::Saved& s) {
  T* obs = cv.take(B * step.obs_dim());
  T* action = cv.take(B * step.action_dim());
  step.carve(cv, B, s);
  s.obs = obs;
  s.action = action;
  return {obs, action};
}

std::tuple<Tensor, SavedTensors> step_forward(const Config& c, const Tensor& obs_, const Tensor& action_,
                                              const Tensor& action_to_torque, double dt,
                                              const std::vector<Tensor>& prm) {
  const at::ScalarType st = float_dtype(obs_, "obs");
  TORCH_CHECK(action_.device().is_cpu(), "the native LNN kernel runs on CPU tensors only");
  const int64_t od = c.n_p + 2 * c.n_r + c.n, m = action_to_torque.size(0);
  TORCH_CHECK(obs_.dim() == 2 && obs_.size(1) == od, "obs must be (B, ", od, ")");
  const int64_t B = obs_.size(0);
  TORCH_CHECK(action_.dim() == 2 && action_.size(0) == B && action_.size(1) == m, "action must be (B, ", m, ")");
  TORCH_CHECK(action_.scalar_type() == st, "obs and action must have the same dtype");
  const Tensor obs = obs_.contiguous(), action = action_.contiguous();
  return dispatch(st, [&](auto zero) -> std::tuple<Tensor, SavedTensors> {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, prm, st);
    const RowChunks ch = split_rows(B, chunk_count(B));
    const int64_t C = ch.count();
    std::vector<typename LnnStep<T>::Saved> s(C);  // per row chunk (one: the whole batch)
    std::vector<typename LnnStep<T>::Scratch> w(C);
    std::vector<std::pair<T*, T*>> copies(C);
    Buffer saved = carve_buffer<T>([&](Carver<T>& cv) {
      for (int64_t k = 0; k < C; ++k) copies[k] = carve_step(cv, step, ch.rows[k], s[k]);
    });
    Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) {
      for (int64_t k = 0; k < C; ++k) step.carve(cv, ch.rows[k], w[k]);
    });
    Tensor out = at::empty({B, od}, obs.options());
    const T *o = obs.data_ptr<T>(), *a = action.data_ptr<T>();
    T* y = out.data_ptr<T>();
    for_each_chunk(C, [&](int64_t k) {
      const int64_t r0 = ch.first[k], Bc = ch.rows[k];
      std::memcpy(copies[k].first, o + r0 * od, Bc * od * sizeof(T));
      std::memcpy(copies[k].second, a + r0 * m, Bc * m * sizeof(T));
      step.forward(Bc, s[k], w[k], y + r0 * od);
    });
    return {out, SavedTensors{saved, Kind::STEP, B, st, C}};
  });
}

// [obs_bar, action_bar, *param grads] (param grads undefined without wgrad; the V-net's output bias: none)
std::vector<Tensor> step_backward(const Config& c, const Tensor& gout_, const SavedTensors& sv,
                                  const Tensor& action_to_torque, double dt, const std::vector<Tensor>& prm,
                                  bool wgrad) {
  check_saved(sv, Kind::STEP, gout_.scalar_type(), "step_backward");
  const int64_t B = sv.B, od = c.n_p + 2 * c.n_r + c.n;
  const Tensor gout = checked(gout_, {B, od}, sv.dtype, "the next observation's gradient");
  return dispatch(sv.dtype, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, prm, sv.dtype);
    TORCH_CHECK(sv.chunks >= 1 && sv.chunks <= std::max<int64_t>(B, 1), "step_backward: bad row chunks");
    const RowChunks ch = split_rows(B, sv.chunks);
    const int64_t C = ch.count(), m = step.action_dim();
    std::vector<typename LnnStep<T>::Saved> s(C);
    std::vector<typename LnnStep<T>::Scratch> w(C);
    recarve<T>(sv.buf, [&](Carver<T>& cv) {
      for (int64_t k = 0; k < C; ++k) carve_step(cv, step, ch.rows[k], s[k]);
    });
    Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) {
      for (int64_t k = 0; k < C; ++k) step.carve(cv, ch.rows[k], w[k]);
    });
    std::vector<Tensor> res{at::empty({B, od}, gout.options()), at::empty({B, m}, gout.options())};
    std::vector<T*> gp;
    std::vector<Tensor> grads = gradient_tensors<T>(c, prm, wgrad, gp);
    std::vector<int64_t> sizes;
    for (const Tensor& p : prm) sizes.push_back(p.numel());
    std::vector<std::vector<T*>> cgp;  // per chunk: its gradients (chunk 0: the outputs'), written
    Buffer chunk_grads = chunk_gradients<T>(wgrad ? C : 1, gp, sizes, cgp);
    const T* g = gout.data_ptr<T>();
    T *ob = res[0].data_ptr<T>(), *ab = res[1].data_ptr<T>();
    for_each_chunk(C, [&](int64_t k) {
      const int64_t r0 = ch.first[k];
      step.backward(ch.rows[k], g + r0 * od, s[k], w[k], ob + r0 * od, ab + r0 * m,
                    wgrad ? cgp[k].data() : nullptr);
    });
    if (wgrad) add_chunk_gradients(cgp, sizes);
    res.insert(res.end(), grads.begin(), grads.end());
    return res;
  });
}

// An imagined rollout of the LNN: states (T+1, B, obs), log pi (T, B), the intermediates
std::tuple<Tensor, Tensor, ImagineSaved> imagine_forward(const Config& c, const Tensor& s0, const Tensor& eps,
                                                         const Tensor& action_to_torque, double dt,
                                                         const std::vector<Tensor>& aprm,
                                                         const std::vector<Tensor>& lprm, double log_std_min,
                                                         double log_std_max) {
  const at::ScalarType st = float_dtype(s0, "s0");
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, lprm, st);
    TanhGaussianActor<T> actor(aprm, step.obs_dim(), step.action_dim(), log_std_min, log_std_max, st);
    return rollout_forward<T>(step, actor, Rollout::LNN, s0, eps);
  });
}

std::vector<Tensor> imagine_backward(const Config& c, const Tensor& gS, const Tensor& glogp,
                                     const ImagineSaved& sv, const Tensor& eps, const Tensor& action_to_torque,
                                     double dt, const std::vector<Tensor>& aprm, const std::vector<Tensor>& lprm,
                                     double log_std_min, double log_std_max) {
  return dispatch(sv.dtype, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, lprm, sv.dtype);
    TanhGaussianActor<T> actor(aprm, step.obs_dim(), step.action_dim(), log_std_min, log_std_max, sv.dtype);
    return rollout_backward<T>(step, actor, Rollout::LNN, gS, glogp, sv, eps, aprm);
  });
}

// An imagined rollout of a ReLU-MLP dynamics model (next obs = net([obs, clip(a) * action_scale]))
std::tuple<Tensor, Tensor, ImagineSaved> mlp_imagine_forward(const Tensor& s0, const Tensor& eps,
                                                             const Tensor& action_scale,
                                                             const std::vector<Tensor>& aprm,
                                                             const std::vector<Tensor>& dprm, double log_std_min,
                                                             double log_std_max) {
  const at::ScalarType st = float_dtype(s0, "s0");
  TORCH_CHECK(s0.dim() == 2, "s0 must be (B, obs)");
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    ReluMlpStep<T> step(dprm, action_scale, s0.size(1), st);
    TanhGaussianActor<T> actor(aprm, step.obs_dim(), step.action_dim(), log_std_min, log_std_max, st);
    return rollout_forward<T>(step, actor, Rollout::MLP, s0, eps);
  });
}

std::vector<Tensor> mlp_imagine_backward(const Tensor& gS, const Tensor& glogp, const ImagineSaved& sv,
                                         const Tensor& eps, const Tensor& action_scale,
                                         const std::vector<Tensor>& aprm, const std::vector<Tensor>& dprm,
                                         double log_std_min, double log_std_max) {
  TORCH_CHECK(!aprm.empty() && aprm[0].dim() == 2, "expected the actor's parameters");
  return dispatch(sv.dtype, [&](auto zero) {
    using T = decltype(zero);
    ReluMlpStep<T> step(dprm, action_scale, aprm[0].size(1), sv.dtype);
    TanhGaussianActor<T> actor(aprm, step.obs_dim(), step.action_dim(), log_std_min, log_std_max, sv.dtype);
    return rollout_backward<T>(step, actor, Rollout::MLP, gS, glogp, sv, eps, aprm);
  });
}

// The mean L1 loss's adjoint in place: out (N values) := sign(out - target) / N_mean, autograd's
// d|e|/de (0 at 0 and at NaN, as torch.sign), N_mean the count the mean is over (N, or the whole
// batch's for one row chunk of it); returns sum |out - target| (in long double)
template <typename T>
long double l1_adjoint(int64_t N, const T* target, T* out, int64_t N_mean) {
  long double sum = 0;
  for (int64_t i = 0; i < N; ++i) {
    const T e = out[i] - target[i];
    sum += std::abs(e);
    out[i] = (T(e > T(0)) - T(e < T(0))) / T(N_mean);
  }
  return sum;
}

// A ReLU MLP's mean L1 loss |net(x) - target|.mean() on B rows and its parameters' gradients,
// written into grads (2 per layer)
template <typename T>
class ReluMlpL1 {
 public:
  explicit ReluMlpL1(const ReluMlp<T>& net) : net_(net) {}
  void carve(Carver<T>& cv, int64_t B, int64_t n_out) {
    hidden_ = cv.take(B * net_.hidden_total());
    out_ = cv.take(B * n_out);
    g0_ = cv.take(B * net_.widest());
    g1_ = cv.take(B * net_.widest());
  }
  T operator()(int64_t B, int64_t n_out, const T* x, const T* target, T* const* grads) const {
    net_.forward(B, x, hidden_, out_);
    const long double sum = l1_adjoint(B * n_out, target, out_, B * n_out);
    net_.backward(B, x, hidden_, out_, g0_, g1_, grads, false, nullptr);
    return T(sum / (B * n_out));
  }

 private:
  const ReluMlp<T>& net_;
  T *hidden_, *out_, *g0_, *g1_;
};

void check_gradients(const std::vector<Tensor>& prm, const std::vector<Tensor>& grads, at::ScalarType st,
                     const char* what) {
  TORCH_CHECK(grads.size() == prm.size(), what, ": expected one gradient tensor per parameter");
  for (size_t i = 0; i < prm.size(); ++i)
    TORCH_CHECK(grads[i].numel() == 0 || (grads[i].is_contiguous() && grads[i].sizes() == prm[i].sizes() &&
                                          grads[i].scalar_type() == st && grads[i].device().is_cpu()),
                what, ": gradient ", i, " must be a contiguous CPU tensor of its parameter's shape and dtype",
                " (or empty: none)");
}

// Mean L1 loss |net(x) - target|.mean() of a ReLU MLP (a 0-d tensor) and its parameters' gradients,
// written into grads (contiguous, one per parameter), with autograd's conventions (d|e|/de = sign(e),
// 0 at 0 and at NaN, as torch.sign): models.mlp.relu_mlp_l1_backward in one call.
Tensor mlp_l1_backward(const Tensor& x_, const Tensor& target_, const std::vector<Tensor>& prm,
                       const std::vector<Tensor>& grads) {
  const at::ScalarType st = float_dtype(x_, "x");
  TORCH_CHECK(x_.dim() == 2 && target_.dim() == 2 && target_.size(0) == x_.size(0),
              "x, target must be (B, in), (B, out)");
  const int64_t B = x_.size(0), n_out = target_.size(1);
  const Tensor x = x_.contiguous(), target = checked(target_, {B, n_out}, st, "target");
  check_gradients(prm, grads, st, "mlp_l1_backward");
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    const ReluMlp<T> net(prm, x.size(1), n_out, st, "ReLU MLP");
    // products this small (batch 64, 64 wide) lose on more than one BLAS thread
    SequentialBlas sequential;
    ReluMlpL1<T> l1(net);
    Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) { l1.carve(cv, B, n_out); });
    std::vector<T*> gp;
    for (const Tensor& g : grads) {
      TORCH_CHECK(g.numel() > 0, "mlp_l1_backward: every parameter needs a gradient tensor");
      gp.push_back(g.data_ptr<T>());
    }
    Tensor loss = at::empty({}, x.options());
    *loss.data_ptr<T>() = l1(B, n_out, x.data_ptr<T>(), target.data_ptr<T>(), gp.data());
    return loss;
  });
}

}  // namespace
