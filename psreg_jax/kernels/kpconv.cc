// KPConv's influence and neighbour weighting on CPU, forward and backward, as XLA FFI custom calls
// (see psreg_jax/kernels/__init__.py).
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

#include "common.h"

namespace {

using namespace psreg;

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

}  // namespace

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
