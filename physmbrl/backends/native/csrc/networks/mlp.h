// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "../lnn/lnn_step.h"

namespace {

// ---------------------------------------------------------------------------------------
// A ReLU MLP (Linear, ReLU, ..., Linear), forward and adjoint on B rows
// ---------------------------------------------------------------------------------------
template <typename T>
class ReluMlp {
 public:
  ReluMlp(const std::vector<Tensor>& prm, int64_t n_in, int64_t n_out, at::ScalarType st, const char* what)
      : layers_(dense_layers<T>(prm, 0, prm.size() / 2, n_in, n_out, st, what)) {
    TORCH_CHECK(prm.size() % 2 == 0, what, ": expected (weight, bias) pairs");
    wmax_ = n_in;
    for (size_t l = 0; l < layers_.size(); ++l) {
      if (l + 1 < layers_.size()) {
        hid_off_.push_back(hid_total_);
        hid_total_ += layers_[l].out;
      }
      wmax_ = std::max(wmax_, layers_[l].out);
    }
  }
  int64_t hidden_total() const { return hid_total_; }  // a row of the hidden outputs' block
  int64_t widest() const { return wmax_; }

  // out (B, n_out) = net(x); hidden (B x hidden_total()) receives the hidden layers' outputs.
  // The layers as torch's Linear: the bias, then the product added (at::addmm).
  void forward(int64_t B, const T* x, T* hidden, T* out) const {
    const T* h = x;
    for (size_t l = 0; l < layers_.size(); ++l) {
      const Dense<T>& d = layers_[l];
      const bool last = l + 1 == layers_.size();
      T* dst = last ? out : hidden + B * hid_off_[l];
      fill_rows(B, d.out, d.b, dst);
      mm_nt<T>(B, d.out, d.in, h, d.W, 1, dst);
      if (!last) relu_inplace(B * d.out, dst);
      h = dst;
    }
  }

  // From gout (B, n_out): grads (2 per layer, W then b; null for none) += or = (accumulate) the
  // parameters' gradients, gx (B, n_in; null for none) = the input's.  g0, g1: B x widest() scratch.
  void backward(int64_t B, const T* x, const T* hidden, const T* gout, T* g0, T* g1, T* const* grads,
                bool accumulate, T* gx) const {
    const T* go = gout;
    for (int64_t l = (int64_t)layers_.size() - 1; l >= 0; --l) {
      const Dense<T>& d = layers_[l];
      const T* inp = l > 0 ? hidden + B * hid_off_[l - 1] : x;
      if (grads) {
        mm_tn<T>(d.out, d.in, B, go, inp, accumulate ? T(1) : T(0), grads[2 * l]);
        sum_rows(B, d.out, go, grads[2 * l + 1], accumulate);
      }
      if (l > 0) {  // through the ReLU: the gradient where its output is positive
        T* nxt = go == g0 ? g1 : g0;
        mm_nn<T>(B, d.in, d.out, go, d.W, 0, nxt);
        relu_mask(B * d.in, inp, nxt);
        go = nxt;
      } else if (gx) {
        mm_nn<T>(B, d.in, d.out, go, d.W, 0, gx);
      }
    }
  }

 private:
  std::vector<Dense<T>> layers_;
  std::vector<int64_t> hid_off_;
  int64_t hid_total_ = 0, wmax_;
};

}  // namespace
