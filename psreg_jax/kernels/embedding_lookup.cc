// The structure embedding's lookup gradient on CPU, as an XLA FFI custom call
// (see psreg_jax/kernels/__init__.py).

#include "common.h"

namespace {

using namespace psreg;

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

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PsregEmbeddingLookupBackward, LookupBackward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
