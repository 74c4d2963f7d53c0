// What every CPU kernel of psreg_jax/kernels shares: the XLA FFI API, running chunks of work on
// XLA's intra-op pool, and 8-lane float vectors.
#pragma once

#include <algorithm>
#include <cmath>
#include <atomic>
#include <memory>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace psreg {

// below ~4 M multiply-adds splitting the work costs more than it saves
inline int NumChunks(int64_t work, int64_t units, int64_t threads) {
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>({threads, work / (1 << 22), units})));
}

// body(lo, hi) over `chunks` contiguous ranges of [0, units), run on XLA's intra-op pool (the
// threads XLA itself computes with: separate threads would compete with them for the cores). The
// caller takes chunks too, so this finishes even when every pool thread is busy; a helper that
// starts late finds no chunk left and never touches `body`.
template <typename F>
inline void ParallelFor(ffi::ThreadPool& pool, int64_t units, int chunks, F&& body) {
  if (chunks <= 1) {
    body(int64_t{0}, units);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0};
    std::atomic<int> active{0};
  };
  auto state = std::make_shared<State>();
  auto run = [&body, units, chunks](State& st) {
    for (int64_t c; (c = st.next.fetch_add(1)) < chunks;) body(units * c / chunks, units * (c + 1) / chunks);
  };
  for (int t = 1; t < chunks; ++t) {
    pool.Schedule([state, run]() mutable {
      state->active.fetch_add(1);
      run(*state);
      state->active.fetch_sub(1);
    });
  }
  run(*state);
  while (state->active.load() != 0) std::this_thread::yield();
}

// 8-lane float vectors (GCC/Clang vector extension: AVX with -march=native, two NEON ops on Arm)
typedef float V8 __attribute__((vector_size(32)));
typedef float V8u __attribute__((vector_size(32), aligned(4)));
typedef int32_t V8i __attribute__((vector_size(32)));
constexpr int kLanes = 8;
constexpr int kRowBlock = 5;  // kernel points per register block: 5 accumulators, a row and a weight

template <typename V>
inline V Load(const float* p) {
  if constexpr (sizeof(V) == sizeof(float)) return *p; else return *reinterpret_cast<const V8u*>(p);
}
template <typename V>
inline void Store(float* p, V v) {
  if constexpr (sizeof(V) == sizeof(float)) *p = v; else *reinterpret_cast<V8u*>(p) = v;
}

}  // namespace psreg
