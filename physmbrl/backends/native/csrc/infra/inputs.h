// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "elementwise.h"

namespace {

// ---------------------------------------------------------------------------------------
// Inputs
// ---------------------------------------------------------------------------------------
at::ScalarType float_dtype(const Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), "the native LNN kernel runs on CPU tensors only (", name, ")");
  TORCH_CHECK(t.scalar_type() == at::kDouble || t.scalar_type() == at::kFloat, "float32 or float64 only (", name,
              ")");
  return t.scalar_type();
}

// t as a contiguous tensor of dtype st and the given shape (a copy only if it is not contiguous)
Tensor checked(const Tensor& t, at::IntArrayRef shape, at::ScalarType st, const char* name) {
  TORCH_CHECK(t.defined(), name, " is missing");
  TORCH_CHECK(t.device().is_cpu(), "the native LNN kernel runs on CPU tensors only (", name, ")");
  TORCH_CHECK(t.scalar_type() == st, name, " must be of dtype ", st, ", got ", t.scalar_type());
  TORCH_CHECK(t.sizes() == shape, name, " must be ", shape, ", got ", t.sizes());
  return t.contiguous();
}

// One Linear layer: W (out, in), b (out)
template <typename T>
struct Dense {
  const T* W;
  const T* b;
  int64_t in, out;
};

// The n_layers Linear layers at prm[first], prm[first + 1], ... (W, b each), checked to chain n_in -> n_out
template <typename T>
std::vector<Dense<T>> dense_layers(const std::vector<Tensor>& prm, size_t first, size_t n_layers, int64_t n_in,
                                   int64_t n_out, at::ScalarType st, const char* what) {
  TORCH_CHECK(n_layers >= 1 && prm.size() >= first + 2 * n_layers, what, ": expected ", n_layers, " layers");
  std::vector<Dense<T>> layers;
  int64_t in = n_in;
  for (size_t l = 0; l < n_layers; ++l) {
    const Tensor &W = prm[first + 2 * l], &b = prm[first + 2 * l + 1];
    TORCH_CHECK(W.device().is_cpu() && b.device().is_cpu(), "the native LNN kernel runs on CPU tensors only");
    TORCH_CHECK(W.is_contiguous() && b.is_contiguous() && W.scalar_type() == st && b.scalar_type() == st, what,
                ": parameters must be contiguous and of the inputs' dtype");
    TORCH_CHECK(W.dim() == 2 && W.size(1) == in && b.dim() == 1 && b.size(0) == W.size(0), what, ": layer ", l,
                " has weight ", W.sizes(), " and bias ", b.sizes(), ", expected (out, ", in, ") and (out)");
    layers.push_back({W.data_ptr<T>(), b.data_ptr<T>(), in, W.size(0)});
    in = W.size(0);
  }
  TORCH_CHECK(in == n_out, what, ": output width ", in, ", expected ", n_out);
  return layers;
}

}  // namespace
