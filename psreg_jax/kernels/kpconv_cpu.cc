// KPConv's influence and neighbour weighting, the strided blocks' max pool and the structure
// embedding's lookup gradient on CPU, as XLA FFI custom calls (see psreg_jax/kernels/__init__.py).
//
//   infl[b, m, k, h]  = max(1 - |s[b, nbr[b, m, h]] - q[b, m] - kp[b, k]| / sigma, 0)   (never stored)
//   forward:  out[b, m, k, :]  = sum_h infl[b, m, k, h] * feats[b, nbr[b, m, h], :]
//   backward: g_feats[b, n, :] = sum_{(m, h): nbr[b, m, h] = n} sum_k infl[b, m, k, h] * g_out[b, m, k, :]
//
// Shapes: q [B..., M, 3], s [B..., N, 3], nbr [B..., M, H] int32, kp [B..., K, 3], feats [B..., N, C],
// out / g_out [B..., M, K, C], all float32 but nbr; the leading axes B... are flattened into one.
// Why a kernel: XLA:CPU runs the weighting as B*M tiny [K, H] x [H, C] products (~1-8 GFLOP/s
// here) and its gradient as tiny products, transposes and a scatter-add, and it materialises the
// [M, K, H] influence; the linear influence is also mostly zero (a neighbour lies within sigma of
// a few of the K kernel points), which only a loop can skip. Indices outside [0, N) (the shadow
// index N) gather and receive nothing.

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

// KPConv's linear influence computed in place from the points, so the [M, K, H] influence never
// exists in memory (XLA spent more on building it than the kernels spend on the weighting):
//   buf[q, j] = max(1 - |(s[nbr[j]] - x) - kp[q]| / sigma, 0)      (row stride hp = H rounded up to 8)
// in the XLA formulation's order of operations (psreg_jax/model/kpconv.py), the inner loop over
// neighbours vectorised; out-of-range rows sit far away (no influence). js: the neighbours with
// any influence, rows: their rows; returns their count.
constexpr float kFar = 1e6f;
inline int InfluenceColumns(const float* x, const float* s, const int32_t* nb, const float* kp, int64_t k,
                            int64_t h, int64_t hp, int64_t n, float sigma, float* rel, float* buf, float* any,
                            int32_t* js) {
  float* rx = rel;
  float* ry = rel + hp;
  float* rz = rel + 2 * hp;
  for (int64_t j = 0; j < hp; ++j) {
    const int32_t row = j < h ? nb[j] : -1;
    const bool ok = row >= 0 && row < n;
    rx[j] = ok ? s[row * 3] - x[0] : kFar;
    ry[j] = ok ? s[row * 3 + 1] - x[1] : kFar;
    rz[j] = ok ? s[row * 3 + 2] - x[2] : kFar;
    any[j] = 0.0f;
  }
  for (int64_t q = 0; q < k; ++q) {
    const float kx = kp[q * 3], ky = kp[q * 3 + 1], kz = kp[q * 3 + 2];
    float* w = buf + q * hp;
    for (int64_t j = 0; j < hp; ++j) {
      const float dx = rx[j] - kx, dy = ry[j] - ky, dz = rz[j] - kz;
      const float v = std::max(1.0f - std::sqrt(dx * dx + dy * dy + dz * dz) / sigma, 0.0f);
      w[j] = v;
      any[j] = std::max(any[j], v);
    }
  }
  int nj = 0;
  for (int64_t j = 0; j < h; ++j) {
    if (any[j] > 0.0f) js[nj++] = static_cast<int32_t>(j);
  }
  return nj;
}

struct PointDims {
  int64_t clouds, m, k, h, n, c;
};

// q [.., M, 3], s [.., N, 3], nbr [.., M, H], kp [.., K, 3], feats / g_feats [.., N, C]
ffi::Error PointDimsOf(ffi::Buffer<ffi::F32>& q, ffi::Buffer<ffi::F32>& s, ffi::Buffer<ffi::S32>& nbr,
                       ffi::Buffer<ffi::F32>& kp, ffi::Span<const int64_t> df, PointDims* d) {
  auto dq = q.dimensions(), ds = s.dimensions(), dn = nbr.dimensions(), dk = kp.dimensions();
  const size_t r = dn.size();
  if (r < 2 || dq.size() != r || ds.size() != r || dk.size() != r || df.size() != r || dq[r - 1] != 3 ||
      ds[r - 1] != 3 || dk[r - 1] != 3) {
    return ffi::Error::InvalidArgument("kpconv: q [..., M, 3], s [..., N, 3], nbr [..., M, H], kp [..., K, 3], feats [..., N, C]");
  }
  d->clouds = 1;
  for (size_t i = 0; i + 2 < r; ++i) {
    if (dq[i] != dn[i] || ds[i] != dn[i] || dk[i] != dn[i] || df[i] != dn[i]) {
      return ffi::Error::InvalidArgument("kpconv: leading axes differ");
    }
    d->clouds *= dn[i];
  }
  d->m = dn[r - 2];
  d->h = dn[r - 1];
  d->k = dk[r - 2];
  d->n = ds[r - 2];
  d->c = df[r - 1];
  if (dq[r - 2] != d->m || df[r - 2] != d->n) return ffi::Error::InvalidArgument("kpconv: M or N differ between arguments");
  return ffi::Error::Success();
}

//   out[b, m, k, :] = sum_h infl[b, m, k, h] * feats[b, nbr[b, m, h], :]
ffi::Error PointWeightingForward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> s,
                                 ffi::Buffer<ffi::S32> nbr, ffi::Buffer<ffi::F32> kp, ffi::Buffer<ffi::F32> feats,
                                 float sigma, ffi::ResultBuffer<ffi::F32> out) {
  PointDims d;
  if (auto e = PointDimsOf(q, s, nbr, kp, feats.dimensions(), &d); e.failure()) return e;
  const float *Q = q.typed_data(), *S = s.typed_data(), *KP = kp.typed_data(), *F = feats.typed_data();
  const int32_t* J = nbr.typed_data();
  float* O = out->typed_data();
  const int64_t items = d.clouds * d.m;
  ParallelFor(pool, items, NumChunks(items * d.k * d.h * (d.c + 8), items, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    const int64_t hp = (d.h + kLanes - 1) / kLanes * kLanes;
    std::vector<float> rel(3 * hp), buf(d.k * hp), any(hp);
    std::vector<int32_t> js(d.h);
    std::vector<const float*> rows(d.h);
    for (int64_t it = lo; it < hi; ++it) {
      const int64_t b = it / d.m;
      const int32_t* nb = J + it * d.h;
      float* o = O + it * d.k * d.c;
      const int nj = InfluenceColumns(Q + it * 3, S + b * d.n * 3, nb, KP + b * d.k * 3, d.k, d.h, hp, d.n, sigma,
                                      rel.data(), buf.data(), any.data(), js.data());
      for (int t = 0; t < nj; ++t) rows[t] = F + (b * d.n + nb[js[t]]) * d.c;
      int64_t c0 = 0;
      for (; c0 + kLanes <= d.c; c0 += kLanes) ForwardLanes<V8, kLanes>(buf.data(), d.k, hp, js.data(), rows.data(), nj, c0, d.c, o);
      for (; c0 < d.c; ++c0) ForwardLanes<float, 1>(buf.data(), d.k, hp, js.data(), rows.data(), nj, c0, d.c, o);
    }
  });
  return ffi::Error::Success();
}

//   g_feats[b, n, :] = sum_{(m, h): nbr[b, m, h] = n} sum_k infl[b, m, k, h] * g_out[b, m, k, :]
ffi::Error PointWeightingBackward(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> s,
                                  ffi::Buffer<ffi::S32> nbr, ffi::Buffer<ffi::F32> kp, ffi::Buffer<ffi::F32> g_out,
                                  float sigma, ffi::ResultBuffer<ffi::F32> g_feats) {
  PointDims d;
  if (auto e = PointDimsOf(q, s, nbr, kp, g_feats->dimensions(), &d); e.failure()) return e;
  const float *Q = q.typed_data(), *S = s.typed_data(), *KP = kp.typed_data(), *G = g_out.typed_data();
  const int32_t* J = nbr.typed_data();
  float* GF = g_feats->typed_data();
  // one cloud per thread: every row a cloud's neighbours reach belongs to that cloud, so no races
  ParallelFor(pool, d.clouds, NumChunks(d.clouds * d.m * d.k * d.h * (d.c + 8), d.clouds, pool.num_threads()), [&](int64_t lo, int64_t hi) {
    const int64_t hp = (d.h + kLanes - 1) / kLanes * kLanes;
    std::vector<float> rel(3 * hp), buf(d.k * hp), any(hp);
    std::vector<int32_t> js(d.h);
    std::vector<float*> rows(d.h);
    for (int64_t b = lo; b < hi; ++b) {
      float* gf = GF + b * d.n * d.c;
      std::memset(gf, 0, sizeof(float) * d.n * d.c);
      for (int64_t i = 0; i < d.m; ++i) {
        const int64_t it = b * d.m + i;
        const int32_t* nb = J + it * d.h;
        const int nj = InfluenceColumns(Q + it * 3, S + b * d.n * 3, nb, KP + b * d.k * 3, d.k, d.h, hp, d.n, sigma,
                                        rel.data(), buf.data(), any.data(), js.data());
        for (int t = 0; t < nj; ++t) rows[t] = gf + nb[js[t]] * d.c;
        const float* g = G + it * d.k * d.c;
        int64_t c0 = 0;
        for (; c0 + kLanes <= d.c; c0 += kLanes) BackwardLanes<V8, kLanes>(buf.data(), d.k, hp, js.data(), rows.data(), nj, g, c0, d.c);
        for (; c0 < d.c; ++c0) BackwardLanes<float, 1>(buf.data(), d.k, hp, js.data(), rows.data(), nj, g, c0, d.c);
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
        const float* gg = G + it * n.d;
        // entries of padded superpoints (and masked keys) get an exactly zero gradient: skipping
        // them adds nothing but +-0 (a NaN is != 0 and still propagates)
        bool nonzero = false;
        for (int64_t c = c_lo; c < c_hi && !nonzero; ++c) nonzero = gg[c] != 0.0f;
        if (!nonzero) continue;
        int64_t id;
        float fd;
        Lerp(PD[it], n.t, &id, &fd);
        for (int64_t m = 0; m < n.a; ++m) Lerp(PA[it * n.a + m], n.t, &ia[m], &fa[m]);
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregKpconvPointWeightingForward, PointWeightingForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("sigma")
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregKpconvPointWeightingBackward, PointWeightingBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Attr<float>("sigma")
                                  .Ret<ffi::Buffer<ffi::F32>>());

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
