// Native kernel of the LNN's closed-form acceleration and its hand-derived adjoint, of the
// whole observation-space RK2 step, and of a whole imagined rollout of behaviour learning.
//
// The acceleration computes exactly the quantities of torch_kernel.py (acceleration_forward /
// acceleration_backward, same names, same order), with the matrix products on torch's BLAS
// (at::mm) and every elementwise and n x n step fused into plain loops: at the agent's batch
// of 64 the cost of the pure-torch version is the per-op overhead of its many small tensor
// ops, so here one acceleration is a dozen BLAS calls and a handful of passes over the data.
//
// Two things differ from the Python version only in layout, not in math:
//  - the L-net's forward pass and its JVP share each matrix product: the rows [h; h_dot] are
//    stacked into one (2B, H) matrix (the "_both" tensors), and so are their adjoints;
//  - M^{-1} r is a forward/back substitution on L per sample (n is small).
// "<name>_bar" is the adjoint of the forward quantity <name>.
//
// Parameters arrive in the order of LNN.kernel_params(): W_0, b_0, ..., W_K, b_K of the
// L-net, then of the V-net (W as (out, in)).
//
// One file (about 700 lines) because it is one extension module: the step, the rollout and
// their adjoints all reuse the acceleration and its saved-intermediates layout below.
#include <torch/extension.h>

#include <cmath>
#include <vector>

namespace {

using at::Tensor;

struct Config {
  int64_t n, n_p, n_r, n_hidden, n_tril;  // joints, prismatic, revolute, hidden layers, Cholesky entries
  double eps;                             // diag(L) = softplus(.) + eps
  std::vector<int64_t> prismatic, revolute;  // joint indices
  std::vector<int64_t> tril_row, tril_col, tril_flat;  // Cholesky entry p is L[row, col], flat row * n + col

  Config(int64_t n_, std::vector<int64_t> prismatic_, std::vector<int64_t> revolute_, int64_t n_hidden_,
         double eps_, std::vector<int64_t> tril_row_, std::vector<int64_t> tril_col_)
      : n(n_), n_p((int64_t)prismatic_.size()), n_r((int64_t)revolute_.size()), n_hidden(n_hidden_),
        n_tril((int64_t)tril_row_.size()), eps(eps_), prismatic(std::move(prismatic_)),
        revolute(std::move(revolute_)), tril_row(std::move(tril_row_)), tril_col(std::move(tril_col_)) {
    TORCH_CHECK(tril_row.size() == tril_col.size(), "tril_row/tril_col length mismatch");
    TORCH_CHECK(n_tril == n * (n + 1) / 2, "expected n(n+1)/2 Cholesky entries");
    for (int64_t p = 0; p < n_tril; ++p) {
      TORCH_CHECK((p < n) == (tril_row[p] == tril_col[p]), "Cholesky entries must list the diagonal first");
      tril_flat.push_back(tril_row[p] * n + tril_col[p]);
    }
  }
};

// Intermediate tensors of one forward, kept on the C++ side until its backward: returning
// them to Python for save_for_backward would cost a Python object per tensor per call.
struct SavedTensors {
  std::vector<Tensor> t;
};

template <typename T>
inline T sigm(T z) { return T(1) / (T(1) + std::exp(-z)); }
template <typename T>
inline T softplus(T z) { return z > T(20) ? z : std::log1p(std::exp(z)); }  // torch's beta=1, threshold=20

// Saved-tensor layout (forward output after q''):
enum Saved { V = 0, COS_SIN_Q, DLAG_DX_COS_SIN, L_OUT, L_OUT_DOT, SIGMOID_OUT, DLVEC_DOUT, DKIN_DLVEC,
             DKIN_DOUT, L_MAT, L_DOT_MAT, LT_V, LDOTT_V, QDD, N_FIXED_SAVED };
// then l_h_both[0..K] (K+1), and K each of l_sigmoid, l_z_dot, l_grad_h, l_grad_z, v_h, v_sigmoid,
// v_grad_h, v_grad_z

// Solve (L L^T) x = r for one sample; L row-major n x n lower triangular.
template <typename T>
inline void chol_solve(const T* L, const T* r, T* x, int64_t n) {
  T y[16];
  for (int64_t i = 0; i < n; ++i) {
    T acc = r[i];
    for (int64_t j = 0; j < i; ++j) acc -= L[i * n + j] * y[j];
    y[i] = acc / L[i * n + i];
  }
  for (int64_t i = n - 1; i >= 0; --i) {
    T acc = y[i];
    for (int64_t j = i + 1; j < n; ++j) acc -= L[j * n + i] * x[j];
    x[i] = acc / L[i * n + i];
  }
}

template <typename T>
std::vector<Tensor> forward_impl(const Config& c, const Tensor& q_, const Tensor& v_, const Tensor& tau_,
                                 const std::vector<Tensor>& prm) {
  const int64_t B = q_.size(0), n = c.n, np_ = c.n_p, nr = c.n_r, K = c.n_hidden, NP = c.n_tril;
  const int64_t nin = np_ + 2 * nr;
  TORCH_CHECK(n <= 16, "the native LNN kernel supports at most 16 joints");
  Tensor q = q_.contiguous(), v = v_.contiguous(), tau = tau_.contiguous();
  auto opt = q.options();
  auto lW = [&](int64_t l) -> const Tensor& { return prm[2 * l]; };
  auto lb = [&](int64_t l) -> const Tensor& { return prm[2 * l + 1]; };
  auto vW = [&](int64_t l) -> const Tensor& { return prm[2 * (K + 1) + 2 * l]; };
  auto vb = [&](int64_t l) -> const Tensor& { return prm[2 * (K + 1) + 2 * l + 1]; };
  const T* qp = q.data_ptr<T>();
  const T* vp = v.data_ptr<T>();
  const T* tp = tau.data_ptr<T>();

  // x = [q_p, cos q_r, sin q_r], x_dot = [v_p, -sin q_r v_r, cos q_r v_r], stacked (2B, nin)
  Tensor x_both = at::empty({2 * B, nin}, opt);
  Tensor cos_sin_q = at::empty({2, B, nr}, opt);
  {
    T *x = x_both.data_ptr<T>(), *dx = x + B * nin, *cc = cos_sin_q.data_ptr<T>(), *ss = cc + B * nr;
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) {
        x[b * nin + i] = qp[b * n + c.prismatic[i]];
        dx[b * nin + i] = vp[b * n + c.prismatic[i]];
      }
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c.revolute[r];
        const T co = std::cos(qp[b * n + j]), si = std::sin(qp[b * n + j]), vj = vp[b * n + j];
        x[b * nin + np_ + r] = co;
        x[b * nin + np_ + nr + r] = si;
        dx[b * nin + np_ + r] = -si * vj;
        dx[b * nin + np_ + nr + r] = co * vj;
        cc[b * nr + r] = co;
        ss[b * nr + r] = si;
      }
    }
  }
  // L-net hidden layers on [h; h_dot]: z = h W^T + b, z_dot = h_dot W^T, sg = sigmoid(z), h' = softplus(z),
  // h_dot' = sg z_dot
  std::vector<Tensor> l_h_both{x_both}, l_sigmoid, l_z_dot;
  // (the transcendental functions on torch's vectorised kernels, the rest fused)
  for (int64_t l = 0; l < K; ++l) {
    Tensor Z = at::mm(l_h_both.back(), lW(l).t());
    const int64_t H = Z.size(1);
    Tensor zt = at::add(Z.narrow(0, 0, B), lb(l));
    Tensor sg = at::sigmoid(zt);
    Tensor nxt = at::empty({2 * B, H}, opt);
    Tensor top = nxt.narrow(0, 0, B), bot = nxt.narrow(0, B, B);
    at::softplus_out(top, zt, 1, 20);
    at::mul_out(bot, sg, Z.narrow(0, B, B));
    l_z_dot.push_back(Z.narrow(0, B, B));
    l_sigmoid.push_back(sg);
    l_h_both.push_back(nxt);
  }
  // Output layer -> (l_vec, l_vec_dot) -> L, L_dot; LT_v = L^T v, LdotT_v = L_dot^T v,
  // Mdot_v = L_dot LT_v + L LdotT_v, dkin_dlvec_p = v_i (LT_v)_j at entry p = (i, j),
  // dkin_dout = dlvec_dout * dkin_dlvec
  Tensor l_out_both = at::mm(l_h_both.back(), lW(K).t());
  Tensor l_out = at::empty({B, NP}, opt), sigmoid_out = at::zeros({B, NP}, opt);
  Tensor dlvec_dout = at::empty({B, NP}, opt);
  Tensor dkin_dlvec = at::empty({B, NP}, opt), dkin_dout = at::empty({B, NP}, opt);
  Tensor L_mat = at::zeros({B, n, n}, opt), L_dot_mat = at::zeros({B, n, n}, opt);
  Tensor LT_v = at::empty({B, n}, opt), LdotT_v = at::empty({B, n}, opt), qdd = at::empty({B, n}, opt);
  Tensor Mdot_v = at::empty({B, n}, opt);
  {
    const T *od = l_out_both.data_ptr<T>(), *dod = od + B * NP, *bias = lb(K).template data_ptr<T>();
    T *o = l_out.data_ptr<T>(), *sp = sigmoid_out.data_ptr<T>(), *g = dlvec_dout.data_ptr<T>(),
      *ga = dkin_dlvec.data_ptr<T>(), *ct = dkin_dout.data_ptr<T>(), *L = L_mat.data_ptr<T>(),
      *Ld = L_dot_mat.data_ptr<T>(), *up = LT_v.data_ptr<T>(), *wp = LdotT_v.data_ptr<T>(), *mp = Mdot_v.data_ptr<T>();
    const T eps = (T)c.eps;
    for (int64_t b = 0; b < B; ++b) {
      T* Lb = L + b * n * n;
      T* Ldb = Ld + b * n * n;
      const T* vb_ = vp + b * n;
      for (int64_t p = 0; p < NP; ++p) {
        const int64_t i = b * NP + p;
        const T ov = od[i] + bias[p];
        o[i] = ov;
        T lp, gg;  // l_vec and dlvec_dout of entry p
        if (p < n) {
          const T s = sigm(ov);
          sp[i] = s;
          lp = softplus(ov) + eps;
          gg = s;
        } else {
          lp = ov;
          gg = T(1);
        }
        g[i] = gg;
        Lb[c.tril_flat[p]] = lp;
        Ldb[c.tril_flat[p]] = gg * dod[i];
      }
      T* ub = up + b * n;
      T* wb = wp + b * n;
      for (int64_t i = 0; i < n; ++i) {
        T su = 0, sw = 0;
        for (int64_t k = i; k < n; ++k) {
          su += Lb[k * n + i] * vb_[k];
          sw += Ldb[k * n + i] * vb_[k];
        }
        ub[i] = su;
        wb[i] = sw;
      }
      for (int64_t i = 0; i < n; ++i) {
        T acc = 0;
        for (int64_t k = 0; k <= i; ++k) acc += Ldb[i * n + k] * ub[k] + Lb[i * n + k] * wb[k];
        mp[b * n + i] = acc;
      }
      for (int64_t p = 0; p < NP; ++p) {
        const int64_t i = b * NP + p;
        ga[i] = vb_[c.tril_row[p]] * ub[c.tril_col[p]];
        ct[i] = g[i] * ga[i];
      }
    }
  }
  // L-net reverse pass with cotangent dkin_dout: grad_h_K = dkin_dout W_K, grad_z_l = grad_h_l * sig_l,
  // grad_h_{l-1} = grad_z_l W_l
  std::vector<Tensor> l_grad_h(K), l_grad_z(K);
  Tensor g = at::mm(dkin_dout, lW(K));
  for (int64_t l = K - 1; l >= 0; --l) {
    l_grad_h[l] = g;
    l_grad_z[l] = g * l_sigmoid[l];
    g = at::mm(l_grad_z[l], lW(l));
  }
  Tensor dkin_dx = g;
  // V-net hidden layers (V itself is not needed) and reverse pass with cotangent 1 (from W_K)
  std::vector<Tensor> v_h{x_both.narrow(0, 0, B)}, v_sigmoid, v_grad_h(K), v_grad_z(K);
  for (int64_t l = 0; l < K; ++l) {
    Tensor Z = at::addmm(vb(l), v_h.back(), vW(l).t());
    v_sigmoid.push_back(at::sigmoid(Z));
    if (l < K - 1) v_h.push_back(at::softplus(Z, 1, 20));
  }
  g = vW(K).expand({B, vW(K).size(1)}).contiguous();
  for (int64_t l = K - 1; l >= 0; --l) {
    v_grad_h[l] = g;
    v_grad_z[l] = g * v_sigmoid[l];
    g = at::mm(v_grad_z[l], vW(l));
  }
  // dlag_dq = d(v^T M v / 2 - V)/dq via x(q); rhs = tau + dlag_dq - Mdot_v; q'' = (L L^T)^{-1} rhs
  Tensor dlag_dx_cos_sin = at::empty({2, B, nr}, opt);
  {
    const T *gL = dkin_dx.data_ptr<T>(), *gV = g.data_ptr<T>(), *cc = cos_sin_q.data_ptr<T>(), *ss = cc + B * nr,
            *L = L_mat.data_ptr<T>(), *mp = Mdot_v.data_ptr<T>();
    T *gc = dlag_dx_cos_sin.data_ptr<T>(), *gs = gc + B * nr, *qd = qdd.data_ptr<T>();
    T rhs[16];
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) rhs[c.prismatic[i]] = gL[b * nin + i] - gV[b * nin + i];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t ic = b * nin + np_ + r, is = ic + nr, k = b * nr + r;
        gc[k] = gL[ic] - gV[ic];
        gs[k] = gL[is] - gV[is];
        rhs[c.revolute[r]] = cc[k] * gs[k] - ss[k] * gc[k];
      }
      for (int64_t i = 0; i < n; ++i) rhs[i] += tp[b * n + i] - mp[b * n + i];
      chol_solve(L + b * n * n, rhs, qd + b * n, n);
    }
  }
  std::vector<Tensor> res{qdd, v, cos_sin_q, dlag_dx_cos_sin, l_out, l_out_both.narrow(0, B, B), sigmoid_out,
                          dlvec_dout, dkin_dlvec, dkin_dout, L_mat, L_dot_mat, LT_v, LdotT_v, qdd};
  for (auto* vec : {&l_h_both, &l_sigmoid, &l_z_dot, &l_grad_h, &l_grad_z, &v_h, &v_sigmoid, &v_grad_h,
                    &v_grad_z})
    for (auto& t : *vec) res.push_back(t);
  return res;
}

template <typename T>
std::vector<Tensor> backward_impl(const Config& c, const Tensor& qdd_bar_, const std::vector<Tensor>& sv,
                                  const std::vector<Tensor>& prm, bool wgrad) {
  const int64_t n = c.n, np_ = c.n_p, nr = c.n_r, K = c.n_hidden, NP = c.n_tril, nin = np_ + 2 * nr;
  const Tensor& v = sv[V];
  const int64_t B = v.size(0);
  auto opt = v.options();
  Tensor qdd_bar = qdd_bar_.contiguous();
  auto lW = [&](int64_t l) -> const Tensor& { return prm[2 * l]; };
  auto vW = [&](int64_t l) -> const Tensor& { return prm[2 * (K + 1) + 2 * l]; };
  const int64_t o0 = N_FIXED_SAVED;
  auto l_h_both = [&](int64_t l) -> const Tensor& { return sv[o0 + l]; };
  auto l_sigmoid = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + l]; };
  auto l_z_dot = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + K + l]; };
  auto l_grad_h = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 2 * K + l]; };
  auto l_grad_z = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 3 * K + l]; };
  auto v_h = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 4 * K + l]; };
  auto v_sigmoid = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 5 * K + l]; };
  auto v_grad_h = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 6 * K + l]; };
  auto v_grad_z = [&](int64_t l) -> const Tensor& { return sv[o0 + (K + 1) + 7 * K + l]; };
  const T *vp = v.data_ptr<T>(), *cc = sv[COS_SIN_Q].data_ptr<T>(), *ss = cc + B * nr,
          *gc = sv[DLAG_DX_COS_SIN].data_ptr<T>(), *gs = gc + B * nr, *L = sv[L_MAT].data_ptr<T>(),
          *Ld = sv[L_DOT_MAT].data_ptr<T>(), *qd = sv[QDD].data_ptr<T>(), *gp = qdd_bar.data_ptr<T>();

  // rhs_bar = M^{-1} qdd_bar; L_bar = ((A + A^T) L), A = -rhs_bar qdd^T; dlag_dx_bar (of dkin_dx - dV_dx)
  Tensor rhs_bar = at::empty({B, n}, opt), L_bar = at::empty({B, n, n}, opt);
  Tensor dlag_dx_bar = at::empty({B, nin}, opt), cos_sin_q_bar = at::empty({2, B, nr}, opt);
  {
    T *r = rhs_bar.data_ptr<T>(), *Lbp = L_bar.data_ptr<T>(), *gxp = dlag_dx_bar.data_ptr<T>(),
      *cb = cos_sin_q_bar.data_ptr<T>(), *sb = cb + B * nr;
    for (int64_t b = 0; b < B; ++b) {
      T* rr = r + b * n;
      const T* Lb = L + b * n * n;
      const T* qb = qd + b * n;
      chol_solve(Lb, gp + b * n, rr, n);
      T* Lo = Lbp + b * n * n;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < n; ++j) {
          T acc = 0;
          for (int64_t k = j; k < n; ++k) acc += -(rr[i] * qb[k] + rr[k] * qb[i]) * Lb[k * n + j];
          Lo[i * n + j] = acc;
        }
      for (int64_t i = 0; i < np_; ++i) gxp[b * nin + i] = rr[c.prismatic[i]];
      for (int64_t q = 0; q < nr; ++q) {
        const int64_t k = b * nr + q;
        const T gqr = rr[c.revolute[q]];
        gxp[b * nin + np_ + q] = -ss[k] * gqr;
        gxp[b * nin + np_ + nr + q] = cc[k] * gqr;
        cb[k] = gs[k] * gqr;
        sb[k] = -gc[k] * gqr;
      }
    }
  }
  std::vector<Tensor> l_param_bar(2 * (K + 1)), v_param_bar(2 * (K + 1));
  // V-net reverse chain adjoint (g = -dlag_dx_bar), then its forward chain
  std::vector<Tensor> v_sigmoid_bar(K);
  Tensor g = -dlag_dx_bar;
  for (int64_t l = 0; l < K; ++l) {
    if (wgrad) v_param_bar[2 * l] = at::mm(v_grad_z(l).t(), g);
    Tensor grad_z_bar = at::mm(g, vW(l).t());
    v_sigmoid_bar[l] = grad_z_bar * v_grad_h(l);
    g = grad_z_bar * v_sigmoid(l);
  }
  if (wgrad) v_param_bar[2 * K] = g.sum(0, true);
  Tensor h_bar;
  for (int64_t l = K - 1; l >= 0; --l) {
    const Tensor& sgt = v_sigmoid(l);
    const int64_t H = sgt.size(1);
    Tensor z_bar = at::empty({B, H}, opt);
    const T *s = sgt.data_ptr<T>(), *sb = v_sigmoid_bar[l].data_ptr<T>();
    const T* hb = h_bar.defined() ? h_bar.data_ptr<T>() : nullptr;
    T* zb = z_bar.data_ptr<T>();
    for (int64_t i = 0; i < B * H; ++i) {
      T val = sb[i] * s[i] * (T(1) - s[i]);
      if (hb) val += hb[i] * s[i];
      zb[i] = val;
    }
    if (wgrad) {
      v_param_bar[2 * l] = v_param_bar[2 * l] + at::mm(z_bar.t(), v_h(l));
      v_param_bar[2 * l + 1] = z_bar.sum(0);
    }
    h_bar = at::mm(z_bar, vW(l));
  }
  Tensor x_bar = h_bar;
  // L-net reverse chain adjoint (g = dlag_dx_bar)
  std::vector<Tensor> l_sigmoid_bar(K);
  g = dlag_dx_bar;
  for (int64_t l = 0; l < K; ++l) {
    if (wgrad) l_param_bar[2 * l] = at::mm(l_grad_z(l).t(), g);
    Tensor grad_z_bar = at::mm(g, lW(l).t());
    l_sigmoid_bar[l] = grad_z_bar * l_grad_h(l);
    g = grad_z_bar * l_sigmoid(l);
  }
  if (wgrad) l_param_bar[2 * K] = at::mm(sv[DKIN_DOUT].t(), g);
  Tensor dkin_dout_bar = at::mm(g, lW(K).t());
  // n x n algebra: back through dkin_dout = dlvec_dout * dkin_dlvec, Mdot_v = L_dot LT_v + L LdotT_v,
  // LT_v = L^T v, LdotT_v = L_dot^T v, L = mat(l_vec), L_dot = mat(l_vec_dot), and l_vec, dlvec_dout,
  // l_vec_dot from l_out, l_out_dot -> l_out_both_bar = [l_out_bar; l_out_dot_bar]
  Tensor l_out_both_bar = at::empty({2 * B, NP}, opt), v_bar = at::empty({B, n}, opt);
  {
    const T *cbp = dkin_dout_bar.data_ptr<T>(), *dkin_dlvec = sv[DKIN_DLVEC].data_ptr<T>(),
            *dlvec_dout = sv[DLVEC_DOUT].data_ptr<T>(), *up = sv[LT_V].data_ptr<T>(), *wp = sv[LDOTT_V].data_ptr<T>(),
            *l_out_dot = sv[L_OUT_DOT].data_ptr<T>(), *sigmoid_out = sv[SIGMOID_OUT].data_ptr<T>(),
            *r = rhs_bar.data_ptr<T>();
    T *ob = l_out_both_bar.data_ptr<T>(), *dob = ob + B * NP, *vbp = v_bar.data_ptr<T>(), *Lbp = L_bar.data_ptr<T>();
    T v_LTv_bar[256], L_dot_bar[256], LT_v_bar[16], LdotT_v_bar[16], Mdot_v_bar[16];
    for (int64_t b = 0; b < B; ++b) {
      const T *vb_ = vp + b * n, *LT_v = up + b * n, *LdotT_v = wp + b * n, *Lb = L + b * n * n,
              *Ldm = Ld + b * n * n;
      T* Lo = Lbp + b * n * n;
      T* vo = vbp + b * n;
      for (int64_t k = 0; k < n * n; ++k) v_LTv_bar[k] = 0;
      for (int64_t p = 0; p < NP; ++p) v_LTv_bar[c.tril_flat[p]] = cbp[b * NP + p] * dlvec_dout[b * NP + p];
      for (int64_t i = 0; i < n; ++i) Mdot_v_bar[i] = -r[b * n + i];
      for (int64_t i = 0; i < n; ++i) {
        T a = 0, ubv = 0, wbv = 0;
        for (int64_t j = 0; j < n; ++j) {
          a += v_LTv_bar[i * n + j] * LT_v[j];
          ubv += v_LTv_bar[j * n + i] * vb_[j] + Ldm[j * n + i] * Mdot_v_bar[j];
          wbv += Lb[j * n + i] * Mdot_v_bar[j];
        }
        vo[i] = a;
        LT_v_bar[i] = ubv;
        LdotT_v_bar[i] = wbv;
      }
      for (int64_t i = 0; i < n; ++i) {
        T a = 0;
        for (int64_t j = 0; j < n; ++j) {
          Lo[i * n + j] += Mdot_v_bar[i] * LdotT_v[j] + vb_[i] * LT_v_bar[j];
          L_dot_bar[i * n + j] = Mdot_v_bar[i] * LT_v[j] + vb_[i] * LdotT_v_bar[j];
          a += Lb[i * n + j] * LT_v_bar[j] + Ldm[i * n + j] * LdotT_v_bar[j];
        }
        vo[i] += a;
      }
      for (int64_t p = 0; p < NP; ++p) {
        const int64_t i = b * NP + p;
        const T l_vec_bar = Lo[c.tril_flat[p]], l_vec_dot_bar = L_dot_bar[c.tril_flat[p]];
        const T dlvec_dout_bar = cbp[i] * dkin_dlvec[i] + l_vec_dot_bar * l_out_dot[i];
        dob[i] = l_vec_dot_bar * dlvec_dout[i];
        ob[i] = p < n ? (l_vec_bar + dlvec_dout_bar * (T(1) - sigmoid_out[i])) * sigmoid_out[i] : l_vec_bar;
      }
    }
  }
  // output layer and hidden layers of the L-net, on stacked [z_bar; z_dot_bar]
  if (wgrad) {
    l_param_bar[2 * K] = l_param_bar[2 * K] + at::mm(l_out_both_bar.t(), l_h_both(K));
    l_param_bar[2 * K + 1] = l_out_both_bar.narrow(0, 0, B).sum(0);
  }
  Tensor h_both_bar = at::mm(l_out_both_bar, lW(K));
  for (int64_t l = K - 1; l >= 0; --l) {
    const int64_t H = l_sigmoid(l).size(1);
    Tensor z_both_bar = at::empty({2 * B, H}, opt);
    const T *s = l_sigmoid(l).template data_ptr<T>(), *e = l_z_dot(l).template data_ptr<T>(),
            *sb = l_sigmoid_bar[l].data_ptr<T>(), *hb = h_both_bar.data_ptr<T>(), *db = hb + B * H;
    T *zb = z_both_bar.data_ptr<T>(), *eb = zb + B * H;
    for (int64_t i = 0; i < B * H; ++i) {
      const T sgv = s[i];
      const T sbv = sb[i] + db[i] * e[i];
      eb[i] = db[i] * sgv;
      zb[i] = hb[i] * sgv + sbv * sgv * (T(1) - sgv);
    }
    if (wgrad) {
      l_param_bar[2 * l] = l_param_bar[2 * l] + at::mm(z_both_bar.t(), l_h_both(l));
      l_param_bar[2 * l + 1] = z_both_bar.narrow(0, 0, B).sum(0);
    }
    h_both_bar = at::mm(z_both_bar, lW(l));
  }
  // back through x(q), x_dot(q, v)
  Tensor q_bar = at::empty({B, n}, opt);
  {
    const T *xb = x_bar.data_ptr<T>(), *hb = h_both_bar.data_ptr<T>(), *db = hb + B * nin,
            *cb = cos_sin_q_bar.data_ptr<T>(), *sb = cb + B * nr;
    T *qb = q_bar.data_ptr<T>(), *vb_ = v_bar.data_ptr<T>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) {
        const int64_t j = c.prismatic[i], k = b * nin + i;
        qb[b * n + j] = xb[k] + hb[k];
        vb_[b * n + j] += db[k];
      }
      for (int64_t q = 0; q < nr; ++q) {
        const int64_t j = c.revolute[q], k = b * nr + q, ic = b * nin + np_ + q, is = ic + nr;
        const T vr = vp[b * n + j], co = cc[k], si = ss[k];
        const T xc = xb[ic] + hb[ic], xs = xb[is] + hb[is], dc = db[ic], ds = db[is];
        const T cbar = cb[k] + xc + ds * vr, sbar = sb[k] + xs - dc * vr;
        qb[b * n + j] = co * sbar - si * cbar;
        vb_[b * n + j] += co * ds - si * dc;
      }
    }
  }
  std::vector<Tensor> res{q_bar, v_bar, rhs_bar};
  for (int64_t l = 0; l <= K; ++l) {
    res.push_back(wgrad ? l_param_bar[2 * l] : Tensor());
    res.push_back(wgrad ? l_param_bar[2 * l + 1] : Tensor());
  }
  for (int64_t l = 0; l <= K; ++l) {
    res.push_back(wgrad ? v_param_bar[2 * l] : Tensor());
    res.push_back(Tensor());
  }
  if (wgrad)
    for (int64_t l = 0; l < K; ++l) res[3 + 2 * (K + 1) + 2 * l + 1] = v_param_bar[2 * l + 1];
  return res;
}

void check_inputs(const Config& c, const Tensor& q, const std::vector<Tensor>& prm) {
  TORCH_CHECK(q.device().is_cpu(), "the native LNN kernel runs on CPU tensors only");
  TORCH_CHECK(q.dim() == 2 && q.size(1) == c.n, "q must be (B, n)");
  TORCH_CHECK(q.scalar_type() == at::kDouble || q.scalar_type() == at::kFloat, "float32 or float64 only");
  TORCH_CHECK((int64_t)prm.size() == 4 * (c.n_hidden + 1), "expected the L-net and V-net parameters");
  for (const auto& p : prm)
    TORCH_CHECK(p.is_contiguous() && p.scalar_type() == q.scalar_type(),
                "parameters must be contiguous and of q's dtype");
}

std::vector<Tensor> forward(const Config& c, const Tensor& q, const Tensor& v, const Tensor& tau,
                            const std::vector<Tensor>& prm) {
  check_inputs(c, q, prm);
  at::NoGradGuard ng;
  if (q.scalar_type() == at::kDouble) return forward_impl<double>(c, q, v, tau, prm);
  return forward_impl<float>(c, q, v, tau, prm);
}

std::vector<Tensor> backward(const Config& c, const Tensor& qdd_bar, const std::vector<Tensor>& saved,
                             const std::vector<Tensor>& prm, bool wgrad) {
  at::NoGradGuard ng;
  if (qdd_bar.scalar_type() == at::kDouble) return backward_impl<double>(c, qdd_bar, saved, prm, wgrad);
  return backward_impl<float>(c, qdd_bar, saved, prm, wgrad);
}


// ---------------------------------------------------------------------------------------
// One Ralston RK2 step in observation space (LNN.forward): obs, action -> next obs.
// obs = [q_prismatic, (cos q_r, sin q_r) interleaved, v]; tau = clip(a, -1, 1) @ action_to_torque (m, n).
// ---------------------------------------------------------------------------------------
constexpr double RALSTON_ALPHA = 2.0 / 3.0;

std::vector<Tensor> step_forward(const Config& c, const Tensor& obs_, const Tensor& action_,
                                 const Tensor& action_to_torque, double dt, const std::vector<Tensor>& prm) {
  at::NoGradGuard ng;
  Tensor obs = obs_.contiguous(), action = action_.contiguous();
  const int64_t B = obs.size(0), n = c.n, np_ = c.n_p, nr = c.n_r, od = np_ + 2 * nr + n;
  TORCH_CHECK(obs.device().is_cpu() && action.device().is_cpu(), "the native LNN kernel runs on CPU tensors only");
  TORCH_CHECK(obs.dim() == 2 && obs.size(1) == od, "obs must be (B, ", od, ")");
  TORCH_CHECK(action.dim() == 2 && action.size(0) == B && action.size(1) == action_to_torque.size(0),
              "action must be (B, ", action_to_torque.size(0), ")");
  TORCH_CHECK(action.scalar_type() == obs.scalar_type(), "obs and action must have the same dtype");
  // q, v from the observation; tau from the clipped action
  Tensor q = at::empty({B, n}, obs.options()), v = obs.narrow(1, np_ + 2 * nr, n).contiguous();
  Tensor tau = at::matmul(action.clamp(-1.0, 1.0), action_to_torque);
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_q", [&] {
    const scalar_t* o = obs.data_ptr<scalar_t>();
    scalar_t* qp = q.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) qp[b * n + c.prismatic[i]] = o[b * od + i];
      for (int64_t r = 0; r < nr; ++r)
        qp[b * n + c.revolute[r]] = std::atan2(o[b * od + np_ + 2 * r + 1], o[b * od + np_ + 2 * r]);
    }
  });
  const double al = RALSTON_ALPHA, w2 = 1.0 / (2.0 * al), w1 = 1.0 - w2;
  std::vector<Tensor> f1 = forward(c, q, v, tau, prm);  // checks the parameters
  Tensor a1 = f1[0];
  Tensor q2 = q + (al * dt) * v, v2 = v + (al * dt) * a1;
  std::vector<Tensor> f2 = forward(c, q2, v2, tau, prm);
  Tensor a2 = f2[0];
  Tensor qn = q + dt * (w1 * v + w2 * v2);
  Tensor vn = v + dt * (w1 * a1 + w2 * a2);
  Tensor out = at::empty({B, od}, obs.options());
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_obs", [&] {
    const scalar_t *qp = qn.data_ptr<scalar_t>(), *vp = vn.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) o[b * od + i] = qp[b * n + c.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const scalar_t a = qp[b * n + c.revolute[r]];
        o[b * od + np_ + 2 * r] = std::cos(a);
        o[b * od + np_ + 2 * r + 1] = std::sin(a);
      }
      for (int64_t i = 0; i < n; ++i) o[b * od + np_ + 2 * nr + i] = vp[b * n + i];
    }
  });
  // [out, obs, action, qn, n1, *saved1, *saved2]
  std::vector<Tensor> res{out, obs, action, qn, at::empty({(int64_t)f1.size() - 1}, at::kLong)};
  res.insert(res.end(), f1.begin() + 1, f1.end());
  res.insert(res.end(), f2.begin() + 1, f2.end());
  return res;
}

// Gradients of (obs, action, *params) from the next observation's gradient.
std::vector<Tensor> step_backward(const Config& c, const Tensor& gout_, const std::vector<Tensor>& sv,
                                  const Tensor& action_to_torque, double dt, const std::vector<Tensor>& prm,
                                  bool wgrad) {
  at::NoGradGuard ng;
  Tensor gout = gout_.contiguous();
  const Tensor &obs = sv[0], &action = sv[1], &qn = sv[2];
  const int64_t ns = sv[3].size(0);
  std::vector<Tensor> s1(sv.begin() + 4, sv.begin() + 4 + ns), s2(sv.begin() + 4 + ns, sv.end());
  const int64_t B = obs.size(0), n = c.n, np_ = c.n_p, nr = c.n_r, od = np_ + 2 * nr + n;
  const double al = RALSTON_ALPHA, w2 = 1.0 / (2.0 * al), w1 = 1.0 - w2;
  Tensor qnbar = at::empty({B, n}, obs.options());
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_qnbar", [&] {
    const scalar_t *g = gout.data_ptr<scalar_t>(), *qp = qn.data_ptr<scalar_t>();
    scalar_t* qb = qnbar.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) qb[b * n + c.prismatic[i]] = g[b * od + i];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c.revolute[r];
        const scalar_t a = qp[b * n + j];
        qb[b * n + j] = -std::sin(a) * g[b * od + np_ + 2 * r] + std::cos(a) * g[b * od + np_ + 2 * r + 1];
      }
    }
  });
  Tensor vnbar = gout.narrow(1, np_ + 2 * nr, n);
  // q' = q + h (w1 v + w2 v2), v' = v + h (w1 a1 + w2 a2); q2 = q + al h v, v2 = v + al h a1
  Tensor a2bar = (dt * w2) * vnbar;
  std::vector<Tensor> g2 = backward(c, a2bar, s2, prm, wgrad);
  Tensor qbar = qnbar + g2[0];
  Tensor v2bar = (dt * w2) * qnbar + g2[1];
  Tensor vbar = vnbar + (dt * w1) * qnbar + (al * dt) * g2[0] + v2bar;
  Tensor a1bar = (dt * w1) * vnbar + (al * dt) * v2bar;
  std::vector<Tensor> g1 = backward(c, a1bar, s1, prm, wgrad);
  qbar = qbar + g1[0];
  vbar = vbar + g1[1];
  Tensor taubar = g1[2] + g2[2];
  Tensor abar = at::matmul(taubar, action_to_torque.t()) * at::logical_and(action >= -1.0, action <= 1.0);
  Tensor obsbar = at::empty({B, od}, obs.options());
  AT_DISPATCH_FLOATING_TYPES(obs.scalar_type(), "lnn_step_obsbar", [&] {
    const scalar_t *o = obs.data_ptr<scalar_t>(), *qb = qbar.data_ptr<scalar_t>();
    const Tensor vc = vbar.contiguous();
    const scalar_t* vb_ = vc.data_ptr<scalar_t>();
    scalar_t* ob = obsbar.data_ptr<scalar_t>();
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) ob[b * od + i] = qb[b * n + c.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {  // q_r = atan2(s, c)
        const scalar_t co = o[b * od + np_ + 2 * r], si = o[b * od + np_ + 2 * r + 1];
        const scalar_t rr = co * co + si * si, g = qb[b * n + c.revolute[r]];
        ob[b * od + np_ + 2 * r] = -si / rr * g;
        ob[b * od + np_ + 2 * r + 1] = co / rr * g;
      }
      for (int64_t i = 0; i < n; ++i) ob[b * od + np_ + 2 * nr + i] = vb_[b * n + i];
    }
  });
  std::vector<Tensor> res{obsbar, abar};
  for (size_t i = 3; i < g1.size(); ++i) {
    if (g1[i].defined() && g2[i].defined()) res.push_back(g1[i] + g2[i]);
    else res.push_back(Tensor());
  }
  return res;
}

// ---------------------------------------------------------------------------------------
// A whole imagined rollout of behaviour learning: the tanh-Gaussian actor (a ReLU MLP) and
// the LNN step, T times, forward and adjoint (actor weights only; the LNN is frozen there).
// Same expressions as the agent's Actor.sample (physmbrl.agents) and DynamicsModel.imagine; kept
// here so that a behaviour rollout is one call instead of T actor and step nodes in autograd.
// ---------------------------------------------------------------------------------------
constexpr double LOG_SQRT_2PI = 0.91893853320467274178;  // 0.5 * log(2 pi)

struct ImagineSaved {
  std::vector<Tensor> S;                      // s_0 .. s_T
  std::vector<std::vector<Tensor>> act;       // per step: h_1..h_{K-1}, raw, std, a, 1 - a^2, clamped
  std::vector<SavedTensors> dyn;              // per step: the LNN step's intermediates
};

std::tuple<Tensor, Tensor, ImagineSaved> imagine_forward(const Config& c, const Tensor& s0, const Tensor& eps,
                                                         const Tensor& action_to_torque, double dt,
                                                         const std::vector<Tensor>& aprm,
                                                         const std::vector<Tensor>& lprm, double log_std_min,
                                                         double log_std_max) {
  at::NoGradGuard ng;
  const int64_t T = eps.size(0), m = eps.size(2), KA = (int64_t)aprm.size() / 2;
  ImagineSaved sv;
  sv.S.push_back(s0.contiguous());
  std::vector<Tensor> logps;
  for (int64_t t = 0; t < T; ++t) {
    const Tensor& s = sv.S.back();
    const Tensor e = eps[t];
    std::vector<Tensor> actor_saved;
    Tensor h = s;
    for (int64_t l = 0; l < KA - 1; ++l) {
      h = at::addmm(aprm[2 * l + 1], h, aprm[2 * l].t()).relu_();
      actor_saved.push_back(h);
    }
    Tensor out = at::addmm(aprm[2 * KA - 1], h, aprm[2 * KA - 2].t());
    Tensor mu = out.narrow(1, 0, m), raw = out.narrow(1, m, m);
    Tensor log_std = raw.clamp(log_std_min, log_std_max);
    Tensor stdv = log_std.exp();
    Tensor a = at::tanh(at::addcmul(mu, stdv, e));
    Tensor one_minus_a2 = 1.0 - a.square();
    Tensor one_minus_a2_clamped = one_minus_a2.clamp_min(1e-6);
    Tensor logp = (-0.5 * e.square() - log_std - LOG_SQRT_2PI).sum(-1) - at::log(one_minus_a2_clamped).sum(-1);
    actor_saved.insert(actor_saved.end(), {raw, stdv, a, one_minus_a2, one_minus_a2_clamped});
    std::vector<Tensor> r = step_forward(c, s, a, action_to_torque, dt, lprm);
    sv.S.push_back(r[0]);
    sv.dyn.push_back(SavedTensors{std::vector<Tensor>(r.begin() + 1, r.end())});
    sv.act.push_back(std::move(actor_saved));
    logps.push_back(logp);
  }
  Tensor S = at::stack(sv.S), L = at::stack(logps);
  return {S, L, std::move(sv)};
}

// Gradients of the actor's parameters from those of S (T+1, B, obs) and log pi (T, B).
std::vector<Tensor> imagine_backward(const Config& c, const Tensor& gS_, const Tensor& glogp_, const ImagineSaved& sv,
                                     const Tensor& eps, const Tensor& action_to_torque, double dt,
                                     const std::vector<Tensor>& aprm, const std::vector<Tensor>& lprm,
                                     double log_std_min, double log_std_max) {
  at::NoGradGuard ng;
  const int64_t T = eps.size(0), KA = (int64_t)aprm.size() / 2;
  const bool have_gS = gS_.defined(), have_gl = glogp_.defined();
  std::vector<Tensor> grads(aprm.size());
  for (size_t i = 0; i < aprm.size(); ++i) grads[i] = at::zeros_like(aprm[i]);
  Tensor g = have_gS ? gS_[T].clone() : at::zeros_like(sv.S[T]);
  for (int64_t t = T - 1; t >= 0; --t) {
    // s_{t+1} = LNN(s_t, a_t)
    std::vector<Tensor> gl = step_backward(c, g, sv.dyn[t].t, action_to_torque, dt, lprm, false);
    Tensor gs = gl[0], ga = gl[1];
    // a_t, logp_t = actor(s_t, eps_t)
    const std::vector<Tensor>& actor_saved = sv.act[t];
    const Tensor &raw = actor_saved[KA - 1], &stdv = actor_saved[KA], &a = actor_saved[KA + 1],
                 &one_minus_a2 = actor_saved[KA + 2], &one_minus_a2_clamped = actor_saved[KA + 3];
    Tensor gla = have_gl ? glogp_[t].unsqueeze(-1) : at::zeros_like(a.narrow(1, 0, 1));
    Tensor ga_tot = ga + gla * (2.0 * a / one_minus_a2_clamped) * (one_minus_a2 >= 1e-6);
    Tensor gx = ga_tot * one_minus_a2;
    Tensor g_raw = (gx * eps[t] * stdv - gla) * at::logical_and(raw >= log_std_min, raw <= log_std_max);
    Tensor go = at::cat({gx, g_raw}, 1);
    for (int64_t l = KA - 1; l >= 0; --l) {
      const Tensor& inp = l > 0 ? actor_saved[l - 1] : sv.S[t];
      grads[2 * l].addmm_(go.t(), inp);
      grads[2 * l + 1].add_(go.sum(0));
      if (l > 0) go = at::mm(go, aprm[2 * l]).mul_(actor_saved[l - 1] > 0);
      else if (t > 0) go = at::mm(go, aprm[0]);  // s_0 comes from the replay: no gradient
    }
    if (t == 0) break;
    g = gs + go;
    if (have_gS) g = g + gS_[t];
  }
  return grads;
}

std::tuple<Tensor, SavedTensors> forward_py(const Config& c, const Tensor& q, const Tensor& v, const Tensor& tau,
                                            const std::vector<Tensor>& prm) {
  std::vector<Tensor> r = forward(c, q, v, tau, prm);
  Tensor out = r[0];
  return {out, SavedTensors{std::vector<Tensor>(r.begin() + 1, r.end())}};
}

std::vector<Tensor> backward_py(const Config& c, const Tensor& qdd_bar, const SavedTensors& sv,
                                const std::vector<Tensor>& prm, bool wgrad) {
  return backward(c, qdd_bar, sv.t, prm, wgrad);
}

std::tuple<Tensor, SavedTensors> step_forward_py(const Config& c, const Tensor& obs, const Tensor& action,
                                                 const Tensor& action_to_torque, double dt,
                                                 const std::vector<Tensor>& prm) {
  std::vector<Tensor> r = step_forward(c, obs, action, action_to_torque, dt, prm);
  Tensor out = r[0];
  return {out, SavedTensors{std::vector<Tensor>(r.begin() + 1, r.end())}};
}

std::vector<Tensor> step_backward_py(const Config& c, const Tensor& gout, const SavedTensors& sv,
                                     const Tensor& action_to_torque, double dt, const std::vector<Tensor>& prm,
                                     bool wgrad) {
  return step_backward(c, gout, sv.t, action_to_torque, dt, prm, wgrad);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "physmbrl: native LNN acceleration (closed form) and its adjoint";
  pybind11::class_<Config>(m, "Config")
      .def(pybind11::init<int64_t, std::vector<int64_t>, std::vector<int64_t>, int64_t, double,
                          std::vector<int64_t>, std::vector<int64_t>>(),
           pybind11::arg("n"), pybind11::arg("prismatic"), pybind11::arg("revolute"), pybind11::arg("n_hidden"),
           pybind11::arg("eps"), pybind11::arg("tril_row"), pybind11::arg("tril_col"));
  pybind11::class_<SavedTensors>(m, "SavedTensors");
  m.def("forward", &forward_py, "q'' and the intermediates its backward needs");
  m.def("backward", &backward_py, "gradients of (q, v, tau, *params)");
  m.def("step_forward", &step_forward_py, "next observation (Ralston RK2) and the intermediates its backward needs");
  m.def("step_backward", &step_backward_py, "gradients of (obs, action, *params)");
  pybind11::class_<ImagineSaved>(m, "ImagineSaved");
  m.def("imagine_forward", &imagine_forward, "states (T+1, B, obs), log pi (T, B) of an imagined rollout");
  m.def("imagine_backward", &imagine_backward, "gradients of the actor's parameters");
}
