// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "threads.h"

namespace {

// ---------------------------------------------------------------------------------------
// Elementwise functions (scalar)
// ---------------------------------------------------------------------------------------
template <typename T>
inline T sigm(T z) { return T(1) / (T(1) + std::exp(-z)); }
template <typename T>
inline T softplus(T z) { return z > T(20) ? z : std::log1p(std::exp(z)); }  // torch's beta=1, threshold=20
template <typename T>
inline T clamp(T x, T lo, T hi) { return x < lo ? lo : (x > hi ? hi : x); }  // NaN stays NaN, as at::clamp
template <typename T>
inline T relu(T x) { return x < T(0) ? T(0) : x; }  // NaN stays NaN, as at::relu
template <typename T>
inline T inside(T x, T lo, T hi) { return T(x >= lo && x <= hi); }  // a clamp's gradient mask (1 at the bounds)

// ---------------------------------------------------------------------------------------
// Vectorised elementwise work: sigmoid and softplus of the LNN's hidden layers, the ReLU
// ---------------------------------------------------------------------------------------
// Sigmoid and softplus are most of the transcendental work (~1e4 values per acceleration): as scalar std::exp /
// std::log1p they would cost several times torch's vectorised kernels.  So they run on GCC/Clang
// vector extensions (32-byte packs; AVX2 + FMA where the CPU has them, by function cloning, which
// can move a result by an ulp) with exp and log1p written out as polynomials:  e = exp(-|z|),
// sigmoid(z) = 1/(1+e) for z >= 0 and e/(1+e) below, softplus(z) = max(z, 0) + log1p(e), and
// softplus(z) = z above torch's threshold 20; within 2 ulp of the exact values wherever they are
// normal numbers (checked from -800 to 800), exact at +-inf, NaN propagates, and exp(-|z|) below
// the normal range is 0.
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define PHYSMBRL_SIMD_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define PHYSMBRL_SIMD_CLONES
#endif

template <typename T>
struct Simd;
template <>
struct Simd<float> {
  typedef float V __attribute__((vector_size(32)));
  typedef uint32_t UV __attribute__((vector_size(32)));
  typedef uint32_t U;
  static constexpr float exp_min = -87.6f;  // exp below: 0 (above, 2^k with k >= -126 is normal)
  static constexpr float round_magic = 0x1.8p23f;  // x + magic rounds x to an integer kept in the low bits
  static constexpr float ln2_hi = 0.693359375f, ln2_lo = -2.12194440e-4f;  // ln 2 = hi + lo, k hi exact
  static constexpr U exp_bias = 127;
  static constexpr int mantissa_bits = 23, exp_degree = 7, log1p_terms = 6;
};
template <>
struct Simd<double> {
  typedef double V __attribute__((vector_size(32)));
  typedef uint64_t UV __attribute__((vector_size(32)));
  typedef uint64_t U;
  static constexpr double exp_min = -708.7;  // k >= -1022
  static constexpr double round_magic = 0x1.8p52;
  static constexpr double ln2_hi = 0x1.62e42fee00000p-1, ln2_lo = 0x1.a39ef35793c76p-33;
  static constexpr U exp_bias = 1023;
  static constexpr int mantissa_bits = 52, exp_degree = 13, log1p_terms = 12;
};

constexpr double kInvFactorial[] = {1.0,           1.0,           1.0 / 2,        1.0 / 6,         1.0 / 24,
                                    1.0 / 120,     1.0 / 720,     1.0 / 5040,     1.0 / 40320,     1.0 / 362880,
                                    1.0 / 3628800, 1.0 / 39916800, 1.0 / 479001600, 1.0 / 6227020800.0};

// (The helpers are always_inline: compiled into each clone of the functions that use them.)

template <typename To, typename From>
__attribute__((always_inline)) inline To bit_cast(const From& x) {  // std::bit_cast of C++20
  static_assert(sizeof(To) == sizeof(From), "bit_cast: sizes differ");
  To y;
  std::memcpy(&y, &x, sizeof(To));
  return y;
}

// exp(x) for x <= 0 (and NaN): x = k ln2 + r, |r| <= ln2/2, exp(x) = 2^k exp(r), exp(r) by its
// Taylor polynomial (the first omitted term < 1e-17 relative in double, < 1e-8 in float)
template <typename T>
__attribute__((always_inline)) inline typename Simd<T>::V exp_nonpositive(typename Simd<T>::V x) {
  using S = Simd<T>;
  using V = typename S::V;
  using UV = typename S::UV;
  const V zero = V{}, lo = zero + S::exp_min;
  const V xc = x < lo ? lo : x;
  const V kr = xc * T(1.4426950408889634074) + S::round_magic;  // magic + k
  const V k = kr - S::round_magic;
  const V r = (xc - k * S::ln2_hi) - k * S::ln2_lo;
  V p = zero + T(kInvFactorial[S::exp_degree]);
  for (int j = S::exp_degree - 1; j >= 0; --j) p = p * r + T(kInvFactorial[j]);
  const UV kbits = bit_cast<UV>(kr) - bit_cast<typename S::U>(S::round_magic);  // k
  const V two_k = bit_cast<V>((kbits + S::exp_bias) << S::mantissa_bits);
  const V e = p * two_k;
  return x < lo ? zero : (x != x ? x : e);
}

// log1p(t) for 0 <= t <= 1 (and NaN): for t > 1/2, log1p(t) = ln 2 + log1p(u), u = (t - 1)/2
// (exact), else u = t; then log1p(u) = 2 atanh(s), s = u / (2 + u), |s| <= 1/5, by its series
// 2 s sum_j s^(2j) / (2j + 1) (the first omitted term < 2e-17 relative in double, < 1e-8 in float)
template <typename T>
__attribute__((always_inline)) inline typename Simd<T>::V log1p_unit(typename Simd<T>::V t) {
  using S = Simd<T>;
  using V = typename S::V;
  const V zero = V{}, half = zero + T(0.5);
  const auto upper = t > half;
  const V u = upper ? (t - T(1)) * T(0.5) : t;
  const V s = u / (u + T(2)), w = s * s;
  V p = zero + T(1.0 / (2 * (S::log1p_terms - 1) + 1));
  for (int j = S::log1p_terms - 2; j >= 0; --j) p = p * w + T(1.0 / (2 * j + 1));
  return (upper ? zero + T(0.69314718055994530942) : zero) + s * T(2) * p;
}

// sigmoid(z) and softplus(z) of one pack
template <typename T>
__attribute__((always_inline)) inline void sigmoid_softplus_pack(typename Simd<T>::V z, typename Simd<T>::V& sg,
                                                                 typename Simd<T>::V& sp) {
  using V = typename Simd<T>::V;
  const V zero = V{};
  const V e = exp_nonpositive<T>(z < zero ? z : -z);  // exp(-|z|)
  const V inv = (zero + T(1)) / (e + T(1));
  sg = z >= zero ? inv : e * inv;
  const V small = (z > zero ? z : zero) + log1p_unit<T>(e);
  sp = z > zero + T(20) ? z : small;
}

// sg = sigmoid(Z + bias) and, where sp is given, sp = softplus(Z + bias); Z rows x cols, bias per
// column.  Whole packs are loaded and stored as such, a row's last partial pack through a padded copy.
template <typename T>
PHYSMBRL_SIMD_CLONES void sigmoid_softplus(int64_t rows, int64_t cols, const T* Z, const T* bias, T* sg, T* sp) {
  using V = typename Simd<T>::V;
  constexpr int64_t W = sizeof(V) / sizeof(T);
  for (int64_t i = 0; i < rows; ++i) {
    const T* zr = Z + i * cols;
    T *gr = sg + i * cols, *pr = sp ? sp + i * cols : nullptr;
    int64_t j = 0;
    for (; j + W <= cols; j += W) {
      V z, b, s, p;
      std::memcpy(&z, zr + j, sizeof(V));
      std::memcpy(&b, bias + j, sizeof(V));
      sigmoid_softplus_pack<T>(z + b, s, p);
      std::memcpy(gr + j, &s, sizeof(V));
      if (pr) std::memcpy(pr + j, &p, sizeof(V));
    }
    if (j < cols) {
      T buf[4][W] = {};  // z, bias, sigmoid, softplus of the last columns, zero-padded
      const int64_t w = cols - j;
      std::memcpy(buf[0], zr + j, w * sizeof(T));
      std::memcpy(buf[1], bias + j, w * sizeof(T));
      V z, b, s, p;
      std::memcpy(&z, buf[0], sizeof(V));
      std::memcpy(&b, buf[1], sizeof(V));
      sigmoid_softplus_pack<T>(z + b, s, p);
      std::memcpy(buf[2], &s, sizeof(V));
      std::memcpy(buf[3], &p, sizeof(V));
      std::memcpy(gr + j, buf[2], w * sizeof(T));
      if (pr) std::memcpy(pr + j, buf[3], w * sizeof(T));
    }
  }
}

// x = relu(x) and g *= [h > 0] (the ReLU's gradient mask, as a product: NaN stays NaN), in packs
// (as plain loops GCC compiles the comparisons to branches)
template <typename T>
PHYSMBRL_SIMD_CLONES void relu_inplace(int64_t n, T* x) {
  using V = typename Simd<T>::V;
  constexpr int64_t W = sizeof(V) / sizeof(T);
  int64_t i = 0;
  for (; i + W <= n; i += W) {
    V v;
    std::memcpy(&v, x + i, sizeof(V));
    v = v < V{} ? V{} : v;
    std::memcpy(x + i, &v, sizeof(V));
  }
  for (; i < n; ++i) x[i] = relu(x[i]);
}
template <typename T>
PHYSMBRL_SIMD_CLONES void relu_mask(int64_t n, const T* h, T* g) {
  using V = typename Simd<T>::V;
  constexpr int64_t W = sizeof(V) / sizeof(T);
  int64_t i = 0;
  for (; i + W <= n; i += W) {
    V hv, gv;
    std::memcpy(&hv, h + i, sizeof(V));
    std::memcpy(&gv, g + i, sizeof(V));
    gv *= hv > V{} ? V{} + T(1) : V{};
    std::memcpy(g + i, &gv, sizeof(V));
  }
  for (; i < n; ++i) g[i] *= T(h[i] > T(0));
}

}  // namespace
