// One coloured Gauss-Seidel sweep of the cloth constraints (stretch, shear, isometric bend) per
// scene, with the scene's dx (and x0 where it fits) held in shared memory through the whole sweep:
// the XLA FFI handler behind vhr_jax/sim/cuda_sweep.py (SolverConfig.color_update="cuda"), the
// projection of vhr_jax/sim/gs_kernel.py for a substep's only iteration (multipliers start at zero
// and are not returned).
//
// The Pallas (Triton) kernel of gs_kernel.py gathers every particle of every row from global
// memory (L1 / L2) because Triton cannot gather from a scratch buffer; here a block of threads
// is one scene: it loads the scene's particles into shared memory once, projects every colour of
// every kind with a barrier between colours (rows of one colour share no particle), and writes dx
// back once. A row reads each of its particles once (x0 and dx into registers) and writes each
// particle's dx once; its constraint data are read before its mask is looked at, so the loads of
// a row go out together (padding rows point at particle 0 and store nothing).
//
// A particle in shared memory is three packed floats (12 bytes; one 16-byte float4 a particle,
// tried on an H100, was no faster where two scenes fit an SM either way and slower where it left
// room for one). The `layout` attribute says what is held: x0 beside dx (kLayoutShared: 24 bytes a
// particle, 111 KB for the 4,638-particle gown, two gowns to an H100 SM), dx alone with x0 read
// where it lies in global memory through the read-only cache (kLayoutGlobal), or the positions
// y = x0 + dx alone (kLayoutPositions: 12 bytes a particle and no x0 read until the end, where the
// result dx_in + (y - (x0 + dx_in)) is written; a row's relative coordinates are then y_b - y_a,
// rounded at the positions' magnitude after each correction where the other layouts round dx).
//
// Inputs, in order (the layout of gs_kernel.Packed, per kind stretch, shear, bend): idx (arity, R)
// int32, w (arity, R), rest (R,), compliance (R,), aux (n_aux, R), mask (R,) int32; then x0 and dx
// (P, 3) float32; then each kind's extents (K,) int32 (a colour's rows up to its last unmasked one:
// the rows past it are not visited). Each input may carry leading batch dimensions (jax.ffi's
// vmap_method="expand_dims"): size-1 ones (shared by every scene, as a cloth's constraints are) or
// the scenes' (read per scene). Output: dx (P, 3) per scene. Attributes: the colour count of each
// kind, alpha_scale = 1 / h^2, threads a scene, layout, group (scenes a block: a block of group x
// threads holds `group` scenes side by side, stepping through the colours together). (A thread
// taking two of its rows of a colour at once, their loads in flight together, was tried on an H100:
// 1.27-1.35x slower, its registers spilling under the 1,024-thread launch bounds; a thread loading
// its next row's data one row ahead, across the colours' barriers, 1.10-1.16x slower.)
//
// A second handler (VhrXpbdSweepPairs, cuda_sweep.sweep_pairs) runs cloth self-collision over the
// frame's pair list after the sweep in the same kernel (PairList below): extra inputs w (P,), pi,
// pj (M,) int32 and count (1,) int32 between dx and the extents, extra attributes distance, mu_s
// and mu_k; results dx, the stale-overlap shift (P, 3) and two scratch buffers.
//
// More kernels of the CUDA path live here: the frame's self-collision pair search (VhrPairSearch, a
// block a scene), a substep's contacts with the rigid geoms followed by the substep's end
// (VhrContactEnd, a thread a particle; VhrContacts, the contacts alone) and the frame's force labels
// (VhrLabelForces, a block a frame).
//
// Compiled by nvcc for the GPU; compiled as plain C++ (no CUDA) it is the same projection on the
// host, rows one after another (VhrXpbdSweepHost, and the host entries of the other kernels), which
// the tests compare with the XLA forms.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#ifdef __CUDACC__
#include <cuda_runtime.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
#else
#define __host__
#define __device__
#define __forceinline__ inline
#endif

namespace {

constexpr float kTinySq = 1e-20f;  // vhr_jax.safe.TINY_SQ

struct Kind {
  const int32_t* idx;
  const float* w;
  const float* rest;
  const float* comp;
  const float* aux;
  const int32_t* mask;
  int64_t s_idx, s_w, s_rest, s_comp, s_aux, s_mask;  // per-scene strides in elements (0: shared)
  int rows;    // R = colours x padded rows
  int colors;  // K
  int n_aux;
  // (K,) int32: each colour's rows up to its last unmasked one; the rows past it (the colour's
  // padding, and masked rows at its end) change nothing and are not visited.
  const int32_t* extent;
  int64_t s_extent;
};

__host__ __device__ __forceinline__ float safe_div(float num, float den) { return den != 0.0f ? num / den : 0.0f; }

__host__ __device__ __forceinline__ float root(float sq) { return sq > kTinySq ? std::sqrt(sq) : 0.0f; }

__host__ __device__ __forceinline__ float max_of(float a, float b) { return a > b ? a : b; }
__host__ __device__ __forceinline__ float min_of(float a, float b) { return a < b ? a : b; }

struct V3 {
  float x, y, z;
};

__host__ __device__ __forceinline__ V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
__host__ __device__ __forceinline__ V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
__host__ __device__ __forceinline__ V3 operator*(V3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
__host__ __device__ __forceinline__ float dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
__host__ __device__ __forceinline__ V3 vdiv(V3 a, float s) { return {safe_div(a.x, s), safe_div(a.y, s), safe_div(a.z, s)}; }

// 2 (the default): the constraint projections divide and take roots with the GPU's quick forms,
// subnormals flushed (div.approx.ftz, x * rsqrt.approx.ftz(x): within two ulps, where IEEE division
// and sqrt are a dozen dependent instructions each), which shortens every row's dependent chain;
// 1: the same without the flush (__fdividef, rsqrtf: a few fix-up instructions more); 0: IEEE, as
// XLA. On the host all are IEEE. The rows use them, and the contacts with VHR_CONTACT_FAST_MATH
// (not the pair pass or the labels). On an H100, 1,024 scenes a substep, 0 -> 1: 25 x 25 sheets
// 154.2 -> 128.1 us, 50 x 50 496.4 -> 418.9, 100 x 100 1.97 -> 1.74 ms; on an H200, 1 -> 2:
// 120.9 -> 117.1 us, 385.0 -> 371.2, 1.55 -> 1.50 ms (the sweep is bound by each row's chain of
// dependent latencies, not by its bytes: skipping 45 % of a 25 x 25 sheet's rows gained 4 %,
// sharing rows between scenes none).
#ifndef VHR_SWEEP_FAST_MATH
#define VHR_SWEEP_FAST_MATH 2
#endif

#ifdef __CUDA_ARCH__
// The quick forms with subnormals flushed (2: no fix-up instructions around the approximations; a
// row's operands are far from subnormal).
__device__ __forceinline__ float div_ftz(float num, float den) {
  float q;
  asm("div.approx.ftz.f32 %0, %1, %2;" : "=f"(q) : "f"(num), "f"(den));
  return q;
}
__device__ __forceinline__ float rsqrt_ftz(float x) {
  float r;
  asm("rsqrt.approx.ftz.f32 %0, %1;" : "=f"(r) : "f"(x));
  return r;
}
#endif

__host__ __device__ __forceinline__ float quick_div(float num, float den) {
#if defined(__CUDA_ARCH__) && VHR_SWEEP_FAST_MATH == 2
  return den != 0.0f ? div_ftz(num, den) : 0.0f;
#elif defined(__CUDA_ARCH__) && VHR_SWEEP_FAST_MATH
  return den != 0.0f ? __fdividef(num, den) : 0.0f;
#else
  return safe_div(num, den);
#endif
}

#if defined(__CUDA_ARCH__) && VHR_SWEEP_FAST_MATH
// 1 / sqrt(x) in the quick form VHR_SWEEP_FAST_MATH picks (x > 0).
__device__ __forceinline__ float quick_rsqrt(float x) { return VHR_SWEEP_FAST_MATH == 2 ? rsqrt_ftz(x) : rsqrtf(x); }
#endif

__host__ __device__ __forceinline__ float quick_root(float sq) {
#if defined(__CUDA_ARCH__) && VHR_SWEEP_FAST_MATH
  return sq > kTinySq ? sq * quick_rsqrt(sq) : 0.0f;
#else
  return root(sq);
#endif
}

__host__ __device__ __forceinline__ V3 quick_vdiv(V3 a, float s) {
  return {quick_div(a.x, s), quick_div(a.y, s), quick_div(a.z, s)};
}

// A scene's particles in shared memory (or, on the host, a scratch copy): three packed floats a particle.
struct Particles {
  float* s;
  __host__ __device__ __forceinline__ V3 get(int p) const { return {s[3 * p], s[3 * p + 1], s[3 * p + 2]}; }
  __host__ __device__ __forceinline__ void set(int p, V3 v) const {
    s[3 * p] = v.x;
    s[3 * p + 1] = v.y;
    s[3 * p + 2] = v.z;
  }
};

// x0 read where it lies: the scene's (P, 3) input rows (global memory through the read-only cache
// on the GPU).
struct GlobalX0 {
  const float* g;
  __host__ __device__ __forceinline__ V3 get(int p) const {
#ifdef __CUDA_ARCH__
    return {__ldg(g + 3 * p), __ldg(g + 3 * p + 1), __ldg(g + 3 * p + 2)};
#else
    return {g[3 * p], g[3 * p + 1], g[3 * p + 2]};
#endif
  }
};

// x0 of the positions layout: a row's gather of "x0" is zero and of "dx" the positions y = x0 + dx,
// so its relative coordinates (x0_b - x0_a) + (dx_b - dx_a) are y_b - y_a and its corrections move y.
struct Origin {
  __host__ __device__ __forceinline__ V3 get(int) const { return {0.0f, 0.0f, 0.0f}; }
};

// dx of the positions layout where x0 is needed beside it (the self-collision pass): y - x0.
struct Moved {
  Particles y;
  GlobalX0 x0;
  __host__ __device__ __forceinline__ V3 get(int p) const { return y.get(p) - x0.get(p); }
};

// The positions layout's result for particle p: dx_in + (y - (x0 + dx_in)), the sweep's motion added to
// the dx it was given, so a particle no row moved keeps its dx bit for bit (y - x0 would round it at
// x0's magnitude).
__host__ __device__ __forceinline__ V3 moved_by_sweep(const Particles& y, const GlobalX0& x0, const float* dx_in,
                                                      int p) {
  const V3 d = {dx_in[3 * p], dx_in[3 * p + 1], dx_in[3 * p + 2]};
  return d + (y.get(p) - (x0.get(p) + d));
}

// What a sweep holds in shared memory (the `layout` attribute; cuda_sweep.LAYOUTS).
constexpr int kLayoutGlobal = 0, kLayoutShared = 1, kLayoutPositions = 2;

// A row's constraint data, loaded before anything else of the row.
template <int kArity, int kAux>
struct Row {
  int i[kArity];
  float w[kArity];
  float aux[kAux > 0 ? kAux : 1];
  float rest, comp;
  bool active;
};

template <int kArity, int kAux>
__host__ __device__ __forceinline__ Row<kArity, kAux> load_row(const Kind& k, int64_t scene, int row) {
  Row<kArity, kAux> r;
  const int R = k.rows;
  const int32_t* idx = k.idx + scene * k.s_idx;
  const float* w = k.w + scene * k.s_w;
  const float* aux = k.aux + scene * k.s_aux;
  for (int a = 0; a < kArity; ++a) {
    r.i[a] = idx[a * R + row];
    r.w[a] = w[a * R + row];
  }
  for (int a = 0; a < kAux; ++a) r.aux[a] = aux[a * R + row];
  r.rest = k.rest[scene * k.s_rest + row];
  r.comp = k.comp[scene * k.s_comp + row];
  r.active = k.mask[scene * k.s_mask + row] != 0;
  return r;
}

// A row's particles: x0 and dx of each, read once (gather), before its projection (apply) writes
// each particle's dx once (a colour's rows share no particle, so no other thread touches them until
// the barrier).
template <int kArity>
struct Near {
  V3 p[kArity], d[kArity];
};

template <int kArity, int kAux, class X0, class DX>
__host__ __device__ __forceinline__ Near<kArity> gather(const Row<kArity, kAux>& r, const X0& x0, const DX& dx) {
  Near<kArity> q;
  for (int a = 0; a < kArity; ++a) {
    q.p[a] = x0.get(r.i[a]);
    q.d[a] = dx.get(r.i[a]);
  }
  return q;
}

// The projections, in relative coordinates (x0_b - x0_a) + (dx_b - dx_a) as the XLA sweep forms them.
template <class DX>
__host__ __device__ __forceinline__ void apply(const Row<2, 0>& r, const Near<2>& q, float a_scale, const DX& dx) {
  V3 d = (q.p[1] - q.p[0]) + (q.d[1] - q.d[0]);
  float length = quick_root(dot(d, d));
  V3 n = quick_vdiv(d, length);
  float dlam = quick_div(-(length - r.rest), r.w[0] + r.w[1] + r.comp * a_scale);
  if (!r.active) return;
  dx.set(r.i[0], q.d[0] + (n * -1.0f) * r.w[0] * dlam);
  dx.set(r.i[1], q.d[1] + n * r.w[1] * dlam);
}

template <class DX>
__host__ __device__ __forceinline__ void apply(const Row<3, 4>& r, const Near<3>& q, float a_scale, const DX& dx) {
  const float a00 = r.aux[0], a01 = r.aux[1], a10 = r.aux[2], a11 = r.aux[3];
  V3 e1 = (q.p[1] - q.p[0]) + (q.d[1] - q.d[0]), e2 = (q.p[2] - q.p[0]) + (q.d[2] - q.d[0]);
  V3 f1 = e1 * a00 + e2 * a10;
  V3 f2 = e1 * a01 + e2 * a11;
  float n1 = quick_root(dot(f1, f1)), n2 = quick_root(dot(f2, f2));
  float inv12 = quick_div(1.0f, n1 * n2);
  float c = dot(f1, f2) * inv12;
  float s1 = quick_div(c, n1 * n1), s2 = quick_div(c, n2 * n2);
  V3 g1 = f2 * inv12 - f1 * s1;
  V3 g2 = f1 * inv12 - f2 * s2;
  V3 ge1 = g1 * a00 + g2 * a01;
  V3 ge2 = g1 * a10 + g2 * a11;
  V3 g0 = (ge1 + ge2) * -1.0f;
  float denom = r.w[0] * dot(g0, g0) + r.w[1] * dot(ge1, ge1) + r.w[2] * dot(ge2, ge2) + r.comp * a_scale;
  float dlam = quick_div(-(c - r.rest), denom);
  if (!r.active) return;
  dx.set(r.i[0], q.d[0] + g0 * r.w[0] * dlam);
  dx.set(r.i[1], q.d[1] + ge1 * r.w[1] * dlam);
  dx.set(r.i[2], q.d[2] + ge2 * r.w[2] * dlam);
}

template <class DX>
__host__ __device__ __forceinline__ void apply(const Row<4, 4>& r, const Near<4>& q, float a_scale, const DX& dx) {
  const float* kw = r.aux;
  V3 c = ((q.p[1] - q.p[0]) + (q.d[1] - q.d[0])) * kw[1] + ((q.p[2] - q.p[0]) + (q.d[2] - q.d[0])) * kw[2];
  c = c + ((q.p[3] - q.p[0]) + (q.d[3] - q.d[0])) * kw[3];
  float denom = r.w[0] * kw[0] * kw[0] + r.w[1] * kw[1] * kw[1] + r.w[2] * kw[2] * kw[2] + r.w[3] * kw[3] * kw[3] +
                r.comp * a_scale;
  V3 dlam = {quick_div(-c.x, denom), quick_div(-c.y, denom), quick_div(-c.z, denom)};
  if (!r.active) return;
  for (int a = 0; a < 4; ++a) dx.set(r.i[a], q.d[a] + dlam * (r.w[a] * kw[a]));
}

// The row layout of kind T (0 stretch, 1 shear, 2 bend): arity and aux rows.
template <int T>
struct KindShape;
template <>
struct KindShape<0> {
  static constexpr int kArity = 2, kAux = 0;
};
template <>
struct KindShape<1> {
  static constexpr int kArity = 3, kAux = 4;
};
template <>
struct KindShape<2> {
  static constexpr int kArity = 4, kAux = 4;
};

// Every colour of kind T, a barrier after each (this colour's corrections before the next colour's
// reads); `step` rows apart per thread (the block's threads), from `first`. kFold: each row is projected
// for `fold` scenes whose rows are the same, their particles `stride` floats apart from dx's
// (VHR_SWEEP_FOLD), so a block's scenes load each row once between them.
template <int T, bool kFold = false, class X0, class DX>
__host__ __device__ __forceinline__ void kind_pass(const Kind& k, int64_t scene, int first, int step, float a_scale,
                                                   const X0& x0, const DX& dx, int fold = 1, int stride = 0) {
  using S = KindShape<T>;
  using R = Row<S::kArity, S::kAux>;
  const int padded = k.rows / k.colors;
  const int32_t* extent = k.extent + scene * k.s_extent;
  // Colour c's rows that may change something: up to its extent (never past its padded rows).
  auto bound = [&](int c) {
    const int e = extent[c];
    return e < padded ? e : padded;
  };
  int end = bound(0);
  for (int c = 0; c < k.colors; ++c) {
    const int end_next = c + 1 < k.colors ? bound(c + 1) : 0;  // loaded while this colour projects
    for (int r = first; r < end; r += step) {
      const R row = load_row<S::kArity, S::kAux>(k, scene, c * padded + r);
      if constexpr (kFold) {
        for (int g = 0; g < fold; ++g) {
          const Particles y{dx.s + stride * g};
          apply(row, gather(row, x0, y), a_scale, y);
        }
      } else {
        apply(row, gather(row, x0, dx), a_scale, dx);
      }
    }
#ifdef __CUDA_ARCH__
    __syncthreads();
#endif
    end = end_next;
  }
}

template <class X0, class DX>
__host__ __device__ __forceinline__ void all_kinds(const Kind* kinds, int64_t scene, int first, int step,
                                                   float a_scale, const X0& x0, const DX& dx) {
  kind_pass<0>(kinds[0], scene, first, step, a_scale, x0, dx);
  kind_pass<1>(kinds[1], scene, first, step, a_scale, x0, dx);
  kind_pass<2>(kinds[2], scene, first, step, a_scale, x0, dx);
}

// Cloth self-collision over a frame's pair list (xpbd._solve_self_collision_pairs, the pass of
// vhr_jax/sim/pair_kernel.py) after the sweep, on the sweep's dx: a count pass (each particle's
// touching pairs), then each touching pair's velocity-changing correction and stale-overlap shift
// added to both ends, every pair computed from the dx the sweep left (Jacobi over the pairs). The
// sums are the XLA form's in another order; n, vel and shift are one scene's (P,), (P, 3), (P, 3),
// zero before the passes (global memory on the GPU, summed by atomics).
struct PairList {
  const int32_t* pi;
  const int32_t* pj;
  const int32_t* count;
  const float* w;
  int64_t s_pi, s_pj, s_count, s_w;  // per-scene strides in elements (0: shared)
  int capacity;                      // M, the list's slots
  float distance, mu_s, mu_k;
  float* n;
  float* vel;
  float* shift;
};

__host__ __device__ __forceinline__ void accumulate(float* at, float v) {
#ifdef __CUDA_ARCH__
  atomicAdd(at, v);
#else
  *at += v;
#endif
}

// A value the block's threads summed by atomics (read from L2, past any stale L1 line).
__host__ __device__ __forceinline__ float summed(const float* at) {
#ifdef __CUDA_ARCH__
  return __ldcg(at);
#else
  return *at;
#endif
}

struct PairGeometry {
  int a, b;
  V3 rel, d;
  float length, c_end, c_start;
  bool active;
};

template <class X0, class DX>
__host__ __device__ __forceinline__ PairGeometry pair_geometry(const PairList& L, int64_t scene, int row, int P,
                                                               const X0& x0, const DX& dx) {
  PairGeometry g;
  int a = L.pi[scene * L.s_pi + row], b = L.pj[scene * L.s_pj + row];
  const bool valid = a >= 0 && a < P && b >= 0 && b < P;  // the list is padded with the sentinel P
  g.a = valid ? a : 0;
  g.b = valid ? b : 0;
  V3 d0 = x0.get(g.a) - x0.get(g.b);
  g.rel = dx.get(g.a) - dx.get(g.b);
  g.d = d0 + g.rel;
  g.length = root(dot(g.d, g.d));
  g.c_end = g.length - L.distance;
  g.c_start = root(dot(d0, d0)) - L.distance;
  g.active = valid && g.c_end < 0.0f;
  return g;
}

template <class X0, class DX>
__host__ __device__ __forceinline__ void pair_passes(const PairList& L, int64_t scene, int first, int step, int P,
                                                     const X0& x0, const DX& dx) {
  const int listed = L.count[scene * L.s_count];
  const int count = listed < L.capacity ? listed : L.capacity;
  float* n = L.n + scene * P;
  float* vel = L.vel + scene * 3 * P;
  float* shift = L.shift + scene * 3 * P;
  const float* w = L.w + scene * L.s_w;
  for (int r = first; r < count; r += step) {
    PairGeometry g = pair_geometry(L, scene, r, P, x0, dx);
    if (!g.active) continue;
    accumulate(n + g.a, 1.0f);
    accumulate(n + g.b, 1.0f);
  }
#ifdef __CUDA_ARCH__
  __syncthreads();  // every count before any share is read
#endif
  for (int r = first; r < count; r += step) {
    PairGeometry g = pair_geometry(L, scene, r, P, x0, dx);
    if (!g.active) continue;
    const float scale = 1.0f / max_of(max_of(summed(n + g.a), summed(n + g.b)), 1.0f);
    const float wa = w[g.a], wb = w[g.b];
    const float share_a = safe_div(wa, wa + wb) * scale, share_b = safe_div(wb, wa + wb) * scale;
    // The pair response (xpbd._pair_response).
    const float push = -g.c_end;
    const float stale = min_of(max_of(-g.c_start, 0.0f), push);
    const V3 nrm = vdiv(g.d, g.length);  // safe_normalize: 0 at |d| ~ 0
    const V3 slip = g.rel - nrm * dot(g.rel, nrm);
    const float slip_len = root(dot(slip, slip));
    const float cancel = slip_len < L.mu_s * push ? slip_len : min_of(L.mu_k * push, slip_len);
    const float ratio = safe_div(cancel, slip_len);
    const V3 move = nrm * (push - stale) + slip * -ratio;
    const V3 shifted = nrm * stale;
    const float m[3] = {move.x, move.y, move.z}, sh[3] = {shifted.x, shifted.y, shifted.z};
    for (int c = 0; c < 3; ++c) {
      accumulate(vel + 3 * g.a + c, share_a * m[c]);
      accumulate(vel + 3 * g.b + c, -share_b * m[c]);
      accumulate(shift + 3 * g.a + c, share_a * sh[c]);
      accumulate(shift + 3 * g.b + c, -share_b * sh[c]);
    }
  }
#ifdef __CUDA_ARCH__
  __syncthreads();  // every pair's correction summed before dx takes them
#endif
}

// ---- The frame's self-collision pair search (cuda_sweep.find_pairs) ----
//
// neighbors.neighbor_pairs for one scene in one block, every structure in shared memory: the
// cloud's corner (a block min), each valid particle's cell and hash bucket (the Teschner hash of
// neighbors._cell_hash), a counting sort of the particles by bucket (occupancies by atomics, a
// block scan, a scatter, then each bucket's particles put in index order, so the table is
// neighbors._grid's stable sort), then two passes of the half-shell search: one counts each
// particle's pairs, a block scan places them, the second writes them. The same list as the XLA
// search, slot for slot: the pairs grouped by the end that found them in index order, each
// particle's in candidate order (its 14 buckets in neighbors._HALF_OFFSETS order, a bucket hashed
// to twice read once, at most cell_capacity particles a bucket, at most candidate_capacity in
// all), pi = min and pj = max of the two ends, the sentinel P past them; the same statistics
// (pairs found, most a particle found, fullest bucket, most candidates a particle read). The
// float tests are the XLA form's operations, unfused: cell = floor((x - corner) * inv_cell),
// |d|^2 = (dx dx + dy dy) + dz dz against radius^2 and, at rest, exclusion_radius^2.

struct Search {
  int particles;      // P
  int capacity;       // M, pair slots
  int per_particle;   // pairs one particle may keep
  int cell_capacity;  // C, particles read a bucket
  int table_size;     // T, buckets
  int limit;          // candidates read a particle (candidate_capacity, or no limit)
  float inv_cell, r2, excl2;
  bool has_rest;
};

// Where a block's search keeps its scene: float4 table[P] (position, index bits) in bucket order,
// int end[T] (after the sort: one past each bucket's last slot), int count[P] (pairs a particle
// keeps, then where its first goes), int scan[threads + 1], float corner[3], int stats[4].
struct SearchScratch {
  float* table;  // (P, 4)
  int* end;
  int* count;
  int* scan;
  float* corner;
  int* stats;  // pairs found, most a particle found, fullest bucket, most candidates read
};

constexpr uint32_t kPrimes[3] = {73856093u, 19349663u, 83492791u};  // neighbors._PRIMES

__host__ __device__ __forceinline__ float mul_rn(float a, float b) {
#ifdef __CUDA_ARCH__
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
__host__ __device__ __forceinline__ float add_rn(float a, float b) {
#ifdef __CUDA_ARCH__
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}
__host__ __device__ __forceinline__ float sub_rn(float a, float b) {
#ifdef __CUDA_ARCH__
  return __fsub_rn(a, b);
#else
  return a - b;
#endif
}

__host__ __device__ __forceinline__ float norm_sq(V3 d) {
  return add_rn(add_rn(mul_rn(d.x, d.x), mul_rn(d.y, d.y)), mul_rn(d.z, d.z));
}

struct Cell {
  int c[3];
};

__host__ __device__ __forceinline__ Cell cell_of(V3 x, const float* corner, float inv_cell) {
  return {{static_cast<int>(floorf(mul_rn(sub_rn(x.x, corner[0]), inv_cell))),
           static_cast<int>(floorf(mul_rn(sub_rn(x.y, corner[1]), inv_cell))),
           static_cast<int>(floorf(mul_rn(sub_rn(x.z, corner[2]), inv_cell)))}};
}

__host__ __device__ __forceinline__ int bucket_of(int cx, int cy, int cz, int table_size) {
  const uint32_t h = (static_cast<uint32_t>(cx) * kPrimes[0]) ^ (static_cast<uint32_t>(cy) * kPrimes[1]) ^
                     (static_cast<uint32_t>(cz) * kPrimes[2]);
  return static_cast<int>(h % static_cast<uint32_t>(table_size));
}

__host__ __device__ __forceinline__ int add_int(int* at, int v) {
#ifdef __CUDA_ARCH__
  return atomicAdd(at, v);
#else
  const int old = *at;
  *at += v;
  return old;
#endif
}

__host__ __device__ __forceinline__ void max_int(int* at, int v) {
#ifdef __CUDA_ARCH__
  atomicMax(at, v);
#else
  if (v > *at) *at = v;
#endif
}

__host__ __device__ __forceinline__ void block_sync() {
#ifdef __CUDA_ARCH__
  __syncthreads();
#endif
}

// Replaces a[0, n) by its exclusive running sum and returns the sum: each of the block's `step`
// threads sums a chunk, warp 0 scans the chunk sums (scan[step] the total), each thread rescans its
// chunk. On the host (one thread) a plain running sum. Ends with a barrier.
__host__ __device__ __forceinline__ int block_exclusive_scan(int* a, int n, int* scan, int tid, int step) {
  const int chunk = (n + step - 1) / step;
  const int lo = tid * chunk < n ? tid * chunk : n;
  const int hi = lo + chunk < n ? lo + chunk : n;
  int sum = 0;
  for (int k = lo; k < hi; ++k) sum += a[k];
  scan[tid] = sum;
  block_sync();
#ifdef __CUDA_ARCH__
  if (tid < 32) {
    const int per = (step + 31) / 32;
    const int first = tid * per < step ? tid * per : step;
    const int last = first + per < step ? first + per : step;
    int mine = 0;
    for (int k = first; k < last; ++k) mine += scan[k];
    int inclusive = mine;
    for (int d = 1; d < 32; d <<= 1) {
      const int v = __shfl_up_sync(0xffffffffu, inclusive, d);
      if (tid >= d) inclusive += v;
    }
    int run = inclusive - mine;
    for (int k = first; k < last; ++k) {
      const int v = scan[k];
      scan[k] = run;
      run += v;
    }
    if (tid == 31) scan[step] = inclusive;
  }
#else
  scan[1] = scan[0];
  scan[0] = 0;
#endif
  block_sync();
  int run = scan[tid];
  for (int k = lo; k < hi; ++k) {
    const int v = a[k];
    a[k] = run;
    run += v;
  }
  const int total = scan[step];
  block_sync();
  return total;
}

__host__ __device__ __forceinline__ float nan_min(float m, float v) { return (v < m || v != v) ? v : m; }

// The cloud's corner (the smallest valid coordinates; 0 where none is finite), as neighbors._grid.
__host__ __device__ __forceinline__ void block_corner(const float* x, const int32_t* mask, int P, float* corner,
                                                      float* scan, int tid, int step) {
  const float inf = INFINITY;
  float m[3] = {inf, inf, inf};
  for (int q = tid; q < P; q += step) {
    if (!mask[q]) continue;
    for (int c = 0; c < 3; ++c) m[c] = nan_min(m[c], x[3 * q + c]);
  }
#ifdef __CUDA_ARCH__
  for (int c = 0; c < 3; ++c) {
    for (int d = 16; d > 0; d >>= 1) m[c] = nan_min(m[c], __shfl_xor_sync(0xffffffffu, m[c], d));
  }
  if ((tid & 31) == 0) {
    for (int c = 0; c < 3; ++c) scan[3 * (tid >> 5) + c] = m[c];
  }
  __syncthreads();
  if (tid == 0) {
    for (int w = 1; w < (step + 31) / 32; ++w) {
      for (int c = 0; c < 3; ++c) m[c] = nan_min(m[c], scan[3 * w + c]);
    }
  }
#endif
  if (tid == 0) {
    for (int c = 0; c < 3; ++c) corner[c] = (m[c] - m[c] == 0.0f) ? m[c] : 0.0f;  // finite
  }
  block_sync();
}

__host__ __device__ __forceinline__ int int_bits(float f) {
#ifdef __CUDA_ARCH__
  return __float_as_int(f);
#else
  int i;
  std::memcpy(&i, &f, sizeof i);
  return i;
#endif
}

__host__ __device__ __forceinline__ float float_bits(int i) {
#ifdef __CUDA_ARCH__
  return __int_as_float(i);
#else
  float f;
  std::memcpy(&f, &i, sizeof f);
  return f;
#endif
}

// The pairs particle i (at xi) finds over its half shell: their number, and (kWrite) the first
// `keep` of them written from slot `first` (slots past the list's capacity dropped). *read: the
// candidates its buckets hold (at most C a bucket, not capped by the limit), as neighbors' count.
template <bool kWrite>
__host__ __device__ __forceinline__ int search_one(const Search& s, const SearchScratch& g, const float* rest, int i,
                                                   V3 xi, int first, int keep, int32_t* pi, int32_t* pj, int* read) {
  const Cell ci = cell_of(xi, g.corner, s.inv_cell);
  V3 ri = {0.0f, 0.0f, 0.0f};
  if (s.has_rest) ri = {rest[3 * i], rest[3 * i + 1], rest[3 * i + 2]};
  int buckets[14];
  int n = 0, held_sum = 0, hits = 0;
  // The cell itself, then the 13 offsets of {-1, 0, 1}^3 after (0, 0, 0) in lexicographic order.
  for (int k = -1; k < 27; ++k) {
    int o[3] = {0, 0, 0};
    if (k >= 0) {
      o[0] = k / 9 - 1;
      o[1] = (k / 3) % 3 - 1;
      o[2] = k % 3 - 1;
      if (9 * o[0] + 3 * o[1] + o[2] <= 0) continue;
    }
    const int b = bucket_of(ci.c[0] + o[0], ci.c[1] + o[1], ci.c[2] + o[2], s.table_size);
    bool seen = false;
    for (int u = 0; u < n; ++u) seen = seen || buckets[u] == b;
    buckets[n++] = b;
    if (seen) continue;
    const int lo = b > 0 ? g.end[b - 1] : 0;
    const int occupancy = g.end[b] - lo;
    const int held = occupancy < s.cell_capacity ? occupancy : s.cell_capacity;
    for (int slot = 0; slot < held && held_sum + slot < s.limit; ++slot) {
      const float* row = g.table + 4 * (lo + slot);
      const V3 xj = {row[0], row[1], row[2]};
      const int j = int_bits(row[3]);
      const Cell cj = cell_of(xj, g.corner, s.inv_cell);
      const int r0 = cj.c[0] - ci.c[0], r1 = cj.c[1] - ci.c[1], r2 = cj.c[2] - ci.c[2];
      if (r0 < -1 || r0 > 1 || r1 < -1 || r1 > 1 || r2 < -1 || r2 > 1) continue;  // a hash collision's cell
      const int order = 9 * r0 + 3 * r1 + r2;
      if (!(order > 0 || (order == 0 && j > i))) continue;  // the pair's other end finds it
      if (!(norm_sq(xj - xi) < s.r2)) continue;
      if (s.has_rest) {
        const V3 rj = {rest[3 * j], rest[3 * j + 1], rest[3 * j + 2]};
        if (norm_sq(rj - ri) < s.excl2) continue;  // mesh neighbours at rest
      }
      if (kWrite && hits < keep && first + hits < s.capacity) {
        pi[first + hits] = i < j ? i : j;
        pj[first + hits] = i < j ? j : i;
      }
      ++hits;
    }
    held_sum += held;
  }
  *read = held_sum;
  return hits;
}

// One scene's search by a block of `step` threads (on the host one thread): x (P, 3), mask (P,),
// rest (P, 3) or null; writes pi, pj (M,) and stats (4,).
__host__ __device__ __forceinline__ void search_scene(const Search& s, const SearchScratch& g, const float* x,
                                                      const int32_t* mask, const float* rest, int32_t* pi, int32_t* pj,
                                                      int32_t* stats, int tid, int step) {
  const int P = s.particles, T = s.table_size;
  for (int b = tid; b < T; b += step) g.end[b] = 0;
  for (int k = tid; k < 4; k += step) g.stats[k] = 0;
  block_corner(x, mask, P, g.corner, reinterpret_cast<float*>(g.scan), tid, step);  // ends with a barrier
  // Counting sort by bucket: occupancies, their running sum (each bucket's first slot), the scatter
  // (end[b] then one past bucket b's last slot), each bucket's particles in index order.
  for (int q = tid; q < P; q += step) {
    if (!mask[q]) continue;
    const Cell c = cell_of({x[3 * q], x[3 * q + 1], x[3 * q + 2]}, g.corner, s.inv_cell);
    add_int(g.end + bucket_of(c.c[0], c.c[1], c.c[2], T), 1);
  }
  block_sync();
  for (int b = tid; b < T; b += step) max_int(g.stats + 2, g.end[b]);
  block_exclusive_scan(g.end, T, g.scan, tid, step);
  for (int q = tid; q < P; q += step) {
    if (!mask[q]) continue;
    const V3 xq = {x[3 * q], x[3 * q + 1], x[3 * q + 2]};
    const Cell c = cell_of(xq, g.corner, s.inv_cell);
    float* row = g.table + 4 * add_int(g.end + bucket_of(c.c[0], c.c[1], c.c[2], T), 1);
    row[0] = xq.x;
    row[1] = xq.y;
    row[2] = xq.z;
    row[3] = float_bits(q);
  }
  block_sync();
  for (int b = tid; b < T; b += step) {  // insertion sort by index: a bucket holds a few particles
    const int lo = b > 0 ? g.end[b - 1] : 0, hi = g.end[b];
    for (int u = lo + 1; u < hi; ++u) {
      float v[4] = {g.table[4 * u], g.table[4 * u + 1], g.table[4 * u + 2], g.table[4 * u + 3]};
      const int key = int_bits(v[3]);
      int at = u;
      for (; at > lo && int_bits(g.table[4 * (at - 1) + 3]) > key; --at) {
        for (int c = 0; c < 4; ++c) g.table[4 * at + c] = g.table[4 * (at - 1) + c];
      }
      for (int c = 0; c < 4; ++c) g.table[4 * at + c] = v[c];
    }
  }
  block_sync();
  // Pass 1: each particle's pairs counted; the kept ones (at most per_particle) placed by a scan.
  for (int q = tid; q < P; q += step) {
    int hits = 0, read = 0;
    if (mask[q]) {
      hits = search_one<false>(s, g, rest, q, {x[3 * q], x[3 * q + 1], x[3 * q + 2]}, 0, 0, pi, pj, &read);
      add_int(g.stats, hits);
      max_int(g.stats + 1, hits);
      max_int(g.stats + 3, read);
    }
    g.count[q] = hits < s.per_particle ? hits : s.per_particle;
  }
  block_sync();
  const int kept = block_exclusive_scan(g.count, P, g.scan, tid, step);
  // Pass 2: the kept pairs written where the scan put them, then the sentinel past them.
  for (int q = tid; q < P; q += step) {
    const int keep = (q + 1 < P ? g.count[q + 1] : kept) - g.count[q];
    int read = 0;
    if (keep > 0) {
      search_one<true>(s, g, rest, q, {x[3 * q], x[3 * q + 1], x[3 * q + 2]}, g.count[q], keep, pi, pj, &read);
    }
  }
  for (int m = (kept < s.capacity ? kept : s.capacity) + tid; m < s.capacity; m += step) pi[m] = pj[m] = P;
  block_sync();
  for (int k = tid; k < 4; k += step) stats[k] = g.stats[k];
}

// The scratch of a scene's search carved from `base` (16-byte aligned): its size in bytes is
// search_bytes(P, T, threads).
__host__ __device__ __forceinline__ int search_scan_slots(int threads) { return threads + 1 > 96 ? threads + 1 : 96; }

__host__ __device__ __forceinline__ size_t search_bytes(int P, int T, int threads) {
  return sizeof(float) * (5 * static_cast<size_t>(P) + T + search_scan_slots(threads) + 7);
}

__host__ __device__ __forceinline__ SearchScratch search_scratch(float* base, int P, int T, int threads) {
  SearchScratch g;
  g.table = base;
  g.end = reinterpret_cast<int*>(base + 4 * P);
  g.count = g.end + T;
  g.scan = g.count + P;
  g.corner = reinterpret_cast<float*>(g.scan + search_scan_slots(threads));
  g.stats = reinterpret_cast<int*>(g.corner + 3);
  return g;
}

// ---- Contacts with the rigid geoms (cuda_sweep.contacts) ----
//
// xpbd._contacts_xla for one particle a thread: the signed distance and normal of every geom in
// its local frame (the analytic kernels of colliders.py: plane, sphere, capsule, cylinder, box,
// and the ellipsoid by Eberly's secular equation with colliders' 16 clipped Newton steps; with
// the frame's ellipsoid cull, the exact ellipsoid distance only for the culled particles and
// colliders.ellipsoid_distance_bound, with a zero normal, for the rest), the first geom of the
// smallest distance (as jnp.argmin picks it), then the contact's normal projection with its
// multiplier, static and kinetic friction on the substep's slip, and the contact point on the
// surface. A geom is 17 floats: pos (3), rot (3 x 3, row-major, columns the local axes), size (3),
// mu_s, mu_k. Meshes are not here (xpbd keeps the XLA contacts for a world with one).

constexpr int kGeomFloats = 17;
constexpr int kNewtonSteps = 16;  // colliders.ELLIPSOID_NEWTON_STEPS
enum GeomKind : int { kPlane = 0, kSphere = 2, kCapsule = 3, kEllipsoid = 4, kCylinder = 5, kBox = 6 };

struct Sdf {
  float phi;
  V3 n;
};

// 1 (the default): the contacts (the geoms' distances and normals, the contact and friction
// projections, the tethers, the substep's end) divide and take roots with the rows' quick forms
// (VHR_SWEEP_FAST_MATH's; a normal is v * rsqrt(|v|^2), a velocity dx * (damp / h)); 0: IEEE, as
// XLA. The ellipsoid's Newton steps stay IEEE. On an H200, 1,024 scenes a substep, with the rows at
// VHR_SWEEP_FAST_MATH=2: 25 x 25 sheets 117.1 -> 112.9 us, 50 x 50 371.2 -> 341.0, 100 x 100 1.50 ->
// 1.38 ms.
#ifndef VHR_CONTACT_FAST_MATH
#define VHR_CONTACT_FAST_MATH 1
#endif

__host__ __device__ __forceinline__ float contact_div(float num, float den) {
#if VHR_CONTACT_FAST_MATH
  return quick_div(num, den);
#else
  return safe_div(num, den);
#endif
}

__host__ __device__ __forceinline__ float safe_norm3(V3 v) {
#if VHR_CONTACT_FAST_MATH
  return quick_root(dot(v, v));
#else
  return root(dot(v, v));
#endif
}

__host__ __device__ __forceinline__ V3 safe_normalize3(V3 v, V3 fallback) {
  const float sq = dot(v, v);
  if (!(sq > kTinySq)) return fallback;
#if VHR_CONTACT_FAST_MATH && VHR_SWEEP_FAST_MATH && defined(__CUDA_ARCH__)
  const float inv = quick_rsqrt(sq);
  return {v.x * inv, v.y * inv, v.z * inv};
#else
  const float len = std::sqrt(sq);
  return {v.x / len, v.y / len, v.z / len};
#endif
}

__host__ __device__ __forceinline__ float sign_of(float v) { return v >= 0.0f ? 1.0f : -1.0f; }
__host__ __device__ __forceinline__ float clip(float v, float lo, float hi) { return min_of(max_of(v, lo), hi); }

__host__ __device__ __forceinline__ Sdf sdf_capsule(V3 x, const float* size) {
  const V3 off = {x.x, x.y, x.z - clip(x.z, -size[1], size[1])};
  return {safe_norm3(off) - size[0], safe_normalize3(off, {1.0f, 0.0f, 0.0f})};
}

__host__ __device__ __forceinline__ Sdf sdf_sphere(V3 x, const float* size) {
  return {safe_norm3(x) - size[0], safe_normalize3(x, {0.0f, 0.0f, 1.0f})};
}

__host__ __device__ __forceinline__ Sdf sdf_cylinder(V3 x, const float* size) {
  const V3 planar = {x.x, x.y, 0.0f};
  const float rho = safe_norm3(planar);
  const V3 radial = safe_normalize3(planar, {1.0f, 0.0f, 0.0f});
  const V3 axial = {0.0f, 0.0f, sign_of(x.z)};
  const float d_side = rho - size[0], d_cap = std::fabs(x.z) - size[1];
  if (max_of(d_side, d_cap) > 0.0f) {
    const float q_side = max_of(d_side, 0.0f), q_cap = max_of(d_cap, 0.0f);
    return {root(q_side * q_side + q_cap * q_cap), safe_normalize3(radial * q_side + axial * q_cap, {0.0f, 0.0f, 0.0f})};
  }
  return d_side > d_cap ? Sdf{d_side, radial} : Sdf{d_cap, axial};
}

__host__ __device__ __forceinline__ Sdf sdf_box(V3 x, const float* size) {
  const float s[3] = {sign_of(x.x), sign_of(x.y), sign_of(x.z)};
  const float xs[3] = {x.x, x.y, x.z};
  float e[3];
  int face = 0;
  for (int i = 0; i < 3; ++i) {
    e[i] = xs[i] * s[i] - size[i];
    if (e[i] > e[face]) face = i;  // the first largest, as argmax
  }
  if (max_of(max_of(e[0], e[1]), e[2]) > 0.0f) {
    const V3 pos = {max_of(e[0], 0.0f), max_of(e[1], 0.0f), max_of(e[2], 0.0f)};
    return {safe_norm3(pos), safe_normalize3({s[0] * pos.x, s[1] * pos.y, s[2] * pos.z}, {0.0f, 0.0f, 0.0f})};
  }
  V3 n = {0.0f, 0.0f, 0.0f};
  if (face == 0) n.x = s[0];
  if (face == 1) n.y = s[1];
  if (face == 2) n.z = s[2];
  return {e[face], n};
}

// colliders._ellipsoid_secular's w for sigma: w_i = r_i n_i / (sigma + r_i - 1) (0 where 0 / 0).
__host__ __device__ __forceinline__ void secular_w(float sigma, const float* scaled, const float* rm1, float* w) {
  for (int i = 0; i < 3; ++i) w[i] = safe_div(scaled[i], sigma + rm1[i]);
}

__host__ __device__ __forceinline__ Sdf sdf_ellipsoid(V3 x, const float* a) {
  const float smallest = min_of(min_of(a[0], a[1]), a[2]);
  const float xs[3] = {x.x, x.y, x.z};
  float rm1[3], n[3], scaled[3];
  for (int i = 0; i < 3; ++i) {
    rm1[i] = (a[i] * a[i] - smallest * smallest) / (smallest * smallest);
    n[i] = xs[i] / a[i];
    scaled[i] = (1.0f + rm1[i]) * n[i];
  }
  // The bracket and the degenerate case (x on the smallest axis' plane(s) with no root).
  float small_sq = 0.0f, lo2 = -INFINITY;
  bool on_plane = true;
  for (int i = 0; i < 3; ++i) {
    const bool s = rm1[i] <= 0.0f;
    if (s) small_sq += n[i] * n[i];
    if (s && n[i] != 0.0f) on_plane = false;
    lo2 = max_of(lo2, std::fabs(scaled[i]) - rm1[i]);
  }
  float w[3];
  secular_w(0.0f, scaled, rm1, w);
  const bool degenerate = on_plane && (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) - 1.0f < 0.0f;
  const float lo = max_of(root(small_sq), lo2);
  const float hi = root(scaled[0] * scaled[0] + scaled[1] * scaled[1] + scaled[2] * scaled[2]);
  float sigma = lo;
  for (int step = 0; step < kNewtonSteps; ++step) {
    float den[3], wi[3], wsq[3];
    for (int i = 0; i < 3; ++i) {
      den[i] = sigma + rm1[i];
      wi[i] = safe_div(scaled[i], den[i]);
      wsq[i] = wi[i] * wi[i];
    }
    const float fprime = -2.0f * (safe_div(wsq[0], den[0]) + safe_div(wsq[1], den[1]) + safe_div(wsq[2], den[2]));
    const float g = wsq[0] + wsq[1] + wsq[2];
    sigma = clip(sigma + safe_div(2.0f * g * (1.0f - std::sqrt(g)), fprime), lo, hi);
  }
  if (degenerate) sigma = 0.0f;
  secular_w(sigma, scaled, rm1, w);
  if (degenerate) {
    const int first = a[0] <= a[1] && a[0] <= a[2] ? 0 : (a[1] <= a[2] ? 1 : 2);  // argmin: the first smallest
    const float rest = 1.0f - (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    w[first] += rest > 0.0f ? std::sqrt(rest) : 0.0f;
  }
  const V3 u = {w[0], w[1], w[2]};
  const V3 normal = safe_normalize3({u.x / a[0], u.y / a[1], u.z / a[2]}, {0.0f, 0.0f, 1.0f});
  const V3 closest = {a[0] * u.x, a[1] * u.y, a[2] * u.z};
  return {dot(x - closest, normal), normal};
}

// colliders.ellipsoid_distance_bound in the local frame: min(a) (|x / a| - 1).
__host__ __device__ __forceinline__ float ellipsoid_bound(V3 x, const float* a) {
  return min_of(min_of(a[0], a[1]), a[2]) * (safe_norm3({x.x / a[0], x.y / a[1], x.z / a[2]}) - 1.0f);
}

struct ContactIn {
  const float *x, *dx, *lam_n, *lam_t, *w, *geoms;
  const bool *mask, *solved, *near;
  const int32_t* types;
  int64_t s_w, s_mask, s_solved, s_near, s_geoms;  // per-scene strides (0: shared)
  int particles, geom_count;
  float distance, slack;
  bool cull;
  int64_t s_x = 0, s_dx = 0, s_lam_n = 0, s_lam_t = 0;  // per-scene strides of the particles' inputs (0: shared)
};

// The frame's sums a substep adds to (the solver's acc), read by the substep's end (contact_end).
struct FrameSums {
  const float *force, *friction, *point, *normal;
  const bool* touching;
  const int32_t* geom;
  float h, damp, alpha;  // substep [s], velocity damping factor, 1 / h^2
  bool in_place = false;  // the results are these buffers: a particle that touches nothing leaves them as they are
  int64_t s_force = 0, s_friction = 0, s_point = 0, s_normal = 0, s_touching = 0, s_geom = 0;  // (0: shared)
};

struct ContactOut {
  float *dx, *lam_n, *lam_t, *surface, *normal;
  int32_t* geom;
  bool* miss;
};

// What the substep's end writes: the new positions and velocities and the frame's sums.
struct EndOut {
  float *x, *v, *force, *friction, *point, *normal;
  bool* touching;
  int32_t* geom;
  bool* miss;
};

// One particle's contact: the displacement after it, the multipliers, the contact point and normal,
// the closest geom and whether the cull missed the particle.
struct Contact {
  V3 dx, lam_t, surface, normal;
  float lam_n;
  int geom;
  bool miss;
};

__host__ __device__ __forceinline__ V3 load3(const float* p) { return {p[0], p[1], p[2]}; }
__host__ __device__ __forceinline__ void store3(float* p, V3 v) {
  p[0] = v.x;
  p[1] = v.y;
  p[2] = v.z;
}

// One particle q of scene `scene`: its closest geom, contact projection and friction.
// x0, dx: its substep-start position and displacement so far.
__host__ __device__ __forceinline__ Contact contact_of(const ContactIn& in, int64_t scene, int q, V3 x0, V3 dx) {
  const V3 p = x0 + dx;
  const float* geoms = in.geoms + scene * in.s_geoms;
  const bool solved = !in.cull || in.solved[scene * in.s_solved + q];
  float best = 0.0f, min_bound = INFINITY;
  V3 best_n = {0.0f, 0.0f, 0.0f};
  int best_g = 0;
  for (int g = 0; g < in.geom_count; ++g) {
    const float* G = geoms + kGeomFloats * g;
    const V3 d = p - load3(G);
    // x_local = rot^T (p - pos); the normal back with rot.
    const V3 xl = {G[3] * d.x + G[6] * d.y + G[9] * d.z, G[4] * d.x + G[7] * d.y + G[10] * d.z,
                   G[5] * d.x + G[8] * d.y + G[11] * d.z};
    const float* size = G + 12;
    Sdf s;
    switch (in.types[g]) {
      case kPlane: s = {xl.z, {0.0f, 0.0f, 1.0f}}; break;
      case kSphere: s = sdf_sphere(xl, size); break;
      case kCapsule: s = sdf_capsule(xl, size); break;
      case kCylinder: s = sdf_cylinder(xl, size); break;
      case kBox: s = sdf_box(xl, size); break;
      default: {  // kEllipsoid
        const float bound = ellipsoid_bound(xl, size);
        min_bound = min_of(min_bound, bound);
        s = solved ? sdf_ellipsoid(xl, size) : Sdf{bound, {0.0f, 0.0f, 0.0f}};
      }
    }
    const V3 n = {G[3] * s.n.x + G[4] * s.n.y + G[5] * s.n.z, G[6] * s.n.x + G[7] * s.n.y + G[8] * s.n.z,
                  G[9] * s.n.x + G[10] * s.n.y + G[11] * s.n.z};
    const bool better = g == 0 || s.phi < best || (s.phi != s.phi && best == best);  // the first NaN wins too
    if (better) {
      best = s.phi;
      best_n = n;
      best_g = g;
    }
  }
  const float phi = best + dot(best_n, (x0 - p) + dx);  // what float32 lost in forming p
  const V3 surface = p - best_n * phi;
  const float wq = in.w[scene * in.s_w + q];
  const bool can = in.mask[scene * in.s_mask + q] && wq > 0.0f;
  const float lam0 = in.lam_n[scene * in.s_lam_n + q];
  const float lam = can ? max_of(lam0 + contact_div(-(phi - in.distance), wq), 0.0f) : 0.0f;
  V3 moved = dx + best_n * (wq * (lam - lam0));
  const V3 slip = moved - best_n * dot(moved, best_n);
  const V3 lt0 = load3(in.lam_t + scene * in.s_lam_t + 3 * q);
  const V3 cand = lt0 - V3{contact_div(slip.x, wq), contact_div(slip.y, wq), contact_div(slip.z, wq)};
  const float cand_norm = safe_norm3(cand);
  const float* G = geoms + kGeomFloats * best_g;
  const bool stick = cand_norm < G[15] * lam;
  const V3 lt = lam > 0.0f ? (stick ? cand : cand * contact_div(G[16] * lam, cand_norm)) : V3{0.0f, 0.0f, 0.0f};
  moved = moved + (lt - lt0) * wq;
  return {moved, lt, surface, best_n, lam, best_g,
          in.cull && !in.near[scene * in.s_near + q] && min_bound < in.distance + in.slack};
}

__host__ __device__ __forceinline__ void contact_one(const ContactIn& in, const ContactOut& out, int64_t scene, int q) {
  const int64_t at = scene * in.particles + q;
  const Contact c =
      contact_of(in, scene, q, load3(in.x + scene * in.s_x + 3 * q), load3(in.dx + scene * in.s_dx + 3 * q));
  store3(out.dx + 3 * at, c.dx);
  out.lam_n[at] = c.lam_n;
  store3(out.lam_t + 3 * at, c.lam_t);
  store3(out.surface + 3 * at, c.surface);
  store3(out.normal + 3 * at, c.normal);
  out.geom[at] = c.geom;
  out.miss[at] = c.miss;
}

// Threads of a contact block: a thread a particle (cuda_sweep.CONTACT_THREADS).
constexpr int kContactThreads = 256;
// Blocks of the substep's end an SM must hold at once (__launch_bounds__; 0: the compiler's choice, 73
// registers a thread, three blocks; 4 caps it at 64 registers).
#ifndef VHR_CONTACT_MIN_BLOCKS
#define VHR_CONTACT_MIN_BLOCKS 0
#endif

// The tethers a substep projects before its contacts (xpbd._frame, one iteration): particle q stays
// within length[q] of anchor point points[anchor[q]] (the gripper point plus a grasp offset). The
// reaction's sum over a block's particles is added to the block's slot of `reaction` (A: anchors).
struct TetherIn {
  const int32_t* anchor;
  const float *length, *points, *reaction;
  const bool* mask;
  int64_t s_anchor = 0, s_length = 0, s_points = 0, s_reaction = 0, s_mask = 0;  // per-scene strides (0: shared)
  int anchors = 0;
  bool on = false;
};

// Particle q's tether step (lam n, lam <= 0: zero where it is slack, masked or pinned); dx moves by w step.
__host__ __device__ __forceinline__ V3 tether_step(const TetherIn& t, float wq, int64_t scene, int q, V3 x0, V3* dx) {
  if (!t.on || !t.mask[scene * t.s_mask + q] || !(wq > 0.0f)) return {0.0f, 0.0f, 0.0f};
  const int raw = t.anchor[scene * t.s_anchor + q];
  const int a = raw < 0 ? 0 : (raw < t.anchors ? raw : t.anchors - 1);
  const V3 d = (x0 - load3(t.points + scene * t.s_points + 3 * a)) + *dx;
  const float c = safe_norm3(d) - t.length[scene * t.s_length + q];
  const V3 step = safe_normalize3(d, {0.0f, 0.0f, 0.0f}) * min_of(contact_div(-c, wq), 0.0f);
  *dx = *dx + step * wq;
  return step;
}

// The tethers (where t.on), the contact, then the substep's end (xpbd._frame): v = dx / h * damp, x + dx,
// and the frame's sums: force and friction multipliers times 1 / h^2 added, the contact point, normal
// and geom of a touching particle kept, touching or-ed. Returns the tether step (the reaction's share).
__host__ __device__ __forceinline__ V3 contact_end(const ContactIn& in, const FrameSums& sums, const EndOut& out,
                                                   const TetherIn& t, int64_t scene, int q) {
  const int64_t at = scene * in.particles + q;
  const V3 x0 = load3(in.x + scene * in.s_x + 3 * q);
  V3 dx = load3(in.dx + scene * in.s_dx + 3 * q);
  const V3 step = tether_step(t, in.w[scene * in.s_w + q], scene, q, x0, &dx);
  const Contact c = contact_of(in, scene, q, x0, dx);
  const bool touching = c.lam_n > 0.0f;
  store3(out.x + 3 * at, x0 + c.dx);
#if VHR_CONTACT_FAST_MATH && defined(__CUDA_ARCH__)
  const float to_v = sums.damp / sums.h;
  store3(out.v + 3 * at, c.dx * to_v);
#else
  store3(out.v + 3 * at, V3{c.dx.x / sums.h * sums.damp, c.dx.y / sums.h * sums.damp, c.dx.z / sums.h * sums.damp});
#endif
  out.miss[at] = c.miss;
  // A particle that touches nothing adds zero multipliers (lam_n = 0, so lam_t = 0) and keeps its point,
  // normal, geom and flag: where the sums are updated in place, it neither reads nor writes them (90 of its
  // ~160 bytes a substep; 1.12x dressing generation on an H200).
  if (!touching && sums.in_place) return step;
  out.force[at] = sums.force[scene * sums.s_force + q] + c.lam_n * sums.alpha;
  store3(out.friction + 3 * at, load3(sums.friction + scene * sums.s_friction + 3 * q) + c.lam_t * sums.alpha);
  store3(out.point + 3 * at, touching ? c.surface : load3(sums.point + scene * sums.s_point + 3 * q));
  store3(out.normal + 3 * at, touching ? c.normal : load3(sums.normal + scene * sums.s_normal + 3 * q));
  out.touching[at] = sums.touching[scene * sums.s_touching + q] || touching;
  out.geom[at] = touching ? c.geom : sums.geom[scene * sums.s_geom + q];
  return step;
}

// ---- Force labels (cuda_sweep.label_forces) ----
//
// labels.distribute_forces for one scene in one block: the frame's contacts spread their forces
// over the object points within eps with inverse-distance weights d^-xi (a contact lying on points
// puts all its weight on those). Pass 1, a thread a contact: its weights' sum over the points (or
// the count of points it lies on) and whether it reaches any point (the force of one that reaches
// none is unassigned); pass 2, a thread a point: the sum over the contacts of weight / sum x
// force. Points (x, y, z, valid) and contacts (x, y, z, force; 0 where masked) are read from shared
// memory; d^2 = (dx dx + dy dy) + dz dz, unfused, as labels._weights forms it.

struct LabelIn {
  const float *points, *contacts, *forces;
  const int32_t *point_mask, *contact_mask;
  int64_t s_points, s_point_mask, s_contacts, s_forces, s_contact_mask;  // per-scene strides (0: shared)
  int n, m;             // points, contacts
  float r2, exponent;   // eps^2, xi
  bool paper;           // xi = 0.5: d^-xi = rsqrt(sqrt(d^2))
};

__host__ __device__ __forceinline__ float label_weight(float d2, const LabelIn& in) {
#ifdef __CUDA_ARCH__
  return in.paper ? rsqrtf(sqrtf(d2)) : powf(d2, -0.5f * in.exponent);
#else
  return in.paper ? 1.0f / std::sqrt(std::sqrt(d2)) : std::pow(d2, -0.5f * in.exponent);
#endif
}

__host__ __device__ __forceinline__ void accumulate_float(float* at, float v) {
#ifdef __CUDA_ARCH__
  atomicAdd(at, v);
#else
  *at += v;
#endif
}

__host__ __device__ __forceinline__ size_t label_bytes(int n, int m) {
  return sizeof(float) * (4 * static_cast<size_t>(n) + 6 * static_cast<size_t>(m) + 4);
}

// One scene: smem holds label_bytes(n, m); writes force (n,) and unassigned (1,).
__host__ __device__ __forceinline__ void label_scene(const LabelIn& in, int64_t scene, float* smem, float* force,
                                                     float* unassigned, int tid, int step) {
  float* P = smem;                 // (n, 4): x, y, z, valid
  float* C = P + 4 * in.n;         // (m, 4): x, y, z, force (0 where masked)
  float* total = C + 4 * in.m;     // (m,): the weights' sum, or the points a contact lies on
  float* exact = total + in.m;     // (m,): 1 where a contact lies on a point
  float* sum = exact + in.m;       // the unassigned force
  const float* points = in.points + scene * in.s_points;
  const int32_t* pmask = in.point_mask + scene * in.s_point_mask;
  const float* contacts = in.contacts + scene * in.s_contacts;
  const float* forces = in.forces + scene * in.s_forces;
  const int32_t* cmask = in.contact_mask + scene * in.s_contact_mask;
  for (int k = tid; k < in.n; k += step) {
    for (int c = 0; c < 3; ++c) P[4 * k + c] = points[3 * k + c];
    P[4 * k + 3] = pmask[k] != 0 ? 1.0f : 0.0f;
  }
  for (int k = tid; k < in.m; k += step) {
    for (int c = 0; c < 3; ++c) C[4 * k + c] = contacts[3 * k + c];
    C[4 * k + 3] = cmask[k] != 0 ? forces[k] : 0.0f;
  }
  if (tid == 0) sum[0] = 0.0f;
  block_sync();
  for (int k = tid; k < in.m; k += step) {
    total[k] = 0.0f;
    exact[k] = 0.0f;
    if (cmask[k] == 0) continue;
    const V3 c = load3(C + 4 * k);
    float inverse = 0.0f;
    int on = 0;
    bool reached = false;
    for (int j = 0; j < in.n; ++j) {
      if (P[4 * j + 3] == 0.0f) continue;
      const float d2 = norm_sq(c - load3(P + 4 * j));
      if (!(d2 < in.r2)) continue;
      reached = true;
      if (d2 == 0.0f) ++on;
      else inverse += label_weight(d2, in);
    }
    total[k] = on > 0 ? static_cast<float>(on) : inverse;
    exact[k] = on > 0 ? 1.0f : 0.0f;
    if (!reached) accumulate_float(sum, C[4 * k + 3]);
  }
  block_sync();
  for (int j = tid; j < in.n; j += step) {
    float f = 0.0f;
    if (P[4 * j + 3] != 0.0f) {
      const V3 pj = load3(P + 4 * j);
      for (int k = 0; k < in.m; ++k) {
        const float fk = C[4 * k + 3];
        if (fk == 0.0f) continue;  // masked, or no force to spread
        const float d2 = norm_sq(load3(C + 4 * k) - pj);
        if (!(d2 < in.r2)) continue;
        const float w = exact[k] != 0.0f ? (d2 == 0.0f ? 1.0f : 0.0f) : (d2 > 0.0f ? label_weight(d2, in) : 0.0f);
        f += safe_div(w, total[k]) * fk;
      }
    }
    force[j] = f;
  }
  block_sync();
  if (tid == 0) unassigned[0] = sum[0];
}

// 1 (the default): a sweep's blocks ask for only the shared memory of the blocks an SM holds,
// leaving the rest to L1 (where the rows of a colour serve the SM's other scenes); 0: all of it
// shared memory. On an H100 with the quick projections, 1,024 scenes: 25 x 25 sheets 128.1 -> 122.7
// us a substep, 100 x 100 1.74 -> 1.64 ms (VHR_JAX_NVCC_FLAGS=-DVHR_SWEEP_CARVEOUT=0 for the old split).
#ifndef VHR_SWEEP_CARVEOUT
#define VHR_SWEEP_CARVEOUT 1
#endif

// 1: a block of several scenes (`group` > 1, the positions layout, no pair pass, rows shared by the
// scenes) steps all its threads through the rows, each thread projecting every row it loads for each
// of the block's scenes (kind_pass's kFold), so the rows are loaded once a block, not once a scene; 0 (the
// default): each scene of a block has its own threads and loads its rows itself. An experiment for
// small cloths, whose rows are 39 % of the bytes a sweep moves through an SM.
#ifndef VHR_SWEEP_FOLD
#define VHR_SWEEP_FOLD 0
#endif

// The sweep of `fold` scenes whose rows are the same, in the positions layout, every thread on every
// scene (VHR_SWEEP_FOLD): x0, dx_in and dx_out are the first scene's (P, 3) rows with the others after
// them; `held` takes each scene's positions x0 + dx one after another (3 P floats a scene).
__host__ __device__ __forceinline__ void fold_sweep(const Kind* kinds, const float* x0, const float* dx_in,
                                                    float* dx_out, int P, int fold, float a_scale, float* held,
                                                    int first, int step) {
  for (int g = 0; g < fold; ++g) {
    const Particles y{held + 3 * P * g};
    const GlobalX0 x0g{x0 + 3 * P * g};
    const float* d = dx_in + 3 * P * g;
    for (int q = first; q < P; q += step) y.set(q, x0g.get(q) + V3{d[3 * q], d[3 * q + 1], d[3 * q + 2]});
  }
  block_sync();
  const Particles first_scene{held};
  kind_pass<0, true>(kinds[0], 0, first, step, a_scale, Origin{}, first_scene, fold, 3 * P);
  kind_pass<1, true>(kinds[1], 0, first, step, a_scale, Origin{}, first_scene, fold, 3 * P);
  kind_pass<2, true>(kinds[2], 0, first, step, a_scale, Origin{}, first_scene, fold, 3 * P);
  for (int g = 0; g < fold; ++g) {
    const Particles y{held + 3 * P * g};
    const GlobalX0 x0g{x0 + 3 * P * g};
    float* out = dx_out + 3 * P * g;
    for (int q = first; q < P; q += step) {
      const V3 v = moved_by_sweep(y, x0g, dx_in + 3 * P * g, q);
      out[3 * q] = v.x;
      out[3 * q + 1] = v.y;
      out[3 * q + 2] = v.z;
    }
  }
}

#ifdef __CUDACC__
struct Params {
  Kind kind[3];
  const float* x0;  // (scenes, P, 3)
  const float* dx_in;
  float* dx_out;
  int particles;
  int scenes;  // of the batch
  int group;   // scenes a block (the block's threads split evenly among them)
  float alpha_scale;
  PairList pairs;  // kPairs only
};

// kLayout: what shared memory holds (kLayoutShared: x0 copied beside dx; kLayoutGlobal: dx, x0 read
// from global memory where it is; kLayoutPositions: y = x0 + dx, x0 read at the end). kPairs:
// self-collision over the scene's pair list after the sweep (PairList). At most 1,024 threads a
// block, so at most 64 registers a thread.
template <int kLayout, bool kPairs>
__global__ void __launch_bounds__(1024) sweep_kernel(Params p) {
  extern __shared__ float smem[];
  const int P = p.particles;
  if (VHR_SWEEP_FOLD && kLayout == kLayoutPositions && !kPairs && p.group > 1) {
    // Every thread on every scene of the block (VHR_SWEEP_FOLD); the last block's scenes past the batch are not held.
    const int64_t base = static_cast<int64_t>(blockIdx.x) * p.group, at = base * 3 * P;
    const int fold = static_cast<int>(p.scenes - base < p.group ? p.scenes - base : p.group);
    fold_sweep(p.kind, p.x0 + at, p.dx_in + at, p.dx_out + at, P, fold, p.alpha_scale, smem, threadIdx.x, blockDim.x);
    return;
  }
  // A block holds p.group scenes, each with blockDim.x / p.group threads and its own particles; they
  // step through the colours together (the barriers are the block's), so the rows a colour reads
  // once from L2 serve the block's other scenes from L1 where the scenes share them. A block's last
  // scenes may lie past the batch (`live` false): their threads take the barriers and nothing else.
  const int per_scene = blockDim.x / p.group;
  const int local = threadIdx.x / per_scene, lane = threadIdx.x % per_scene;
  const int64_t wanted = static_cast<int64_t>(blockIdx.x) * p.group + local;
  const bool live = wanted < p.scenes;
  const int64_t scene = live ? wanted : p.scenes - 1;  // reads in bounds; writes only where live
  float* held = smem + local * (kLayout == kLayoutShared ? 6 : 3) * P;
  const Particles dx{held};  // y in the positions layout
  const Particles x0_s{held + 3 * P};
  const float* x0_g = p.x0 + scene * 3 * P;
  const float* dx_g = p.dx_in + scene * 3 * P;
  const GlobalX0 x0_rows{x0_g};
  for (int q = lane; live && q < P; q += per_scene) {
    const V3 d = {dx_g[3 * q], dx_g[3 * q + 1], dx_g[3 * q + 2]};
    dx.set(q, kLayout == kLayoutPositions ? x0_rows.get(q) + d : d);
    if (kLayout == kLayoutShared) x0_s.set(q, {x0_g[3 * q], x0_g[3 * q + 1], x0_g[3 * q + 2]});
    if (kPairs) {
      p.pairs.n[scene * P + q] = 0.0f;
      for (int c = 0; c < 3; ++c) {
        p.pairs.vel[(scene * P + q) * 3 + c] = 0.0f;
        p.pairs.shift[(scene * P + q) * 3 + c] = 0.0f;
      }
    }
  }
  __syncthreads();
  const int first = live ? lane : (1 << 30), step = per_scene;  // past every row and pair: no work
  if (kLayout == kLayoutShared) all_kinds(p.kind, scene, first, step, p.alpha_scale, x0_s, dx);
  else if (kLayout == kLayoutPositions) all_kinds(p.kind, scene, first, step, p.alpha_scale, Origin{}, dx);
  else all_kinds(p.kind, scene, first, step, p.alpha_scale, x0_rows, dx);
  if (kPairs) {
    if (kLayout == kLayoutShared) pair_passes(p.pairs, scene, first, step, P, x0_s, dx);
    else if (kLayout == kLayoutPositions) pair_passes(p.pairs, scene, first, step, P, x0_rows, Moved{dx, x0_rows});
    else pair_passes(p.pairs, scene, first, step, P, x0_rows, dx);
  }
  float* out = p.dx_out + scene * 3 * P;
  for (int q = lane; live && q < P; q += per_scene) {
    V3 v = kLayout == kLayoutPositions ? moved_by_sweep(dx, x0_rows, dx_g, q) : dx.get(q);
    if (kPairs) {
      const float* vel = p.pairs.vel + (scene * P + q) * 3;
      v = v + V3{summed(vel), summed(vel + 1), summed(vel + 2)};
    }
    out[3 * q] = v.x;
    out[3 * q + 1] = v.y;
    out[3 * q + 2] = v.z;
  }
}

// Per-scene stride of an input whose last `core` elements are one scene's: 0 if shared.
ffi::Error stride_of(size_t count, int64_t core, int64_t scenes, const char* name, int64_t* stride) {
  if (core > 0 && count == static_cast<size_t>(core)) {
    *stride = 0;
  } else if (core > 0 && count == static_cast<size_t>(core * scenes)) {
    *stride = core;
  } else {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      std::string(name) + ": " + std::to_string(count) + " elements are neither one scene's (" +
                          std::to_string(core) + ") nor " + std::to_string(scenes) + " scenes'");
  }
  return ffi::Error::Success();
}

using I32 = ffi::Buffer<ffi::S32>;
using F32 = ffi::Buffer<ffi::F32>;
using B8 = ffi::Buffer<ffi::PRED>;  // bool, a byte an element

ffi::Error fill_kind(Kind* k, const char* name, I32 idx, F32 w, F32 rest, F32 comp, F32 aux, I32 mask, I32 extent,
                     int64_t colors, int64_t scenes) {
  auto d_idx = idx.dimensions(), d_aux = aux.dimensions();
  if (d_idx.size() < 2 || d_aux.size() < 2 || rest.dimensions().size() < 1) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, std::string(name) + ": idx and aux must be (n, R), rest (R,)");
  }
  const int64_t R = rest.dimensions().back();
  const int64_t arity = d_idx[d_idx.size() - 2];
  const int64_t n_aux = d_aux[d_aux.size() - 2];
  if (colors < 1 || R % colors) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      std::string(name) + ": " + std::to_string(R) + " rows do not split into " + std::to_string(colors) + " colours");
  }
  k->idx = idx.typed_data();
  k->w = w.typed_data();
  k->rest = rest.typed_data();
  k->comp = comp.typed_data();
  k->aux = aux.typed_data();
  k->mask = mask.typed_data();
  k->rows = static_cast<int>(R);
  k->colors = static_cast<int>(colors);
  k->n_aux = static_cast<int>(n_aux);
  ffi::Error e = stride_of(idx.element_count(), arity * R, scenes, "idx", &k->s_idx);
  if (e.failure()) return e;
  if ((e = stride_of(w.element_count(), arity * R, scenes, "w", &k->s_w)).failure()) return e;
  if ((e = stride_of(rest.element_count(), R, scenes, "rest", &k->s_rest)).failure()) return e;
  if ((e = stride_of(comp.element_count(), R, scenes, "compliance", &k->s_comp)).failure()) return e;
  if ((e = stride_of(aux.element_count(), n_aux * R, scenes, "aux", &k->s_aux)).failure()) return e;
  if ((e = stride_of(mask.element_count(), R, scenes, "mask", &k->s_mask)).failure()) return e;
  k->extent = extent.typed_data();
  return stride_of(extent.element_count(), colors, scenes, "extent", &k->s_extent);
}

// A block of `group` scenes with `threads` each (p.scenes, p.group filled in here).
ffi::Error launch(cudaStream_t stream, Params& p, int64_t scenes, int64_t threads, int64_t group, int64_t layout,
                  bool pairs, int limit) {
  const size_t per_particle = 3 * sizeof(float);
  const size_t particles = static_cast<size_t>(p.particles);
  if (layout < kLayoutGlobal || layout > kLayoutPositions) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "layout must be 0, 1 or 2, got " + std::to_string(layout));
  }
  if (group < 1 || group * threads > 1024) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "group must be at least 1 with group x threads <= 1024, got " + std::to_string(group) +
                          " scenes of " + std::to_string(threads) + " threads");
  }
  group = group < scenes ? group : scenes;
  const size_t scene_bytes = (layout == kLayoutShared ? 2 : 1) * per_particle * particles;
  const size_t bytes = static_cast<size_t>(group) * scene_bytes;
  if (bytes > static_cast<size_t>(limit)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      std::to_string(group) + " scene(s) of " + std::to_string(particles) + " particles need " +
                          std::to_string(bytes) + " bytes of shared memory, a block may have " + std::to_string(limit));
  }
  if (VHR_SWEEP_FOLD && layout == kLayoutPositions && !pairs && group > 1) {
    for (const Kind& k : p.kind) {
      if (k.s_idx || k.s_w || k.s_rest || k.s_comp || k.s_aux || k.s_mask || k.s_extent) {
        return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                          "VHR_SWEEP_FOLD projects a row for every scene of a block: the rows must be shared by "
                          "the scenes, these are the scenes' own");
      }
    }
  }
  p.scenes = static_cast<int>(scenes);
  p.group = static_cast<int>(group);
  const int64_t blocks = (scenes + group - 1) / group;
  using Kernel = void (*)(Params);
  const Kernel kernels[3][2] = {{sweep_kernel<kLayoutGlobal, false>, sweep_kernel<kLayoutGlobal, true>},
                                {sweep_kernel<kLayoutShared, false>, sweep_kernel<kLayoutShared, true>},
                                {sweep_kernel<kLayoutPositions, false>, sweep_kernel<kLayoutPositions, true>}};
  const Kernel kernel = kernels[layout][pairs ? 1 : 0];
  cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes));
  // x0 held (shared, positions): as much of the SM's L1 / shared memory as shared memory; x0 read in
  // the sweep (global): the driver's split, which leaves L1 for the reads of x0.
  int carveout = layout == kLayoutGlobal ? cudaSharedmemCarveoutDefault : cudaSharedmemCarveoutMaxShared;
  cudaFuncSetAttribute(kernel, cudaFuncAttributePreferredSharedMemoryCarveout, carveout);
  if (VHR_SWEEP_CARVEOUT && layout != kLayoutGlobal) {
    // The shared memory of the blocks an SM holds anyway (registers and threads permitting), the
    // rest L1, where the colours' rows stay for the SM's other scenes.
    int resident = 0, device = 0, sm_bytes = 0;
    cudaOccupancyMaxActiveBlocksPerMultiprocessor(&resident, kernel, static_cast<int>(threads * group), bytes);
    cudaGetDevice(&device);
    cudaDeviceGetAttribute(&sm_bytes, cudaDevAttrMaxSharedMemoryPerMultiprocessor, device);
    const double need = static_cast<double>(resident) * (bytes + 1024);  // 1 KB a block the system keeps
    carveout = sm_bytes > 0 ? static_cast<int>(std::ceil(100.0 * need / sm_bytes)) : 100;
    carveout = carveout < 1 ? 1 : (carveout > 100 ? 100 : carveout);
    cudaFuncSetAttribute(kernel, cudaFuncAttributePreferredSharedMemoryCarveout, carveout);
  }
  kernel<<<static_cast<unsigned>(blocks), static_cast<unsigned>(threads * group), bytes, stream>>>(p);
  cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) {
    return ffi::Error(ffi::ErrorCode::kInternal, std::string("sweep kernel launch: ") + cudaGetErrorString(err));
  }
  return ffi::Error::Success();
}

// Params of a sweep from the FFI arguments; `limit` the shared memory a block may opt into.
ffi::Error fill_sweep(Params* p, int* limit, int64_t* scenes, I32 s_idx, F32 s_w, F32 s_rest, F32 s_comp, F32 s_aux,
                      I32 s_mask, I32 h_idx, F32 h_w, F32 h_rest, F32 h_comp, F32 h_aux, I32 h_mask, I32 b_idx,
                      F32 b_w, F32 b_rest, F32 b_comp, F32 b_aux, I32 b_mask, F32 x0, F32 dx, I32 s_ext, I32 h_ext,
                      I32 b_ext, float* out, int64_t stretch_colors, int64_t shear_colors, int64_t bend_colors,
                      float alpha_scale, int64_t threads) {
  auto d = dx.dimensions();
  if (d.size() < 2 || d.back() != 3) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "dx must be (..., P, 3)");
  }
  const int64_t particles = d[d.size() - 2];
  *scenes = particles ? dx.element_count() / (particles * 3) : 0;
  if (x0.element_count() != dx.element_count()) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "x0 and dx must have the same shape");
  }
  if (threads < 32 || threads > 1024 || threads % 32) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "threads must be a multiple of 32 in [32, 1024], got " + std::to_string(threads));
  }
  if (*scenes == 0) return ffi::Error::Success();
  ffi::Error e = fill_kind(&p->kind[0], "stretch", s_idx, s_w, s_rest, s_comp, s_aux, s_mask, s_ext, stretch_colors,
                           *scenes);
  if (e.failure()) return e;
  e = fill_kind(&p->kind[1], "shear", h_idx, h_w, h_rest, h_comp, h_aux, h_mask, h_ext, shear_colors, *scenes);
  if (e.failure()) return e;
  e = fill_kind(&p->kind[2], "bend", b_idx, b_w, b_rest, b_comp, b_aux, b_mask, b_ext, bend_colors, *scenes);
  if (e.failure()) return e;
  p->x0 = x0.typed_data();
  p->dx_in = dx.typed_data();
  p->dx_out = out;
  p->particles = static_cast<int>(particles);
  p->alpha_scale = alpha_scale;
  int device = 0;
  cudaGetDevice(&device);
  cudaDeviceGetAttribute(limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device);
  return ffi::Error::Success();
}

ffi::Error sweep_impl(cudaStream_t stream, I32 s_idx, F32 s_w, F32 s_rest, F32 s_comp, F32 s_aux, I32 s_mask,
                      I32 h_idx, F32 h_w, F32 h_rest, F32 h_comp, F32 h_aux, I32 h_mask, I32 b_idx, F32 b_w,
                      F32 b_rest, F32 b_comp, F32 b_aux, I32 b_mask, F32 x0, F32 dx, I32 s_ext, I32 h_ext, I32 b_ext,
                      ffi::ResultBuffer<ffi::F32> out, int64_t stretch_colors, int64_t shear_colors,
                      int64_t bend_colors, float alpha_scale, int64_t threads, int64_t layout, int64_t group) {
  Params p;
  int limit = 0;
  int64_t scenes = 0;
  ffi::Error e = fill_sweep(&p, &limit, &scenes, s_idx, s_w, s_rest, s_comp, s_aux, s_mask, h_idx, h_w, h_rest, h_comp,
                            h_aux, h_mask, b_idx, b_w, b_rest, b_comp, b_aux, b_mask, x0, dx, s_ext, h_ext, b_ext,
                            out->typed_data(), stretch_colors, shear_colors, bend_colors, alpha_scale, threads);
  if (e.failure() || scenes == 0) return e;
  return launch(stream, p, scenes, threads, group, layout, false, limit);
}

// The sweep, then self-collision over the pair list (pi, pj (M,) int32, count (1,) int32, w (P,)
// inverse masses): results dx (P, 3), the stale-overlap shift (P, 3) and two scratch buffers the
// kernel sums into, n (P,) and vel (P, 3).
ffi::Error sweep_pairs_impl(cudaStream_t stream, I32 s_idx, F32 s_w, F32 s_rest, F32 s_comp, F32 s_aux, I32 s_mask,
                            I32 h_idx, F32 h_w, F32 h_rest, F32 h_comp, F32 h_aux, I32 h_mask, I32 b_idx, F32 b_w,
                            F32 b_rest, F32 b_comp, F32 b_aux, I32 b_mask, F32 x0, F32 dx, F32 w, I32 pi, I32 pj,
                            I32 count, I32 s_ext, I32 h_ext, I32 b_ext, ffi::ResultBuffer<ffi::F32> out,
                            ffi::ResultBuffer<ffi::F32> shift, ffi::ResultBuffer<ffi::F32> n,
                            ffi::ResultBuffer<ffi::F32> vel, int64_t stretch_colors, int64_t shear_colors,
                            int64_t bend_colors, float alpha_scale, int64_t threads, int64_t layout, int64_t group,
                            float distance, float mu_s, float mu_k) {
  Params p;
  int limit = 0;
  int64_t scenes = 0;
  ffi::Error e = fill_sweep(&p, &limit, &scenes, s_idx, s_w, s_rest, s_comp, s_aux, s_mask, h_idx, h_w, h_rest, h_comp,
                            h_aux, h_mask, b_idx, b_w, b_rest, b_comp, b_aux, b_mask, x0, dx, s_ext, h_ext, b_ext,
                            out->typed_data(), stretch_colors, shear_colors, bend_colors, alpha_scale, threads);
  if (e.failure() || scenes == 0) return e;
  auto d_pi = pi.dimensions();
  if (d_pi.size() < 1 || pj.dimensions().size() < 1 || pj.dimensions().back() != d_pi.back()) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "pi and pj must be (M,) lists of one length");
  }
  PairList& L = p.pairs;
  L.capacity = static_cast<int>(d_pi.back());
  L.pi = pi.typed_data();
  L.pj = pj.typed_data();
  L.count = count.typed_data();
  L.w = w.typed_data();
  if ((e = stride_of(pi.element_count(), L.capacity, scenes, "pi", &L.s_pi)).failure()) return e;
  if ((e = stride_of(pj.element_count(), L.capacity, scenes, "pj", &L.s_pj)).failure()) return e;
  if ((e = stride_of(count.element_count(), 1, scenes, "count", &L.s_count)).failure()) return e;
  if ((e = stride_of(w.element_count(), p.particles, scenes, "w", &L.s_w)).failure()) return e;
  L.distance = distance;
  L.mu_s = mu_s;
  L.mu_k = mu_k;
  L.n = n->typed_data();
  L.vel = vel->typed_data();
  L.shift = shift->typed_data();
  return launch(stream, p, scenes, threads, group, layout, true, limit);
}


// The pair search: a block a scene, its scratch in dynamic shared memory.
__global__ void __launch_bounds__(1024) search_kernel(Search s, const float* scalars, int64_t s_scalars, const float* x,
                                                      const int32_t* mask, int64_t s_mask, const float* rest,
                                                      int64_t s_rest, int32_t* pi, int32_t* pj, int32_t* stats) {
  extern __shared__ float4 search_smem[];
  const int64_t scene = blockIdx.x;
  const float* sc = scalars + scene * s_scalars;
  s.inv_cell = sc[0];
  s.r2 = sc[1];
  s.excl2 = sc[2];
  const SearchScratch g = search_scratch(reinterpret_cast<float*>(search_smem), s.particles, s.table_size, blockDim.x);
  search_scene(s, g, x + scene * 3 * s.particles, mask + scene * s_mask, s.has_rest ? rest + scene * s_rest : nullptr,
               pi + scene * s.capacity, pj + scene * s.capacity, stats + scene * 4, threadIdx.x, blockDim.x);
}

// x (P, 3), mask (P,) int32, rest (P, 3) (read where has_rest), scalars (3,): 1 / cell edge,
// radius^2, exclusion radius^2 (computed by XLA as neighbors computes them); results pi, pj (M,)
// and stats (4,) int32. Each input may carry the scenes' leading dimensions or size-1 ones.
ffi::Error search_impl(cudaStream_t stream, F32 x, I32 mask, F32 rest, F32 scalars, ffi::ResultBuffer<ffi::S32> pi,
                       ffi::ResultBuffer<ffi::S32> pj, ffi::ResultBuffer<ffi::S32> stats, int64_t per_particle,
                       int64_t cell_capacity, int64_t table_size, int64_t candidate_limit, int64_t has_rest,
                       int64_t threads) {
  auto d = x.dimensions();
  if (d.size() < 2 || d.back() != 3) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "x must be (..., P, 3)");
  const int64_t P = d[d.size() - 2];
  const int64_t scenes = P ? x.element_count() / (3 * P) : 0;
  auto d_pi = pi->dimensions();
  if (d_pi.size() < 1) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "pi must be (..., M)");
  if (threads < 128 || threads > 1024 || threads % 32) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "threads must be a multiple of 32 in [128, 1024], got " + std::to_string(threads));
  }
  if (per_particle < 1 || cell_capacity < 1 || table_size < 1 || candidate_limit < 1) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "per_particle, cell_capacity, table_size and the limit must be >= 1");
  }
  if (scenes == 0) return ffi::Error::Success();
  Search s{static_cast<int>(P), static_cast<int>(d_pi.back()), static_cast<int>(per_particle),
           static_cast<int>(cell_capacity), static_cast<int>(table_size), static_cast<int>(candidate_limit),
           0.0f, 0.0f, 0.0f, has_rest != 0};
  int64_t s_mask = 0, s_rest = 0, s_scalars = 0;
  ffi::Error e = stride_of(mask.element_count(), P, scenes, "mask", &s_mask);
  if (e.failure()) return e;
  if (s.has_rest && (e = stride_of(rest.element_count(), 3 * P, scenes, "rest", &s_rest)).failure()) return e;
  if ((e = stride_of(scalars.element_count(), 3, scenes, "scalars", &s_scalars)).failure()) return e;
  if (pi->element_count() != static_cast<size_t>(scenes * s.capacity) ||
      pj->element_count() != static_cast<size_t>(scenes * s.capacity) || stats->element_count() != static_cast<size_t>(scenes * 4)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "pi, pj must be (scenes, M) and stats (scenes, 4)");
  }
  int device = 0, limit = 0;
  cudaGetDevice(&device);
  cudaDeviceGetAttribute(&limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device);
  const size_t bytes = search_bytes(s.particles, s.table_size, static_cast<int>(threads));
  if (bytes > static_cast<size_t>(limit)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "the pair search of " + std::to_string(P) + " particles and " + std::to_string(table_size) +
                          " buckets needs " + std::to_string(bytes) + " bytes of shared memory, a block may have " +
                          std::to_string(limit));
  }
  cudaFuncSetAttribute(search_kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes));
  search_kernel<<<static_cast<unsigned>(scenes), static_cast<unsigned>(threads), bytes, stream>>>(
      s, scalars.typed_data(), s_scalars, x.typed_data(), mask.typed_data(), s_mask, rest.typed_data(), s_rest,
      pi->typed_data(), pj->typed_data(), stats->typed_data());
  const cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) return ffi::Error(ffi::ErrorCode::kInternal, std::string("pair search launch: ") + cudaGetErrorString(err));
  return ffi::Error::Success();
}

// The contacts: a thread a particle, blockIdx.y the scene.
__global__ void __launch_bounds__(kContactThreads) contact_kernel(ContactIn in, ContactOut out) {
  const int q = blockIdx.x * blockDim.x + threadIdx.x;
  if (q < in.particles) contact_one(in, out, blockIdx.y, q);
}

// The substep's end; with tethers, each block adds its particles' tether steps (warps by shuffles, then
// the warps' sums in order: the same bits every run) to its slot of the scene's reaction.
__global__ void __launch_bounds__(kContactThreads, VHR_CONTACT_MIN_BLOCKS)
    contact_end_kernel(ContactIn in, FrameSums sums, EndOut out, TetherIn t, float* reaction) {
  const int q = blockIdx.x * blockDim.x + threadIdx.x;
  V3 step = {0.0f, 0.0f, 0.0f};
  if (q < in.particles) step = contact_end(in, sums, out, t, blockIdx.y, q);
  if (!t.on) return;  // the same for the whole block
  for (int o = 16; o > 0; o >>= 1) {
    step.x += __shfl_down_sync(0xffffffffu, step.x, o);
    step.y += __shfl_down_sync(0xffffffffu, step.y, o);
    step.z += __shfl_down_sync(0xffffffffu, step.z, o);
  }
  __shared__ float warp_sums[3 * (kContactThreads / 32)];
  if ((threadIdx.x & 31) == 0) store3(warp_sums + 3 * (threadIdx.x >> 5), step);
  __syncthreads();
  if (threadIdx.x == 0) {
    V3 sum = {0.0f, 0.0f, 0.0f};
    for (int k = 0; k < kContactThreads / 32; ++k) sum = sum + load3(warp_sums + 3 * k);
    const int64_t scene = blockIdx.y;
    const float* before = t.reaction + scene * t.s_reaction + 3 * blockIdx.x;
    store3(reaction + 3 * (scene * gridDim.x + blockIdx.x), load3(before) + sum);
  }
}

// The inputs of both contact handlers, checked; `grid` their launch. `out_count`: the elements of a
// (scenes, P, 3) result, which sets the scenes (each input may be the scenes' or shared by them).
ffi::Error contact_inputs(ContactIn* in, dim3* grid, F32 x, F32 dx, F32 lam_n, F32 lam_t, F32 w, B8 mask, B8 solved,
                          B8 near, F32 geoms, I32 types, float distance, float slack, int64_t cull, size_t out_count) {
  auto d = x.dimensions();
  if (d.size() < 2 || d.back() != 3) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "x must be (..., P, 3)");
  const int64_t P = d[d.size() - 2];
  const int64_t scenes = P ? static_cast<int64_t>(out_count) / (3 * P) : 0;
  const int64_t G = types.element_count();
  if (G < 1 || geoms.dimensions().back() != kGeomFloats) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "geoms must be (G, 17) with G >= 1 and types (G,)");
  }
  *in = ContactIn{x.typed_data(), dx.typed_data(), lam_n.typed_data(), lam_t.typed_data(), w.typed_data(),
                  geoms.typed_data(), mask.typed_data(), solved.typed_data(), near.typed_data(), types.typed_data(),
                  0, 0, 0, 0, 0, static_cast<int>(P), static_cast<int>(G), distance, slack, cull != 0};
  *grid = dim3(static_cast<unsigned>((P + kContactThreads - 1) / kContactThreads), static_cast<unsigned>(scenes));
  if (scenes == 0) return ffi::Error::Success();
  ffi::Error e = stride_of(x.element_count(), 3 * P, scenes, "x", &in->s_x);
  if (e.failure()) return e;
  if ((e = stride_of(dx.element_count(), 3 * P, scenes, "dx", &in->s_dx)).failure()) return e;
  if ((e = stride_of(lam_n.element_count(), P, scenes, "lam_n", &in->s_lam_n)).failure()) return e;
  if ((e = stride_of(lam_t.element_count(), 3 * P, scenes, "lam_t", &in->s_lam_t)).failure()) return e;
  if ((e = stride_of(w.element_count(), P, scenes, "w", &in->s_w)).failure()) return e;
  if ((e = stride_of(mask.element_count(), P, scenes, "mask", &in->s_mask)).failure()) return e;
  if ((e = stride_of(solved.element_count(), P, scenes, "solved", &in->s_solved)).failure()) return e;
  if ((e = stride_of(near.element_count(), P, scenes, "near", &in->s_near)).failure()) return e;
  return stride_of(geoms.element_count(), kGeomFloats * G, scenes, "geoms", &in->s_geoms);
}

ffi::Error launched(const char* what) {
  const cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) return ffi::Error(ffi::ErrorCode::kInternal, std::string(what) + " launch: " + cudaGetErrorString(err));
  return ffi::Error::Success();
}

// x, dx (P, 3), lam_n (P,), lam_t (P, 3), w (P,), mask, solved, near (P,) bool, geoms (G, 17),
// types (G,) int32; results dx, lam_n, lam_t, surface, normal, geom, miss (bool). Attributes: the contact
// distance, the cull's rounding slack, whether the frame has a cull.
ffi::Error contacts_impl(cudaStream_t stream, F32 x, F32 dx, F32 lam_n, F32 lam_t, F32 w, B8 mask, B8 solved,
                         B8 near, F32 geoms, I32 types, ffi::ResultBuffer<ffi::F32> dx_out,
                         ffi::ResultBuffer<ffi::F32> lam_n_out, ffi::ResultBuffer<ffi::F32> lam_t_out,
                         ffi::ResultBuffer<ffi::F32> surface, ffi::ResultBuffer<ffi::F32> normal,
                         ffi::ResultBuffer<ffi::S32> geom, ffi::ResultBuffer<ffi::PRED> miss, float distance,
                         float slack, int64_t cull) {
  ContactIn in;
  dim3 grid;
  ffi::Error e = contact_inputs(&in, &grid, x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, distance, slack,
                                cull, dx_out->element_count());
  if (e.failure() || grid.y == 0) return e;
  ContactOut out{dx_out->typed_data(), lam_n_out->typed_data(), lam_t_out->typed_data(), surface->typed_data(),
                 normal->typed_data(), geom->typed_data(), miss->typed_data()};
  contact_kernel<<<grid, kContactThreads, 0, stream>>>(in, out);
  return launched("contacts");
}

// The contacts, then the substep's end: inputs as contacts_impl's, then the frame's sums so far
// (force (P,), friction (P, 3), touching (P,) bool, point, normal (P, 3), geom (P,) int32), then the
// tethers (anchor (P,) int32, length (P,), mask (P,) bool, the anchor points (A, 3), the frame's
// reaction so far (NB, 3): a slot a block of kContactThreads particles; read where `tethers`);
// results x, v (P, 3), the sums after the substep, miss, and the reaction after it (written where
// `tethers`). Attributes: also h, damp, alpha, tethers. x, the sums and the reaction may share their
// results' buffers (the solver aliases them): each element is read by the thread that writes it, first.
ffi::Error contact_end_impl(cudaStream_t stream, F32 x, F32 dx, F32 lam_n, F32 lam_t, F32 w, B8 mask, B8 solved,
                            B8 near, F32 geoms, I32 types, F32 force, F32 friction, B8 touching, F32 point,
                            F32 normal, I32 geom, I32 anchor, F32 length, B8 tether_mask, F32 points, F32 reaction,
                            ffi::ResultBuffer<ffi::F32> x_out, ffi::ResultBuffer<ffi::F32> v_out,
                            ffi::ResultBuffer<ffi::F32> force_out, ffi::ResultBuffer<ffi::F32> friction_out,
                            ffi::ResultBuffer<ffi::PRED> touching_out, ffi::ResultBuffer<ffi::F32> point_out,
                            ffi::ResultBuffer<ffi::F32> normal_out, ffi::ResultBuffer<ffi::S32> geom_out,
                            ffi::ResultBuffer<ffi::PRED> miss, ffi::ResultBuffer<ffi::F32> reaction_out,
                            float distance, float slack, int64_t cull, float h, float damp, float alpha,
                            int64_t tethers) {
  ContactIn in;
  dim3 grid;
  ffi::Error e = contact_inputs(&in, &grid, x, dx, lam_n, lam_t, w, mask, solved, near, geoms, types, distance, slack,
                                cull, x_out->element_count());
  if (e.failure() || grid.y == 0) return e;
  FrameSums sums{force.typed_data(), friction.typed_data(), point.typed_data(), normal.typed_data(),
                 touching.typed_data(), geom.typed_data(), h, damp, alpha};
  sums.in_place = force.typed_data() == force_out->typed_data() &&
                  friction.typed_data() == friction_out->typed_data() &&
                  point.typed_data() == point_out->typed_data() && normal.typed_data() == normal_out->typed_data() &&
                  touching.typed_data() == touching_out->typed_data() && geom.typed_data() == geom_out->typed_data();
  const int64_t P = in.particles, scenes = grid.y;
  if ((e = stride_of(force.element_count(), P, scenes, "force", &sums.s_force)).failure()) return e;
  if ((e = stride_of(friction.element_count(), 3 * P, scenes, "friction", &sums.s_friction)).failure()) return e;
  if ((e = stride_of(point.element_count(), 3 * P, scenes, "point", &sums.s_point)).failure()) return e;
  if ((e = stride_of(normal.element_count(), 3 * P, scenes, "normal", &sums.s_normal)).failure()) return e;
  if ((e = stride_of(touching.element_count(), P, scenes, "touching", &sums.s_touching)).failure()) return e;
  if ((e = stride_of(geom.element_count(), P, scenes, "geom", &sums.s_geom)).failure()) return e;
  const int64_t blocks = grid.x;
  if (reaction_out->element_count() != static_cast<size_t>(3 * blocks * scenes)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "the reaction must be (" + std::to_string(blocks) +
                                                            ", 3) a scene, a slot a block of particles");
  }
  TetherIn t{anchor.typed_data(), length.typed_data(), points.typed_data(), reaction.typed_data(),
             tether_mask.typed_data()};
  t.on = tethers != 0;
  if (t.on) {
    auto pd = points.dimensions();
    if (pd.size() < 2 || pd.back() != 3 || pd[pd.size() - 2] < 1) {
      return ffi::Error(ffi::ErrorCode::kInvalidArgument, "the tethers' anchor points must be (..., A, 3), A >= 1");
    }
    t.anchors = static_cast<int>(pd[pd.size() - 2]);
    if ((e = stride_of(anchor.element_count(), P, scenes, "tether anchor", &t.s_anchor)).failure()) return e;
    if ((e = stride_of(length.element_count(), P, scenes, "tether length", &t.s_length)).failure()) return e;
    if ((e = stride_of(tether_mask.element_count(), P, scenes, "tether mask", &t.s_mask)).failure()) return e;
    e = stride_of(points.element_count(), 3 * t.anchors, scenes, "anchor points", &t.s_points);
    if (e.failure()) return e;
    if ((e = stride_of(reaction.element_count(), 3 * blocks, scenes, "reaction", &t.s_reaction)).failure()) return e;
  }
  const EndOut out{x_out->typed_data(), v_out->typed_data(), force_out->typed_data(), friction_out->typed_data(),
                   point_out->typed_data(), normal_out->typed_data(), touching_out->typed_data(),
                   geom_out->typed_data(), miss->typed_data()};
  contact_end_kernel<<<grid, kContactThreads, 0, stream>>>(in, sums, out, t, reaction_out->typed_data());
  return launched("contact end");
}

// The labels: a block a scene.
__global__ void __launch_bounds__(512) label_kernel(LabelIn in, float* force, float* unassigned) {
  extern __shared__ float4 label_smem[];
  const int64_t scene = blockIdx.x;
  label_scene(in, scene, reinterpret_cast<float*>(label_smem), force + scene * in.n, unassigned + scene, threadIdx.x,
              blockDim.x);
}

// points (N, 3), point_mask (N,) int32, contacts (M, 3), forces (M,), contact_mask (M,) int32;
// results force (N,) and unassigned (1,). Attributes: eps^2, xi, whether xi is the paper's 0.5.
ffi::Error labels_impl(cudaStream_t stream, F32 points, I32 point_mask, F32 contacts, F32 forces, I32 contact_mask,
                       ffi::ResultBuffer<ffi::F32> force, ffi::ResultBuffer<ffi::F32> unassigned, float r2,
                       float exponent, int64_t paper) {
  auto dp = points.dimensions(), dc = contacts.dimensions();
  if (dp.size() < 2 || dp.back() != 3 || dc.size() < 2 || dc.back() != 3) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "points and contacts must be (..., N, 3) and (..., M, 3)");
  }
  const int64_t n = dp[dp.size() - 2], m = dc[dc.size() - 2];
  const int64_t scenes = static_cast<int64_t>(unassigned->element_count());
  if (scenes == 0) return ffi::Error::Success();  // no points: every contact's force is unassigned
  LabelIn in{points.typed_data(), contacts.typed_data(), forces.typed_data(), point_mask.typed_data(),
             contact_mask.typed_data(), 0, 0, 0, 0, 0, static_cast<int>(n), static_cast<int>(m), r2, exponent, paper != 0};
  ffi::Error e = stride_of(points.element_count(), 3 * n, scenes, "points", &in.s_points);
  if (e.failure()) return e;
  if ((e = stride_of(point_mask.element_count(), n, scenes, "point_mask", &in.s_point_mask)).failure()) return e;
  if (m > 0) {
    if ((e = stride_of(contacts.element_count(), 3 * m, scenes, "contacts", &in.s_contacts)).failure()) return e;
    if ((e = stride_of(forces.element_count(), m, scenes, "forces", &in.s_forces)).failure()) return e;
    if ((e = stride_of(contact_mask.element_count(), m, scenes, "contact_mask", &in.s_contact_mask)).failure()) return e;
  }
  int device = 0, limit = 0;
  cudaGetDevice(&device);
  cudaDeviceGetAttribute(&limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device);
  const size_t bytes = label_bytes(in.n, in.m);
  if (bytes > static_cast<size_t>(limit)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "the labels of " + std::to_string(n) + " points and " +
                                                            std::to_string(m) + " contacts need " + std::to_string(bytes) +
                                                            " bytes of shared memory, a block may have " + std::to_string(limit));
  }
  cudaFuncSetAttribute(label_kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes));
  label_kernel<<<static_cast<unsigned>(scenes), 512, bytes, stream>>>(in, force->typed_data(), unassigned->typed_data());
  return launched("labels");
}

#endif  // __CUDACC__

// The same sweep for one scene on the host, rows one after another (a colour's rows share no
// particle, so any order within a colour is the kernel's result): a check of the projection on a
// machine without a GPU. ptrs: the 18 constraint arrays in the FFI order, then x0 and dx (P, 3);
// dims: rows, colours and aux rows of each kind (9 ints); layout: read x0 from a packed copy (as
// the kernel's shared memory, 1), from the (P, 3) rows (as its global reads, 0), or hold the
// positions x0 + dx (2); pairs: null, or the self-collision pass after the sweep (its n, vel and
// shift zeroed here; shift_out gets the shift). Writes dx_out (P, 3).
void host_sweep(const Kind* kinds, const float* x0_g, const float* dx_g, int particles, float alpha_scale,
                int layout, PairList* pairs, float* dx_out) {
  float* scratch = new float[6 * particles];
  const Particles dx{scratch}, x0{scratch + 3 * particles};  // dx: y in the positions layout
  const GlobalX0 x0_rows{x0_g};
  for (int q = 0; q < particles; ++q) {
    const V3 d = {dx_g[3 * q], dx_g[3 * q + 1], dx_g[3 * q + 2]};
    dx.set(q, layout == kLayoutPositions ? x0_rows.get(q) + d : d);
    x0.set(q, {x0_g[3 * q], x0_g[3 * q + 1], x0_g[3 * q + 2]});
  }
  if (layout == kLayoutShared) all_kinds(kinds, 0, 0, 1, alpha_scale, x0, dx);
  else if (layout == kLayoutPositions) all_kinds(kinds, 0, 0, 1, alpha_scale, Origin{}, dx);
  else all_kinds(kinds, 0, 0, 1, alpha_scale, x0_rows, dx);
  if (pairs) {
    for (int q = 0; q < particles; ++q) pairs->n[q] = 0.0f;
    for (int q = 0; q < 3 * particles; ++q) pairs->vel[q] = pairs->shift[q] = 0.0f;
    if (layout == kLayoutShared) pair_passes(*pairs, 0, 0, 1, particles, x0, dx);
    else if (layout == kLayoutPositions) pair_passes(*pairs, 0, 0, 1, particles, x0_rows, Moved{dx, x0_rows});
    else pair_passes(*pairs, 0, 0, 1, particles, x0_rows, dx);
  }
  for (int q = 0; q < particles; ++q) {
    V3 v = layout == kLayoutPositions ? moved_by_sweep(dx, x0_rows, dx_g, q) : dx.get(q);
    if (pairs) v = v + V3{pairs->vel[3 * q], pairs->vel[3 * q + 1], pairs->vel[3 * q + 2]};
    dx_out[3 * q] = v.x;
    dx_out[3 * q + 1] = v.y;
    dx_out[3 * q + 2] = v.z;
  }
  delete[] scratch;
}

void host_kinds(const void* const* ptrs, const int* dims, Kind* kinds) {
  for (int t = 0; t < 3; ++t) {
    const void* const* a = ptrs + 6 * t;
    kinds[t] = Kind{static_cast<const int32_t*>(a[0]), static_cast<const float*>(a[1]),
                    static_cast<const float*>(a[2]), static_cast<const float*>(a[3]),
                    static_cast<const float*>(a[4]), static_cast<const int32_t*>(a[5]),
                    0, 0, 0, 0, 0, 0, dims[3 * t], dims[3 * t + 1], dims[3 * t + 2],
                    static_cast<const int32_t*>(ptrs[20 + t]), 0};
  }
}

}  // namespace

extern "C" int VhrXpbdSweepHost(const void* const* ptrs, const int* dims, int particles, float alpha_scale,
                                int layout, float* dx_out) {
  Kind kinds[3];
  host_kinds(ptrs, dims, kinds);
  host_sweep(kinds, static_cast<const float*>(ptrs[18]), static_cast<const float*>(ptrs[19]), particles, alpha_scale,
        layout, nullptr, dx_out);
  return 0;
}

// The folded sweep (VHR_SWEEP_FOLD's, fold_sweep) of `scenes` scenes on the host: x0 and dx (ptrs[18],
// ptrs[19]) are (scenes, P, 3), the rows shared; writes dx_out (scenes, P, 3).
extern "C" int VhrXpbdSweepFoldHost(const void* const* ptrs, const int* dims, int particles, int scenes,
                                    float alpha_scale, float* dx_out) {
  Kind kinds[3];
  host_kinds(ptrs, dims, kinds);
  std::vector<float> held(static_cast<size_t>(3) * particles * scenes);
  fold_sweep(kinds, static_cast<const float*>(ptrs[18]), static_cast<const float*>(ptrs[19]), dx_out, particles,
             scenes, alpha_scale, held.data(), 0, 1);
  return 0;
}

// The sweep and the self-collision pass on the host: pair_ptrs w (P,), pi, pj (capacity,), count
// (1,); writes dx_out and shift_out (P, 3).
extern "C" int VhrXpbdSweepPairsHost(const void* const* ptrs, const int* dims, int particles, float alpha_scale,
                                     int layout, const void* const* pair_ptrs, int capacity,
                                     float distance, float mu_s, float mu_k, float* dx_out, float* shift_out) {
  Kind kinds[3];
  host_kinds(ptrs, dims, kinds);
  float* n = new float[particles];
  float* vel = new float[3 * particles];
  PairList L{static_cast<const int32_t*>(pair_ptrs[1]), static_cast<const int32_t*>(pair_ptrs[2]),
             static_cast<const int32_t*>(pair_ptrs[3]), static_cast<const float*>(pair_ptrs[0]),
             0, 0, 0, 0, capacity, distance, mu_s, mu_k, n, vel, shift_out};
  host_sweep(kinds, static_cast<const float*>(ptrs[18]), static_cast<const float*>(ptrs[19]), particles, alpha_scale,
        layout, &L, dx_out);
  delete[] n;
  delete[] vel;
  return 0;
}

// The pair search of one scene on the host (one thread): x (P, 3), mask (P,), rest (P, 3) or null,
// scalars (3,) as the handler's; writes pi, pj (capacity,) and stats (4,).
extern "C" int VhrPairSearchHost(const float* x, const int32_t* mask, const float* rest, const float* scalars,
                                 int particles, int capacity, int per_particle, int cell_capacity, int table_size,
                                 int candidate_limit, int32_t* pi, int32_t* pj, int32_t* stats) {
  const Search s{particles, capacity, per_particle, cell_capacity, table_size, candidate_limit,
                 scalars[0], scalars[1], scalars[2], rest != nullptr};
  std::vector<float> scratch(search_bytes(particles, table_size, 1) / sizeof(float));
  search_scene(s, search_scratch(scratch.data(), particles, table_size, 1), x, mask, rest, pi, pj, stats, 0, 1);
  return 0;
}

// The contacts of one scene on the host: in (P particles, G geoms, strides 0) -> out.
extern "C" int VhrContactsHost(const float* x, const float* dx, const float* lam_n, const float* lam_t, const float* w,
                               const bool* mask, const bool* solved, const bool* near, const float* geoms,
                               const int32_t* types, int particles, int geom_count, float distance, float slack,
                               int cull, float* dx_out, float* lam_n_out, float* lam_t_out, float* surface,
                               float* normal, int32_t* geom, bool* miss) {
  const ContactIn in{x, dx, lam_n, lam_t, w, geoms, mask, solved, near, types, 0, 0, 0, 0, 0,
                     particles, geom_count, distance, slack, cull != 0};
  const ContactOut out{dx_out, lam_n_out, lam_t_out, surface, normal, geom, miss};
  for (int q = 0; q < particles; ++q) contact_one(in, out, 0, q);
  return 0;
}

// The contacts and the substep's end of one scene on the host: sums_in force, friction, point, normal
// (floats), touching (bool) and geom (int32); the tethers (where `tethers`: anchor, length, mask, the
// anchor points (anchors, 3), the reaction so far (a slot a block of kContactThreads particles)); out x,
// v, force, friction, point, normal, then touching (bool), geom (int32), miss (bool), the reaction. The
// sums' results may be their inputs (the same pointers: updated in place, as on the GPU).
extern "C" int VhrContactEndHost(const float* x, const float* dx, const float* lam_n, const float* lam_t,
                                 const float* w, const bool* mask, const bool* solved, const bool* near,
                                 const float* geoms, const int32_t* types, int particles, int geom_count,
                                 float distance, float slack, int cull, const float* force, const float* friction,
                                 const float* point, const float* normal, const bool* touching, const int32_t* geom,
                                 float h, float damp, float alpha, const int32_t* anchor, const float* length,
                                 const bool* tether_mask, const float* points, int anchors, const float* reaction,
                                 int tethers, float* x_out, float* v_out, float* force_out, float* friction_out,
                                 float* point_out, float* normal_out, bool* touching_out, int32_t* geom_out,
                                 bool* miss, float* reaction_out) {
  const ContactIn in{x, dx, lam_n, lam_t, w, geoms, mask, solved, near, types, 0, 0, 0, 0, 0,
                     particles, geom_count, distance, slack, cull != 0};
  FrameSums sums{force, friction, point, normal, touching, geom, h, damp, alpha};
  sums.in_place = force == force_out && friction == friction_out && point == point_out && normal == normal_out &&
                  touching == touching_out && geom == geom_out;
  const EndOut out{x_out, v_out, force_out, friction_out, point_out, normal_out, touching_out, geom_out, miss};
  TetherIn t{anchor, length, points, reaction, tether_mask};
  t.anchors = anchors;
  t.on = tethers != 0;
  const int blocks = (particles + kContactThreads - 1) / kContactThreads;
  for (int b = 0; b < blocks; ++b) {
    V3 sum = {0.0f, 0.0f, 0.0f};
    for (int q = b * kContactThreads; q < particles && q < (b + 1) * kContactThreads; ++q) {
      sum = sum + contact_end(in, sums, out, t, 0, q);
    }
    if (t.on) store3(reaction_out + 3 * b, load3(reaction + 3 * b) + sum);
  }
  return 0;
}

// The labels of one scene on the host.
extern "C" int VhrLabelForcesHost(const float* points, const int32_t* point_mask, const float* contacts,
                                  const float* forces, const int32_t* contact_mask, int n, int m, float r2,
                                  float exponent, int paper, float* force, float* unassigned) {
  const LabelIn in{points, contacts, forces, point_mask, contact_mask, 0, 0, 0, 0, 0, n, m, r2, exponent, paper != 0};
  std::vector<float> scratch(label_bytes(n, m) / sizeof(float));
  label_scene(in, 0, scratch.data(), force, unassigned, 0, 1);
  return 0;
}

#ifdef __CUDACC__
XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrXpbdSweep, sweep_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<F32>()   // x0
                                  .Arg<F32>()   // dx
                                  .Arg<I32>().Arg<I32>().Arg<I32>()   // the colours' extents
                                  .Ret<F32>()
                                  .Attr<int64_t>("stretch_colors")
                                  .Attr<int64_t>("shear_colors")
                                  .Attr<int64_t>("bend_colors")
                                  .Attr<float>("alpha_scale")
                                  .Attr<int64_t>("threads")
                                  .Attr<int64_t>("layout")
                                  .Attr<int64_t>("group"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrXpbdSweepPairs, sweep_pairs_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<F32>()   // x0
                                  .Arg<F32>()   // dx
                                  .Arg<F32>()   // w
                                  .Arg<I32>()   // pi
                                  .Arg<I32>()   // pj
                                  .Arg<I32>()   // count
                                  .Arg<I32>().Arg<I32>().Arg<I32>()   // the colours' extents
                                  .Ret<F32>()   // dx
                                  .Ret<F32>()   // shift
                                  .Ret<F32>()   // n (scratch)
                                  .Ret<F32>()   // vel (scratch)
                                  .Attr<int64_t>("stretch_colors")
                                  .Attr<int64_t>("shear_colors")
                                  .Attr<int64_t>("bend_colors")
                                  .Attr<float>("alpha_scale")
                                  .Attr<int64_t>("threads")
                                  .Attr<int64_t>("layout")
                                  .Attr<int64_t>("group")
                                  .Attr<float>("distance")
                                  .Attr<float>("mu_s")
                                  .Attr<float>("mu_k"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrPairSearch, search_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<F32>()   // x
                                  .Arg<I32>()   // mask
                                  .Arg<F32>()   // rest
                                  .Arg<F32>()   // scalars
                                  .Ret<ffi::Buffer<ffi::S32>>()   // pi
                                  .Ret<ffi::Buffer<ffi::S32>>()   // pj
                                  .Ret<ffi::Buffer<ffi::S32>>()   // stats
                                  .Attr<int64_t>("per_particle")
                                  .Attr<int64_t>("cell_capacity")
                                  .Attr<int64_t>("table_size")
                                  .Attr<int64_t>("candidate_limit")
                                  .Attr<int64_t>("has_rest")
                                  .Attr<int64_t>("threads"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrContacts, contacts_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<F32>()   // x
                                  .Arg<F32>()   // dx
                                  .Arg<F32>()   // lam_n
                                  .Arg<F32>()   // lam_t
                                  .Arg<F32>()   // w
                                  .Arg<B8>()    // mask
                                  .Arg<B8>()    // solved
                                  .Arg<B8>()    // near
                                  .Arg<F32>()   // geoms
                                  .Arg<I32>()   // types
                                  .Ret<F32>()   // dx
                                  .Ret<F32>()   // lam_n
                                  .Ret<F32>()   // lam_t
                                  .Ret<F32>()   // surface
                                  .Ret<F32>()   // normal
                                  .Ret<ffi::Buffer<ffi::S32>>()   // geom
                                  .Ret<B8>()    // miss
                                  .Attr<float>("distance")
                                  .Attr<float>("slack")
                                  .Attr<int64_t>("cull"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrContactEnd, contact_end_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>()   // x, dx, lam_n, lam_t, w
                                  .Arg<B8>().Arg<B8>().Arg<B8>()                            // mask, solved, near
                                  .Arg<F32>().Arg<I32>()                                    // geoms, types
                                  .Arg<F32>().Arg<F32>().Arg<B8>().Arg<F32>().Arg<F32>().Arg<I32>()  // the sums
                                  .Arg<I32>().Arg<F32>().Arg<B8>().Arg<F32>().Arg<F32>()    // the tethers, reaction
                                  .Ret<F32>().Ret<F32>()                                    // x, v
                                  .Ret<F32>().Ret<F32>().Ret<B8>()                          // force, friction, touching
                                  .Ret<F32>().Ret<F32>().Ret<ffi::Buffer<ffi::S32>>()       // point, normal, geom
                                  .Ret<B8>().Ret<F32>()                                     // miss, reaction
                                  .Attr<float>("distance")
                                  .Attr<float>("slack")
                                  .Attr<int64_t>("cull")
                                  .Attr<float>("h")
                                  .Attr<float>("damp")
                                  .Attr<float>("alpha")
                                  .Attr<int64_t>("tethers"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrLabelForces, labels_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<F32>()   // points
                                  .Arg<I32>()   // point_mask
                                  .Arg<F32>()   // contacts
                                  .Arg<F32>()   // forces
                                  .Arg<I32>()   // contact_mask
                                  .Ret<F32>()   // force
                                  .Ret<F32>()   // unassigned
                                  .Attr<float>("r2")
                                  .Attr<float>("exponent")
                                  .Attr<int64_t>("paper"));
#endif  // __CUDACC__
