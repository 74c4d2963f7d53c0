// The strided blocks' max pool over a neighbour table on CPU, as XLA FFI custom calls
// (see psreg_jax/kernels/__init__.py).

#include "common.h"

namespace {

using namespace psreg;

// max pool over a neighbour table: best[b, m, c] = max_h feats[b, nbr[b, m, h], c] and the row of its
// first maximum (ties keep the earlier column, as torch's max(dim)); the shadow row if none is valid
ffi::Error MaxPoolForward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> feats, ffi::Buffer<ffi::S32> nbr,
                          ffi::ResultBuffer<ffi::F32> best, ffi::ResultBuffer<ffi::S32> arg_rows) {
  auto df = feats.dimensions();
  auto dn = nbr.dimensions();
  if (df.size() < 2 || dn.size() != df.size()) return ffi::Error::InvalidArgument("max pool: feats [..., N, C], nbr [..., M, H]");
  const int64_t r = df.size(), n = df[r - 2], c = df[r - 1], m = dn[r - 2], h = dn[r - 1];
  int64_t clouds = 1;
  for (int64_t i = 0; i < r - 2; ++i) clouds *= df[i];
  const float* F = feats.typed_data();
  const int32_t* J = nbr.typed_data();
  float* B = best->typed_data();
  int32_t* R = arg_rows->typed_data();
  const int64_t items = clouds * m;
  ParallelFor(pool, items, NumChunks(items * h * c * 4, items, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    for (int64_t it = lo; it < hi; ++it) {
      const int64_t b = it / m;
      float* bo = B + it * c;
      int32_t* ro = R + it * c;
      const int32_t* nb = J + it * h;
      // a lane block of channels keeps its maximum and source row in registers over the neighbours
      int64_t q0 = 0;
      for (; q0 + kLanes <= c; q0 += kLanes) {
        V8 best = V8{} - std::numeric_limits<float>::infinity();
        V8i arg = V8i{} - 1;
        for (int64_t j = 0; j < h; ++j) {
          const int32_t row = nb[j];
          if (row < 0 || row >= n) continue;
          const V8 f = Load<V8>(F + (b * n + row) * c + q0);
          const V8i gt = f > best;
          best = gt ? f : best;
          arg = gt ? V8i{} + row : arg;
        }
        Store<V8>(bo + q0, best);
        std::memcpy(ro + q0, &arg, sizeof(arg));
      }
      for (int64_t q = q0; q < c; ++q) {
        bo[q] = -std::numeric_limits<float>::infinity();
        ro[q] = -1;
      }
      for (int64_t j = 0; j < h && q0 < c; ++j) {
        const int32_t row = nb[j];
        if (row < 0 || row >= n) continue;
        const float* f = F + (b * n + row) * c;
        for (int64_t q = q0; q < c; ++q) {
          const bool gt = f[q] > bo[q];
          bo[q] = gt ? f[q] : bo[q];
          ro[q] = gt ? row : ro[q];
        }
      }
      for (int64_t q = 0; q < c; ++q) {
        if (ro[q] < 0) {
          bo[q] = 0.0f;
          ro[q] = static_cast<int32_t>(n - 1);
        }
      }
    }
  });
  return ffi::Error::Success();
}

// g_feats[b, rows[b, m, c], c] += g[b, m, c], one cloud per chunk (no races)
ffi::Error MaxPoolBackward(ffi::ThreadPool pool, ffi::Buffer<ffi::S32> arg_rows, ffi::Buffer<ffi::F32> g,
                           ffi::ResultBuffer<ffi::F32> g_feats) {
  auto dr = arg_rows.dimensions();
  auto dg = g_feats->dimensions();
  if (dr.size() < 2 || dg.size() != dr.size()) return ffi::Error::InvalidArgument("max pool: rows [..., M, C], g_feats [..., N, C]");
  const int64_t r = dr.size(), m = dr[r - 2], c = dr[r - 1], n = dg[r - 2];
  int64_t clouds = 1;
  for (int64_t i = 0; i < r - 2; ++i) clouds *= dr[i];
  const int32_t* R = arg_rows.typed_data();
  const float* G = g.typed_data();
  float* GF = g_feats->typed_data();
  ParallelFor(pool, clouds, NumChunks(clouds * m * c * 64, clouds, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    for (int64_t b = lo; b < hi; ++b) {
      float* gf = GF + b * n * c;
      std::memset(gf, 0, sizeof(float) * n * c);
      const int32_t* rr = R + b * m * c;
      const float* gg = G + b * m * c;
      for (int64_t i = 0; i < m * c; ++i) {
        const int32_t row = rr[i];
        if (row >= 0 && row < n) gf[row * c + i % c] += gg[i];
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregMaxPoolForward, MaxPoolForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregMaxPoolBackward, MaxPoolBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
