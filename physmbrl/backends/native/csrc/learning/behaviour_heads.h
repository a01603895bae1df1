// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "model_learning.h"

namespace {

// ---------------------------------------------------------------------------------------
// The heads of behaviour learning on an imagined rollout (MBRLAgent.behaviour_losses and the
// backward pass up to the rollout): with N = T B rows (row t B + b),
//   r = reward(S[1:]), V' = target(S[1:]), V = critic(S[:-1])            (ReLU MLPs)
//   c_t = r_t + coef_t V'_t, coef_t = gamma (1 - lam) (t < T-1), gamma (t = T-1)
//   V_lam(t) = c_t + gamma lam V_lam(t+1), V_lam(T-1) = c_{T-1}          (the paper's recursion)
//   critic loss = 0.5 sum_t (V - V_lam)^2 / B,  actor loss = -sum_t (V_lam - alpha log pi) / B
//   (with huber = delta > 0 the critic's per-state term is Huber: 0.5 d^2 for |d| <= delta, else
//   delta (|d| - delta / 2), whose derivative is d clamped to [-delta, delta]; with bounds =
//   {r_lo, r_hi, v_lo, v_hi} r is clamped to [r_lo, r_hi] and V' to [v_lo, v_hi], with no gradient
//   where a value was clamped, as torch.clamp)
// and the adjoint: the critic's parameter gradients (written; its input is detached), the
// gradients of the states (S[1:] through the reward model and the target critic; S[0] none) and
// of log pi (alpha / B), which the rollout's backward carries to the actor.  The row chunks
// of the three networks run on torch's threads (their weight gradients summed after).
// ---------------------------------------------------------------------------------------
template <typename Tp>
class BehaviourHeads {
 public:
  // cgrads: the critic's gradient pointers (written by run); T steps of B rows of od values
  BehaviourHeads(const std::vector<Tensor>& rprm, const std::vector<Tensor>& cprm, std::vector<Tp*> cgrads,
                 const std::vector<Tensor>& tprm, int64_t T, int64_t B, int64_t od, at::ScalarType st)
      : reward(rprm, od, 1, st, "reward model"), critic(cprm, od, 1, st, "critic"),
        target(tprm, od, 1, st, "target critic"), T_(T), B_(B), od_(od), N(T * B),
        ch(split_rows(T * B, chunk_count(T * B))) {
    const int64_t C = ch.count();
    for (const Tensor& p : cprm) sizes.push_back(p.numel());
    chunk_grads = chunk_gradients<Tp>(C, cgrads, sizes, cgp);
    const int64_t wmax = std::max({reward.widest(), critic.widest(), target.widest()});
    g0.resize(C);
    g1.resize(C);
    buf = carve_buffer<Tp>([&](Carver<Tp>& cv) {
      hr = cv.take(N * reward.hidden_total());
      hc = cv.take(N * critic.hidden_total());
      ht = cv.take(N * target.hidden_total());
      for (Tp** q : {&r, &vc, &vt, &gr, &gt}) *q = cv.take(N);
      gst = cv.take(N * od);
      for (int64_t k = 0; k < C; ++k) {
        g0[k] = cv.take(ch.rows[k] * wmax);
        g1[k] = cv.take(ch.rows[k] * wmax);
      }
    });
  }

  // From the states S (T+1, B, od) and log pi lp (T, B): the critic's gradients (written), the
  // states' gS (rows of S[1:] written; S[0]'s untouched) and log pi's glp; returns (critic, actor) loss
  std::pair<Tp, Tp> run(const Tp* S, const Tp* lp, Tp* gS, Tp* glp, double gamma, double lam, double alpha,
                        double huber, const std::vector<double>& bounds) {
    const int64_t od = od_, T = T_, B = B_;
    const Tp* s0 = S;
    const Tp* s1 = S + B * od;  // S[1:]
    Tp* gs1 = gS + B * od;
    // forward of the three networks, by row chunks
    for_each_chunk(ch.count(), [&](int64_t k) {
      const int64_t r0 = ch.first[k], n = ch.rows[k];
      reward.forward(n, s1 + r0 * od, hr + r0 * reward.hidden_total(), r + r0);
      target.forward(n, s1 + r0 * od, ht + r0 * target.hidden_total(), vt + r0);
      critic.forward(n, s0 + r0 * od, hc + r0 * critic.hidden_total(), vc + r0);
    });
    const bool bounded = !bounds.empty();
    if (bounded) {  // the bounded-returns option: clamp, and remember where (no gradient there)
      TORCH_CHECK(bounds.size() == 4, "bounds must be {r_lo, r_hi, v_lo, v_hi}");
      const Tp rl = Tp(bounds[0]), rh = Tp(bounds[1]), vlo = Tp(bounds[2]), vhi = Tp(bounds[3]);
      clamped.assign(2 * N, 0);
      for (int64_t i = 0; i < N; ++i) {
        clamped[i] = clamp_marked(r[i], rl, rh);
        clamped[N + i] = clamp_marked(vt[i], vlo, vhi);
      }
    }
    // lambda-returns, losses and the heads' output gradients (serial: O(N))
    const Tp g = Tp(gamma), gl = Tp(gamma * lam), a = Tp(alpha), inv_b = Tp(1) / Tp(B), delta = Tp(huber);
    long double closs = 0, aloss = 0;
    for (int64_t b = 0; b < B; ++b) {
      Tp vl = 0;  // V_lam(t + 1) (none after T - 1)
      for (int64_t t = T - 1; t >= 0; --t) {  // V_lam backwards in t
        const int64_t i = t * B + b;
        const Tp coef = t == T - 1 ? g : Tp(gamma * (1 - lam));
        vl = r[i] + coef * vt[i] + gl * vl;
        const Tp d = vc[i] - vl;
        if (huber > 0 && std::abs(d) > delta) {  // the robust option: linear beyond delta
          closs += (long double)delta * ((long double)std::abs(d) - 0.5L * delta);
          vc[i] = (d > 0 ? delta : -delta) * inv_b;
        } else {
          closs += 0.5L * d * d;
          vc[i] = d * inv_b;  // dL_critic / dV
        }
        aloss -= (long double)vl - (long double)(a * lp[i]);
      }
      Tp gc = 0;
      for (int64_t t = 0; t < T; ++t) {  // dL_actor / dc_t = -(1/B) sum_{j <= t} (gamma lam)^(t - j), forwards
        const int64_t i = t * B + b;
        gc = -inv_b + gl * gc;
        const Tp coef = t == T - 1 ? g : Tp(gamma * (1 - lam));
        gr[i] = gc;         // through r_t
        gt[i] = coef * gc;  // through V'_t
        if (bounded) {
          if (clamped[i]) gr[i] = 0;
          if (clamped[N + i]) gt[i] = 0;
        }
        glp[i] = a * inv_b;
      }
    }
    // backward of the three networks, by row chunks: the critic's weights, the states' gradient
    for_each_chunk(ch.count(), [&](int64_t k) {
      const int64_t r0 = ch.first[k], n = ch.rows[k];
      critic.backward(n, s0 + r0 * od, hc + r0 * critic.hidden_total(), vc + r0, g0[k], g1[k], cgp[k].data(),
                      false, nullptr);
      reward.backward(n, s1 + r0 * od, hr + r0 * reward.hidden_total(), gr + r0, g0[k], g1[k], nullptr, false,
                      gs1 + r0 * od);
      target.backward(n, s1 + r0 * od, ht + r0 * target.hidden_total(), gt + r0, g0[k], g1[k], nullptr, false,
                      gst + r0 * od);
      for (int64_t j = r0 * od; j < (r0 + n) * od; ++j) gs1[j] += gst[j];
    });
    add_chunk_gradients(cgp, sizes);
    return {Tp(closs / B), Tp(aloss / B)};
  }

 private:
  const ReluMlp<Tp> reward, critic, target;
  const int64_t T_, B_, od_, N;
  const RowChunks ch;
  std::vector<int64_t> sizes;
  std::vector<std::vector<Tp*>> cgp;  // per row chunk: the critic's gradients (chunk 0: the caller's)
  Buffer chunk_grads, buf;
  Tp *hr, *hc, *ht, *r, *vc, *vt, *gr, *gt, *gst;
  std::vector<Tp*> g0, g1;
  std::vector<uint8_t> clamped;  // bounded returns: r (first N) and V' (next N) clamped here
};

std::vector<Tensor> behaviour_heads(const Tensor& S_, const Tensor& logp_, const std::vector<Tensor>& rprm,
                                    const std::vector<Tensor>& cprm, const std::vector<Tensor>& cgrads,
                                    const std::vector<Tensor>& tprm, double gamma, double lam, double alpha,
                                    double huber, const std::vector<double>& bounds) {
  const at::ScalarType st = float_dtype(S_, "states");
  TORCH_CHECK(S_.dim() == 3 && S_.size(0) >= 2, "states must be (T+1, B, obs) with T >= 1");
  const int64_t T = S_.size(0) - 1, B = S_.size(1), od = S_.size(2);
  TORCH_CHECK(B >= 1, "empty behaviour batch");
  const Tensor S = S_.contiguous(), logp = checked(logp_, {T, B}, st, "log pi");
  check_gradients(cprm, cgrads, st, "critic");
  return dispatch(st, [&](auto zero) {
    using Tp = decltype(zero);
    std::vector<Tp*> gp;
    for (const Tensor& g : cgrads) {
      TORCH_CHECK(g.numel() > 0, "critic: every parameter needs a gradient tensor");
      gp.push_back(g.data_ptr<Tp>());
    }
    BehaviourHeads<Tp> heads(rprm, cprm, gp, tprm, T, B, od, st);
    Tensor gS = at::zeros({T + 1, B, od}, S.options()), glogp = at::empty({T, B}, S.options());
    const auto [closs, aloss] = heads.run(S.data_ptr<Tp>(), logp.data_ptr<Tp>(), gS.data_ptr<Tp>(),
                                          glogp.data_ptr<Tp>(), gamma, lam, alpha, huber, bounds);
    Tensor losses = at::empty({2}, S.options());
    losses.data_ptr<Tp>()[0] = closs;
    losses.data_ptr<Tp>()[1] = aloss;
    return std::vector<Tensor>{losses, gS, glogp};
  });
}

}  // namespace
