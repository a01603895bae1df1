// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "workspace.h"

namespace {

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

}  // namespace
