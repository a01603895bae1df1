// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <algorithm>
#include <array>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <functional>
#include <memory>
#include <mutex>
#include <tuple>
#include <vector>

// Fortran BLAS (32-bit integers), as MKL in the torch CPU wheel exports it.  Weak: on a torch
// build without them the symbols resolve to null and the products go through ATen.
extern "C" {
void sgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k, const float* alpha,
            const float* a, const int* lda, const float* b, const int* ldb, const float* beta, float* c,
            const int* ldc) __attribute__((weak));
void dgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k, const double* alpha,
            const double* a, const int* lda, const double* b, const int* ldb, const double* beta, double* c,
            const int* ldc) __attribute__((weak));
// MKL's thread count of the calling thread (returns the previous one; 0: the global setting): the C
// function, which mkl_service.h names mkl_set_num_threads_local (the lowercase symbol is Fortran's, int*)
int MKL_Set_Num_Threads_Local(int nt) __attribute__((weak));
}

#pragma GCC diagnostic ignored "-Wpsabi"  // 32-byte vector arguments of inlined helpers: no ABI crosses a call

namespace {

using at::Tensor;

// ---------------------------------------------------------------------------------------
// Matrix products
// ---------------------------------------------------------------------------------------
bool aten_products = false;  // tests: the ATen fallback even where BLAS is exported (use_direct_blas(False))
// benchmarks: while set (record_products), the (M, N, K) of every product, which ATen's profiler no longer sees
std::unique_ptr<std::vector<std::array<int64_t, 3>>> recorded_products;
std::mutex recorded_products_mutex;  // products of row chunks run in parallel (see RowChunks)

bool direct_blas() { return !aten_products && sgemm_ != nullptr && dgemm_ != nullptr; }

void fortran_gemm(const char* ta, const char* tb, const int* m, const int* n, const int* k, const float* alpha,
                  const float* a, const int* lda, const float* b, const int* ldb, const float* beta, float* c,
                  const int* ldc) {
  sgemm_(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
}
void fortran_gemm(const char* ta, const char* tb, const int* m, const int* n, const int* k, const double* alpha,
                  const double* a, const int* lda, const double* b, const int* ldb, const double* beta, double* c,
                  const int* ldc) {
  dgemm_(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
}

// C (M x N) = op(A) op(B) + beta C, row-major with row strides lda, ldb, ldc; op(A) is M x K
// (A is stored K x M if trans_a), op(B) is K x N.  beta = 0: C is only written.
template <typename T>
void gemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t K, const T* A, int64_t lda, const T* B,
          int64_t ldb, T beta, T* C, int64_t ldc) {
  if (M == 0 || N == 0) return;
  if (K == 0) {  // an empty sum (BLAS would reject the leading dimension 0)
    for (int64_t i = 0; i < M; ++i)
      for (int64_t j = 0; j < N; ++j) C[i * ldc + j] = beta == T(0) ? T(0) : beta * C[i * ldc + j];
    return;
  }
  if (direct_blas()) {
    TORCH_CHECK(std::max({M, N, K, lda, ldb, ldc}) <= INT_MAX, "native kernel: matrix too large for BLAS");
    if (recorded_products) {  // (the fallback's are ATen ops)
      std::lock_guard<std::mutex> lock(recorded_products_mutex);
      recorded_products->push_back({M, N, K});
    }
    // row-major C = op(A) op(B) is column-major C^T = op(B)^T op(A)^T: the operands swap places
    // (as torch's at::mm does for row-major operands)
    const char ta = trans_b ? 'T' : 'N', tb = trans_a ? 'T' : 'N';
    const int m = int(N), n = int(M), k = int(K), la = int(ldb), lb = int(lda), lc = int(ldc);
    const T one = 1;
    fortran_gemm(&ta, &tb, &m, &n, &k, &one, B, &la, A, &lb, &beta, C, &lc);
    return;
  }
  at::NoGradGuard no_grad;
  const auto opt = at::TensorOptions().dtype(c10::CppTypeToScalarType<T>::value);
  auto wrap = [&](const T* p, int64_t rows, int64_t cols, int64_t ld) {
    return at::from_blob(const_cast<T*>(p), {rows, cols}, {ld, 1}, opt);
  };
  const Tensor a = trans_a ? wrap(A, K, M, lda).t() : wrap(A, M, K, lda);
  const Tensor b = trans_b ? wrap(B, N, K, ldb).t() : wrap(B, K, N, ldb);
  Tensor c = wrap(C, M, N, ldc);
  if (beta == T(0))
    at::mm_out(c, a, b);
  else
    c.addmm_(a, b, beta);
}

// C (M x N) = A B^T + beta C, A (M x K), B (N x K): a layer's pre-activation h W^T
template <typename T>
void mm_nt(int64_t M, int64_t N, int64_t K, const T* A, const T* B, T beta, T* C) {
  gemm(false, true, M, N, K, A, K, B, K, beta, C, N);
}
// C (M x N) = A B + beta C, A (M x K), B (K x N): back through a layer, g W
template <typename T>
void mm_nn(int64_t M, int64_t N, int64_t K, const T* A, const T* B, T beta, T* C) {
  gemm(false, false, M, N, K, A, K, B, N, beta, C, N);
}
// C (M x N) = A^T B + beta C, A (K x M), B (K x N): a weight's gradient g^T h
template <typename T>
void mm_tn(int64_t M, int64_t N, int64_t K, const T* A, const T* B, T beta, T* C) {
  gemm(true, false, M, N, K, A, M, B, N, beta, C, N);
}

// out (cols) = [out +] sum of the rows of X (rows x cols): a bias' gradient
template <typename T>
void sum_rows(int64_t rows, int64_t cols, const T* X, T* out, bool accumulate) {
  if (!accumulate) std::fill(out, out + cols, T(0));
  for (int64_t r = 0; r < rows; ++r)
    for (int64_t j = 0; j < cols; ++j) out[j] += X[r * cols + j];
}

// Rows of Y (rows x cols) = bias: an addmm's starting value (then gemm with beta = 1, as at::addmm)
template <typename T>
void fill_rows(int64_t rows, int64_t cols, const T* bias, T* Y) {
  for (int64_t r = 0; r < rows; ++r) std::memcpy(Y + r * cols, bias, cols * sizeof(T));
}

}  // namespace
