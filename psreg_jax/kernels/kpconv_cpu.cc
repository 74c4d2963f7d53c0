// KPConv's neighbour weighting and the strided blocks' max pool on CPU, as XLA FFI custom calls
// (see psreg_jax/kernels/__init__.py).
//
//   forward:  out[b, m, k, :]  = sum_h infl[b, m, k, h] * feats[b, nbr[b, m, h], :]
//   backward: g_feats[b, n, :] = sum_{(m, h): nbr[b, m, h] = n} sum_k infl[b, m, k, h] * g_out[b, m, k, :]
//
// Shapes: infl [B..., M, K, H] float32, nbr [B..., M, H] int32, feats [B..., N, C] float32,
// out / g_out [B..., M, K, C]; all leading axes B... are flattened into one cloud axis.
// Why a kernel: XLA:CPU runs the weighting as B*M tiny [K, H] x [H, C] products (~1-8 GFLOP/s
// here) and its gradient as tiny products, transposes and a scatter-add; the linear influence is
// also mostly zero (a neighbour lies within sigma of a few of the K kernel points), which only a
// loop can skip. Indices outside [0, N) (none arise from the pipeline) gather and receive nothing.

#include <algorithm>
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

namespace {

// below ~4 M multiply-adds splitting the work costs more than it saves
int NumChunks(int64_t work, int64_t units, int64_t threads) {
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>({threads, work / (1 << 22), units})));
}

// body(lo, hi) over `chunks` contiguous ranges of [0, units), run on XLA's intra-op pool (the
// threads XLA itself computes with: separate threads would compete with them for the cores). The
// caller takes chunks too, so this finishes even when every pool thread is busy; a helper that
// starts late finds no chunk left and never touches `body`.
template <typename F>
void ParallelFor(ffi::ThreadPool& pool, int64_t units, int chunks, F&& body) {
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

// out[q, c0:c0+W] = sum_t inf[q, js[t]] * rows[t][c0:c0+W] for all q, one lane block of channels
template <typename V, int W>
inline void ForwardLanes(const float* inf, int64_t k, int64_t h, const int32_t* js, const float* const* rows,
                         int nj, int64_t c0, int64_t c, float* o) {
  for (int64_t q0 = 0; q0 < k; q0 += kRowBlock) {
    V acc[kRowBlock] = {};
    for (int t = 0; t < nj; ++t) {
      const V f = Load<V>(rows[t] + c0);
      for (int qq = 0; qq < kRowBlock; ++qq) {
        if (q0 + qq < k) acc[qq] += inf[(q0 + qq) * h + js[t]] * f;
      }
    }
    for (int qq = 0; qq < kRowBlock && q0 + qq < k; ++qq) Store<V>(o + (q0 + qq) * c + c0, acc[qq]);
  }
}

// gf[rows[t]][c0:c0+W] += sum_q inf[q, js[t]] * g[q][c0:c0+W] for all t: g's lane block stays in
// registers (kGradBlock kernel points at a time) while the neighbours stream past
constexpr int kGradBlock = 8;
template <typename V, int W>
inline void BackwardLanes(const float* inf, int64_t k, int64_t h, const int32_t* js, float* const* rows, int nj,
                          const float* g, int64_t c0, int64_t c) {
  for (int64_t q0 = 0; q0 < k; q0 += kGradBlock) {
    V gq[kGradBlock] = {};
    for (int qq = 0; qq < kGradBlock && q0 + qq < k; ++qq) gq[qq] = Load<V>(g + (q0 + qq) * c + c0);
    for (int t = 0; t < nj; ++t) {
      const float* w = inf + q0 * h + js[t];
      V acc = {};
      for (int qq = 0; qq < kGradBlock; ++qq) {
        if (q0 + qq < k) acc += w[qq * h] * gq[qq];
      }
      Store<V>(rows[t] + c0, Load<V>(rows[t] + c0) + acc);
    }
  }
}

struct Dims {
  int64_t clouds, m, k, h, n, c;
};

ffi::Error CheckDims(ffi::Buffer<ffi::F32>& infl, ffi::Buffer<ffi::S32>& nbr, int64_t rows_rank_n,
                     int64_t n, int64_t c, Dims* d) {
  auto di = infl.dimensions();
  auto dn = nbr.dimensions();
  if (di.size() < 3 || dn.size() != di.size() - 1) {
    return ffi::Error::InvalidArgument("kpconv weighting: infl must be [..., M, K, H] and nbr [..., M, H]");
  }
  int64_t r = di.size();
  d->m = di[r - 3];
  d->k = di[r - 2];
  d->h = di[r - 1];
  d->clouds = 1;
  for (int64_t i = 0; i < r - 3; ++i) {
    if (dn[i] != di[i]) return ffi::Error::InvalidArgument("kpconv weighting: leading axes differ");
    d->clouds *= di[i];
  }
  if (dn[r - 3] != d->m || dn[r - 2] != d->h) {
    return ffi::Error::InvalidArgument("kpconv weighting: nbr does not match infl's [M, H]");
  }
  (void)rows_rank_n;
  d->n = n;
  d->c = c;
  return ffi::Error::Success();
}

ffi::Error WeightingForward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> infl, ffi::Buffer<ffi::S32> nbr, ffi::Buffer<ffi::F32> feats,
                            ffi::ResultBuffer<ffi::F32> out) {
  auto df = feats.dimensions();
  if (df.size() != infl.dimensions().size() - 1) {
    return ffi::Error::InvalidArgument("kpconv weighting: feats must be [..., N, C]");
  }
  Dims d;
  if (auto e = CheckDims(infl, nbr, 0, df[df.size() - 2], df[df.size() - 1], &d); e.failure()) return e;
  const float* I = infl.typed_data();
  const int32_t* J = nbr.typed_data();
  const float* F = feats.typed_data();
  float* O = out->typed_data();
  const int64_t items = d.clouds * d.m;
  ParallelFor(pool, items, NumChunks(items * d.k * d.h * d.c, items, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    std::vector<int32_t> js(d.h);
    std::vector<const float*> rows(d.h);
    for (int64_t it = lo; it < hi; ++it) {
      const int64_t b = it / d.m;
      const float* inf = I + it * d.k * d.h;
      const int32_t* nb = J + it * d.h;
      float* o = O + it * d.k * d.c;
      // neighbours with any influence (the shadow and far points have none), then dense lane blocks
      int nj = 0;
      for (int64_t j = 0; j < d.h; ++j) {
        const int32_t row = nb[j];
        if (row < 0 || row >= d.n) continue;
        bool any = false;
        for (int64_t q = 0; q < d.k; ++q) any |= inf[q * d.h + j] != 0.0f;
        if (any) {
          js[nj] = static_cast<int32_t>(j);
          rows[nj++] = F + (b * d.n + row) * d.c;
        }
      }
      int64_t c0 = 0;
      for (; c0 + kLanes <= d.c; c0 += kLanes) ForwardLanes<V8, kLanes>(inf, d.k, d.h, js.data(), rows.data(), nj, c0, d.c, o);
      for (; c0 < d.c; ++c0) ForwardLanes<float, 1>(inf, d.k, d.h, js.data(), rows.data(), nj, c0, d.c, o);
    }
  });
  return ffi::Error::Success();
}

ffi::Error WeightingBackward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> infl, ffi::Buffer<ffi::S32> nbr, ffi::Buffer<ffi::F32> g_out,
                             ffi::ResultBuffer<ffi::F32> g_feats) {
  auto dg = g_feats->dimensions();
  if (dg.size() != infl.dimensions().size() - 1) {
    return ffi::Error::InvalidArgument("kpconv weighting: g_feats must be [..., N, C]");
  }
  Dims d;
  if (auto e = CheckDims(infl, nbr, 0, dg[dg.size() - 2], dg[dg.size() - 1], &d); e.failure()) return e;
  const float* I = infl.typed_data();
  const int32_t* J = nbr.typed_data();
  const float* G = g_out.typed_data();
  float* GF = g_feats->typed_data();
  // one cloud per thread: every row a cloud's neighbours reach belongs to that cloud, so no races
  ParallelFor(pool, d.clouds, NumChunks(d.clouds * d.m * d.k * d.h * d.c, d.clouds, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    std::vector<int32_t> js(d.h);
    std::vector<float*> rows(d.h);
    for (int64_t b = lo; b < hi; ++b) {
      float* gf = GF + b * d.n * d.c;
      std::memset(gf, 0, sizeof(float) * d.n * d.c);
      for (int64_t i = 0; i < d.m; ++i) {
        const int64_t it = b * d.m + i;
        const float* inf = I + it * d.k * d.h;
        const int32_t* nb = J + it * d.h;
        const float* g = G + it * d.k * d.c;
        int nj = 0;
        for (int64_t j = 0; j < d.h; ++j) {
          const int32_t row = nb[j];
          if (row < 0 || row >= d.n) continue;
          bool any = false;
          for (int64_t q = 0; q < d.k; ++q) any |= inf[q * d.h + j] != 0.0f;
          if (any) {
            js[nj] = static_cast<int32_t>(j);
            rows[nj++] = gf + row * d.c;
          }
        }
        int64_t c0 = 0;
        for (; c0 + kLanes <= d.c; c0 += kLanes) BackwardLanes<V8, kLanes>(inf, d.k, d.h, js.data(), rows.data(), nj, g, c0, d.c);
        for (; c0 < d.c; ++c0) BackwardLanes<float, 1>(inf, d.k, d.h, js.data(), rows.data(), nj, g, c0, d.c);
      }
    }
  });
  return ffi::Error::Success();
}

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
      for (int64_t q = 0; q < c; ++q) {
        bo[q] = -std::numeric_limits<float>::infinity();
        ro[q] = -1;
      }
      const int32_t* nb = J + it * h;
      for (int64_t j = 0; j < h; ++j) {
        const int32_t row = nb[j];
        if (row < 0 || row >= n) continue;
        const float* f = F + (b * n + row) * c;
        for (int64_t q = 0; q < c; ++q) {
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

// The gradient of the structure embedding's table lookups (psreg_jax/model/embedding.py, table mode,
// max over angles; the forward runs in XLA, which fuses its gathers well):
//   out[e, :] = lerp(table_d, pos_d[e]) + max_m lerp(table_a, pos_a[e, m])      (first maximum per channel)
//   lerp(t, p) = t[i] (1 - f) + t[i + 1] f,  i = min(floor(p), T - 2),  f = p - i,  p already in [0, T - 1]
// Shapes: table_d / table_a [L..., T, D], pos_d [L..., E], pos_a [L..., E, A] -> out [L..., E, D].
inline void Lerp(float p, int64_t t, int64_t* i, float* f) {
  int64_t k = static_cast<int64_t>(p);
  if (k > t - 2) k = t - 2;
  if (k < 0) k = 0;
  *i = k;
  *f = p - static_cast<float>(k);
}

struct LookupDims {
  int64_t groups, t, d, e, a;
};

ffi::Error LookupDimsOf(ffi::Buffer<ffi::F32>& table_d, ffi::Buffer<ffi::F32>& pos_d, ffi::Buffer<ffi::F32>& pos_a,
                        LookupDims* out) {
  auto dt = table_d.dimensions();
  auto dd = pos_d.dimensions();
  auto da = pos_a.dimensions();
  if (dt.size() < 2 || dd.size() != dt.size() - 1 || da.size() != dt.size()) {
    return ffi::Error::InvalidArgument("embedding lookup: tables [..., T, D], pos_d [..., E], pos_a [..., E, A]");
  }
  const int64_t r = dt.size();
  out->t = dt[r - 2];
  out->d = dt[r - 1];
  out->e = dd[r - 2];
  out->a = da[r - 1];
  out->groups = 1;
  for (int64_t i = 0; i < r - 2; ++i) out->groups *= dt[i];
  if (out->t < 2 || da[r - 2] != out->e) return ffi::Error::InvalidArgument("embedding lookup: bad table or position shape");
  return ffi::Error::Success();
}

// gradients of both tables; each chunk owns a range of channels of every table (no races)
ffi::Error LookupBackward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> table_a, ffi::Buffer<ffi::F32> pos_d,
                          ffi::Buffer<ffi::F32> pos_a, ffi::Buffer<ffi::F32> g, ffi::ResultBuffer<ffi::F32> g_table_d,
                          ffi::ResultBuffer<ffi::F32> g_table_a) {
  LookupDims n;
  if (auto e = LookupDimsOf(table_a, pos_d, pos_a, &n); e.failure()) return e;
  const float* TA = table_a.typed_data();
  const float* PD = pos_d.typed_data();
  const float* PA = pos_a.typed_data();
  const float* G = g.typed_data();
  float* GD = g_table_d->typed_data();
  float* GA = g_table_a->typed_data();
  const int64_t blocks = (n.d + kLanes - 1) / kLanes;
  ParallelFor(pool, blocks, NumChunks(n.groups * n.e * n.d * (n.a + 1) * 4, blocks, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    const int64_t c_lo = lo * kLanes, c_hi = std::min(n.d, hi * kLanes);
    std::vector<int64_t> ia(n.a);
    std::vector<float> fa(n.a);
    for (int64_t grp = 0; grp < n.groups; ++grp) {
      const float* ta = TA + grp * n.t * n.d;
      float* gd = GD + grp * n.t * n.d;
      float* ga = GA + grp * n.t * n.d;
      for (int64_t row = 0; row < n.t; ++row) {
        std::memset(gd + row * n.d + c_lo, 0, sizeof(float) * (c_hi - c_lo));
        std::memset(ga + row * n.d + c_lo, 0, sizeof(float) * (c_hi - c_lo));
      }
      for (int64_t e = 0; e < n.e; ++e) {
        const int64_t it = grp * n.e + e;
        int64_t id;
        float fd;
        Lerp(PD[it], n.t, &id, &fd);
        for (int64_t m = 0; m < n.a; ++m) Lerp(PA[it * n.a + m], n.t, &ia[m], &fa[m]);
        const float* gg = G + it * n.d;
        int64_t c = c_lo;
        for (; c + kLanes <= c_hi; c += kLanes) {
          const V8 gc = Load<V8>(gg + c);
          float* d0 = gd + id * n.d + c;
          Store<V8>(d0, Load<V8>(d0) + gc * (1.0f - fd));
          Store<V8>(d0 + n.d, Load<V8>(d0 + n.d) + gc * fd);
          // the first maximum over angles, per channel, as the forward took it
          V8 best = Load<V8>(ta + ia[0] * n.d + c) * (1.0f - fa[0]) + Load<V8>(ta + (ia[0] + 1) * n.d + c) * fa[0];
          V8 arg = {};
          for (int64_t m = 1; m < n.a; ++m) {
            const V8 cand = Load<V8>(ta + ia[m] * n.d + c) * (1.0f - fa[m]) + Load<V8>(ta + (ia[m] + 1) * n.d + c) * fa[m];
            const auto gt = cand > best;
            best = gt ? cand : best;
            arg = gt ? V8{} + static_cast<float>(m) : arg;
          }
          for (int64_t m = 0; m < n.a; ++m) {
            const V8 gm = (arg == static_cast<float>(m)) ? gc : V8{};
            float* a0 = ga + ia[m] * n.d + c;
            Store<V8>(a0, Load<V8>(a0) + gm * (1.0f - fa[m]));
            Store<V8>(a0 + n.d, Load<V8>(a0 + n.d) + gm * fa[m]);
          }
        }
        for (; c < c_hi; ++c) {
          const float gc = gg[c];
          gd[id * n.d + c] += gc * (1.0f - fd);
          gd[(id + 1) * n.d + c] += gc * fd;
          int64_t arg = 0;
          float best = ta[ia[0] * n.d + c] * (1.0f - fa[0]) + ta[(ia[0] + 1) * n.d + c] * fa[0];
          for (int64_t m = 1; m < n.a; ++m) {
            const float cand = ta[ia[m] * n.d + c] * (1.0f - fa[m]) + ta[(ia[m] + 1) * n.d + c] * fa[m];
            if (cand > best) {
              best = cand;
              arg = m;
            }
          }
          ga[ia[arg] * n.d + c] += gc * (1.0f - fa[arg]);
          ga[(ia[arg] + 1) * n.d + c] += gc * fa[arg];
        }
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregKpconvWeightingForward, WeightingForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregKpconvWeightingBackward, WeightingBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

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

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregEmbeddingLookupBackward, LookupBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
