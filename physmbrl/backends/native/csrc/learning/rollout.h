// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "../networks/mlp_step.h"

namespace {

// ---------------------------------------------------------------------------------------
// A whole imagined rollout of behaviour learning: T times a_t, logp_t = actor(s_t, eps_t),
// s_{t+1} = step(s_t, a_t), forward and adjoint (actor weights only; the model is frozen there).
// Same expressions as the agent's Actor.sample and DynamicsModel.imagine; kept here so that a
// behaviour rollout is one call instead of T actor and step nodes in autograd.  The dynamics
// step is the template parameter Step (LnnStep or ReluMlpStep).
// ---------------------------------------------------------------------------------------
enum class Rollout { LNN = 1, MLP = 2 };

struct ImagineSaved {
  Buffer buf;  // the states, and per row chunk and step the actor's and the dynamics step's intermediates
  Rollout kind;
  int64_t T, B;
  at::ScalarType dtype;
  int64_t chunks;  // row chunks (RowChunks) of the forward
};

// The states of all rows, then per row chunk (one: the whole batch) and step the actor's and the
// step's intermediates of the chunk's rows; a chunk's state at step t is its rows of s_t
template <typename T, typename Step>
struct RolloutLayout {
  RolloutLayout(const TanhGaussianActor<T>& actor_, const Step& step_, int64_t n_steps, int64_t B_,
                const RowChunks& chunks_)
      : actor(actor_), step(step_), T_(n_steps), B(B_), od(step_.obs_dim()), chunks(chunks_) {}
  const TanhGaussianActor<T>& actor;
  const Step& step;
  const int64_t T_, B, od;
  const RowChunks& chunks;
  T* states = nullptr;  // s_0 .. s_T, (T+1, B, od)
  std::vector<std::vector<typename TanhGaussianActor<T>::Saved>> act;  // [chunk][t]
  std::vector<std::vector<typename Step::Saved>> dyn;

  void operator()(Carver<T>& cv) {
    states = cv.take((T_ + 1) * B * od);
    const int64_t C = chunks.count();
    act.assign(C, std::vector<typename TanhGaussianActor<T>::Saved>(T_));
    dyn.assign(C, std::vector<typename Step::Saved>(T_));
    for (int64_t c = 0; c < C; ++c)
      for (int64_t t = 0; t < T_; ++t) {
        actor.carve(cv, chunks.rows[c], act[c][t]);
        step.carve(cv, chunks.rows[c], dyn[c][t]);
        dyn[c][t].obs = states + (t * B + chunks.first[c]) * od;
        dyn[c][t].action = act[c][t].a;
      }
  }
};

template <typename T, typename Step>
struct RolloutScratch {
  typename TanhGaussianActor<T>::Scratch act;
  typename Step::Scratch dyn;
  T *g, *gs, *ga, *gs_actor;

  void carve(Carver<T>& cv, const TanhGaussianActor<T>& actor, const Step& step, int64_t B) {
    actor.carve(cv, B, act);
    step.carve(cv, B, dyn);
    g = cv.take(B * step.obs_dim());
    gs = cv.take(B * step.obs_dim());
    gs_actor = cv.take(B * step.obs_dim());
    ga = cv.take(B * step.action_dim());
  }
};

void check_rollout_inputs(const Tensor& s0, const Tensor& eps, int64_t od, int64_t m) {
  float_dtype(s0, "s0");
  TORCH_CHECK(s0.dim() == 2 && s0.size(1) == od, "s0 must be (B, ", od, ")");
  TORCH_CHECK(eps.dim() == 3 && eps.size(1) == s0.size(0) && eps.size(2) == m, "eps must be (T, B, ", m, ")");
  TORCH_CHECK(eps.scalar_type() == s0.scalar_type() && eps.device().is_cpu(), "eps must be of s0's dtype");
}

// x clamped to [l, h] in place, as torch.clamp (NaN stays NaN); true where it was clamped, so
// that the adjoint passes no gradient there.  Both bounded options use it (bounded speeds here,
// bounded returns in the behaviour heads).
template <typename T>
inline bool clamp_marked(T& x, T l, T h) {
  const bool out = x < l || x > h;
  if (out) x = x < l ? l : h;
  return out;
}

// The bounded-speeds option: every imagined state s_1 .. s_T clamped to [lo, hi] per observation
// component (infinite bounds where there are none), with no gradient through a clamped component
// (as torch.clamp); clamped[(t * B + b) * od + j] marks component j of row b of s_t (t >= 1).
template <typename T>
struct StateBounds {
  const double* lo = nullptr;  // null: unbounded (the paper's rollout)
  const double* hi = nullptr;
  uint8_t* clamped = nullptr;  // (T+1) B od flags

  void apply(T* s, uint8_t* mark, int64_t rows, int64_t od) const {
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t j = 0; j < od; ++j) mark[r * od + j] = clamp_marked(s[r * od + j], T(lo[j]), T(hi[j]));
  }
  void mask(T* g, const uint8_t* mark, int64_t n) const {
    for (int64_t i = 0; i < n; ++i)
      if (mark[i]) g[i] = T(0);
  }
};

// The rollout's forward on carved buffers (sv.states' first B rows hold s_0): the states, and log pi
// (T, B) into logp; e the noise (T, B, m); bounds: the bounded-speeds clamp, if any
template <typename T, typename Step>
void run_rollout_forward(const Step& step, const TanhGaussianActor<T>& actor, const RolloutLayout<T, Step>& sv,
                         const std::vector<RolloutScratch<T, Step>>& w, const T* e, T* logp,
                         const StateBounds<T>& bounds = {}) {
  const int64_t od = sv.od, m = step.action_dim(), T_ = sv.T_, B = sv.B;
  for_each_chunk(sv.chunks.count(), [&](int64_t c) {  // the chunk's rows r0 .. r0 + Bc - 1 of every step
    const int64_t r0 = sv.chunks.first[c], Bc = sv.chunks.rows[c];
    for (int64_t t = 0; t < T_; ++t) {
      actor.forward(Bc, sv.states + (t * B + r0) * od, e + (t * B + r0) * m, sv.act[c][t], w[c].act,
                    logp + t * B + r0);
      T* next = sv.states + ((t + 1) * B + r0) * od;
      step.forward(Bc, sv.dyn[c][t], w[c].dyn, next);
      if (bounds.lo) bounds.apply(next, bounds.clamped + ((t + 1) * B + r0) * od, Bc, od);
    }
  });
}

// Its adjoint from the gradients of the states gSp (T+1, B, od; row block 0 unread) and of log pi glp
// (T, B), either null for none: cgp[c] the actor's gradients of chunk c (written), summed into chunk 0's
template <typename T, typename Step>
void run_rollout_backward(const Step& step, const TanhGaussianActor<T>& actor, const RolloutLayout<T, Step>& sv,
                          const std::vector<RolloutScratch<T, Step>>& w, const T* e, const T* gSp, const T* glp,
                          const std::vector<std::vector<T*>>& cgp, const std::vector<int64_t>& sizes,
                          const StateBounds<T>& bounds = {}) {
  const int64_t od = sv.od, m = step.action_dim(), T_ = sv.T_, B = sv.B, BO = B * od;
  for_each_chunk(sv.chunks.count(), [&](int64_t c) {  // the chunk's rows r0 .. r0 + Bc - 1 of every step
    const int64_t r0 = sv.chunks.first[c], Bc = sv.chunks.rows[c], BOc = Bc * od;
    const RolloutScratch<T, Step>& wc = w[c];
    for (size_t i = 0; i < sizes.size(); ++i) std::fill(cgp[c][i], cgp[c][i] + sizes[i], T(0));
    if (gSp)
      std::memcpy(wc.g, gSp + T_ * BO + r0 * od, BOc * sizeof(T));
    else
      std::fill(wc.g, wc.g + BOc, T(0));
    for (int64_t t = T_ - 1; t >= 0; --t) {
      // s_{t+1} = step(s_t, a_t); a_t, logp_t = actor(s_t, eps_t)  (s_0 is data: no gradient)
      if (bounds.lo) bounds.mask(wc.g, bounds.clamped + ((t + 1) * B + r0) * od, BOc);  // through the clamp
      step.backward(Bc, wc.g, sv.dyn[c][t], wc.dyn, wc.gs, wc.ga);
      actor.backward(Bc, sv.states + t * BO + r0 * od, e + (t * B + r0) * m, wc.ga,
                     glp ? glp + t * B + r0 : nullptr, sv.act[c][t], wc.act, cgp[c].data(),
                     t > 0 ? wc.gs_actor : nullptr);
      if (t == 0) break;
      for (int64_t i = 0; i < BOc; ++i) wc.g[i] = wc.gs[i] + wc.gs_actor[i];
      if (gSp)
        for (int64_t i = 0; i < BOc; ++i) wc.g[i] += gSp[t * BO + r0 * od + i];
    }
  });
  add_chunk_gradients(cgp, sizes);
}

template <typename T, typename Step>
std::tuple<Tensor, Tensor, ImagineSaved> rollout_forward(const Step& step, const TanhGaussianActor<T>& actor,
                                                         Rollout kind, const Tensor& s0_, const Tensor& eps_) {
  const int64_t od = step.obs_dim(), m = step.action_dim();
  check_rollout_inputs(s0_, eps_, od, m);
  const Tensor s0 = s0_.contiguous(), eps = eps_.contiguous();
  const int64_t T_ = eps.size(0), B = s0.size(0);
  const RowChunks ch = split_rows(B, chunk_count(B));
  const int64_t C = ch.count();
  RolloutLayout<T, Step> sv(actor, step, T_, B, ch);
  Buffer saved = carve_buffer<T>(sv);
  std::vector<RolloutScratch<T, Step>> w(C);
  Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) {
    for (int64_t c = 0; c < C; ++c) w[c].carve(cv, actor, step, ch.rows[c]);
  });
  Tensor S = at::empty({T_ + 1, B, od}, s0.options()), L = at::empty({T_, B}, s0.options());
  std::memcpy(sv.states, s0.data_ptr<T>(), B * od * sizeof(T));
  run_rollout_forward(step, actor, sv, w, eps.data_ptr<T>(), L.data_ptr<T>());
  std::memcpy(S.data_ptr<T>(), sv.states, (T_ + 1) * B * od * sizeof(T));
  return {S, L, ImagineSaved{saved, kind, T_, B, s0.scalar_type(), C}};
}

// Gradients of the actor's parameters from those of S (T+1, B, obs) and log pi (T, B) (either undefined: 0).
template <typename T, typename Step>
std::vector<Tensor> rollout_backward(const Step& step, const TanhGaussianActor<T>& actor, Rollout kind,
                                     const Tensor& gS_, const Tensor& glogp_, const ImagineSaved& saved,
                                     const Tensor& eps_, const std::vector<Tensor>& aprm) {
  const int64_t od = step.obs_dim(), m = step.action_dim(), T_ = saved.T, B = saved.B;
  const at::ScalarType st = saved.dtype;
  TORCH_CHECK(saved.kind == kind, "these intermediates are of another rollout kernel");
  const Tensor eps = checked(eps_, {T_, B, m}, st, "eps");
  const Tensor gS = gS_.defined() ? checked(gS_, {T_ + 1, B, od}, st, "the states' gradient") : Tensor();
  const Tensor glogp = glogp_.defined() ? checked(glogp_, {T_, B}, st, "log pi's gradient") : Tensor();
  TORCH_CHECK(saved.chunks >= 1 && saved.chunks <= std::max<int64_t>(B, 1), "native kernel: bad row chunks");
  const RowChunks ch = split_rows(B, saved.chunks);
  const int64_t C = ch.count();
  RolloutLayout<T, Step> sv(actor, step, T_, B, ch);
  recarve<T>(saved.buf, sv);  // the forward's pointers into its buffer
  std::vector<RolloutScratch<T, Step>> w(C);
  Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) {
    for (int64_t c = 0; c < C; ++c) w[c].carve(cv, actor, step, ch.rows[c]);
  });
  std::vector<Tensor> grads;
  std::vector<T*> gp;
  std::vector<int64_t> sizes;
  for (const Tensor& p : aprm) {
    grads.push_back(at::empty(p.sizes(), p.options()));
    gp.push_back(grads.back().data_ptr<T>());
    sizes.push_back(p.numel());
  }
  std::vector<std::vector<T*>> cgp;  // per chunk: its gradients (chunk 0: the outputs')
  Buffer chunk_grads = chunk_gradients<T>(C, gp, sizes, cgp);
  run_rollout_backward(step, actor, sv, w, eps.data_ptr<T>(), gS.defined() ? gS.data_ptr<T>() : nullptr,
                       glogp.defined() ? glogp.data_ptr<T>() : nullptr, cgp, sizes);
  return grads;
}

}  // namespace
