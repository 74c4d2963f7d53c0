// GroupNorm over valid rows on CPU, forward and backward, as XLA FFI custom calls
// (see psreg_jax/kernels/__init__.py).

#include "common.h"

namespace {

using namespace psreg;

// GroupNorm over valid rows (psreg_jax/model/layers.py group_norm): x [S..., R..., C] with the
// last `pooled` axes before C pooled into one sample's rows, mask [S..., R...] (1 valid, 0 not),
// scale / bias [C] or [S..., C] (vmap broadcasts them). Per sample and group of C / G channels:
//   mean = sum(x m) / n,  var = sum(((x - mean) m)^2) / n,  n = max(sum(m) C / G, 1)
//   y = ((x - mean) rsqrt(var + eps) scale + bias) m
// Why a kernel: XLA:CPU runs these reductions over [rows, G, C / G] as slow reduce loops, forward
// and backward (~130 ms of the GeoTransformer 5k training step). Row chunks run in parallel,
// each summing its rows per channel in lanes; chunk sums are then added in order.
struct NormDims {
  int64_t samples, rows, c, groups;
};

ffi::Error NormDimsOf(ffi::Span<const int64_t> dx, ffi::Span<const int64_t> dm, int64_t pooled, int64_t groups,
                      NormDims* d) {
  const int64_t r = dx.size();
  if (r < 2 || static_cast<int64_t>(dm.size()) != r - 1 || pooled < 1 || pooled > r - 1 || groups < 1) {
    return ffi::Error::InvalidArgument("group norm: x [..., C], mask [...] and 1 <= pooled < rank");
  }
  d->samples = 1;
  d->rows = 1;
  for (int64_t i = 0; i < r - 1; ++i) {
    if (dm[i] != dx[i]) return ffi::Error::InvalidArgument("group norm: mask does not match x");
    (i < r - 1 - pooled ? d->samples : d->rows) *= dx[i];
  }
  d->c = dx[r - 1];
  d->groups = groups;
  if (d->c % groups) return ffi::Error::InvalidArgument("group norm: channels do not split into groups");
  return ffi::Error::Success();
}

// per-channel sums over rows of f(row, channel block) -> out [C], row chunks in parallel, added in order
template <typename F>
void ChannelSums(ffi::ThreadPool& pool, int64_t rows, int64_t c, F&& f, float* out) {
  const int chunks = NumChunks(rows * c * 16, rows, pool.num_threads());
  std::vector<float> part(chunks * c, 0.0f);
  ParallelFor(pool, chunks, chunks, [&](int64_t lo, int64_t hi) {
    for (int64_t ch = lo; ch < hi; ++ch) f(rows * ch / chunks, rows * (ch + 1) / chunks, part.data() + ch * c);
  });
  for (int64_t q = 0; q < c; ++q) {
    float acc = 0.0f;
    for (int ch = 0; ch < chunks; ++ch) acc += part[ch * c + q];
    out[q] = acc;
  }
}

// acc[q] += v(q) over a row's channels, in lanes
template <typename Fn>
inline void AddRow(float* acc, int64_t c, Fn&& v) {
  int64_t q = 0;
  for (; q + kLanes <= c; q += kLanes) Store<V8>(acc + q, Load<V8>(acc + q) + v(q, V8{}));
  for (; q < c; ++q) acc[q] += v(q, 0.0f);
}

inline float GroupSum(const float* per_channel, int64_t g, int64_t cg) {
  float acc = 0.0f;
  for (int64_t q = g * cg; q < (g + 1) * cg; ++q) acc += per_channel[q];
  return acc;
}

ffi::Error GroupNormForward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> mask,
                            ffi::Buffer<ffi::F32> scale, ffi::Buffer<ffi::F32> bias, int64_t groups, int64_t pooled,
                            float eps, ffi::ResultBuffer<ffi::F32> y, ffi::ResultBuffer<ffi::F32> mean_out,
                            ffi::ResultBuffer<ffi::F32> inv_out) {
  NormDims d;
  if (auto e = NormDimsOf(x.dimensions(), mask.dimensions(), pooled, groups, &d); e.failure()) return e;
  const int64_t c = d.c, cg = c / groups, rows = d.rows;
  const bool shared = scale.dimensions().size() == 1;
  const int64_t scale_size = shared ? c : d.samples * c;
  if (static_cast<int64_t>(scale.element_count()) != scale_size || static_cast<int64_t>(bias.element_count()) != scale_size) {
    return ffi::Error::InvalidArgument("group norm: scale and bias must be [C] or [samples..., C]");
  }
  std::vector<float> sums(c), mean_c(c), inv_c(c);
  for (int64_t smp = 0; smp < d.samples; ++smp) {
    const float* X = x.typed_data() + smp * rows * c;
    const float* M = mask.typed_data() + smp * rows;
    const float* SC = scale.typed_data() + (shared ? 0 : smp * c);
    const float* BI = bias.typed_data() + (shared ? 0 : smp * c);
    float* Y = y->typed_data() + smp * rows * c;
    float* MEAN = mean_out->typed_data() + smp * groups;
    float* INV = inv_out->typed_data() + smp * groups;
    float valid = 0.0f;
    for (int64_t r = 0; r < rows; ++r) valid += M[r];
    const float n = std::max(valid * static_cast<float>(cg), 1.0f);
    ChannelSums(pool, rows, c, [&](int64_t lo, int64_t hi, float* acc) {
      for (int64_t r = lo; r < hi; ++r) {
        if (M[r] == 0.0f) continue;
        const float* xr = X + r * c;
        AddRow(acc, c, [&](int64_t q, auto zero) {
          if constexpr (sizeof(zero) == sizeof(float)) return xr[q]; else return Load<V8>(xr + q);
        });
      }
    }, sums.data());
    for (int64_t g = 0; g < groups; ++g) {
      MEAN[g] = GroupSum(sums.data(), g, cg) / n;
      for (int64_t q = g * cg; q < (g + 1) * cg; ++q) mean_c[q] = MEAN[g];
    }
    ChannelSums(pool, rows, c, [&](int64_t lo, int64_t hi, float* acc) {
      for (int64_t r = lo; r < hi; ++r) {
        if (M[r] == 0.0f) continue;
        const float* xr = X + r * c;
        AddRow(acc, c, [&](int64_t q, auto zero) {
          if constexpr (sizeof(zero) == sizeof(float)) {
            const float t = xr[q] - mean_c[q];
            return t * t;
          } else {
            const V8 t = Load<V8>(xr + q) - Load<V8>(mean_c.data() + q);
            return t * t;
          }
        });
      }
    }, sums.data());
    for (int64_t g = 0; g < groups; ++g) {
      INV[g] = 1.0f / std::sqrt(GroupSum(sums.data(), g, cg) / n + eps);
      for (int64_t q = g * cg; q < (g + 1) * cg; ++q) inv_c[q] = INV[g];
    }
    ParallelFor(pool, rows, NumChunks(rows * c * 16, rows, pool.num_threads()), [&](int64_t lo, int64_t hi) {
      for (int64_t r = lo; r < hi; ++r) {
        const float* xr = X + r * c;
        float* yr = Y + r * c;
        if (M[r] == 0.0f) {
          std::memset(yr, 0, sizeof(float) * c);
          continue;
        }
        int64_t q = 0;
        for (; q + kLanes <= c; q += kLanes) {
          const V8 t = (Load<V8>(xr + q) - Load<V8>(mean_c.data() + q)) * Load<V8>(inv_c.data() + q);
          Store<V8>(yr + q, t * Load<V8>(SC + q) + Load<V8>(BI + q));
        }
        for (; q < c; ++q) yr[q] = (xr[q] - mean_c[q]) * inv_c[q] * SC[q] + BI[q];
      }
    });
  }
  return ffi::Error::Success();
}

// dx = inv (scale dy - sum(scale dy) / n - xhat sum(scale dy xhat) / n) on valid rows (0 elsewhere),
// d_scale = sum(dy xhat), d_bias = sum(dy) per channel; xhat = (x - mean) inv
ffi::Error GroupNormBackward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> mask,
                             ffi::Buffer<ffi::F32> scale, ffi::Buffer<ffi::F32> mean_in, ffi::Buffer<ffi::F32> inv_in,
                             ffi::Buffer<ffi::F32> g_y, int64_t groups, int64_t pooled, ffi::ResultBuffer<ffi::F32> g_x,
                             ffi::ResultBuffer<ffi::F32> g_scale, ffi::ResultBuffer<ffi::F32> g_bias) {
  NormDims d;
  if (auto e = NormDimsOf(x.dimensions(), mask.dimensions(), pooled, groups, &d); e.failure()) return e;
  const int64_t c = d.c, cg = c / groups, rows = d.rows;
  const bool shared = scale.dimensions().size() == 1;
  const int64_t scale_size = shared ? c : d.samples * c;
  if (static_cast<int64_t>(g_scale->element_count()) != scale_size || static_cast<int64_t>(scale.element_count()) != scale_size) {
    return ffi::Error::InvalidArgument("group norm: scale must be [C] or [samples..., C]");
  }
  std::memset(g_scale->typed_data(), 0, sizeof(float) * scale_size);
  std::memset(g_bias->typed_data(), 0, sizeof(float) * scale_size);
  std::vector<float> mean_c(c), inv_c(c), sum_dy(c), sum_dyx(c), a_c(c), b_c(c);
  for (int64_t smp = 0; smp < d.samples; ++smp) {
    const float* X = x.typed_data() + smp * rows * c;
    const float* M = mask.typed_data() + smp * rows;
    const float* G = g_y.typed_data() + smp * rows * c;
    const float* SC = scale.typed_data() + (shared ? 0 : smp * c);
    float* GX = g_x->typed_data() + smp * rows * c;
    float* GS = g_scale->typed_data() + (shared ? 0 : smp * c);
    float* GB = g_bias->typed_data() + (shared ? 0 : smp * c);
    float valid = 0.0f;
    for (int64_t r = 0; r < rows; ++r) valid += M[r];
    const float n = std::max(valid * static_cast<float>(cg), 1.0f);
    for (int64_t q = 0; q < c; ++q) {
      mean_c[q] = mean_in.typed_data()[smp * groups + q / cg];
      inv_c[q] = inv_in.typed_data()[smp * groups + q / cg];
    }
    ChannelSums(pool, rows, c, [&](int64_t lo, int64_t hi, float* acc) {
      for (int64_t r = lo; r < hi; ++r) {
        if (M[r] == 0.0f) continue;
        const float* gr = G + r * c;
        AddRow(acc, c, [&](int64_t q, auto zero) {
          if constexpr (sizeof(zero) == sizeof(float)) return gr[q]; else return Load<V8>(gr + q);
        });
      }
    }, sum_dy.data());
    ChannelSums(pool, rows, c, [&](int64_t lo, int64_t hi, float* acc) {
      for (int64_t r = lo; r < hi; ++r) {
        if (M[r] == 0.0f) continue;
        const float* xr = X + r * c;
        const float* gr = G + r * c;
        AddRow(acc, c, [&](int64_t q, auto zero) {
          if constexpr (sizeof(zero) == sizeof(float)) {
            return gr[q] * ((xr[q] - mean_c[q]) * inv_c[q]);
          } else {
            return Load<V8>(gr + q) * ((Load<V8>(xr + q) - Load<V8>(mean_c.data() + q)) * Load<V8>(inv_c.data() + q));
          }
        });
      }
    }, sum_dyx.data());
    for (int64_t q = 0; q < c; ++q) {
      GS[q] += sum_dyx[q];
      GB[q] += sum_dy[q];
      a_c[q] = sum_dy[q] * SC[q];
      b_c[q] = sum_dyx[q] * SC[q];
    }
    for (int64_t g = 0; g < groups; ++g) {
      const float a = GroupSum(a_c.data(), g, cg) / n, b = GroupSum(b_c.data(), g, cg) / n;
      for (int64_t q = g * cg; q < (g + 1) * cg; ++q) {
        a_c[q] = a;
        b_c[q] = b;
      }
    }
    ParallelFor(pool, rows, NumChunks(rows * c * 16, rows, pool.num_threads()), [&](int64_t lo, int64_t hi) {
      for (int64_t r = lo; r < hi; ++r) {
        float* gxr = GX + r * c;
        if (M[r] == 0.0f) {
          std::memset(gxr, 0, sizeof(float) * c);
          continue;
        }
        const float* xr = X + r * c;
        const float* gr = G + r * c;
        int64_t q = 0;
        for (; q + kLanes <= c; q += kLanes) {
          const V8 inv = Load<V8>(inv_c.data() + q);
          const V8 xhat = (Load<V8>(xr + q) - Load<V8>(mean_c.data() + q)) * inv;
          Store<V8>(gxr + q, inv * (Load<V8>(gr + q) * Load<V8>(SC + q) - Load<V8>(a_c.data() + q) - xhat * Load<V8>(b_c.data() + q)));
        }
        for (; q < c; ++q) {
          const float xhat = (xr[q] - mean_c[q]) * inv_c[q];
          gxr[q] = inv_c[q] * (gr[q] * SC[q] - a_c[q] - xhat * b_c[q]);
        }
      }
    });
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregGroupNormForward, GroupNormForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("groups")
                                  .Attr<int64_t>("pooled")
                                  .Attr<float>("eps")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregGroupNormBackward, GroupNormBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("groups")
                                  .Attr<int64_t>("pooled")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
