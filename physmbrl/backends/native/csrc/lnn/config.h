// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "../infra/inputs.h"

namespace {

// ---------------------------------------------------------------------------------------
// The LNN's layout
// ---------------------------------------------------------------------------------------
struct Config {
  int64_t n, n_p, n_r, n_hidden, n_tril;  // joints, prismatic, revolute, hidden layers, Cholesky entries
  double eps;                             // diag(L) = softplus(.) + eps
  // The DLNN's learned friction (see Dissipation): 0 none (the LNN), 1 "full" (D(q) = L_D L_D^T
  // from the D-net), 2 "joint" (D = diag(softplus(d_raw))); Coulomb terms f = softplus(c_raw)
  // smoothed as -f tanh(v / coulomb_eps); diag(L_D) = sqrt(softplus(. + diagonal_shift)).
  int64_t dissipation = 0;
  bool coulomb = false;
  double coulomb_eps = 1.0, diagonal_shift = 0.0;
  std::vector<int64_t> prismatic, revolute;  // joint indices
  std::vector<int64_t> tril_row, tril_col, tril_flat;  // Cholesky entry p is L[row, col], flat row * n + col

  Config(int64_t n_, std::vector<int64_t> prismatic_, std::vector<int64_t> revolute_, int64_t n_hidden_,
         double eps_, std::vector<int64_t> tril_row_, std::vector<int64_t> tril_col_)
      : n(n_), n_p((int64_t)prismatic_.size()), n_r((int64_t)revolute_.size()), n_hidden(n_hidden_),
        n_tril((int64_t)tril_row_.size()), eps(eps_), prismatic(std::move(prismatic_)),
        revolute(std::move(revolute_)), tril_row(std::move(tril_row_)), tril_col(std::move(tril_col_)) {
    TORCH_CHECK(tril_row.size() == tril_col.size(), "tril_row/tril_col length mismatch");
    TORCH_CHECK(n_tril == n * (n + 1) / 2, "expected n(n+1)/2 Cholesky entries");
    TORCH_CHECK(n_p + n_r == n, "every joint must be prismatic or revolute");
    for (const auto* idx : {&prismatic, &revolute, &tril_row, &tril_col})
      for (int64_t j : *idx) TORCH_CHECK(j >= 0 && j < n, "joint index ", j, " out of range");
    for (int64_t p = 0; p < n_tril; ++p) {
      TORCH_CHECK((p < n) == (tril_row[p] == tril_col[p]), "Cholesky entries must list the diagonal first");
      tril_flat.push_back(tril_row[p] * n + tril_col[p]);
    }
  }
};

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

}  // namespace
