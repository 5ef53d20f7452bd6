// One coloured Gauss-Seidel sweep of the cloth constraints (stretch, shear, isometric bend) per
// scene, with the scene's x0 and dx held in shared memory through the whole sweep: the XLA FFI
// handler behind vhr_jax/sim/cuda_sweep.py (SolverConfig.color_update="cuda"), the projection of
// vhr_jax/sim/gs_kernel.py for a substep's only iteration (multipliers start at zero and are not
// returned).
//
// The Pallas (Triton) kernel of gs_kernel.py gathers every particle of every row from global
// memory (L1 / L2) because Triton cannot gather from a scratch buffer; here a block of threads
// is one scene: it loads the scene's particles into shared memory once (24 bytes a particle: x0
// and dx as three floats each; 111 KB for the 4,638-particle gown, so two scenes fit an H100
// SM's 228 KB), projects every colour of every kind with a barrier between colours (rows of one
// colour share no particle), and writes dx back once. With x0_shared = 0 (or -1 where 24 bytes a
// particle do not fit) only dx is held (12 bytes a particle) and x0 is read where it lies.
//
// Inputs, in order (the layout of gs_kernel.Packed, per kind stretch, shear, bend): idx (arity, R)
// int32, w (arity, R), rest (R,), compliance (R,), aux (n_aux, R), mask (R,) int32; then x0 and dx
// (P, 4) float32 (a zero fourth lane). Each input may carry leading batch dimensions (jax.ffi's
// vmap_method="expand_dims"): size-1 ones (shared by every scene, as a cloth's constraints are) or
// the scenes' (read per scene). Output: dx (P, 4) per scene. Attributes: the colour count of each
// kind, alpha_scale = 1 / h^2, threads per block, x0_shared (1, 0 or -1: 1 where it fits).
//
// Compiled by nvcc for the GPU; compiled as plain C++ (no CUDA) it is the same projection on the
// host, rows one after another (VhrXpbdSweepHost), which the tests compare with the XLA sweep.
#include <cmath>
#include <cstdint>
#include <string>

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
};

__host__ __device__ __forceinline__ float safe_div(float num, float den) { return den != 0.0f ? num / den : 0.0f; }

__host__ __device__ __forceinline__ float root(float sq) { return sq > kTinySq ? std::sqrt(sq) : 0.0f; }

struct V3 {
  float x, y, z;
};

__host__ __device__ __forceinline__ V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
__host__ __device__ __forceinline__ V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
__host__ __device__ __forceinline__ V3 operator*(V3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
__host__ __device__ __forceinline__ float dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
__host__ __device__ __forceinline__ V3 vdiv(V3 a, float s) { return {safe_div(a.x, s), safe_div(a.y, s), safe_div(a.z, s)}; }

__host__ __device__ __forceinline__ V3 load3(const float* s, int p) { return {s[3 * p], s[3 * p + 1], s[3 * p + 2]}; }
__host__ __device__ __forceinline__ void store3(float* s, int p, V3 v) {
  s[3 * p] = v.x;
  s[3 * p + 1] = v.y;
  s[3 * p + 2] = v.z;
}

// Where x0 is read from: a packed (P, 3) copy (shared memory on the GPU), or the (P, 4) input rows
// themselves (global memory through the read-only cache on the GPU).
struct PackedX0 {
  const float* s;
  __host__ __device__ __forceinline__ V3 operator()(int p) const { return load3(s, p); }
};

struct RowX0 {
  const float* g;
  __host__ __device__ __forceinline__ V3 operator()(int p) const {
#ifdef __CUDA_ARCH__
    float4 v = __ldg(reinterpret_cast<const float4*>(g) + p);
    return {v.x, v.y, v.z};
#else
    return {g[4 * p], g[4 * p + 1], g[4 * p + 2]};
#endif
  }
};

// (x_b - x_a) as (x0_b - x0_a) + (dx_b - dx_a), the kernel's relative coordinates.
template <class X0>
__host__ __device__ __forceinline__ V3 rel(const X0& x0, const float* dx, int a, int b) {
  return (x0(b) - x0(a)) + (load3(dx, b) - load3(dx, a));
}

__host__ __device__ inline void add(float* dx, int p, V3 corr) { store3(dx, p, load3(dx, p) + corr); }

template <class X0>
__host__ __device__ inline void stretch(const Kind& k, int64_t scene, int row, float a_scale, const X0& x0, float* dx) {
  const int R = k.rows;
  const int32_t* idx = k.idx + scene * k.s_idx;
  const float* w = k.w + scene * k.s_w;
  int i0 = idx[row], i1 = idx[R + row];
  float w0 = w[row], w1 = w[R + row];
  float at = k.comp[scene * k.s_comp + row] * a_scale;
  V3 d = rel(x0, dx, i0, i1);
  float length = root(dot(d, d));
  V3 n = vdiv(d, length);
  float dlam = safe_div(-(length - k.rest[scene * k.s_rest + row]), w0 + w1 + at);
  add(dx, i0, (n * -1.0f) * w0 * dlam);
  add(dx, i1, n * w1 * dlam);
}

template <class X0>
__host__ __device__ inline void shear(const Kind& k, int64_t scene, int row, float a_scale, const X0& x0, float* dx) {
  const int R = k.rows;
  const int32_t* idx = k.idx + scene * k.s_idx;
  const float* w = k.w + scene * k.s_w;
  const float* aux = k.aux + scene * k.s_aux;
  int i0 = idx[row], i1 = idx[R + row], i2 = idx[2 * R + row];
  float w0 = w[row], w1 = w[R + row], w2 = w[2 * R + row];
  float a00 = aux[row], a01 = aux[R + row], a10 = aux[2 * R + row], a11 = aux[3 * R + row];
  float at = k.comp[scene * k.s_comp + row] * a_scale;
  V3 e1 = rel(x0, dx, i0, i1), e2 = rel(x0, dx, i0, i2);
  V3 f1 = e1 * a00 + e2 * a10;
  V3 f2 = e1 * a01 + e2 * a11;
  float n1 = root(dot(f1, f1)), n2 = root(dot(f2, f2));
  float inv12 = safe_div(1.0f, n1 * n2);
  float c = dot(f1, f2) * inv12;
  float s1 = safe_div(c, n1 * n1), s2 = safe_div(c, n2 * n2);
  V3 g1 = f2 * inv12 - f1 * s1;
  V3 g2 = f1 * inv12 - f2 * s2;
  V3 ge1 = g1 * a00 + g2 * a01;
  V3 ge2 = g1 * a10 + g2 * a11;
  V3 g0 = (ge1 + ge2) * -1.0f;
  float denom = w0 * dot(g0, g0) + w1 * dot(ge1, ge1) + w2 * dot(ge2, ge2) + at;
  float dlam = safe_div(-(c - k.rest[scene * k.s_rest + row]), denom);
  add(dx, i0, g0 * w0 * dlam);
  add(dx, i1, ge1 * w1 * dlam);
  add(dx, i2, ge2 * w2 * dlam);
}

template <class X0>
__host__ __device__ inline void bend(const Kind& k, int64_t scene, int row, float a_scale, const X0& x0, float* dx) {
  const int R = k.rows;
  const int32_t* idx = k.idx + scene * k.s_idx;
  const float* w = k.w + scene * k.s_w;
  const float* aux = k.aux + scene * k.s_aux;
  int i[4];
  float ws[4], kw[4];
  for (int a = 0; a < 4; ++a) {
    i[a] = idx[a * R + row];
    ws[a] = w[a * R + row];
    kw[a] = aux[a * R + row];
  }
  float at = k.comp[scene * k.s_comp + row] * a_scale;
  V3 c = rel(x0, dx, i[0], i[1]) * kw[1] + rel(x0, dx, i[0], i[2]) * kw[2];
  c = c + rel(x0, dx, i[0], i[3]) * kw[3];
  float denom = ws[0] * kw[0] * kw[0] + ws[1] * kw[1] * kw[1] + ws[2] * kw[2] * kw[2] + ws[3] * kw[3] * kw[3] + at;
  V3 dlam = {safe_div(-c.x, denom), safe_div(-c.y, denom), safe_div(-c.z, denom)};
  for (int a = 0; a < 4; ++a) add(dx, i[a], dlam * (ws[a] * kw[a]));
}

template <class X0>
__host__ __device__ inline void project(const Kind& k, int t, int64_t scene, int row, float a_scale, const X0& x0,
                                        float* dx) {
  if (t == 0) stretch(k, scene, row, a_scale, x0, dx);
  else if (t == 1) shear(k, scene, row, a_scale, x0, dx);
  else bend(k, scene, row, a_scale, x0, dx);
}

#ifdef __CUDACC__
struct Params {
  Kind kind[3];
  const float4* x0;
  const float4* dx_in;
  float4* dx_out;
  int particles;
  float alpha_scale;
};

// kSharedX0: x0 copied into shared memory beside dx (24 bytes a particle), or read from global
// memory where it is (12 bytes a particle of shared memory, for dx alone).
template <bool kSharedX0>
__global__ void sweep_kernel(Params p) {
  extern __shared__ float smem[];
  float* dx = smem;
  float* x0_s = smem + 3 * p.particles;
  const int64_t scene = blockIdx.x;
  const float4* x0_g = p.x0 + scene * p.particles;
  const float4* dx_g = p.dx_in + scene * p.particles;
  for (int q = threadIdx.x; q < p.particles; q += blockDim.x) {
    float4 b = dx_g[q];
    store3(dx, q, {b.x, b.y, b.z});
    if (kSharedX0) {
      float4 a = x0_g[q];
      store3(x0_s, q, {a.x, a.y, a.z});
    }
  }
  __syncthreads();
  const PackedX0 x0_packed{x0_s};
  const RowX0 x0_rows{reinterpret_cast<const float*>(x0_g)};
  for (int t = 0; t < 3; ++t) {
    const Kind& k = p.kind[t];
    const int padded = k.rows / k.colors;
    const int32_t* mask = k.mask + scene * k.s_mask;
    for (int c = 0; c < k.colors; ++c) {
      for (int r = threadIdx.x; r < padded; r += blockDim.x) {
        const int row = c * padded + r;
        if (mask[row] == 0) continue;
        if (kSharedX0) project(k, t, scene, row, p.alpha_scale, x0_packed, dx);
        else project(k, t, scene, row, p.alpha_scale, x0_rows, dx);
      }
      __syncthreads();  // this colour's corrections before the next colour's reads
    }
  }
  float4* out = p.dx_out + scene * p.particles;
  for (int q = threadIdx.x; q < p.particles; q += blockDim.x) {
    V3 v = load3(dx, q);
    out[q] = make_float4(v.x, v.y, v.z, 0.0f);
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

ffi::Error fill_kind(Kind* k, const char* name, I32 idx, F32 w, F32 rest, F32 comp, F32 aux, I32 mask,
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
  return stride_of(mask.element_count(), R, scenes, "mask", &k->s_mask);
}

ffi::Error sweep_impl(cudaStream_t stream, I32 s_idx, F32 s_w, F32 s_rest, F32 s_comp, F32 s_aux, I32 s_mask,
                      I32 h_idx, F32 h_w, F32 h_rest, F32 h_comp, F32 h_aux, I32 h_mask, I32 b_idx, F32 b_w,
                      F32 b_rest, F32 b_comp, F32 b_aux, I32 b_mask, F32 x0, F32 dx, ffi::ResultBuffer<ffi::F32> out,
                      int64_t stretch_colors, int64_t shear_colors, int64_t bend_colors, float alpha_scale,
                      int64_t threads, int64_t x0_shared) {
  auto d = dx.dimensions();
  if (d.size() < 2 || d.back() != 4) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "dx must be (..., P, 4)");
  }
  const int64_t particles = d[d.size() - 2];
  const int64_t scenes = particles ? dx.element_count() / (particles * 4) : 0;
  if (x0.element_count() != dx.element_count()) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "x0 and dx must have the same shape");
  }
  if (threads < 32 || threads > 1024 || threads % 32) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "threads must be a multiple of 32 in [32, 1024], got " + std::to_string(threads));
  }
  if (scenes == 0) return ffi::Error::Success();
  Params p;
  ffi::Error e = fill_kind(&p.kind[0], "stretch", s_idx, s_w, s_rest, s_comp, s_aux, s_mask, stretch_colors, scenes);
  if (e.failure()) return e;
  if ((e = fill_kind(&p.kind[1], "shear", h_idx, h_w, h_rest, h_comp, h_aux, h_mask, shear_colors, scenes)).failure()) return e;
  if ((e = fill_kind(&p.kind[2], "bend", b_idx, b_w, b_rest, b_comp, b_aux, b_mask, bend_colors, scenes)).failure()) return e;
  p.x0 = reinterpret_cast<const float4*>(x0.typed_data());
  p.dx_in = reinterpret_cast<const float4*>(dx.typed_data());
  p.dx_out = reinterpret_cast<float4*>(out->typed_data());
  p.particles = static_cast<int>(particles);
  p.alpha_scale = alpha_scale;
  int device = 0, limit = 0;
  cudaGetDevice(&device);
  cudaDeviceGetAttribute(&limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device);
  const size_t per_particle = 3 * sizeof(float);
  const bool shared_x0 = x0_shared > 0 || (x0_shared < 0 && 2 * per_particle * particles <= static_cast<size_t>(limit));
  const size_t bytes = (shared_x0 ? 2 : 1) * per_particle * particles;
  if (bytes > static_cast<size_t>(limit)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "a scene of " + std::to_string(particles) + " particles needs " + std::to_string(bytes) +
                          " bytes of shared memory, a block may have " + std::to_string(limit));
  }
  auto kernel = shared_x0 ? sweep_kernel<true> : sweep_kernel<false>;
  cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes));
  // x0 shared: as much of the SM's L1 / shared memory as shared memory (two gown-sized scenes to an SM);
  // x0 global: the driver's split, which leaves L1 for the reads of x0.
  cudaFuncSetAttribute(kernel, cudaFuncAttributePreferredSharedMemoryCarveout,
                       shared_x0 ? cudaSharedmemCarveoutMaxShared : cudaSharedmemCarveoutDefault);
  kernel<<<static_cast<unsigned>(scenes), static_cast<unsigned>(threads), bytes, stream>>>(p);
  cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) {
    return ffi::Error(ffi::ErrorCode::kInternal, std::string("sweep kernel launch: ") + cudaGetErrorString(err));
  }
  return ffi::Error::Success();
}

#endif  // __CUDACC__

}  // namespace

// The same sweep for one scene on the host, rows one after another (a colour's rows share no
// particle, so any order within a colour is the kernel's result): a check of the projection on a
// machine without a GPU. ptrs: the 18 constraint arrays in the FFI order, then x0 and dx (P, 4);
// dims: rows, colours and aux rows of each kind (9 ints); x0_shared: read x0 from a packed copy
// (as the kernel's shared memory) or from the (P, 4) rows (as its global reads). Writes dx_out (P, 4);
// returns 0.
extern "C" int VhrXpbdSweepHost(const void* const* ptrs, const int* dims, int particles, float alpha_scale,
                                int x0_shared, float* dx_out) {
  Kind kinds[3];
  for (int t = 0; t < 3; ++t) {
    Kind& k = kinds[t];
    const void* const* a = ptrs + 6 * t;
    k = Kind{static_cast<const int32_t*>(a[0]), static_cast<const float*>(a[1]), static_cast<const float*>(a[2]),
             static_cast<const float*>(a[3]), static_cast<const float*>(a[4]), static_cast<const int32_t*>(a[5]),
             0, 0, 0, 0, 0, 0, dims[3 * t], dims[3 * t + 1], dims[3 * t + 2]};
  }
  const float* x0_g = static_cast<const float*>(ptrs[18]);
  const float* dx_g = static_cast<const float*>(ptrs[19]);
  float* x0 = new float[3 * particles];
  float* dx = new float[3 * particles];
  for (int q = 0; q < particles; ++q) {
    for (int c = 0; c < 3; ++c) {
      x0[3 * q + c] = x0_g[4 * q + c];
      dx[3 * q + c] = dx_g[4 * q + c];
    }
  }
  for (int t = 0; t < 3; ++t) {
    const Kind& k = kinds[t];
    const int padded = k.rows / k.colors;
    for (int c = 0; c < k.colors; ++c) {
      for (int r = 0; r < padded; ++r) {
        const int row = c * padded + r;
        if (k.mask[row] == 0) continue;
        if (x0_shared) project(k, t, 0, row, alpha_scale, PackedX0{x0}, dx);
        else project(k, t, 0, row, alpha_scale, RowX0{x0_g}, dx);
      }
    }
  }
  for (int q = 0; q < particles; ++q) {
    for (int c = 0; c < 3; ++c) dx_out[4 * q + c] = dx[3 * q + c];
    dx_out[4 * q + 3] = 0.0f;
  }
  delete[] x0;
  delete[] dx;
  return 0;
}

#ifdef __CUDACC__
XLA_FFI_DEFINE_HANDLER_SYMBOL(VhrXpbdSweep, sweep_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::PlatformStream<cudaStream_t>>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<I32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<F32>().Arg<I32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Ret<F32>()
                                  .Attr<int64_t>("stretch_colors")
                                  .Attr<int64_t>("shear_colors")
                                  .Attr<int64_t>("bend_colors")
                                  .Attr<float>("alpha_scale")
                                  .Attr<int64_t>("threads")
                                  .Attr<int64_t>("x0_shared"));
#endif  // __CUDACC__
