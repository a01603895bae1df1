// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "behaviour_heads.h"

namespace {

// ---------------------------------------------------------------------------------------
// Behaviour learning end to end: k batches of MBRLAgent.behaviour_step in one call.  Per batch:
// the imagined rollout (run_rollout_forward), the heads (BehaviourHeads: the critic's gradient
// written), the rollout's adjoint (the actor's gradient written), each network's gradient clipped
// to a norm of at most max_norm, the batch skipped (no update) if a norm or loss is not finite,
// else one AdamW step of the actor and the critic and, every target_every applied updates, the
// critic copied into the target critic.  The same expressions as the Python path (the tests
// compare the two), with no tensor, autograd node or Python between batches.
// ---------------------------------------------------------------------------------------
struct BehaviourNets {  // everything of behaviour learning but the dynamics model
  std::vector<Tensor> aprm, agrads, actor_opt, cprm, cgrads, critic_opt, tprm, rprm;
  Tensor actor_step, critic_step;
};

template <typename T, typename Step>
std::tuple<Tensor, Tensor, int64_t> behaviour_learning_loop(const Step& step, const BehaviourNets& nets,
                                                            const Tensor& S0_, const Tensor& EPS_,
                                                            const std::vector<double>& hyper, double gamma,
                                                            double lam, double alpha, double log_std_min,
                                                            double log_std_max, int64_t updates,
                                                            int64_t target_every, double huber,
                                                            const std::vector<double>& bounds,
                                                            const std::vector<double>& state_lo,
                                                            const std::vector<double>& state_hi, at::ScalarType st) {
  const AdamWHyper h = adamw_hyper(hyper);
  const int64_t od = step.obs_dim(), m = step.action_dim();
  TORCH_CHECK(S0_.dim() == 3 && S0_.size(2) == od && S0_.size(1) >= 1, "start states must be (k, B, ", od, ")");
  const int64_t k = S0_.size(0), B = S0_.size(1);
  TORCH_CHECK(EPS_.dim() == 4 && EPS_.size(0) == k && EPS_.size(1) >= 1 && EPS_.size(2) == B && EPS_.size(3) == m,
              "noise must be (k, T, B, ", m, ") with T >= 1, got ", EPS_.sizes());
  const int64_t T_ = EPS_.size(1);
  TORCH_CHECK(target_every >= 1, "target_every must be at least 1");
  const Tensor S0 = checked(S0_, {k, B, od}, st, "start states"), EPS = checked(EPS_, {k, T_, B, m}, st, "noise");
  const FlatAdamW<T> fa = flat_adamw<T>(nets.actor_opt, st, "actor optimiser"),
                     fc = flat_adamw<T>(nets.critic_opt, st, "critic optimiser");
  const std::vector<T*> agp = gradient_pointers<T>(nets.aprm, nets.agrads, fa, st, "actor");
  const std::vector<T*> cgp = gradient_pointers<T>(nets.cprm, nets.cgrads, fc, st, "critic");
  TORCH_CHECK(nets.tprm.size() == nets.cprm.size(), "the target critic must have the critic's parameters");
  for (size_t i = 0; i < nets.tprm.size(); ++i)
    TORCH_CHECK(nets.tprm[i].sizes() == nets.cprm[i].sizes() && nets.tprm[i].is_contiguous() &&
                    nets.tprm[i].scalar_type() == st && nets.tprm[i].data_ptr() != nets.cprm[i].data_ptr(),
                "target critic parameter ", i, ": expected a separate contiguous copy of the critic's");
  for (const Tensor& s : {nets.actor_step, nets.critic_step})
    TORCH_CHECK(s.numel() == 1 && s.device().is_cpu(), "the AdamW steps must be one-element CPU tensors");
  const TanhGaussianActor<T> actor(nets.aprm, od, m, log_std_min, log_std_max, st);
  const RowChunks ch = split_rows(B, chunk_count(B));
  const int64_t C = ch.count();
  RolloutLayout<T, Step> sv(actor, step, T_, B, ch);
  Buffer saved = carve_buffer<T>(sv);
  std::vector<RolloutScratch<T, Step>> w(C);
  T *logp, *gS, *glogp;
  Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) {
    for (int64_t c = 0; c < C; ++c) w[c].carve(cv, actor, step, ch.rows[c]);
    logp = cv.take(T_ * B);
    gS = cv.take((T_ + 1) * B * od);
    glogp = cv.take(T_ * B);
  });
  std::vector<int64_t> asizes;
  for (const Tensor& p : nets.aprm) asizes.push_back(p.numel());
  std::vector<std::vector<T*>> acgp;  // per row chunk: the actor's gradients (chunk 0: the flat buffer's)
  Buffer achunks = chunk_gradients<T>(C, agp, asizes, acgp);
  BehaviourHeads<T> heads(nets.rprm, nets.cprm, cgp, nets.tprm, T_, B, od, st);
  TORCH_CHECK(state_lo.size() == state_hi.size() && (state_lo.empty() || (int64_t)state_lo.size() == od),
              "state bounds must be empty or two lists of ", od, " values");
  std::vector<uint8_t> clamped(state_lo.empty() ? 0 : (T_ + 1) * B * od, 0);
  StateBounds<T> sb;
  if (!state_lo.empty()) sb = StateBounds<T>{state_lo.data(), state_hi.data(), clamped.data()};
  double sa = nets.actor_step.item<double>(), sc = nets.critic_step.item<double>();
  Tensor losses = at::empty({k, 2}, S0.options());
  Tensor ok = at::empty({k}, S0.options().dtype(at::kBool));
  T* L = losses.data_ptr<T>();
  bool* okp = ok.data_ptr<bool>();
  const T *s0 = S0.data_ptr<T>(), *eps = EPS.data_ptr<T>();
  for (int64_t i = 0; i < k; ++i) {
    const T* e = eps + i * T_ * B * m;
    std::memcpy(sv.states, s0 + i * B * od, B * od * sizeof(T));
    run_rollout_forward(step, actor, sv, w, e, logp, sb);
    const auto [cl, al] = heads.run(sv.states, logp, gS, glogp, gamma, lam, alpha, huber, bounds);
    run_rollout_backward(step, actor, sv, w, e, gS, glogp, acgp, asizes, sb);
    const bool good = step_pair(fa, fc, sa, sc, al, cl, h);
    if (good && ++updates % target_every == 0)  // the target critic's copy counts applied updates only
      for (size_t j = 0; j < nets.cprm.size(); ++j)
        std::memcpy(nets.tprm[j].data_ptr<T>(), nets.cprm[j].data_ptr<T>(), nets.cprm[j].numel() * sizeof(T));
    L[2 * i] = cl;
    L[2 * i + 1] = al;
    okp[i] = good;
  }
  nets.actor_step.fill_(sa);
  nets.critic_step.fill_(sc);
  return {losses, ok, updates};
}

// k behaviour batches on the LNN (or DLNN: its Config's dissipation) as the dynamics model
std::tuple<Tensor, Tensor, int64_t> lnn_behaviour_learning(
    const Config& c, const Tensor& action_to_torque, double dt, const std::vector<Tensor>& lprm,
    const std::vector<Tensor>& aprm, const std::vector<Tensor>& agrads, const std::vector<Tensor>& actor_opt,
    Tensor actor_step, const std::vector<Tensor>& cprm, const std::vector<Tensor>& cgrads,
    const std::vector<Tensor>& critic_opt, Tensor critic_step, const std::vector<Tensor>& tprm,
    const std::vector<Tensor>& rprm, const Tensor& S0, const Tensor& EPS, const std::vector<double>& hyper,
    double gamma, double lam, double alpha, double log_std_min, double log_std_max, int64_t updates,
    int64_t target_every, double huber, const std::vector<double>& bounds,
    const std::vector<double>& state_lo, const std::vector<double>& state_hi) {
  const at::ScalarType st = float_dtype(S0, "start states");
  const BehaviourNets nets{aprm, agrads, actor_opt, cprm, cgrads, critic_opt, tprm, rprm, actor_step, critic_step};
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, lprm, st);
    return behaviour_learning_loop<T>(step, nets, S0, EPS, hyper, gamma, lam, alpha, log_std_min, log_std_max,
                                      updates, target_every, huber, bounds, state_lo, state_hi, st);
  });
}

// k behaviour batches on a ReLU-MLP dynamics model (the DNN)
std::tuple<Tensor, Tensor, int64_t> mlp_behaviour_learning(
    const Tensor& action_scale, const std::vector<Tensor>& dprm, const std::vector<Tensor>& aprm,
    const std::vector<Tensor>& agrads, const std::vector<Tensor>& actor_opt, Tensor actor_step,
    const std::vector<Tensor>& cprm, const std::vector<Tensor>& cgrads, const std::vector<Tensor>& critic_opt,
    Tensor critic_step, const std::vector<Tensor>& tprm, const std::vector<Tensor>& rprm, const Tensor& S0,
    const Tensor& EPS, const std::vector<double>& hyper, double gamma, double lam, double alpha,
    double log_std_min, double log_std_max, int64_t updates, int64_t target_every, double huber, const std::vector<double>& bounds,
    const std::vector<double>& state_lo, const std::vector<double>& state_hi) {
  const at::ScalarType st = float_dtype(S0, "start states");
  TORCH_CHECK(S0.dim() == 3 && !dprm.empty() && dprm[0].dim() == 2 &&
                  S0.size(2) + action_scale.numel() == dprm[0].size(1),
              "start states must be (k, B, obs) with obs + actions the dynamics model's input width");
  const BehaviourNets nets{aprm, agrads, actor_opt, cprm, cgrads, critic_opt, tprm, rprm, actor_step, critic_step};
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    ReluMlpStep<T> step(dprm, action_scale, S0.size(2), st);
    return behaviour_learning_loop<T>(step, nets, S0, EPS, hyper, gamma, lam, alpha, log_std_min, log_std_max,
                                      updates, target_every, huber, bounds, state_lo, state_hi, st);
  });
}

}  // namespace
