// Native kernel of the LNN's closed-form acceleration and its hand-derived adjoint, of the
// whole observation-space RK2 step (with the DLNN's dissipation torque where its Config asks),
// of whole imagined rollouts of behaviour learning (the tanh-Gaussian actor with the LNN's
// step, or with a ReLU-MLP dynamics model's: the DNN), of a ReLU MLP's L1 loss gradient (model
// learning of the DNN and of the reward model), and of model learning and behaviour learning
// end to end (chunks of batches with their clipping and AdamW steps).
//
// Why raw BLAS and one workspace per call.  At the agent's batch of 64 one acceleration is a
// dozen small matrix products and a few passes over (64 x 64) arrays; through ATen each of them
// is an op dispatch, a tensor allocation and often a view (narrow, t()), which together cost
// about as much as the arithmetic.  So inside a call nothing is an ATen op: the matrix products
// call the BLAS torch itself calls (MKL's Fortran sgemm_/dgemm_, exported by the torch CPU
// wheel's libtorch_cpu.so) on raw pointers, everything else is plain loops, and every
// intermediate lives in one buffer per call, carved into pieces (see Carver): the intermediates a
// backward needs in a buffer that a SavedTensors / ImagineSaved object holds until then, the
// rest in a scratch buffer freed at the end of the call.  The only ATen ops of a call allocate
// the tensors it returns.  Where a torch build does not export the BLAS symbols, the products
// fall back to at::mm_out / addmm_ on tensors wrapping the pointers.
//
// Threads.  With torch's intra-op thread count above 1, the LNN step and the imagined rollouts
// (forward and adjoint) split their batch's rows into one chunk per thread and run the chunks in
// parallel, each on single-threaded BLAS and its own pieces of the buffers, the parameters'
// gradients summed in chunk order after (see RowChunks); with one thread nothing changes.
//
// The acceleration computes the quantities of torch_kernel.py (acceleration_forward /
// acceleration_backward, same names, same order).  Two things differ only in layout:
//  - the L-net's forward pass and its JVP share each matrix product: the rows [h; h_dot] are
//    stacked into one (2B, H) matrix (the "_both" arrays), and so are their adjoints;
//  - M^{-1} r is a forward/back substitution on L per sample (n is small).
// "<name>_bar" is the adjoint of the forward quantity <name>.  All matrices are row-major; a
// weight W is (out, in).
//
// Parameters arrive in the order of LNN.kernel_params(): W_0, b_0, ..., W_K, b_K of the L-net,
// then of the V-net; an actor's or a ReLU MLP's as W_0, b_0, ... of its Linear layers.
//
// One file because it is one extension module: the step, the rollouts and their adjoints reuse
// the acceleration, the ReLU MLP and the actor below.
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

// ---------------------------------------------------------------------------------------
// Workspace: one allocation per call, carved into pieces
// ---------------------------------------------------------------------------------------
class Buffer {  // raw memory (64-byte aligned) for `size` elements, shared by copies
 public:
  Buffer() = default;
  Buffer(int64_t size, size_t elem_bytes) : size_(size) {
    const size_t bytes = size_t(size) * elem_bytes;
    if (bytes == 0) return;
    void* p = std::aligned_alloc(64, (bytes + 63) / 64 * 64);
    TORCH_CHECK(p != nullptr, "native kernel: cannot allocate ", bytes, " bytes");
    p_.reset(p, std::free);
  }
  template <typename T>
  T* data() const { return static_cast<T*>(p_.get()); }
  int64_t size() const { return size_; }

 private:
  std::shared_ptr<void> p_;
  int64_t size_ = 0;
};

// Hands out consecutive 64-byte aligned pieces of a buffer.  Without a buffer it only counts: a
// layout run once on a counting Carver and once on the buffer sizes it, then carves it.
template <typename T>
class Carver {
 public:
  explicit Carver(T* base = nullptr) : base_(base) {}
  T* take(int64_t count) {
    T* p = base_ ? base_ + used_ : nullptr;
    used_ += (count + kAlign - 1) / kAlign * kAlign;
    return p;
  }
  int64_t used() const { return used_; }

 private:
  static constexpr int64_t kAlign = 64 / sizeof(T);
  T* base_;
  int64_t used_ = 0;
};

// A buffer carved by `layout` (a callable on a Carver<T>&, which sets the pointers it takes).
template <typename T, typename Layout>
Buffer carve_buffer(Layout&& layout) {
  Carver<T> count;
  layout(count);
  Buffer buf(count.used(), sizeof(T));
  Carver<T> carve(buf.data<T>());
  layout(carve);
  return buf;
}

// Runs `layout` on a buffer a forward carved, for its backward: the same pointers, provided the
// layout still has the forward's size (same parameter shapes), else an error, not a stray read.
template <typename T, typename Layout>
void recarve(const Buffer& buf, Layout&& layout) {
  Carver<T> count;
  layout(count);
  TORCH_CHECK(count.used() == buf.size(), "native kernel: these intermediates are of other parameter shapes");
  Carver<T> carve(buf.data<T>());
  layout(carve);
}

// ---------------------------------------------------------------------------------------
// Row chunks: a call's batch split across torch's intra-op threads
// ---------------------------------------------------------------------------------------
// With torch's intra-op thread count above 1, the calls that pay for it (the LNN step and the
// imagined rollouts, forward and adjoint) split their batch's rows into chunks, one per thread
// (at least kMinChunkRows rows each: B = 64 on 2 threads is 2 x 32), and run each chunk's whole
// computation in parallel (torch's own OpenMP pool, warm between calls: see for_each_chunk) on
// its own pieces of the call's buffers, with single-threaded BLAS: inside an OpenMP parallel
// region MKL runs sequentially by itself (nested parallelism is off), and mkl_set_num_threads_local(1)
// makes sure where MKL exports it (the calls create no thread: test_native_kernel.py).  At the agent's batch of 64 this grain pays where MKL's own
// threading of each small product does not (its products are too small to split well).
// Rows are independent, so a chunk's outputs are the whole batch's rows up to the products'
// rounding; the parameters' gradients, sums over rows, are each chunk's, added up after the
// parallel region in chunk order.  The chunking is fixed by B and the thread count (and
// recorded with the intermediates, so that a backward uses its forward's), hence a run with the
// same thread count is reproducible; with one chunk the code is the single-threaded one, with
// the same buffer layout.
constexpr int64_t kMinChunkRows = 16;

// at::parallel_for of torch's OpenMP backend is a template whose `omp parallel` compiles into the
// caller, and this file is built without -fopenmp (there it would run the chunks one after the
// other).  So there the chunks go to GOMP_parallel, what GCC compiles `omp parallel` into, of the
// OpenMP runtime torch loaded (its own libgomp): torch's pool, as at::parallel_for would use.
#if AT_PARALLEL_OPENMP && !defined(_OPENMP)
#define PHYSMBRL_GOMP_PARALLEL 1
extern "C" {
void GOMP_parallel(void (*fn)(void*), void* data, unsigned num_threads, unsigned flags) __attribute__((weak));
int omp_get_thread_num(void) __attribute__((weak));
int omp_get_num_threads(void) __attribute__((weak));
}
#endif

// whether chunks run in parallel (else there is always one chunk)
bool parallel_chunks() {
#ifdef PHYSMBRL_GOMP_PARALLEL
  return GOMP_parallel != nullptr && omp_get_thread_num != nullptr && omp_get_num_threads != nullptr;
#else
  return true;
#endif
}

struct RowChunks {  // chunk c: the rows first[c] .. first[c] + rows[c] - 1
  std::vector<int64_t> first, rows;
  int64_t count() const { return (int64_t)rows.size(); }
};

// B rows in C chunks, as equal as they can be (the first B % C chunks one row longer)
RowChunks split_rows(int64_t B, int64_t C) {
  TORCH_CHECK(C >= 1 && (C == 1 || C <= B), "native kernel: cannot split ", B, " rows into ", C, " chunks");
  RowChunks ch;
  for (int64_t c = 0, r = 0; c < C; ++c) {
    const int64_t n = B / C + (c < B % C ? 1 : 0);
    ch.first.push_back(r);
    ch.rows.push_back(n);
    r += n;
  }
  return ch;
}

// The number of chunks for a batch of B rows now: 1 with one thread, or inside a parallel region
int64_t chunk_count(int64_t B) {
  if (at::in_parallel_region() || !parallel_chunks()) return 1;
  return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), B / kMinChunkRows));
}

// The calling thread's MKL on one thread while it lives (where MKL exports the setting)
class SequentialBlas {
 public:
  SequentialBlas() : on_(MKL_Set_Num_Threads_Local != nullptr) {
    if (on_) prev_ = MKL_Set_Num_Threads_Local(1);
  }
  ~SequentialBlas() {
    if (on_) MKL_Set_Num_Threads_Local(prev_);
  }
  SequentialBlas(const SequentialBlas&) = delete;
  SequentialBlas& operator=(const SequentialBlas&) = delete;

 private:
  bool on_;
  int prev_ = 0;
};

#ifdef PHYSMBRL_GOMP_PARALLEL
// One parallel region's work: thread k of the team runs the chunks k, k + team size, ...; the
// first exception is rethrown after the region
struct ChunkRegion {
  const std::function<void(int64_t)>* f;
  int64_t C;
  std::mutex m;
  std::exception_ptr error;

  static void run(void* p) {
    auto* r = static_cast<ChunkRegion*>(p);
    try {
      SequentialBlas sequential;
      const int64_t team = std::max(1, omp_get_num_threads());
      for (int64_t c = omp_get_thread_num(); c < r->C; c += team) (*r->f)(c);
    } catch (...) {
      std::lock_guard<std::mutex> lock(r->m);
      if (!r->error) r->error = std::current_exception();
    }
  }
};
#endif

// f(c) for every chunk c < C: in the calling thread if C = 1, else in parallel, one chunk per thread
template <typename F>
void for_each_chunk(int64_t C, const F& f) {
  if (C == 1) {
    f(int64_t(0));
    return;
  }
#ifdef PHYSMBRL_GOMP_PARALLEL
  const std::function<void(int64_t)> fn = [&f](int64_t c) { f(c); };
  ChunkRegion region{&fn, C, {}, nullptr};
  GOMP_parallel(&ChunkRegion::run, &region, 0, 0);  // 0 threads: the team torch's thread count sets
  if (region.error) std::rethrow_exception(region.error);
#else
  at::parallel_for(0, C, 1, [&](int64_t begin, int64_t end) {
    SequentialBlas sequential;
    for (int64_t c = begin; c < end; ++c) f(c);
  });
#endif
}

// Parameter gradients of the chunks after the first: pointers into one buffer, null where
// `like` (chunk 0's) is null; sizes[i] elements for gradient i
template <typename T>
Buffer chunk_gradients(int64_t C, const std::vector<T*>& like, const std::vector<int64_t>& sizes,
                       std::vector<std::vector<T*>>& ptrs) {
  ptrs.assign(C, like);
  if (C == 1) return Buffer();
  return carve_buffer<T>([&](Carver<T>& cv) {
    for (int64_t c = 1; c < C; ++c)
      for (size_t i = 0; i < like.size(); ++i) ptrs[c][i] = like[i] ? cv.take(sizes[i]) : nullptr;
  });
}

// chunk 0's gradients += those of chunks 1, 2, ... (in that order)
template <typename T>
void add_chunk_gradients(const std::vector<std::vector<T*>>& ptrs, const std::vector<int64_t>& sizes) {
  for (size_t c = 1; c < ptrs.size(); ++c)
    for (size_t i = 0; i < sizes.size(); ++i) {
      T* dst = ptrs[0][i];
      const T* src = ptrs[c][i];
      if (!dst) continue;
      for (int64_t k = 0; k < sizes[i]; ++k) dst[k] += src[k];
    }
}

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

// ---------------------------------------------------------------------------------------
// The acceleration q'' = M^{-1}(tau + d(T - V)/dq - Mdot v) and its adjoint, on B samples
// ---------------------------------------------------------------------------------------
template <typename T>
class Acceleration {
 public:
  // One forward's intermediates, read by its backward: per-sample arrays, then per-layer blocks
  // (layer l's array at an offset, see the accessors)
  struct Saved {
    T *v, *cos_q, *sin_q, *dlag_dx_cos, *dlag_dx_sin, *l_out_dot, *sigmoid_out, *dlvec_dout, *dkin_dlvec,
        *dkin_dout, *L, *L_dot, *LT_v, *LdotT_v, *qdd;
    T *l_h_both, *l_sigmoid, *l_z_dot, *l_grad_h, *v_h, *v_sigmoid, *v_grad_h;
  };
  // Temporaries of a forward or a backward
  struct Scratch {
    T *Z, *l_out_both, *Mdot_v, *gz, *dkin_dx, *dV_dx;  // forward (gz also backward)
    T *L_bar, *dlag_dx_bar, *cos_q_bar, *sin_q_bar, *g0, *g1, *z_bar, *v_sigmoid_bar, *l_sigmoid_bar, *x_bar,
        *dkin_dout_bar, *l_out_both_bar, *hb0, *hb1, *z_both_bar;
  };

  Acceleration(const Config& c, const std::vector<Tensor>& prm, at::ScalarType st)
      : c_(c), n(c.n), np_(c.n_p), nr(c.n_r), K(c.n_hidden), NP(c.n_tril), nin(c.n_p + 2 * c.n_r) {
    TORCH_CHECK(n <= 16, "the native LNN kernel supports at most 16 joints");
    TORCH_CHECK((int64_t)prm.size() == 4 * (K + 1), "expected the L-net and V-net parameters");
    l_ = dense_layers<T>(prm, 0, K + 1, nin, NP, st, "L-net");
    v_ = dense_layers<T>(prm, 2 * (K + 1), K + 1, nin, 1, st, "V-net");
    wmax_ = std::max(nin, NP);
    for (int64_t i = 0; i <= K; ++i) {
      l_in_off_.push_back(l_in_total_);
      l_in_total_ += l_[i].in;
      if (i >= 1) {
        v_in_off_.push_back(v_in_total_);  // v_h(0) is x itself
        v_in_total_ += v_[i].in;
      } else {
        v_in_off_.push_back(0);
      }
      if (i < K) {
        l_hid_off_.push_back(l_hid_total_);
        l_hid_total_ += l_[i].out;
        v_hid_off_.push_back(v_hid_total_);
        v_hid_total_ += v_[i].out;
      }
      wmax_ = std::max({wmax_, l_[i].in, l_[i].out, v_[i].in, v_[i].out});
    }
  }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.v = cv.take(B * n);
    s.cos_q = cv.take(B * nr);
    s.sin_q = cv.take(B * nr);
    s.dlag_dx_cos = cv.take(B * nr);
    s.dlag_dx_sin = cv.take(B * nr);
    for (T** p : {&s.l_out_dot, &s.sigmoid_out, &s.dlvec_dout, &s.dkin_dlvec, &s.dkin_dout}) *p = cv.take(B * NP);
    s.L = cv.take(B * n * n);
    s.L_dot = cv.take(B * n * n);
    s.LT_v = cv.take(B * n);
    s.LdotT_v = cv.take(B * n);
    s.qdd = cv.take(B * n);
    s.l_h_both = cv.take(2 * B * l_in_total_);
    s.l_sigmoid = cv.take(B * l_hid_total_);
    s.l_z_dot = cv.take(B * l_hid_total_);
    s.l_grad_h = cv.take(B * l_hid_total_);
    s.v_h = cv.take(B * v_in_total_);
    s.v_sigmoid = cv.take(B * v_hid_total_);
    s.v_grad_h = cv.take(B * v_hid_total_);
  }

  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    w.Z = cv.take(2 * B * wmax_);
    w.l_out_both = cv.take(2 * B * NP);
    w.Mdot_v = cv.take(B * n);
    w.gz = cv.take(B * wmax_);
    w.dkin_dx = cv.take(B * nin);
    w.dV_dx = cv.take(B * nin);
    w.L_bar = cv.take(B * n * n);
    w.dlag_dx_bar = cv.take(B * nin);
    w.cos_q_bar = cv.take(B * nr);
    w.sin_q_bar = cv.take(B * nr);
    w.g0 = cv.take(B * wmax_);
    w.g1 = cv.take(B * wmax_);
    w.z_bar = cv.take(B * wmax_);
    w.v_sigmoid_bar = cv.take(B * v_hid_total_);
    w.l_sigmoid_bar = cv.take(B * l_hid_total_);
    w.x_bar = cv.take(B * nin);
    w.dkin_dout_bar = cv.take(B * NP);
    w.l_out_both_bar = cv.take(2 * B * NP);
    w.hb0 = cv.take(2 * B * wmax_);
    w.hb1 = cv.take(2 * B * wmax_);
    w.z_both_bar = cv.take(2 * B * wmax_);
  }

  // q'' into s.qdd from q, tau (B, n) and v (B, n) with row stride ldv
  void forward(int64_t B, const T* q, const T* v, int64_t ldv, const T* tau, const Saved& s,
               const Scratch& w) const {
    // x = [q_p, cos q_r, sin q_r], x_dot = [v_p, -sin q_r v_r, cos q_r v_r], stacked (2B, nin)
    T* x = l_h_both(s, B, 0);
    T* dx = x + B * nin;
    for (int64_t b = 0; b < B; ++b) {
      T* vb = s.v + b * n;
      for (int64_t i = 0; i < n; ++i) vb[i] = v[b * ldv + i];
      for (int64_t i = 0; i < np_; ++i) {
        x[b * nin + i] = q[b * n + c_.prismatic[i]];
        dx[b * nin + i] = vb[c_.prismatic[i]];
      }
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r];
        const T co = std::cos(q[b * n + j]), si = std::sin(q[b * n + j]), vj = vb[j];
        x[b * nin + np_ + r] = co;
        x[b * nin + np_ + nr + r] = si;
        dx[b * nin + np_ + r] = -si * vj;
        dx[b * nin + np_ + nr + r] = co * vj;
        s.cos_q[b * nr + r] = co;
        s.sin_q[b * nr + r] = si;
      }
    }
    // L-net hidden layers on [h; h_dot]: z = h W^T + b, z_dot = h_dot W^T, sg = sigmoid(z),
    // h' = softplus(z), h_dot' = sg z_dot
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = l_[l];
      const int64_t H = d.out;
      mm_nt<T>(2 * B, H, d.in, l_h_both(s, B, l), d.W, 0, w.Z);
      T *sg = l_sigmoid(s, B, l), *nxt = l_h_both(s, B, l + 1), *zd = l_z_dot(s, B, l);
      sigmoid_softplus(B, H, w.Z, d.b, sg, nxt);
      const T* Zd = w.Z + B * H;
      for (int64_t i = 0; i < B * H; ++i) {
        zd[i] = Zd[i];
        nxt[B * H + i] = sg[i] * Zd[i];
      }
    }
    // Output layer -> (l_vec, l_vec_dot) -> L, L_dot; LT_v = L^T v, LdotT_v = L_dot^T v,
    // Mdot_v = L_dot LT_v + L LdotT_v, dkin_dlvec_p = v_i (LT_v)_j at entry p = (i, j),
    // dkin_dout = dlvec_dout * dkin_dlvec
    mm_nt<T>(2 * B, NP, l_[K].in, l_h_both(s, B, K), l_[K].W, 0, w.l_out_both);
    std::fill(s.L, s.L + B * n * n, T(0));
    std::fill(s.L_dot, s.L_dot + B * n * n, T(0));
    {
      const T *od = w.l_out_both, *dod = od + B * NP, *bias = l_[K].b;
      const T eps = T(c_.eps);
      for (int64_t b = 0; b < B; ++b) {
        T *Lb = s.L + b * n * n, *Ldb = s.L_dot + b * n * n;
        const T* vb = s.v + b * n;
        for (int64_t p = 0; p < NP; ++p) {
          const int64_t i = b * NP + p;
          const T ov = od[i] + bias[p];
          T lp, gg;  // l_vec and dlvec_dout of entry p
          if (p < n) {
            const T sgv = sigm(ov);
            s.sigmoid_out[i] = sgv;
            lp = softplus(ov) + eps;
            gg = sgv;
          } else {
            s.sigmoid_out[i] = 0;
            lp = ov;
            gg = T(1);
          }
          s.l_out_dot[i] = dod[i];
          s.dlvec_dout[i] = gg;
          Lb[c_.tril_flat[p]] = lp;
          Ldb[c_.tril_flat[p]] = gg * dod[i];
        }
        T *ub = s.LT_v + b * n, *wb = s.LdotT_v + b * n;
        for (int64_t i = 0; i < n; ++i) {
          T su = 0, sw = 0;
          for (int64_t k = i; k < n; ++k) {
            su += Lb[k * n + i] * vb[k];
            sw += Ldb[k * n + i] * vb[k];
          }
          ub[i] = su;
          wb[i] = sw;
        }
        for (int64_t i = 0; i < n; ++i) {
          T acc = 0;
          for (int64_t k = 0; k <= i; ++k) acc += Ldb[i * n + k] * ub[k] + Lb[i * n + k] * wb[k];
          w.Mdot_v[b * n + i] = acc;
        }
        for (int64_t p = 0; p < NP; ++p) {
          const int64_t i = b * NP + p;
          s.dkin_dlvec[i] = vb[c_.tril_row[p]] * ub[c_.tril_col[p]];
          s.dkin_dout[i] = s.dlvec_dout[i] * s.dkin_dlvec[i];
        }
      }
    }
    // L-net reverse pass with cotangent dkin_dout: grad_h_K = dkin_dout W_K, grad_z_l = grad_h_l * sig_l,
    // grad_h_{l-1} = grad_z_l W_l (grad_h_{-1} = dkin_dx)
    mm_nn<T>(B, l_[K].in, NP, s.dkin_dout, l_[K].W, 0, K > 0 ? l_grad_h(s, B, K - 1) : w.dkin_dx);
    for (int64_t l = K - 1; l >= 0; --l) {
      const int64_t H = l_[l].out;
      const T *gh = l_grad_h(s, B, l), *sg = l_sigmoid(s, B, l);
      for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
      mm_nn<T>(B, l_[l].in, H, w.gz, l_[l].W, 0, l > 0 ? l_grad_h(s, B, l - 1) : w.dkin_dx);
    }
    // V-net hidden layers (V itself is not needed) and reverse pass with cotangent 1 (from W_K)
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = v_[l];
      mm_nt<T>(B, d.out, d.in, v_h(s, B, l), d.W, 0, w.Z);
      sigmoid_softplus(B, d.out, w.Z, d.b, v_sigmoid(s, B, l), l < K - 1 ? v_h(s, B, l + 1) : nullptr);
    }
    {
      T* g = K > 0 ? v_grad_h(s, B, K - 1) : w.dV_dx;
      for (int64_t b = 0; b < B; ++b) std::memcpy(g + b * v_[K].in, v_[K].W, v_[K].in * sizeof(T));
    }
    for (int64_t l = K - 1; l >= 0; --l) {
      const int64_t H = v_[l].out;
      const T *gh = v_grad_h(s, B, l), *sg = v_sigmoid(s, B, l);
      for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
      mm_nn<T>(B, v_[l].in, H, w.gz, v_[l].W, 0, l > 0 ? v_grad_h(s, B, l - 1) : w.dV_dx);
    }
    // dlag_dq = d(v^T M v / 2 - V)/dq via x(q); rhs = tau + dlag_dq - Mdot_v; q'' = (L L^T)^{-1} rhs
    {
      const T *gL = w.dkin_dx, *gV = w.dV_dx;
      T rhs[16];
      for (int64_t b = 0; b < B; ++b) {
        for (int64_t i = 0; i < np_; ++i) rhs[c_.prismatic[i]] = gL[b * nin + i] - gV[b * nin + i];
        for (int64_t r = 0; r < nr; ++r) {
          const int64_t ic = b * nin + np_ + r, is = ic + nr, k = b * nr + r;
          const T gc = gL[ic] - gV[ic], gs = gL[is] - gV[is];
          s.dlag_dx_cos[k] = gc;
          s.dlag_dx_sin[k] = gs;
          rhs[c_.revolute[r]] = s.cos_q[k] * gs - s.sin_q[k] * gc;
        }
        for (int64_t i = 0; i < n; ++i) rhs[i] += tau[b * n + i] - w.Mdot_v[b * n + i];
        chol_solve(s.L + b * n * n, rhs, s.qdd + b * n, n);
      }
    }
  }

  // Adjoint of forward: q_bar, v_bar, tau_bar (B, n) from qdd_bar (B, n).  grads: null, or the
  // parameters' gradients in kernel_params order (the V-net's output bias gets none, may be
  // null), written or, with accumulate, added to.
  void backward(int64_t B, const T* qdd_bar, const Saved& s, const Scratch& w, T* q_bar, T* v_bar, T* tau_bar,
                T* const* grads, bool accumulate) const {
    const T beta0 = accumulate ? T(1) : T(0);  // for a gradient's first term
    auto lWg = [&](int64_t l) { return grads[2 * l]; };
    auto lbg = [&](int64_t l) { return grads[2 * l + 1]; };
    auto vWg = [&](int64_t l) { return grads[2 * (K + 1) + 2 * l]; };
    auto vbg = [&](int64_t l) { return grads[2 * (K + 1) + 2 * l + 1]; };
    // tau_bar = rhs_bar = M^{-1} qdd_bar; L_bar = ((A + A^T) L), A = -rhs_bar qdd^T; dlag_dx_bar
    // (of dkin_dx - dV_dx); cos_q_bar, sin_q_bar
    for (int64_t b = 0; b < B; ++b) {
      T* rr = tau_bar + b * n;
      const T *Lb = s.L + b * n * n, *qb = s.qdd + b * n;
      chol_solve(Lb, qdd_bar + b * n, rr, n);
      T* Lo = w.L_bar + b * n * n;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < n; ++j) {
          T acc = 0;
          for (int64_t k = j; k < n; ++k) acc += -(rr[i] * qb[k] + rr[k] * qb[i]) * Lb[k * n + j];
          Lo[i * n + j] = acc;
        }
      T* gx = w.dlag_dx_bar + b * nin;
      for (int64_t i = 0; i < np_; ++i) gx[i] = rr[c_.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t k = b * nr + r;
        const T gqr = rr[c_.revolute[r]];
        gx[np_ + r] = -s.sin_q[k] * gqr;
        gx[np_ + nr + r] = s.cos_q[k] * gqr;
        w.cos_q_bar[k] = s.dlag_dx_sin[k] * gqr;
        w.sin_q_bar[k] = -s.dlag_dx_cos[k] * gqr;
      }
    }
    // V-net reverse chain adjoint (g = -dlag_dx_bar): grad_z_bar = g W_l^T,
    // v_sigmoid_bar_l = grad_z_bar * grad_h_l, g = grad_z_bar * sig_l
    const T* g = w.g0;
    for (int64_t i = 0; i < B * nin; ++i) w.g0[i] = -w.dlag_dx_bar[i];
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = v_[l];
      const int64_t H = d.out;
      const T *gh = v_grad_h(s, B, l), *sg = v_sigmoid(s, B, l);
      if (grads) {  // grad_z_l^T g
        for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
        mm_tn<T>(H, d.in, B, w.gz, g, beta0, vWg(l));
      }
      mm_nt<T>(B, H, d.in, g, d.W, 0, w.z_bar);
      T* nxt = g == w.g0 ? w.g1 : w.g0;
      T* vsb = v_sigmoid_bar(w, B, l);
      for (int64_t i = 0; i < B * H; ++i) {
        vsb[i] = w.z_bar[i] * gh[i];
        nxt[i] = w.z_bar[i] * sg[i];
      }
      g = nxt;
    }
    if (grads) sum_rows(B, v_[K].in, g, vWg(K), accumulate);
    // V-net forward chain adjoint: z_bar = v_sigmoid_bar sg (1 - sg) + h_bar sg, h_bar = z_bar W_l
    // (-> x_bar, the V-net's part of the gradient of x)
    const T* h_bar = nullptr;
    for (int64_t l = K - 1; l >= 0; --l) {
      const Dense<T>& d = v_[l];
      const int64_t H = d.out;
      const T *sg = v_sigmoid(s, B, l), *vsb = v_sigmoid_bar(w, B, l);
      T* zb = w.z_bar;
      for (int64_t i = 0; i < B * H; ++i) zb[i] = vsb[i] * sg[i] * (T(1) - sg[i]);
      if (h_bar)
        for (int64_t i = 0; i < B * H; ++i) zb[i] += h_bar[i] * sg[i];
      if (grads) {
        mm_tn<T>(H, d.in, B, zb, v_h(s, B, l), 1, vWg(l));
        sum_rows(B, H, zb, vbg(l), accumulate);
      }
      T* dst = l > 0 ? (h_bar == w.g0 ? w.g1 : w.g0) : w.x_bar;
      mm_nn<T>(B, d.in, H, zb, d.W, 0, dst);
      h_bar = dst;
    }
    if (K == 0) std::fill(w.x_bar, w.x_bar + B * nin, T(0));  // a linear V: dV/dx is constant
    // L-net reverse chain adjoint (g = dlag_dx_bar), then dkin_dout_bar = g W_K^T
    g = w.dlag_dx_bar;
    for (int64_t l = 0; l < K; ++l) {
      const Dense<T>& d = l_[l];
      const int64_t H = d.out;
      const T *gh = l_grad_h(s, B, l), *sg = l_sigmoid(s, B, l);
      if (grads) {
        for (int64_t i = 0; i < B * H; ++i) w.gz[i] = gh[i] * sg[i];
        mm_tn<T>(H, d.in, B, w.gz, g, beta0, lWg(l));
      }
      mm_nt<T>(B, H, d.in, g, d.W, 0, w.z_bar);
      T* nxt = g == w.g0 ? w.g1 : w.g0;
      T* lsb = l_sigmoid_bar(w, B, l);
      for (int64_t i = 0; i < B * H; ++i) {
        lsb[i] = w.z_bar[i] * gh[i];
        nxt[i] = w.z_bar[i] * sg[i];
      }
      g = nxt;
    }
    if (grads) mm_tn<T>(NP, l_[K].in, B, s.dkin_dout, g, beta0, lWg(K));
    mm_nt<T>(B, NP, l_[K].in, g, l_[K].W, 0, w.dkin_dout_bar);
    // n x n algebra: back through dkin_dout = dlvec_dout * dkin_dlvec, Mdot_v = L_dot LT_v + L LdotT_v,
    // LT_v = L^T v, LdotT_v = L_dot^T v, L = mat(l_vec), L_dot = mat(l_vec_dot), and l_vec, dlvec_dout,
    // l_vec_dot from l_out, l_out_dot -> l_out_both_bar = [l_out_bar; l_out_dot_bar]; v_bar's first terms
    {
      const T* cbp = w.dkin_dout_bar;
      T *ob = w.l_out_both_bar, *dob = ob + B * NP;
      T v_LTv_bar[256], L_dot_bar[256], LT_v_bar[16], LdotT_v_bar[16], Mdot_v_bar[16];
      for (int64_t b = 0; b < B; ++b) {
        const T *vb = s.v + b * n, *LT_v = s.LT_v + b * n, *LdotT_v = s.LdotT_v + b * n, *Lb = s.L + b * n * n,
                *Ldm = s.L_dot + b * n * n;
        T* Lo = w.L_bar + b * n * n;
        T* vo = v_bar + b * n;
        std::fill(v_LTv_bar, v_LTv_bar + n * n, T(0));
        for (int64_t p = 0; p < NP; ++p) v_LTv_bar[c_.tril_flat[p]] = cbp[b * NP + p] * s.dlvec_dout[b * NP + p];
        for (int64_t i = 0; i < n; ++i) Mdot_v_bar[i] = -tau_bar[b * n + i];
        for (int64_t i = 0; i < n; ++i) {
          T a = 0, ubv = 0, wbv = 0;
          for (int64_t j = 0; j < n; ++j) {
            a += v_LTv_bar[i * n + j] * LT_v[j];
            ubv += v_LTv_bar[j * n + i] * vb[j] + Ldm[j * n + i] * Mdot_v_bar[j];
            wbv += Lb[j * n + i] * Mdot_v_bar[j];
          }
          vo[i] = a;
          LT_v_bar[i] = ubv;
          LdotT_v_bar[i] = wbv;
        }
        for (int64_t i = 0; i < n; ++i) {
          T a = 0;
          for (int64_t j = 0; j < n; ++j) {
            Lo[i * n + j] += Mdot_v_bar[i] * LdotT_v[j] + vb[i] * LT_v_bar[j];
            L_dot_bar[i * n + j] = Mdot_v_bar[i] * LT_v[j] + vb[i] * LdotT_v_bar[j];
            a += Lb[i * n + j] * LT_v_bar[j] + Ldm[i * n + j] * LdotT_v_bar[j];
          }
          vo[i] += a;
        }
        for (int64_t p = 0; p < NP; ++p) {
          const int64_t i = b * NP + p;
          const T l_vec_bar = Lo[c_.tril_flat[p]], l_vec_dot_bar = L_dot_bar[c_.tril_flat[p]];
          const T dlvec_dout_bar = cbp[i] * s.dkin_dlvec[i] + l_vec_dot_bar * s.l_out_dot[i];
          const T so = s.sigmoid_out[i];
          dob[i] = l_vec_dot_bar * s.dlvec_dout[i];
          ob[i] = p < n ? (l_vec_bar + dlvec_dout_bar * (T(1) - so)) * so : l_vec_bar;
        }
      }
    }
    // output layer and hidden layers of the L-net, on stacked [z_bar; z_dot_bar]
    if (grads) {
      mm_tn<T>(NP, l_[K].in, 2 * B, w.l_out_both_bar, l_h_both(s, B, K), 1, lWg(K));
      sum_rows(B, NP, w.l_out_both_bar, lbg(K), accumulate);
    }
    T* hb = w.hb0;  // [h_bar; h_dot_bar]
    mm_nn<T>(2 * B, l_[K].in, NP, w.l_out_both_bar, l_[K].W, 0, hb);
    for (int64_t l = K - 1; l >= 0; --l) {
      const Dense<T>& d = l_[l];
      const int64_t H = d.out;
      const T *sg = l_sigmoid(s, B, l), *e = l_z_dot(s, B, l), *sb = l_sigmoid_bar(w, B, l), *db = hb + B * H;
      T *zb = w.z_both_bar, *eb = zb + B * H;
      for (int64_t i = 0; i < B * H; ++i) {
        const T sgv = sg[i];
        const T sbv = sb[i] + db[i] * e[i];
        eb[i] = db[i] * sgv;
        zb[i] = hb[i] * sgv + sbv * sgv * (T(1) - sgv);
      }
      if (grads) {
        mm_tn<T>(H, d.in, 2 * B, zb, l_h_both(s, B, l), 1, lWg(l));
        sum_rows(B, H, zb, lbg(l), accumulate);
      }
      T* nxt = hb == w.hb0 ? w.hb1 : w.hb0;
      mm_nn<T>(2 * B, d.in, H, zb, d.W, 0, nxt);
      hb = nxt;
    }
    // back through x(q), x_dot(q, v)
    const T *xb = w.x_bar, *db = hb + B * nin;
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t i = 0; i < np_; ++i) {
        const int64_t j = c_.prismatic[i], k = b * nin + i;
        q_bar[b * n + j] = xb[k] + hb[k];
        v_bar[b * n + j] += db[k];
      }
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r], k = b * nr + r, ic = b * nin + np_ + r, is = ic + nr;
        const T vr = s.v[b * n + j], co = s.cos_q[k], si = s.sin_q[k];
        const T xc = xb[ic] + hb[ic], xs = xb[is] + hb[is], dc = db[ic], ds = db[is];
        const T cbar = w.cos_q_bar[k] + xc + ds * vr, sbar = w.sin_q_bar[k] + xs - dc * vr;
        q_bar[b * n + j] = co * sbar - si * cbar;
        v_bar[b * n + j] += co * ds - si * dc;
      }
    }
  }

 private:
  // layer l's array in a per-layer block
  T* l_h_both(const Saved& s, int64_t B, int64_t l) const { return s.l_h_both + 2 * B * l_in_off_[l]; }
  T* l_sigmoid(const Saved& s, int64_t B, int64_t l) const { return s.l_sigmoid + B * l_hid_off_[l]; }
  T* l_z_dot(const Saved& s, int64_t B, int64_t l) const { return s.l_z_dot + B * l_hid_off_[l]; }
  T* l_grad_h(const Saved& s, int64_t B, int64_t l) const { return s.l_grad_h + B * l_hid_off_[l]; }
  T* v_h(const Saved& s, int64_t B, int64_t l) const { return l == 0 ? s.l_h_both : s.v_h + B * v_in_off_[l]; }
  T* v_sigmoid(const Saved& s, int64_t B, int64_t l) const { return s.v_sigmoid + B * v_hid_off_[l]; }
  T* v_grad_h(const Saved& s, int64_t B, int64_t l) const { return s.v_grad_h + B * v_hid_off_[l]; }
  T* v_sigmoid_bar(const Scratch& w, int64_t B, int64_t l) const { return w.v_sigmoid_bar + B * v_hid_off_[l]; }
  T* l_sigmoid_bar(const Scratch& w, int64_t B, int64_t l) const { return w.l_sigmoid_bar + B * l_hid_off_[l]; }

  const Config& c_;
  const int64_t n, np_, nr, K, NP, nin;
  std::vector<Dense<T>> l_, v_;  // L-net, V-net: K hidden layers and the output layer each
  std::vector<int64_t> l_in_off_, l_hid_off_, v_in_off_, v_hid_off_;  // offsets of a layer's array in its block
  int64_t l_in_total_ = 0, l_hid_total_ = 0, v_in_total_ = 0, v_hid_total_ = 0, wmax_;
};

// ---------------------------------------------------------------------------------------
// The DLNN's dissipation torque tau_D(q, v) = -D(q) v - f tanh(v / eps) and its adjoint, on B
// samples (DLNN.dissipation_torque, the same expressions):
//  - "full": D = L_D L_D^T; the D-net (softplus MLP on x(q), the L-net's input and output
//    layout, diagonal first) gives z; diag(L_D) = sqrt(softplus(z_p + shift)), below it z raw;
//  - "joint": D = diag(d), d = softplus(d_raw) (one parameter vector);
//  - Coulomb (optional): f = softplus(c_raw), one parameter vector after D's.
// It enters the step as a torque (tau + tau_D at each RK2 stage): the acceleration is the LNN's,
// unchanged, and the torque's adjoint from it carries the gradient to q, v and D's parameters.
// Parameters: those of Config-layout prm after the L-net's and V-net's 4 (K + 1).
// ---------------------------------------------------------------------------------------
template <typename T>
class Dissipation {
 public:
  struct Saved {
    T *x, *h, *sg, *out, *L, *u, *th, *v;  // x(q); hidden outputs, sigmoids per layer; z; L_D; L_D^T v; tanh(v/eps); v
  };
  struct Scratch {
    T *Z, *g0, *g1, *out_bar, *x_bar;
  };

  Dissipation(const Config& c, const std::vector<Tensor>& prm, size_t first, at::ScalarType st)
      : c_(c), kind_(c.dissipation), n(c.n), np_(c.n_p), nr(c.n_r), K(c.n_hidden), NP(c.n_tril),
        nin(c.n_p + 2 * c.n_r) {
    TORCH_CHECK(kind_ >= 0 && kind_ <= 2, "dissipation must be 0 (none), 1 (full) or 2 (joint)");
    TORCH_CHECK(kind_ != 0 || !c.coulomb, "Coulomb terms need a dissipation kind");
    if (kind_ == 0) {
      TORCH_CHECK(prm.size() == first, "expected the L-net and V-net parameters only");
      return;
    }
    TORCH_CHECK(c.coulomb_eps > 0, "the Coulomb smoothing must be positive");
    size_t next = first;
    if (kind_ == 1) {
      d_ = dense_layers<T>(prm, first, K + 1, nin, NP, st, "D-net");
      next += 2 * (K + 1);
      wmax_ = std::max(nin, NP);
      for (int64_t l = 0; l <= K; ++l) {
        wmax_ = std::max({wmax_, d_[l].in, d_[l].out});
        if (l < K) {
          hid_off_.push_back(hid_total_);
          hid_total_ += d_[l].out;
        }
      }
    } else {
      d_raw_ = vector_param(prm, next++, st, "d_raw", n);
    }
    if (c.coulomb) c_raw_ = vector_param(prm, next++, st, "coulomb_raw", n);
    TORCH_CHECK(prm.size() == next, "expected ", next, " LNN and dissipation parameters, got ", prm.size());
    n_params_ = next - first;
  }

  bool active() const { return kind_ != 0; }
  size_t n_params() const { return n_params_; }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    if (!active()) return;
    s.v = cv.take(B * n);
    s.th = c_.coulomb ? cv.take(B * n) : nullptr;
    if (kind_ != 1) return;
    s.x = cv.take(B * nin);
    s.h = cv.take(B * hid_total_);
    s.sg = cv.take(B * hid_total_);
    s.out = cv.take(B * NP);
    s.L = cv.take(B * n * n);
    s.u = cv.take(B * n);
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    if (kind_ != 1) return;
    w.Z = cv.take(B * wmax_);
    w.g0 = cv.take(B * wmax_);
    w.g1 = cv.take(B * wmax_);
    w.out_bar = cv.take(B * NP);
    w.x_bar = cv.take(B * nin);
  }

  // tau_out (B, n) = tau + tau_D(q, v); q, tau (B, n), v (B, n) with row stride ldv
  void forward(int64_t B, const T* q, const T* v, int64_t ldv, const T* tau, const Saved& s, const Scratch& w,
               T* tau_out) const {
    for (int64_t b = 0; b < B; ++b)
      for (int64_t i = 0; i < n; ++i) s.v[b * n + i] = v[b * ldv + i];
    if (kind_ == 1) {
      for (int64_t b = 0; b < B; ++b) {  // x = [q_p, cos q_r, sin q_r]
        T* x = s.x + b * nin;
        for (int64_t i = 0; i < np_; ++i) x[i] = q[b * n + c_.prismatic[i]];
        for (int64_t r = 0; r < nr; ++r) {
          const T a = q[b * n + c_.revolute[r]];
          x[np_ + r] = std::cos(a);
          x[np_ + nr + r] = std::sin(a);
        }
      }
      const T* h = s.x;
      for (int64_t l = 0; l < K; ++l) {  // h' = softplus(h W^T + b), sg = sigmoid(.)
        const Dense<T>& d = d_[l];
        mm_nt<T>(B, d.out, d.in, h, d.W, 0, w.Z);
        T* nxt = s.h + B * hid_off_[l];
        sigmoid_softplus(B, d.out, w.Z, d.b, s.sg + B * hid_off_[l], nxt);
        h = nxt;
      }
      const Dense<T>& o = d_[K];
      fill_rows(B, NP, o.b, s.out);
      mm_nt<T>(B, NP, o.in, h, o.W, 1, s.out);
      const T shift = T(c_.diagonal_shift);
      for (int64_t b = 0; b < B; ++b) {
        const T *z = s.out + b * NP, *vb = s.v + b * n;
        T *L = s.L + b * n * n, *u = s.u + b * n, *to = tau_out + b * n;
        std::fill(L, L + n * n, T(0));
        for (int64_t p = 0; p < NP; ++p)
          L[c_.tril_flat[p]] = p < n ? std::sqrt(softplus(z[p] + shift)) : z[p];
        for (int64_t j = 0; j < n; ++j) {  // u = L^T v
          T acc = 0;
          for (int64_t i = j; i < n; ++i) acc += L[i * n + j] * vb[i];
          u[j] = acc;
        }
        for (int64_t i = 0; i < n; ++i) {  // tau - L u
          T acc = 0;
          for (int64_t j = 0; j <= i; ++j) acc += L[i * n + j] * u[j];
          to[i] = tau[b * n + i] - acc;
        }
      }
    } else {
      for (int64_t b = 0; b < B; ++b)
        for (int64_t i = 0; i < n; ++i) tau_out[b * n + i] = tau[b * n + i] - softplus(d_raw_[i]) * s.v[b * n + i];
    }
    if (c_.coulomb) {
      const T inv_eps = T(1) / T(c_.coulomb_eps);
      for (int64_t b = 0; b < B; ++b)
        for (int64_t i = 0; i < n; ++i) {
          const T th = std::tanh(s.v[b * n + i] * inv_eps);
          s.th[b * n + i] = th;
          tau_out[b * n + i] -= softplus(c_raw_[i]) * th;
        }
    }
  }

  // From the torque's adjoint tau_bar (B, n): q_bar, v_bar (B, n) += the dissipation's share;
  // grads (null: none): D's parameters' gradients, then Coulomb's, written or added (accumulate)
  void backward(int64_t B, const T* tau_bar, const Saved& s, const Scratch& w, T* q_bar, T* v_bar,
                T* const* grads, bool accumulate) const {
    if (kind_ == 1) {
      const T shift = T(c_.diagonal_shift);
      for (int64_t b = 0; b < B; ++b) {
        const T *L = s.L + b * n * n, *u = s.u + b * n, *vb = s.v + b * n, *tb = tau_bar + b * n,
                *z = s.out + b * NP;
        T wv[16], Lb[16 * 16];
        for (int64_t j = 0; j < n; ++j) {  // wv = L^T tau_bar; tau_D = -L L^T v: v_bar -= L wv
          T acc = 0;
          for (int64_t i = j; i < n; ++i) acc += L[i * n + j] * tb[i];
          wv[j] = acc;
        }
        for (int64_t i = 0; i < n; ++i) {
          T acc = 0;
          for (int64_t j = 0; j <= i; ++j) acc += L[i * n + j] * wv[j];
          v_bar[b * n + i] -= acc;
        }
        for (int64_t i = 0; i < n; ++i)  // L_bar = -(tau_bar u^T + v wv^T), lower triangle
          for (int64_t j = 0; j <= i; ++j) Lb[i * n + j] = -(tb[i] * u[j] + vb[i] * wv[j]);
        T* ob = w.out_bar + b * NP;
        for (int64_t p = 0; p < NP; ++p) {
          const T lb = Lb[c_.tril_flat[p]];
          ob[p] = p < n ? lb * sigm(z[p] + shift) / (T(2) * L[c_.tril_flat[p]]) : lb;
        }
      }
      // back through the D-net: its parameters' gradients, the input's x_bar
      const T* go = w.out_bar;
      for (int64_t l = K; l >= 0; --l) {
        const Dense<T>& d = d_[l];
        const T* inp = l > 0 ? s.h + B * hid_off_[l - 1] : s.x;
        if (grads) {
          mm_tn<T>(d.out, d.in, B, go, inp, accumulate ? T(1) : T(0), grads[2 * l]);
          sum_rows(B, d.out, go, grads[2 * l + 1], accumulate);
        }
        T* nxt = l > 0 ? (go == w.g0 ? w.g1 : w.g0) : w.x_bar;
        mm_nn<T>(B, d.in, d.out, go, d.W, 0, nxt);
        if (l > 0) {  // through softplus: its derivative sigmoid
          const T* sg = s.sg + B * hid_off_[l - 1];
          for (int64_t i = 0; i < B * d.in; ++i) nxt[i] *= sg[i];
        }
        go = nxt;
      }
      for (int64_t b = 0; b < B; ++b) {  // x(q): q_bar
        const T *xb = w.x_bar + b * nin, *x = s.x + b * nin;
        for (int64_t i = 0; i < np_; ++i) q_bar[b * n + c_.prismatic[i]] += xb[i];
        for (int64_t r = 0; r < nr; ++r)
          q_bar[b * n + c_.revolute[r]] += -x[np_ + nr + r] * xb[np_ + r] + x[np_ + r] * xb[np_ + nr + r];
      }
    } else {
      T* g = grads ? grads[0] : nullptr;
      if (g && !accumulate) std::fill(g, g + n, T(0));
      for (int64_t i = 0; i < n; ++i) {
        const T d = softplus(d_raw_[i]), ds = sigm(d_raw_[i]);
        T acc = 0;
        for (int64_t b = 0; b < B; ++b) {
          v_bar[b * n + i] -= d * tau_bar[b * n + i];
          acc -= tau_bar[b * n + i] * s.v[b * n + i];
        }
        if (g) g[i] += acc * ds;
      }
    }
    if (c_.coulomb) {
      const T inv_eps = T(1) / T(c_.coulomb_eps);
      T* g = grads ? grads[n_params_ - 1] : nullptr;
      if (g && !accumulate) std::fill(g, g + n, T(0));
      for (int64_t i = 0; i < n; ++i) {
        const T f = softplus(c_raw_[i]), fs = sigm(c_raw_[i]);
        T acc = 0;
        for (int64_t b = 0; b < B; ++b) {
          const T th = s.th[b * n + i], tb = tau_bar[b * n + i];
          v_bar[b * n + i] -= f * (T(1) - th * th) * inv_eps * tb;
          acc -= tb * th;
        }
        if (g) g[i] += acc * fs;
      }
    }
  }

 private:
  static const T* vector_param(const std::vector<Tensor>& prm, size_t i, at::ScalarType st, const char* what,
                               int64_t n) {
    TORCH_CHECK(prm.size() > i, "missing the dissipation parameter ", what);
    const Tensor& p = prm[i];
    TORCH_CHECK(p.device().is_cpu() && p.is_contiguous() && p.scalar_type() == st && p.dim() == 1 &&
                    p.numel() == n,
                what, ": must be a contiguous 1-d CPU tensor of ", n, " elements and of the inputs' dtype");
    return p.data_ptr<T>();
  }

  const Config& c_;
  const int64_t kind_, n, np_, nr, K, NP, nin;
  std::vector<Dense<T>> d_;
  std::vector<int64_t> hid_off_;
  int64_t hid_total_ = 0, wmax_ = 0;
  const T* d_raw_ = nullptr;
  const T* c_raw_ = nullptr;
  size_t n_params_ = 0;
};

// ---------------------------------------------------------------------------------------
// One Ralston RK2 step in observation space (LNN.forward): obs, action -> next obs.
// obs = [q_prismatic, (cos q_r, sin q_r) interleaved, v]; tau = clip(a, -1, 1) @ action_to_torque (m, n).
// ---------------------------------------------------------------------------------------
constexpr double RALSTON_ALPHA = 2.0 / 3.0;

template <typename T>
class LnnStep {
 public:
  struct Saved {
    const T* obs;     // the step's inputs (set by the caller)
    const T* action;
    T* qn;            // q of the next observation
    typename Acceleration<T>::Saved a1, a2;
    typename Dissipation<T>::Saved d1, d2;  // the DLNN's (nothing for the LNN)
  };
  struct Scratch {
    typename Acceleration<T>::Scratch acc;
    typename Dissipation<T>::Scratch dis;
    T *q, *tau, *q2, *v2, *vn, *tau1, *tau2;  // forward (tau1, tau2: each stage's tau + tau_D, the DLNN's)
    T *qn_bar, *vn_bar, *a2_bar, *q2_bar, *v2_acc_bar, *tau2_bar, *v2_bar, *q_bar, *v_bar, *a1_bar, *q1_bar,
        *v1_bar, *tau1_bar;                                                       // backward
  };

  LnnStep(const Config& c, const Tensor& action_to_torque, double dt, const std::vector<Tensor>& prm,
          at::ScalarType st)
      : c_(c), acc_(c, lagrangian(c, prm), st), dis_(c, prm, 4 * (c.n_hidden + 1), st), n(c.n), np_(c.n_p),
        nr(c.n_r), nin(c.n_p + 2 * c.n_r), od(c.n_p + 2 * c.n_r + c.n), dt_(dt) {
    TORCH_CHECK(action_to_torque.dim() == 2 && action_to_torque.size(1) == n, "action_to_torque must be (m, ", n,
                ")");
    m = action_to_torque.size(0);
    a2t_tensor_ = checked(action_to_torque, {m, n}, st, "action_to_torque");
    a2t_ = a2t_tensor_.data_ptr<T>();
  }

  int64_t obs_dim() const { return od; }
  int64_t action_dim() const { return m; }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.qn = cv.take(B * n);
    acc_.carve(cv, B, s.a1);
    acc_.carve(cv, B, s.a2);
    dis_.carve(cv, B, s.d1);
    dis_.carve(cv, B, s.d2);
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    acc_.carve(cv, B, w.acc);
    dis_.carve(cv, B, w.dis);
    for (T** p : {&w.q, &w.tau, &w.q2, &w.v2, &w.vn, &w.qn_bar, &w.vn_bar, &w.a2_bar, &w.q2_bar, &w.v2_acc_bar,
                  &w.tau2_bar, &w.v2_bar, &w.q_bar, &w.v_bar, &w.a1_bar, &w.q1_bar, &w.v1_bar, &w.tau1_bar})
      *p = cv.take(B * n);
    w.tau1 = w.tau2 = w.tau;  // the LNN: both stages at tau
    if (dis_.active()) {
      w.tau1 = cv.take(B * n);
      w.tau2 = cv.take(B * n);
    }
  }

  // out (B, od): the next observation of s.obs, s.action
  void forward(int64_t B, const Saved& s, const Scratch& w, T* out) const {
    const T al = T(RALSTON_ALPHA * dt_), h = T(dt_), w2 = T(1.0 / (2.0 * RALSTON_ALPHA)),
            w1 = T(1.0 - 1.0 / (2.0 * RALSTON_ALPHA));
    // q from the observation (atan2), v its velocities, tau = clip(a) @ action_to_torque
    for (int64_t b = 0; b < B; ++b) {
      const T* o = s.obs + b * od;
      T* qb = w.q + b * n;
      for (int64_t i = 0; i < np_; ++i) qb[c_.prismatic[i]] = o[i];
      for (int64_t r = 0; r < nr; ++r) qb[c_.revolute[r]] = std::atan2(o[np_ + 2 * r + 1], o[np_ + 2 * r]);
      for (int64_t j = 0; j < n; ++j) {
        T acc = 0;
        for (int64_t i = 0; i < m; ++i) acc += clamp(s.action[b * m + i], T(-1), T(1)) * a2t_[i * n + j];
        w.tau[b * n + j] = acc;
      }
    }
    // a1 = q''(q, v); q2 = q + al h v, v2 = v + al h a1; a2 = q''(q2, v2)
    if (dis_.active()) dis_.forward(B, w.q, s.obs + nin, od, w.tau, s.d1, w.dis, w.tau1);
    acc_.forward(B, w.q, s.obs + nin, od, w.tau1, s.a1, w.acc);
    const T *v = s.a1.v, *a1 = s.a1.qdd;
    for (int64_t i = 0; i < B * n; ++i) {
      w.q2[i] = w.q[i] + al * v[i];
      w.v2[i] = v[i] + al * a1[i];
    }
    if (dis_.active()) dis_.forward(B, w.q2, w.v2, n, w.tau, s.d2, w.dis, w.tau2);
    acc_.forward(B, w.q2, w.v2, n, w.tau2, s.a2, w.acc);
    // q' = q + h (w1 v + w2 v2), v' = v + h (w1 a1 + w2 a2), as an observation
    const T* a2 = s.a2.qdd;
    for (int64_t i = 0; i < B * n; ++i) {
      s.qn[i] = w.q[i] + h * (w1 * v[i] + w2 * w.v2[i]);
      w.vn[i] = v[i] + h * (w1 * a1[i] + w2 * a2[i]);
    }
    for (int64_t b = 0; b < B; ++b) {
      T* o = out + b * od;
      const T* qb = s.qn + b * n;
      for (int64_t i = 0; i < np_; ++i) o[i] = qb[c_.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const T a = qb[c_.revolute[r]];
        o[np_ + 2 * r] = std::cos(a);
        o[np_ + 2 * r + 1] = std::sin(a);
      }
      for (int64_t i = 0; i < n; ++i) o[nin + i] = w.vn[b * n + i];
    }
  }

  // obs_bar (B, od) and action_bar (B, m) from the next observation's gradient gout (B, od);
  // grads: null, or the parameters' gradients (written), as Acceleration::backward
  void backward(int64_t B, const T* gout, const Saved& s, const Scratch& w, T* obs_bar, T* action_bar,
                T* const* grads = nullptr) const {
    const T al = T(RALSTON_ALPHA * dt_), hw2 = T(dt_ * (1.0 / (2.0 * RALSTON_ALPHA))),
            hw1 = T(dt_ * (1.0 - 1.0 / (2.0 * RALSTON_ALPHA)));
    // qn_bar through (cos, sin) of qn; vn_bar
    for (int64_t b = 0; b < B; ++b) {
      const T* g = gout + b * od;
      T* qb = w.qn_bar + b * n;
      for (int64_t i = 0; i < np_; ++i) qb[c_.prismatic[i]] = g[i];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r];
        const T a = s.qn[b * n + j];
        qb[j] = -std::sin(a) * g[np_ + 2 * r] + std::cos(a) * g[np_ + 2 * r + 1];
      }
      for (int64_t i = 0; i < n; ++i) w.vn_bar[b * n + i] = g[nin + i];
    }
    // q' = q + h (w1 v + w2 v2), v' = v + h (w1 a1 + w2 a2); q2 = q + al h v, v2 = v + al h a1
    for (int64_t i = 0; i < B * n; ++i) w.a2_bar[i] = hw2 * w.vn_bar[i];
    acc_.backward(B, w.a2_bar, s.a2, w.acc, w.q2_bar, w.v2_acc_bar, w.tau2_bar, grads, false);
    T* const* dgrads = grads ? grads + 4 * (c_.n_hidden + 1) : nullptr;  // the dissipation's parameters
    if (dis_.active()) dis_.backward(B, w.tau2_bar, s.d2, w.dis, w.q2_bar, w.v2_acc_bar, dgrads, false);
    for (int64_t i = 0; i < B * n; ++i) {
      w.q_bar[i] = w.qn_bar[i] + w.q2_bar[i];
      w.v2_bar[i] = hw2 * w.qn_bar[i] + w.v2_acc_bar[i];
      w.v_bar[i] = w.vn_bar[i] + hw1 * w.qn_bar[i] + al * w.q2_bar[i] + w.v2_bar[i];
      w.a1_bar[i] = hw1 * w.vn_bar[i] + al * w.v2_bar[i];
    }
    acc_.backward(B, w.a1_bar, s.a1, w.acc, w.q1_bar, w.v1_bar, w.tau1_bar, grads, true);
    if (dis_.active()) dis_.backward(B, w.tau1_bar, s.d1, w.dis, w.q1_bar, w.v1_bar, dgrads, true);
    // tau = clip(a) @ action_to_torque: action_bar = (tau_bar action_to_torque^T) * [-1 <= a <= 1]
    for (int64_t b = 0; b < B; ++b)
      for (int64_t i = 0; i < m; ++i) {
        T acc = 0;
        for (int64_t j = 0; j < n; ++j) acc += (w.tau1_bar[b * n + j] + w.tau2_bar[b * n + j]) * a2t_[i * n + j];
        action_bar[b * m + i] = acc * inside(s.action[b * m + i], T(-1), T(1));
      }
    // obs_bar: q_r = atan2(s, c), v
    for (int64_t b = 0; b < B; ++b) {
      const T* o = s.obs + b * od;
      T* ob = obs_bar + b * od;
      const T *qb = w.q_bar + b * n, *q1 = w.q1_bar + b * n;
      for (int64_t i = 0; i < np_; ++i) ob[i] = qb[c_.prismatic[i]] + q1[c_.prismatic[i]];
      for (int64_t r = 0; r < nr; ++r) {
        const int64_t j = c_.revolute[r];
        const T co = o[np_ + 2 * r], si = o[np_ + 2 * r + 1];
        const T rr = co * co + si * si, g = qb[j] + q1[j];
        ob[np_ + 2 * r] = -si / rr * g;
        ob[np_ + 2 * r + 1] = co / rr * g;
      }
      for (int64_t i = 0; i < n; ++i) ob[nin + i] = w.v_bar[b * n + i] + w.v1_bar[b * n + i];
    }
  }

 private:
  // The L-net's and V-net's parameters, the acceleration's (the DLNN's dissipation parameters follow)
  static std::vector<Tensor> lagrangian(const Config& c, const std::vector<Tensor>& prm) {
    const size_t k = 4 * (c.n_hidden + 1);
    TORCH_CHECK(prm.size() >= k, "expected the L-net and V-net parameters");
    return std::vector<Tensor>(prm.begin(), prm.begin() + k);
  }

  const Config& c_;
  Acceleration<T> acc_;
  Dissipation<T> dis_;
  const int64_t n, np_, nr, nin, od;
  int64_t m;
  double dt_;
  Tensor a2t_tensor_;  // keeps a2t_ alive if action_to_torque had to be made contiguous
  const T* a2t_;
};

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

// ---------------------------------------------------------------------------------------
// The agent's tanh-Gaussian actor (Actor.sample in physmbrl.agents.mbrl.networks):
// (mu, raw) = net(s), log_std = clamp(raw), a = tanh(mu + exp(log_std) eps),
// log pi = sum(-eps^2/2 - log_std - log sqrt(2 pi)) - sum(log(clamp(1 - a^2, 1e-6)))
// ---------------------------------------------------------------------------------------
constexpr double LOG_SQRT_2PI = 0.91893853320467274178;  // 0.5 * log(2 pi)
constexpr double TANH_CLAMP = 1e-6;

template <typename T>
class TanhGaussianActor {
 public:
  struct Saved {
    T *hidden, *raw, *std, *a, *one_minus_a2, *one_minus_a2_clamped;
  };
  struct Scratch {
    T *out, *g0, *g1;
  };

  TanhGaussianActor(const std::vector<Tensor>& prm, int64_t obs_dim, int64_t action_dim, double log_std_min,
                    double log_std_max, at::ScalarType st)
      : net_(prm, obs_dim, 2 * action_dim, st, "actor"), od(obs_dim), m(action_dim), lo_(T(log_std_min)),
        hi_(T(log_std_max)) {}

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.hidden = cv.take(B * net_.hidden_total());
    for (T** p : {&s.raw, &s.std, &s.a, &s.one_minus_a2, &s.one_minus_a2_clamped}) *p = cv.take(B * m);
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    w.out = cv.take(B * 2 * m);
    w.g0 = cv.take(B * std::max(net_.widest(), 2 * m));
    w.g1 = cv.take(B * std::max(net_.widest(), 2 * m));
  }

  // s.a and logp (B) from the state x (B, od) and the noise e (B, m)
  void forward(int64_t B, const T* x, const T* e, const Saved& s, const Scratch& w, T* logp) const {
    net_.forward(B, x, s.hidden, w.out);
    for (int64_t b = 0; b < B; ++b) {
      T gauss = 0, squash = 0;
      for (int64_t i = 0; i < m; ++i) {
        const int64_t k = b * m + i;
        const T mu = w.out[b * 2 * m + i], raw = w.out[b * 2 * m + m + i], ek = e[k];
        const T log_std = clamp(raw, lo_, hi_);
        const T sd = std::exp(log_std);
        const T a = std::tanh(mu + sd * ek);
        const T one_minus_a2 = T(1) - a * a;
        const T clamped = one_minus_a2 < T(TANH_CLAMP) ? T(TANH_CLAMP) : one_minus_a2;  // NaN stays NaN
        s.raw[k] = raw;
        s.std[k] = sd;
        s.a[k] = a;
        s.one_minus_a2[k] = one_minus_a2;
        s.one_minus_a2_clamped[k] = clamped;
        gauss += T(-0.5) * (ek * ek) - log_std - T(LOG_SQRT_2PI);
        squash += std::log(clamped);
      }
      logp[b] = gauss - squash;
    }
  }

  // From a_bar (B, m) and logp_bar (B; null for none): grads += the parameters' gradients, x_bar
  // (B, od; null for none) = the state's
  void backward(int64_t B, const T* x, const T* e, const T* a_bar, const T* logp_bar, const Saved& s,
                const Scratch& w, T* const* grads, T* x_bar) const {
    for (int64_t b = 0; b < B; ++b) {
      const T gl = logp_bar ? logp_bar[b] : T(0);
      for (int64_t i = 0; i < m; ++i) {
        const int64_t k = b * m + i;
        const T a = s.a[k], oma2 = s.one_minus_a2[k];
        const T ga = a_bar[k] + gl * (T(2) * a / s.one_minus_a2_clamped[k]) * T(oma2 >= T(TANH_CLAMP));
        const T gx = ga * oma2;
        w.out[b * 2 * m + i] = gx;
        w.out[b * 2 * m + m + i] = (gx * e[k] * s.std[k] - gl) * inside(s.raw[k], lo_, hi_);
      }
    }
    net_.backward(B, x, s.hidden, w.out, w.g0, w.g1, grads, true, x_bar);
  }

 private:
  ReluMlp<T> net_;
  const int64_t od, m;
  const T lo_, hi_;
};

// ---------------------------------------------------------------------------------------
// A ReLU-MLP dynamics model's step (the DNN: physmbrl.models.dnn):
// next obs = net([obs, clip(a, -1, 1) * action_scale])
// ---------------------------------------------------------------------------------------
template <typename T>
class ReluMlpStep {
 public:
  struct Saved {
    const T* obs;  // the step's inputs (set by the caller)
    const T* action;
    T *x, *hidden;  // the net's input and hidden outputs
  };
  struct Scratch {
    T *g0, *g1, *gx;
  };

  ReluMlpStep(const std::vector<Tensor>& prm, const Tensor& action_scale, int64_t obs_dim, at::ScalarType st)
      : od(obs_dim), m(action_scale.numel()),
        net_(prm, obs_dim + action_scale.numel(), obs_dim, st, "dynamics model") {
    scale_tensor_ = checked(action_scale, {m}, st, "action_scale");
    scale_ = scale_tensor_.data_ptr<T>();
  }

  int64_t obs_dim() const { return od; }
  int64_t action_dim() const { return m; }

  void carve(Carver<T>& cv, int64_t B, Saved& s) const {
    s.x = cv.take(B * (od + m));
    s.hidden = cv.take(B * net_.hidden_total());
  }
  void carve(Carver<T>& cv, int64_t B, Scratch& w) const {
    w.g0 = cv.take(B * net_.widest());
    w.g1 = cv.take(B * net_.widest());
    w.gx = cv.take(B * (od + m));
  }

  void forward(int64_t B, const Saved& s, const Scratch&, T* out) const {
    for (int64_t b = 0; b < B; ++b) {
      T* xb = s.x + b * (od + m);
      std::memcpy(xb, s.obs + b * od, od * sizeof(T));
      for (int64_t i = 0; i < m; ++i) xb[od + i] = clamp(s.action[b * m + i], T(-1), T(1)) * scale_[i];
    }
    net_.forward(B, s.x, s.hidden, out);
  }

  // obs_bar (B, od), action_bar (B, m) from gout (B, od); grads (the net's, 2 per layer, written):
  // the parameters' gradients, or null for none (behaviour learning: the model is frozen)
  void backward(int64_t B, const T* gout, const Saved& s, const Scratch& w, T* obs_bar, T* action_bar,
                T* const* grads = nullptr) const {
    net_.backward(B, s.x, s.hidden, gout, w.g0, w.g1, grads, false, w.gx);
    for (int64_t b = 0; b < B; ++b) {
      const T* g = w.gx + b * (od + m);
      std::memcpy(obs_bar + b * od, g, od * sizeof(T));
      for (int64_t i = 0; i < m; ++i)
        action_bar[b * m + i] = g[od + i] * scale_[i] * inside(s.action[b * m + i], T(-1), T(1));
    }
  }

 private:
  const int64_t od, m;
  ReluMlp<T> net_;
  Tensor scale_tensor_;
  const T* scale_;
};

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

// The rollout's forward on carved buffers (sv.states' first B rows hold s_0): the states, and log pi
// (T, B) into logp; e the noise (T, B, m)
template <typename T, typename Step>
void run_rollout_forward(const Step& step, const TanhGaussianActor<T>& actor, const RolloutLayout<T, Step>& sv,
                         const std::vector<RolloutScratch<T, Step>>& w, const T* e, T* logp) {
  const int64_t od = sv.od, m = step.action_dim(), T_ = sv.T_, B = sv.B;
  for_each_chunk(sv.chunks.count(), [&](int64_t c) {  // the chunk's rows r0 .. r0 + Bc - 1 of every step
    const int64_t r0 = sv.chunks.first[c], Bc = sv.chunks.rows[c];
    for (int64_t t = 0; t < T_; ++t) {
      actor.forward(Bc, sv.states + (t * B + r0) * od, e + (t * B + r0) * m, sv.act[c][t], w[c].act,
                    logp + t * B + r0);
      step.forward(Bc, sv.dyn[c][t], w[c].dyn, sv.states + ((t + 1) * B + r0) * od);
    }
  });
}

// Its adjoint from the gradients of the states gSp (T+1, B, od; row block 0 unread) and of log pi glp
// (T, B), either null for none: cgp[c] the actor's gradients of chunk c (written), summed into chunk 0's
template <typename T, typename Step>
void run_rollout_backward(const Step& step, const TanhGaussianActor<T>& actor, const RolloutLayout<T, Step>& sv,
                          const std::vector<RolloutScratch<T, Step>>& w, const T* e, const T* gSp, const T* glp,
                          const std::vector<std::vector<T*>>& cgp, const std::vector<int64_t>& sizes) {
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

// ---------------------------------------------------------------------------------------
// Model learning end to end: k batches of MBRLAgent.model_step in one call.  Per batch: the
// dynamics model's mean L1 loss of the next observation and its gradient, the reward model's
// mean L1 loss and gradient, each network's gradient clipped to a norm of at most max_norm, the
// batch skipped (no update) if any norm or loss is not finite, else one AdamW step of both
// networks.  The same expressions as the Python path (the tests compare the two); at batch 64
// that path spends more time between its kernels than in them.
// ---------------------------------------------------------------------------------------
struct AdamWHyper {
  double lr, beta1, beta2, eps, weight_decay, max_norm;
};

AdamWHyper adamw_hyper(const std::vector<double>& v) {
  TORCH_CHECK(v.size() == 6, "expected [lr, beta1, beta2, eps, weight_decay, max_norm]");
  TORCH_CHECK(v[0] > 0 && v[1] >= 0 && v[1] < 1 && v[2] >= 0 && v[2] < 1 && v[3] >= 0 && v[5] > 0,
              "AdamW hyperparameters out of range: lr ", v[0], ", betas ", v[1], ", ", v[2], ", eps ", v[3],
              ", max_norm ", v[5]);
  return {v[0], v[1], v[2], v[3], v[4], v[5]};
}

// One network's flat parameter buffer and its gradient and AdamW moments (torch's fused AdamW state)
template <typename T>
struct FlatAdamW {
  T *param, *grad, *exp_avg, *exp_avg_sq;
  int64_t size;

  // torch.nn.utils.clip_grad_norm_ of the physmbrl optimiser (FlatParams.clip_grad_norm_):
  // g *= min(1, max_norm / (|g| + 1e-6)), written as torch evaluates it (max_norm * 1/(|g| + 1e-6))
  T clip(double max_norm) const {
    double ss = 0;
    for (int64_t i = 0; i < size; ++i) ss += double(grad[i]) * double(grad[i]);
    const T norm = T(std::sqrt(ss));
    T scale = (T(1) / (norm + T(1e-6))) * T(max_norm);
    scale = scale > T(1) ? T(1) : scale;  // NaN stays NaN, as at::clamp
    if (!(scale == T(1)))
      for (int64_t i = 0; i < size; ++i) grad[i] *= scale;
    return norm;
  }

  // One step of torch's fused AdamW (decoupled weight decay; no amsgrad, no maximize), step >= 1
  void step(double step, const AdamWHyper& h) const {
    const double bc1 = 1 - std::pow(h.beta1, step), bc2 = 1 - std::pow(h.beta2, step);
    const T step_size = T(h.lr / bc1), bc2_sqrt = T(std::sqrt(bc2)), decay = T(1 - h.lr * h.weight_decay),
            w1 = T(1 - h.beta1), b2 = T(h.beta2), w2 = T(1 - h.beta2), eps = T(h.eps);
    const bool small = std::abs(w1) < T(0.5);
    for (int64_t i = 0; i < size; ++i) {
      const T g = grad[i], p = param[i] * decay, m0 = exp_avg[i];
      const T m = small ? m0 + w1 * (g - m0) : g - (g - m0) * (T(1) - w1);  // exp_avg.lerp_(g, 1 - beta1)
      const T v = exp_avg_sq[i] * b2 + w2 * g * g;
      exp_avg[i] = m;
      exp_avg_sq[i] = v;
      param[i] = p - step_size * m / (std::sqrt(v) / bc2_sqrt + eps);
    }
  }
};

// The update of one batch for a pair of networks trained together (dynamics and reward model; actor and
// critic): clip each network's gradient, check that the norms and losses are finite (the agent's check,
// summed in its order: norm_a + norm_b + loss_a + loss_b), then advance both step counts and take both
// AdamW steps. A non-finite batch leaves parameters, moments and step counts as they were. -> applied?
template <typename T>
bool step_pair(const FlatAdamW<T>& a, const FlatAdamW<T>& b, double& step_a, double& step_b, T loss_a, T loss_b,
               const AdamWHyper& h) {
  const T na = a.clip(h.max_norm), nb = b.clip(h.max_norm);
  if (!std::isfinite(na + nb + loss_a + loss_b)) return false;
  step_a += 1;
  step_b += 1;
  a.step(float(step_a), h);  // torch keeps the step count in float32
  b.step(float(step_b), h);
  return true;
}

// [params, grads, exp_avgs, exp_avg_sqs] of one network -> FlatAdamW, checked
template <typename T>
FlatAdamW<T> flat_adamw(const std::vector<Tensor>& t, at::ScalarType st, const char* what) {
  TORCH_CHECK(t.size() == 4, what, ": expected [param, grad, exp_avg, exp_avg_sq]");
  const int64_t size = t[0].numel();
  for (const Tensor& x : t)
    TORCH_CHECK(x.dim() == 1 && x.numel() == size && x.is_contiguous() && x.scalar_type() == st &&
                    x.device().is_cpu(),
                what, ": the flat parameter, gradient and AdamW moments must be contiguous 1-d CPU tensors of ",
                size, " elements and of the inputs' dtype");
  return {t[0].data_ptr<T>(), t[1].data_ptr<T>(), t[2].data_ptr<T>(), t[3].data_ptr<T>(), size};
}

// Per-parameter gradient pointers, each checked to lie in the network's flat gradient buffer (the
// clipping and AdamW read the gradients there); parameter `none` (if any) has none (null)
template <typename T>
std::vector<T*> gradient_pointers(const std::vector<Tensor>& prm, const std::vector<Tensor>& grads,
                                  const FlatAdamW<T>& flat, at::ScalarType st, const char* what,
                                  int64_t none = -1) {
  check_gradients(prm, grads, st, what);
  std::vector<T*> gp;
  for (size_t i = 0; i < grads.size(); ++i) {
    if ((int64_t)i == none) {
      gp.push_back(nullptr);  // whatever was passed for it
      continue;
    }
    TORCH_CHECK(grads[i].numel() > 0, what, ": parameter ", i, " has no gradient tensor");
    T* g = grads[i].data_ptr<T>();
    TORCH_CHECK(g >= flat.grad && g + grads[i].numel() <= flat.grad + flat.size, what, ": gradient ", i,
                " is not a view of the network's flat gradient buffer");
    gp.push_back(g);
  }
  return gp;
}

struct ModelBatches {  // the k batches of one call: obs, action (k, B, .), reward (k, B), next obs
  Tensor obs, action, reward, next_obs;
  int64_t k, B, od, m;
};

ModelBatches model_batches(const Tensor& O, const Tensor& A, const Tensor& R, const Tensor& O1, int64_t od,
                           int64_t m, at::ScalarType st) {
  TORCH_CHECK(O.dim() == 3 && O.size(2) == od, "obs must be (k, B, ", od, ")");
  const int64_t k = O.size(0), B = O.size(1);
  TORCH_CHECK(B >= 1, "empty model batches");
  return {checked(O, {k, B, od}, st, "obs"), checked(A, {k, B, m}, st, "action"),
          checked(R, {k, B}, st, "reward"), checked(O1, {k, B, od}, st, "next_obs"), k, B, od, m};
}

// The loop; dyn(i, grads) -> the dynamics loss of batch i, its gradients written into grads
template <typename T, typename DynamicsL1>
std::tuple<Tensor, Tensor> model_learning_loop(const ModelBatches& mb, DynamicsL1& dyn,
                                               const std::vector<Tensor>& rprm, const std::vector<Tensor>& rgrads,
                                               const FlatAdamW<T>& fd, const std::vector<Tensor>& rew_opt,
                                               Tensor dyn_step, Tensor rew_step, const AdamWHyper& h,
                                               at::ScalarType st) {
  const FlatAdamW<T> fr = flat_adamw<T>(rew_opt, st, "reward optimiser");
  const ReluMlp<T> reward(rprm, mb.od, 1, st, "reward model");
  const std::vector<T*> rgp = gradient_pointers<T>(rprm, rgrads, fr, st, "reward model");
  for (const Tensor& s : {dyn_step, rew_step})
    TORCH_CHECK(s.numel() == 1 && s.device().is_cpu(), "the AdamW steps must be one-element CPU tensors");
  double sd = dyn_step.item<double>(), sr = rew_step.item<double>();
  ReluMlpL1<T> rew_l1(reward);
  Buffer scratch = carve_buffer<T>([&](Carver<T>& cv) { rew_l1.carve(cv, mb.B, 1); });
  Tensor losses = at::empty({mb.k, 2}, mb.obs.options());
  Tensor ok = at::empty({mb.k}, mb.obs.options().dtype(at::kBool));
  T* L = losses.data_ptr<T>();
  bool* okp = ok.data_ptr<bool>();
  const T* r = mb.reward.data_ptr<T>();
  const T* o1 = mb.next_obs.data_ptr<T>();
  for (int64_t i = 0; i < mb.k; ++i) {
    const T dl = dyn(i);
    T rl;
    {
      SequentialBlas sequential;  // products this small lose on more than one BLAS thread
      rl = rew_l1(mb.B, 1, o1 + i * mb.B * mb.od, r + i * mb.B, rgp.data());
    }
    const bool good = step_pair(fd, fr, sd, sr, dl, rl, h);
    L[2 * i] = dl;
    L[2 * i + 1] = rl;
    okp[i] = good;
  }
  dyn_step.fill_(sd);
  rew_step.fill_(sr);
  return {losses, ok};
}

// k LNN model batches: the dynamics loss is that of the Ralston RK2 step (step_forward / step_backward),
// its rows split into chunks on torch's threads as step_forward does
std::tuple<Tensor, Tensor> lnn_model_learning(const Config& c, const Tensor& action_to_torque, double dt,
                                              const std::vector<Tensor>& prm, const std::vector<Tensor>& grads,
                                              const std::vector<Tensor>& rprm, const std::vector<Tensor>& rgrads,
                                              const Tensor& O, const Tensor& A, const Tensor& R, const Tensor& O1,
                                              const std::vector<Tensor>& dyn_opt,
                                              const std::vector<Tensor>& rew_opt, Tensor dyn_step,
                                              Tensor rew_step, const std::vector<double>& hyper) {
  const AdamWHyper h = adamw_hyper(hyper);
  const at::ScalarType st = float_dtype(O, "obs");
  const int64_t od = c.n_p + 2 * c.n_r + c.n;
  const ModelBatches mb = model_batches(O, A, R, O1, od, action_to_torque.size(0), st);
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, prm, st);
    const FlatAdamW<T> fd = flat_adamw<T>(dyn_opt, st, "dynamics optimiser");
    // the V-net's output bias gets no gradient: dV/dq does not depend on it
    const std::vector<T*> gp = gradient_pointers<T>(prm, grads, fd, st, "LNN", (int64_t)v_bias_index(c));
    const int64_t B = mb.B, m = mb.m;
    const RowChunks ch = split_rows(B, chunk_count(B));
    const int64_t C = ch.count();
    std::vector<typename LnnStep<T>::Saved> s(C);
    std::vector<typename LnnStep<T>::Scratch> w(C);
    std::vector<int64_t> sizes;
    for (const Tensor& p : prm) sizes.push_back(p.numel());
    std::vector<std::vector<T*>> cgp;
    Buffer chunk_grads = chunk_gradients<T>(C, gp, sizes, cgp);
    T *y, *obs_bar, *action_bar;
    Buffer buf = carve_buffer<T>([&](Carver<T>& cv) {
      for (int64_t k = 0; k < C; ++k) {
        step.carve(cv, ch.rows[k], s[k]);
        step.carve(cv, ch.rows[k], w[k]);
      }
      y = cv.take(B * od);
      obs_bar = cv.take(B * od);
      action_bar = cv.take(B * m);
    });
    std::vector<long double> sums(C);
    const T *o = mb.obs.data_ptr<T>(), *a = mb.action.data_ptr<T>(), *o1 = mb.next_obs.data_ptr<T>();
    auto dyn = [&](int64_t i) -> T {
      const T *oi = o + i * B * od, *ai = a + i * B * m, *ti = o1 + i * B * od;
      for_each_chunk(C, [&](int64_t k) {
        const int64_t r0 = ch.first[k], Bc = ch.rows[k];
        s[k].obs = oi + r0 * od;
        s[k].action = ai + r0 * m;
        T* yk = y + r0 * od;
        step.forward(Bc, s[k], w[k], yk);
        // the chunk's share of the adjoint: sign(err) / (B od), as step_l1_loss_backward
        sums[k] = l1_adjoint(Bc * od, ti + r0 * od, yk, B * od);
        step.backward(Bc, yk, s[k], w[k], obs_bar + r0 * od, action_bar + r0 * m, cgp[k].data());
      });
      add_chunk_gradients(cgp, sizes);
      long double total = 0;
      for (int64_t k = 0; k < C; ++k) total += sums[k];
      return T(total / (B * od));
    };
    return model_learning_loop<T>(mb, dyn, rprm, rgrads, fd, rew_opt, dyn_step, rew_step, h, st);
  });
}

// k ReLU-MLP (DNN) model batches: next obs = net([obs, clip(a) * action_scale])
std::tuple<Tensor, Tensor> mlp_model_learning(const Tensor& action_scale, const std::vector<Tensor>& prm,
                                              const std::vector<Tensor>& grads, const std::vector<Tensor>& rprm,
                                              const std::vector<Tensor>& rgrads, const Tensor& O, const Tensor& A,
                                              const Tensor& R, const Tensor& O1,
                                              const std::vector<Tensor>& dyn_opt,
                                              const std::vector<Tensor>& rew_opt, Tensor dyn_step,
                                              Tensor rew_step, const std::vector<double>& hyper) {
  const AdamWHyper h = adamw_hyper(hyper);
  const at::ScalarType st = float_dtype(O, "obs");
  TORCH_CHECK(O.dim() == 3, "obs must be (k, B, obs)");
  const int64_t od = O.size(2);
  const ModelBatches mb = model_batches(O, A, R, O1, od, action_scale.numel(), st);
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    ReluMlpStep<T> step(prm, action_scale, od, st);
    const FlatAdamW<T> fd = flat_adamw<T>(dyn_opt, st, "dynamics optimiser");
    const std::vector<T*> gp = gradient_pointers<T>(prm, grads, fd, st, "dynamics model");
    const int64_t B = mb.B, m = mb.m;
    typename ReluMlpStep<T>::Saved s;
    typename ReluMlpStep<T>::Scratch w;
    T *y, *obs_bar, *action_bar;
    Buffer buf = carve_buffer<T>([&](Carver<T>& cv) {
      step.carve(cv, B, s);
      step.carve(cv, B, w);
      y = cv.take(B * od);
      obs_bar = cv.take(B * od);
      action_bar = cv.take(B * m);
    });
    const T *o = mb.obs.data_ptr<T>(), *a = mb.action.data_ptr<T>(), *o1 = mb.next_obs.data_ptr<T>();
    auto dyn = [&](int64_t i) -> T {
      SequentialBlas sequential;
      s.obs = o + i * B * od;
      s.action = a + i * B * m;
      step.forward(B, s, w, y);
      const long double sum = l1_adjoint(B * od, o1 + i * B * od, y, B * od);
      step.backward(B, y, s, w, obs_bar, action_bar, gp.data());
      return T(sum / (B * od));
    };
    return model_learning_loop<T>(mb, dyn, rprm, rgrads, fd, rew_opt, dyn_step, rew_step, h, st);
  });
}

// ---------------------------------------------------------------------------------------
// The heads of behaviour learning on an imagined rollout (MBRLAgent.behaviour_losses and the
// backward pass up to the rollout): with N = T B rows (row t B + b),
//   r = reward(S[1:]), V' = target(S[1:]), V = critic(S[:-1])            (ReLU MLPs)
//   c_t = r_t + coef_t V'_t, coef_t = gamma (1 - lam) (t < T-1), gamma (t = T-1)
//   V_lam(t) = c_t + gamma lam V_lam(t+1), V_lam(T-1) = c_{T-1}          (the paper's recursion)
//   critic loss = 0.5 sum_t (V - V_lam)^2 / B,  actor loss = -sum_t (V_lam - alpha log pi) / B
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
  std::pair<Tp, Tp> run(const Tp* S, const Tp* lp, Tp* gS, Tp* glp, double gamma, double lam, double alpha) {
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
    // lambda-returns, losses and the heads' output gradients (serial: O(N))
    const Tp g = Tp(gamma), gl = Tp(gamma * lam), a = Tp(alpha), inv_b = Tp(1) / Tp(B);
    long double closs = 0, aloss = 0;
    for (int64_t b = 0; b < B; ++b) {
      Tp vl = 0;  // V_lam(t + 1) (none after T - 1)
      for (int64_t t = T - 1; t >= 0; --t) {  // V_lam backwards in t
        const int64_t i = t * B + b;
        const Tp coef = t == T - 1 ? g : Tp(gamma * (1 - lam));
        vl = r[i] + coef * vt[i] + gl * vl;
        const Tp d = vc[i] - vl;
        closs += 0.5L * d * d;
        aloss -= (long double)vl - (long double)(a * lp[i]);
        vc[i] = d * inv_b;  // dL_critic / dV
      }
      Tp gc = 0;
      for (int64_t t = 0; t < T; ++t) {  // dL_actor / dc_t = -(1/B) sum_{j <= t} (gamma lam)^(t - j), forwards
        const int64_t i = t * B + b;
        gc = -inv_b + gl * gc;
        const Tp coef = t == T - 1 ? g : Tp(gamma * (1 - lam));
        gr[i] = gc;         // through r_t
        gt[i] = coef * gc;  // through V'_t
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
};

std::vector<Tensor> behaviour_heads(const Tensor& S_, const Tensor& logp_, const std::vector<Tensor>& rprm,
                                    const std::vector<Tensor>& cprm, const std::vector<Tensor>& cgrads,
                                    const std::vector<Tensor>& tprm, double gamma, double lam, double alpha) {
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
                                          glogp.data_ptr<Tp>(), gamma, lam, alpha);
    Tensor losses = at::empty({2}, S.options());
    losses.data_ptr<Tp>()[0] = closs;
    losses.data_ptr<Tp>()[1] = aloss;
    return std::vector<Tensor>{losses, gS, glogp};
  });
}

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
                                                            int64_t target_every, at::ScalarType st) {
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
  double sa = nets.actor_step.item<double>(), sc = nets.critic_step.item<double>();
  Tensor losses = at::empty({k, 2}, S0.options());
  Tensor ok = at::empty({k}, S0.options().dtype(at::kBool));
  T* L = losses.data_ptr<T>();
  bool* okp = ok.data_ptr<bool>();
  const T *s0 = S0.data_ptr<T>(), *eps = EPS.data_ptr<T>();
  for (int64_t i = 0; i < k; ++i) {
    const T* e = eps + i * T_ * B * m;
    std::memcpy(sv.states, s0 + i * B * od, B * od * sizeof(T));
    run_rollout_forward(step, actor, sv, w, e, logp);
    const auto [cl, al] = heads.run(sv.states, logp, gS, glogp, gamma, lam, alpha);
    run_rollout_backward(step, actor, sv, w, e, gS, glogp, acgp, asizes);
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
    int64_t target_every) {
  const at::ScalarType st = float_dtype(S0, "start states");
  const BehaviourNets nets{aprm, agrads, actor_opt, cprm, cgrads, critic_opt, tprm, rprm, actor_step, critic_step};
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    LnnStep<T> step(c, action_to_torque, dt, lprm, st);
    return behaviour_learning_loop<T>(step, nets, S0, EPS, hyper, gamma, lam, alpha, log_std_min, log_std_max,
                                      updates, target_every, st);
  });
}

// k behaviour batches on a ReLU-MLP dynamics model (the DNN)
std::tuple<Tensor, Tensor, int64_t> mlp_behaviour_learning(
    const Tensor& action_scale, const std::vector<Tensor>& dprm, const std::vector<Tensor>& aprm,
    const std::vector<Tensor>& agrads, const std::vector<Tensor>& actor_opt, Tensor actor_step,
    const std::vector<Tensor>& cprm, const std::vector<Tensor>& cgrads, const std::vector<Tensor>& critic_opt,
    Tensor critic_step, const std::vector<Tensor>& tprm, const std::vector<Tensor>& rprm, const Tensor& S0,
    const Tensor& EPS, const std::vector<double>& hyper, double gamma, double lam, double alpha,
    double log_std_min, double log_std_max, int64_t updates, int64_t target_every) {
  const at::ScalarType st = float_dtype(S0, "start states");
  TORCH_CHECK(S0.dim() == 3 && !dprm.empty() && dprm[0].dim() == 2 &&
                  S0.size(2) + action_scale.numel() == dprm[0].size(1),
              "start states must be (k, B, obs) with obs + actions the dynamics model's input width");
  const BehaviourNets nets{aprm, agrads, actor_opt, cprm, cgrads, critic_opt, tprm, rprm, actor_step, critic_step};
  return dispatch(st, [&](auto zero) {
    using T = decltype(zero);
    ReluMlpStep<T> step(dprm, action_scale, S0.size(2), st);
    return behaviour_learning_loop<T>(step, nets, S0, EPS, hyper, gamma, lam, alpha, log_std_min, log_std_max,
                                      updates, target_every, st);
  });
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "physmbrl: native LNN acceleration (closed form) and its adjoint, the LNN step, imagined rollouts, "
            "a ReLU MLP's L1 loss gradient";
  pybind11::class_<Config>(m, "Config")
      .def(pybind11::init<int64_t, std::vector<int64_t>, std::vector<int64_t>, int64_t, double,
                          std::vector<int64_t>, std::vector<int64_t>>(),
           pybind11::arg("n"), pybind11::arg("prismatic"), pybind11::arg("revolute"), pybind11::arg("n_hidden"),
           pybind11::arg("eps"), pybind11::arg("tril_row"), pybind11::arg("tril_col"))
      .def_readwrite("dissipation", &Config::dissipation,
                     "the DLNN's dissipation in the step, rollout and learning calls: 0 none (the LNN), 1 full, "
                     "2 joint; its parameters follow the L-net's and V-net's")
      .def_readwrite("coulomb", &Config::coulomb, "learned Coulomb terms (their parameter last)")
      .def_readwrite("coulomb_eps", &Config::coulomb_eps, "eps of the Coulomb law f tanh(v / eps)")
      .def_readwrite("diagonal_shift", &Config::diagonal_shift, "diag(L_D) = sqrt(softplus(z + shift))");
  pybind11::class_<SavedTensors>(m, "SavedTensors");
  m.def("forward", &forward, "q'' and the intermediates its backward needs");
  m.def("backward", &backward, "gradients of (q, v, tau, *params)");
  m.def("step_forward", &step_forward, "next observation (Ralston RK2) and the intermediates its backward needs");
  m.def("step_backward", &step_backward, "gradients of (obs, action, *params)");
  pybind11::class_<ImagineSaved>(m, "ImagineSaved");
  m.def("imagine_forward", &imagine_forward, "states (T+1, B, obs), log pi (T, B) of an imagined LNN rollout");
  m.def("imagine_backward", &imagine_backward, "gradients of the actor's parameters");
  m.def("mlp_imagine_forward", &mlp_imagine_forward,
        "states (T+1, B, obs), log pi (T, B) of an imagined rollout of a ReLU-MLP dynamics model");
  m.def("mlp_imagine_backward", &mlp_imagine_backward, "gradients of the actor's parameters");
  m.def("mlp_l1_backward", &mlp_l1_backward,
        "mean L1 loss of a ReLU MLP; its parameters' gradients written into the given tensors");
  m.def("behaviour_heads", &behaviour_heads,
        "losses of behaviour learning on an imagined rollout and their adjoint: ([critic, actor], dS, dlogp); "
        "the critic's gradients written");
  m.def("lnn_behaviour_learning", &lnn_behaviour_learning,
        "k behaviour batches end to end on the LNN (rollout, heads, adjoint, clipping, skip check, AdamW, "
        "target copy): (losses (k, 2) [critic, actor], ok (k), critic updates)");
  m.def("mlp_behaviour_learning", &mlp_behaviour_learning,
        "k behaviour batches end to end on a ReLU-MLP dynamics model: (losses (k, 2), ok (k), critic updates)");
  m.def("lnn_model_learning", &lnn_model_learning,
        "k LNN model-learning batches end to end (losses, clipping, skip check, AdamW): (losses (k, 2), ok (k))");
  m.def("mlp_model_learning", &mlp_model_learning,
        "k ReLU-MLP model-learning batches end to end (losses, clipping, skip check, AdamW): (losses, ok)");
  m.def("parallel_chunks", &parallel_chunks,
        "whether this build runs row chunks in parallel (else there is always one chunk)");
  m.def("row_chunks", &chunk_count,
        "the number of row chunks (threads) a step or rollout call on a batch of B rows uses now (see RowChunks)",
        pybind11::arg("B"));
  m.def("direct_blas", &direct_blas, "whether the matrix products call BLAS directly (else through ATen)");
  m.def("use_direct_blas", [](bool on) { aten_products = !on; },
        "tests: False routes the matrix products through ATen, as on a torch build without BLAS symbols");
  m.def("record_products", [](bool on) {
        std::vector<std::array<int64_t, 3>> done;
        if (recorded_products) done.swap(*recorded_products);
        recorded_products.reset(on ? new std::vector<std::array<int64_t, 3>>() : nullptr);
        return done;
      }, "benchmarks: start (True) or stop (False) recording the (M, N, K) of the kernel's matrix products; "
         "returns those recorded since the last start");
}
