// The variance cost volume of CasMVSNet on the CPU in one pass, and its backward: for every reference pixel
// and depth hypothesis, each source view's feature is sampled (plane-sweep homography, bilinear, zeros
// outside, align_corners=True, as common.geometry.homography_warp does) and the variance over all views is
// written straight into the channels-last volume. No warped volumes are stored; the backward samples again.
//
// Inputs (float32 or float64, CPU):
//   ref    (B, h, w, C)     reference features, contiguous (channels last)
//   src    (B, N, h, w, C)  source features, contiguous (channels last)
//   rot    (B, N, 3, 3)     rotation part of src_proj @ inverse(ref_proj) (pixels at the stage's size)
//   trans  (B, N, 3)        its translation part
//   hyp    (B, D, h, w)     depth hypotheses, any strides (stage 1 passes a broadcast view)
// Volume (B, D, h, w, C) contiguous, or (B, h, w, D, C) with depth_last: variance = (sum of squares -
// sum^2 / V) / V over the V = N + 1 views, the operation order of trainer.model.accumulate_variance.
// Backward: d var / d view_i = 2 (view_i - mean) / V; a source view's gradient goes back to its four taps
// with their bilinear weights (per-thread buffers, summed in thread order: deterministic for a thread count).
// Pixel centres are at integer coordinates; x is the column, y the row. The coordinates' arithmetic follows
// homography_warp and grid_sample (compiled with -ffp-contract=off); a sample with non-finite coordinates
// (a point on the source camera's plane) reads zeros, where grid_sample would give NaN.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros_like.h>
#include <torch/library.h>

#include <cmath>
#include <tuple>
#include <vector>

namespace {

template <typename scalar_t>
struct Geometry {
  int64_t B, H, W, N, D;
  int64_t hyp_stride[4];
  int64_t vol_stride[4];  // of the volume (and its gradient) in elements: b, d, y, x (C innermost)
  const scalar_t* ref;
  const scalar_t* src;
  const scalar_t* rot;
  const scalar_t* trans;
  const scalar_t* hyp;
};

// rot @ (x, y, 1) of every pixel x of row y and every view: rotated (W, N, 3)
template <typename scalar_t>
void rotate_row(const Geometry<scalar_t>& g, int64_t b, int64_t y, scalar_t* __restrict__ rotated) {
  const scalar_t fy = static_cast<scalar_t>(y);
  for (int64_t x = 0; x < g.W; ++x) {
    const scalar_t fx = static_cast<scalar_t>(x);
    for (int64_t n = 0; n < g.N; ++n) {
      const scalar_t* m = g.rot + (b * g.N + n) * 9;
      for (int i = 0; i < 3; ++i) rotated[(x * g.N + n) * 3 + i] = m[3 * i] * fx + m[3 * i + 1] * fy + m[3 * i + 2];
    }
  }
}

// The source coordinates (ix, iy) (N, W) every pixel of a row samples at its hypothesis: homography_warp's
// grid u / ((W - 1) / 2) - 1, unnormalised as grid_sample does, ((g + 1) / 2) * (W - 1). depth (W): the
// row's hypotheses at one plane. A plain loop the compiler vectorises.
template <typename scalar_t>
void row_coordinates(const Geometry<scalar_t>& g, int64_t b, const scalar_t* __restrict__ rotated,
                     const scalar_t* __restrict__ depth, scalar_t* __restrict__ ix, scalar_t* __restrict__ iy) {
  const scalar_t half_w = static_cast<scalar_t>((g.W - 1) / 2.0), half_h = static_cast<scalar_t>((g.H - 1) / 2.0);
  const scalar_t size_w = static_cast<scalar_t>(g.W - 1), size_h = static_cast<scalar_t>(g.H - 1);
  for (int64_t n = 0; n < g.N; ++n) {
    const scalar_t* t = g.trans + (b * g.N + n) * 3;
    const scalar_t t0 = t[0], t1 = t[1], t2 = t[2];
    for (int64_t x = 0; x < g.W; ++x) {
      const scalar_t* r = rotated + (x * g.N + n) * 3;
      const scalar_t px = r[0] * depth[x] + t0, py = r[1] * depth[x] + t1, pz = r[2] * depth[x] + t2;
      ix[n * g.W + x] = ((px / pz / half_w - scalar_t(1) + scalar_t(1)) / scalar_t(2)) * size_w;
      iy[n * g.W + x] = ((py / pz / half_h - scalar_t(1) + scalar_t(1)) / scalar_t(2)) * size_h;
    }
  }
}

// The four bilinear taps (nw, ne, sw, se) of every view at pixel x: pointers to C channel values (zeros:
// a zero vector, for taps outside the image) and weights (0 outside); taps, weights (N, 4).
template <typename scalar_t, int C>
void pixel_taps(const Geometry<scalar_t>& g, int64_t b, const scalar_t* ix, const scalar_t* iy, int64_t x,
                const scalar_t* zeros, const scalar_t** taps, scalar_t* weights) {
  const scalar_t size_w = static_cast<scalar_t>(g.W - 1), size_h = static_cast<scalar_t>(g.H - 1);
  for (int64_t n = 0; n < g.N; ++n) {
    const scalar_t u = ix[n * g.W + x], v = iy[n * g.W + x];
    const scalar_t x0 = std::floor(u), y0 = std::floor(v);
    const bool finite = std::isfinite(x0) && std::isfinite(y0);
    const scalar_t wx1 = u - x0, wx0 = (x0 + 1) - u, wy1 = v - y0, wy0 = (y0 + 1) - v;
    const scalar_t tap_weight[4] = {wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1};
    const scalar_t* base = g.src + (b * g.N + n) * g.H * g.W * C;
    for (int k = 0; k < 4; ++k) {
      const scalar_t tx = x0 + static_cast<scalar_t>(k & 1), ty = y0 + static_cast<scalar_t>(k >> 1);
      const bool inside = finite && tx >= 0 && tx <= size_w && ty >= 0 && ty <= size_h;
      taps[4 * n + k] = inside ? base + (static_cast<int64_t>(ty) * g.W + static_cast<int64_t>(tx)) * C : zeros;
      weights[4 * n + k] = inside ? tap_weight[k] : scalar_t(0);
    }
  }
}

// View n's bilinear sample at the pixel whose taps pixel_taps wrote: C values into value.
template <typename scalar_t, int C>
inline void view_sample(const scalar_t* const* taps, const scalar_t* weights, int64_t n,
                        scalar_t* __restrict__ value) {
  const scalar_t* __restrict__ nw = taps[4 * n];
  const scalar_t* __restrict__ ne = taps[4 * n + 1];
  const scalar_t* __restrict__ sw = taps[4 * n + 2];
  const scalar_t* __restrict__ se = taps[4 * n + 3];
  const scalar_t w0 = weights[4 * n], w1 = weights[4 * n + 1], w2 = weights[4 * n + 2], w3 = weights[4 * n + 3];
  for (int c = 0; c < C; ++c) value[c] = nw[c] * w0 + ne[c] * w1 + sw[c] * w2 + se[c] * w3;
}

// Per-thread scratch of a row: its rotated pixels, one plane's hypotheses and coordinates, one pixel's taps.
template <typename scalar_t, int C>
struct RowScratch {
  explicit RowScratch(const Geometry<scalar_t>& g)
      : rotated(3 * g.N * g.W), depth(g.W), ix(g.N * g.W), iy(g.N * g.W), taps(4 * g.N), weights(4 * g.N) {}

  void plane(const Geometry<scalar_t>& g, int64_t b, int64_t y, int64_t d) {
    const scalar_t* hyp = g.hyp + b * g.hyp_stride[0] + d * g.hyp_stride[1] + y * g.hyp_stride[2];
    for (int64_t x = 0; x < g.W; ++x) depth[x] = hyp[x * g.hyp_stride[3]];
    row_coordinates(g, b, rotated.data(), depth.data(), ix.data(), iy.data());
  }

  std::vector<scalar_t> rotated, depth, ix, iy;
  std::vector<const scalar_t*> taps;
  std::vector<scalar_t> weights;
  scalar_t zeros[C] = {};
};

template <typename scalar_t, int C>
void forward_rows(const Geometry<scalar_t>& g, scalar_t* volume, int64_t begin, int64_t end) {
  const scalar_t views = static_cast<scalar_t>(g.N + 1);
  const scalar_t neg_inv_views = -1 / views;
  RowScratch<scalar_t, C> row(g);
  for (int64_t r_index = begin; r_index < end; ++r_index) {
    const int64_t b = r_index / g.H, y = r_index % g.H;
    rotate_row(g, b, y, row.rotated.data());
    for (int64_t d = 0; d < g.D; ++d) {  // plane by plane: neighbouring pixels read neighbouring taps
      row.plane(g, b, y, d);
      for (int64_t x = 0; x < g.W; ++x) {
        pixel_taps<scalar_t, C>(g, b, row.ix.data(), row.iy.data(), x, row.zeros, row.taps.data(), row.weights.data());
        const scalar_t* r = g.ref + ((b * g.H + y) * g.W + x) * C;
        scalar_t sum[C], sq[C];
        for (int c = 0; c < C; ++c) {
          sum[c] = r[c];
          sq[c] = r[c] * r[c];
        }
        for (int64_t n = 0; n < g.N; ++n) {
          scalar_t value[C];
          view_sample<scalar_t, C>(row.taps.data(), row.weights.data(), n, value);
          for (int c = 0; c < C; ++c) {
            sum[c] += value[c];
            sq[c] += value[c] * value[c];
          }
        }
        scalar_t* out = volume + b * g.vol_stride[0] + d * g.vol_stride[1] + y * g.vol_stride[2] + x * g.vol_stride[3];
        for (int c = 0; c < C; ++c) out[c] = (sq[c] + neg_inv_views * sum[c] * sum[c]) / views;
      }
    }
  }
}

template <typename scalar_t, int C>
void backward_rows(const Geometry<scalar_t>& g, const scalar_t* grad, scalar_t* grad_ref, scalar_t* grad_src,
                   int64_t begin, int64_t end) {
  const scalar_t views = static_cast<scalar_t>(g.N + 1);
  const scalar_t scale = 2 / views;
  RowScratch<scalar_t, C> row(g);
  std::vector<scalar_t> values(g.N * C);
  for (int64_t r_index = begin; r_index < end; ++r_index) {
    const int64_t b = r_index / g.H, y = r_index % g.H;
    rotate_row(g, b, y, row.rotated.data());
    for (int64_t d = 0; d < g.D; ++d) {
      row.plane(g, b, y, d);
      for (int64_t x = 0; x < g.W; ++x) {
        pixel_taps<scalar_t, C>(g, b, row.ix.data(), row.iy.data(), x, row.zeros, row.taps.data(), row.weights.data());
        const scalar_t* r = g.ref + ((b * g.H + y) * g.W + x) * C;
        const scalar_t* up = grad + b * g.vol_stride[0] + d * g.vol_stride[1] + y * g.vol_stride[2] + x * g.vol_stride[3];
        scalar_t mean[C], scaled[C];
        for (int c = 0; c < C; ++c) mean[c] = r[c];
        for (int64_t n = 0; n < g.N; ++n) {  // the views' samples, as in the forward
          scalar_t* value = values.data() + n * C;
          view_sample<scalar_t, C>(row.taps.data(), row.weights.data(), n, value);
          for (int c = 0; c < C; ++c) mean[c] += value[c];
        }
        for (int c = 0; c < C; ++c) {
          mean[c] /= views;
          scaled[c] = up[c] * scale;
        }
        if (grad_ref != nullptr) {
          scalar_t* __restrict__ gr = grad_ref + ((b * g.H + y) * g.W + x) * C;
          for (int c = 0; c < C; ++c) gr[c] += (r[c] - mean[c]) * scaled[c];
        }
        if (grad_src == nullptr) continue;
        for (int64_t n = 0; n < g.N; ++n) {  // d var / d view = 2 (view - mean) / V, to the view's four taps
          scalar_t part[C];
          for (int c = 0; c < C; ++c) part[c] = (values[n * C + c] - mean[c]) * scaled[c];
          for (int k = 0; k < 4; ++k) {
            if (row.weights[4 * n + k] == scalar_t(0)) continue;  // outside the image (or a zero weight)
            scalar_t* __restrict__ target = grad_src + (row.taps[4 * n + k] - g.src);
            const scalar_t weight = row.weights[4 * n + k];
            for (int c = 0; c < C; ++c) target[c] += weight * part[c];
          }
        }
      }
    }
  }
}

template <typename scalar_t>
Geometry<scalar_t> geometry(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& rot,
                            const at::Tensor& trans, const at::Tensor& hyp, bool depth_last) {
  TORCH_CHECK(ref.dim() == 4 && src.dim() == 5 && rot.dim() == 4 && trans.dim() == 3 && hyp.dim() == 4,
              "variance_volume: expected ref (B,h,w,C), src (B,N,h,w,C), rot (B,N,3,3), trans (B,N,3), "
              "hyp (B,D,h,w)");
  for (const at::Tensor* t : {&ref, &src, &rot, &trans, &hyp}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == ref.scalar_type(),
                "variance_volume: CPU tensors of one dtype");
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
  Geometry<scalar_t> g{B, H, W, N, D, {hyp.stride(0), hyp.stride(1), hyp.stride(2), hyp.stride(3)}, {}};
  if (depth_last) {  // (B, h, w, D, C)
    g.vol_stride[0] = H * W * D * C, g.vol_stride[1] = C, g.vol_stride[2] = W * D * C, g.vol_stride[3] = D * C;
  } else {  // (B, D, h, w, C)
    g.vol_stride[0] = D * H * W * C, g.vol_stride[1] = H * W * C, g.vol_stride[2] = W * C, g.vol_stride[3] = C;
  }
  g.ref = ref.data_ptr<scalar_t>();
  g.src = src.data_ptr<scalar_t>();
  g.rot = rot.data_ptr<scalar_t>();
  g.trans = trans.data_ptr<scalar_t>();
  g.hyp = hyp.data_ptr<scalar_t>();
  return g;
}

template <typename F>
void with_channels(int64_t channels, F&& body) {
  switch (channels) {
    case 8: body(std::integral_constant<int, 8>{}); break;
    case 16: body(std::integral_constant<int, 16>{}); break;
    case 32: body(std::integral_constant<int, 32>{}); break;
    default: TORCH_CHECK(false, "variance_volume: 8, 16 or 32 channels (CasMVSNet's), got ", channels);
  }
}

std::vector<int64_t> volume_shape(const at::Tensor& ref, const at::Tensor& hyp, bool depth_last) {
  const int64_t B = ref.size(0), H = ref.size(1), W = ref.size(2), C = ref.size(3), D = hyp.size(1);
  return depth_last ? std::vector<int64_t>{B, H, W, D, C} : std::vector<int64_t>{B, D, H, W, C};
}

at::Tensor variance_volume(const at::Tensor& ref, const at::Tensor& src, const at::Tensor& rot,
                           const at::Tensor& trans, const at::Tensor& hyp, bool depth_last) {
  at::Tensor out = at::empty(volume_shape(ref, hyp, depth_last), ref.options());
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "variance_volume", [&] {
    const Geometry<scalar_t> g = geometry<scalar_t>(ref, src, rot, trans, hyp, depth_last);
    scalar_t* volume = out.data_ptr<scalar_t>();
    with_channels(ref.size(3), [&](auto channels) {
      at::parallel_for(0, g.B * g.H, 1, [&](int64_t begin, int64_t end) {
        forward_rows<scalar_t, decltype(channels)::value>(g, volume, begin, end);
      });
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> variance_volume_backward(const at::Tensor& grad, const at::Tensor& ref,
                                                            const at::Tensor& src, const at::Tensor& rot,
                                                            const at::Tensor& trans, const at::Tensor& hyp,
                                                            bool depth_last, bool need_ref, bool need_src) {
  TORCH_CHECK(grad.is_contiguous() && grad.sizes() == at::IntArrayRef(volume_shape(ref, hyp, depth_last)) &&
                  grad.scalar_type() == ref.scalar_type(),
              "variance_volume_backward: grad must be contiguous, shaped and typed as the volume");
  at::Tensor grad_ref = need_ref ? at::zeros_like(ref) : at::Tensor();
  at::Tensor grad_src = need_src ? at::zeros_like(src) : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES(ref.scalar_type(), "variance_volume_backward", [&] {
    const Geometry<scalar_t> g = geometry<scalar_t>(ref, src, rot, trans, hyp, depth_last);
    const int64_t threads = at::get_num_threads();
    // one gradient buffer per thread for the source views (taps of rows of different threads overlap)
    std::vector<at::Tensor> buffers;
    if (need_src) {
      for (int64_t t = 0; t < threads; ++t) buffers.push_back(t == 0 ? grad_src : at::zeros_like(src));
    }
    scalar_t* ref_out = need_ref ? grad_ref.data_ptr<scalar_t>() : nullptr;
    with_channels(ref.size(3), [&](auto channels) {
      at::parallel_for(0, g.B * g.H, 1, [&](int64_t begin, int64_t end) {
        scalar_t* src_out = need_src ? buffers[at::get_thread_num()].data_ptr<scalar_t>() : nullptr;
        backward_rows<scalar_t, decltype(channels)::value>(g, grad.data_ptr<scalar_t>(), ref_out, src_out, begin,
                                                           end);
      });
    });
    for (int64_t t = 1; t < static_cast<int64_t>(buffers.size()); ++t) grad_src.add_(buffers[t]);  // thread order
  });
  return {grad_ref, grad_src};
}

}  // namespace

TORCH_LIBRARY(sda_mvs, m) {
  m.def("variance_volume(Tensor ref, Tensor src, Tensor rot, Tensor trans, Tensor hyp, bool depth_last) -> Tensor");
  m.def(
      "variance_volume_backward(Tensor grad, Tensor ref, Tensor src, Tensor rot, Tensor trans, Tensor hyp, "
      "bool depth_last, bool need_ref, bool need_src) -> (Tensor, Tensor)");
  m.impl("variance_volume", c10::DispatchKey::CPU, &variance_volume);
  m.impl("variance_volume_backward", c10::DispatchKey::CPU, &variance_volume_backward);
}
