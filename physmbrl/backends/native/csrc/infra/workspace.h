// Part of the native kernel's single extension module (../../kernel.cpp): each header is
// included once, in order, into that one translation unit (hence the unnamed namespace).
#pragma once
#include "blas.h"

namespace {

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

}  // namespace
