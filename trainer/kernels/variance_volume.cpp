// The variance cost volume of CasMVSNet without autograd on the CPU, in one pass: for every reference pixel
// and depth hypothesis, each source view's feature is sampled (plane-sweep homography, bilinear, zeros
// outside, align_corners=True, as common.geometry.homography_warp does) and the variance over all views is
// written straight into the channels-last volume. No warped volumes are stored.
//
// Inputs (float32, CPU):
//   ref    (B, h, w, C)     reference features, contiguous (channels last)
//   src    (B, N, h, w, C)  source features, contiguous (channels last)
//   rot    (B, N, 3, 3)     rotation part of src_proj @ inverse(ref_proj) (pixels at the stage's size)
//   trans  (B, N, 3)        its translation part
//   hyp    (B, D, h, w)     depth hypotheses, any strides (stage 1 passes a broadcast view)
// Output (B, D, h, w, C) contiguous: variance = (sum of squares - sum^2 / V) / V over the V = N + 1 views,
// the operation order of trainer.model.accumulate_variance. Pixel centres are at integer coordinates; x is
// the column, y the row. The arithmetic of the coordinates follows homography_warp and grid_sample.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <cmath>
#include <vector>

namespace {

struct Geometry {
  int64_t B, H, W, N, D;
  int64_t hyp_stride[4];
  const float* ref;
  const float* src;
  const float* rot;
  const float* trans;
  const float* hyp;
  float* out;
};

// The source pixel coordinates (ix, iy) that every pixel x of a row samples at its depth hypothesis, per
// view: homography_warp's grid u / ((W - 1) / 2) - 1, unnormalised as grid_sample does, ((g + 1) / 2) * (W - 1).
// rotated (W, N, 3): rot @ (x, y, 1); depth (W); ix, iy (N, W). A plain loop the compiler vectorises.
void source_coordinates(const Geometry& g, int64_t b, const float* rotated, const float* depth, float* ix,
                        float* iy) {
  const float half_w = static_cast<float>((g.W - 1) / 2.0), half_h = static_cast<float>((g.H - 1) / 2.0);
  const float size_w = static_cast<float>(g.W - 1), size_h = static_cast<float>(g.H - 1);
  for (int64_t n = 0; n < g.N; ++n) {
    const float* t = g.trans + (b * g.N + n) * 3;
    const float t0 = t[0], t1 = t[1], t2 = t[2];
    float* __restrict__ out_x = ix + n * g.W;
    float* __restrict__ out_y = iy + n * g.W;
    for (int64_t x = 0; x < g.W; ++x) {
      const float* r = rotated + (x * g.N + n) * 3;
      const float px = r[0] * depth[x] + t0, py = r[1] * depth[x] + t1, pz = r[2] * depth[x] + t2;
      out_x[x] = ((px / pz / half_w - 1.0f + 1.0f) / 2.0f) * size_w;
      out_y[x] = ((py / pz / half_h - 1.0f + 1.0f) / 2.0f) * size_h;
    }
  }
}

template <int C>
void variance_rows(const Geometry& g, int64_t begin, int64_t end) {
  const float views = static_cast<float>(g.N + 1);
  const float neg_inv_views = -1.0f / views;
  const float size_w = static_cast<float>(g.W - 1), size_h = static_cast<float>(g.H - 1);
  const float zeros[C] = {};
  std::vector<float> rotated(3 * g.N * g.W), depth(g.W), ix(g.N * g.W), iy(g.N * g.W);
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / g.H, y = row % g.H;
    const float fy = static_cast<float>(y);
    for (int64_t x = 0; x < g.W; ++x) {  // rot @ (x, y, 1) of every pixel of the row and view
      const float fx = static_cast<float>(x);
      for (int64_t n = 0; n < g.N; ++n) {
        const float* m = g.rot + (b * g.N + n) * 9;
        for (int i = 0; i < 3; ++i) rotated[(x * g.N + n) * 3 + i] = m[3 * i] * fx + m[3 * i + 1] * fy + m[3 * i + 2];
      }
    }
    // depth by depth along the row: neighbouring pixels read neighbouring source taps
    for (int64_t d = 0; d < g.D; ++d) {
      const float* hyp = g.hyp + b * g.hyp_stride[0] + d * g.hyp_stride[1] + y * g.hyp_stride[2];
      for (int64_t x = 0; x < g.W; ++x) depth[x] = hyp[x * g.hyp_stride[3]];
      source_coordinates(g, b, rotated.data(), depth.data(), ix.data(), iy.data());
      for (int64_t x = 0; x < g.W; ++x) {
        const float* r = g.ref + ((b * g.H + y) * g.W + x) * C;
        float sum[C], sq[C];
        for (int c = 0; c < C; ++c) {
          sum[c] = r[c];
          sq[c] = r[c] * r[c];
        }
        for (int64_t n = 0; n < g.N; ++n) {
          // bilinear taps nw, ne, sw, se; a tap outside the image reads zeros with weight 0
          const float u = ix[n * g.W + x], v = iy[n * g.W + x];
          const float x0 = std::floor(u), y0 = std::floor(v);
          const bool finite = std::isfinite(x0) && std::isfinite(y0);
          const float wx1 = u - x0, wx0 = (x0 + 1.0f) - u, wy1 = v - y0, wy0 = (y0 + 1.0f) - v;
          const float tap_weight[4] = {wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1};
          const float* base = g.src + (b * g.N + n) * g.H * g.W * C;
          const float* tap[4];
          float weight[4];
          for (int k = 0; k < 4; ++k) {
            const float tx = x0 + static_cast<float>(k & 1), ty = y0 + static_cast<float>(k >> 1);
            const bool inside = finite && tx >= 0.0f && tx <= size_w && ty >= 0.0f && ty <= size_h;
            tap[k] = inside ? base + (static_cast<int64_t>(ty) * g.W + static_cast<int64_t>(tx)) * C : zeros;
            weight[k] = inside ? tap_weight[k] : 0.0f;
          }
          const float* __restrict__ nw = tap[0];
          const float* __restrict__ ne = tap[1];
          const float* __restrict__ sw = tap[2];
          const float* __restrict__ se = tap[3];
          for (int c = 0; c < C; ++c) {
            const float value = nw[c] * weight[0] + ne[c] * weight[1] + sw[c] * weight[2] + se[c] * weight[3];
            sum[c] += value;
            sq[c] += value * value;
          }
        }
        float* out = g.out + (((b * g.D + d) * g.H + y) * g.W + x) * C;
        for (int c = 0; c < C; ++c) out[c] = (sq[c] + neg_inv_views * sum[c] * sum[c]) / views;
      }
    }
  }
}

template <int C>
void run(const Geometry& g) {
  at::parallel_for(0, g.B * g.H, 1, [&](int64_t begin, int64_t end) { variance_rows<C>(g, begin, end); });
}

at::Tensor variance_volume(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& rot,
                           const at::Tensor& trans, const at::Tensor& hyp) {
  TORCH_CHECK(ref.dim() == 4 && src.dim() == 5 && rot.dim() == 4 && trans.dim() == 3 && hyp.dim() == 4,
              "variance_volume: expected ref (B,h,w,C), src (B,N,h,w,C), rot (B,N,3,3), trans (B,N,3), "
              "hyp (B,D,h,w)");
  for (const at::Tensor* t : {&ref, &src, &rot, &trans, &hyp}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kFloat, "variance_volume: float32 CPU tensors");
  }
  TORCH_CHECK(ref.is_contiguous() && src.is_contiguous() && rot.is_contiguous() && trans.is_contiguous(),
              "variance_volume: ref, src, rot and trans must be contiguous");
  const int64_t B = ref.size(0), H = ref.size(1), W = ref.size(2), C = ref.size(3);
  const int64_t N = src.size(1), D = hyp.size(1);
  TORCH_CHECK(N >= 1 && src.size(0) == B && src.size(2) == H && src.size(3) == W && src.size(4) == C,
              "variance_volume: src must be (B, N >= 1, h, w, C) like ref");
  TORCH_CHECK(hyp.size(0) == B && hyp.size(2) == H && hyp.size(3) == W, "variance_volume: hyp must be (B,D,h,w)");
  TORCH_CHECK(rot.size(0) == B && rot.size(1) == N && rot.size(2) == 3 && rot.size(3) == 3 && trans.size(0) == B &&
                  trans.size(1) == N && trans.size(2) == 3,
              "variance_volume: rot must be (B,N,3,3), trans (B,N,3)");
  at::Tensor out = at::empty({B, D, H, W, C}, ref.options());
  Geometry g{B, H, W, N, D, {hyp.stride(0), hyp.stride(1), hyp.stride(2), hyp.stride(3)},
             ref.data_ptr<float>(), src.data_ptr<float>(), rot.data_ptr<float>(), trans.data_ptr<float>(),
             hyp.data_ptr<float>(), out.data_ptr<float>()};
  switch (C) {
    case 8: run<8>(g); break;
    case 16: run<16>(g); break;
    case 32: run<32>(g); break;
    default: TORCH_CHECK(false, "variance_volume: 8, 16 or 32 channels (CasMVSNet's), got ", C);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY(sda_mvs, m) {
  m.def("variance_volume(Tensor ref, Tensor src, Tensor rot, Tensor trans, Tensor hyp) -> Tensor");
  m.impl("variance_volume", c10::DispatchKey::CPU, &variance_volume);
}
