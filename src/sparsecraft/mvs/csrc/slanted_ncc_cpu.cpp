// Slanted-window ZNCC for the CPU: the function of sparsecraft/mvs/dense.py's slanted_window_ncc in
// one pass per (hypothesis, pixel, source), with no (K, P, Q) coordinate, sample or product tensors.
//
// For window sample q of pixel p under hypothesis k, w = inverse_depth[k, p] / depth_ratio[k, p, q];
// its source pixel is (a + o w) / (c + o_z w) with a = projected_rays[s, p, q], o = src_offsets[s],
// taken to grid_sample's normalised coordinates, then sampled bilinearly as grid_sample does with
// align_corners=False and padding_mode="border" (coordinates clamped to [0, size - 1]).
// The scores are the torch function's: the weighted mean, second moment and cross term, a variance
// floor, the clamp to [-1, 1], and -1 where the window's corners leave the source (or the plane is
// behind the camera). Sums run in double, so the result matches the torch one to float rounding.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace {

inline float sample_border(const float* image, int64_t height, int64_t width, float gx, float gy) {
  // grid_sample, align_corners=False: pixel = ((g + 1) * size - 1) / 2, border padding clamps it.
  float x = ((gx + 1.0f) * static_cast<float>(width) - 1.0f) * 0.5f;
  float y = ((gy + 1.0f) * static_cast<float>(height) - 1.0f) * 0.5f;
  // !(x > 0) also catches NaN (a window crossing the source camera's plane), which must not reach
  // the integer conversion below.
  x = !(x > 0.0f) ? 0.0f : std::min(x, static_cast<float>(width - 1));
  y = !(y > 0.0f) ? 0.0f : std::min(y, static_cast<float>(height - 1));
  const int64_t x0 = static_cast<int64_t>(x);  // x >= 0: truncation is floor
  const int64_t y0 = static_cast<int64_t>(y);
  const int64_t x1 = std::min(x0 + 1, width - 1);
  const int64_t y1 = std::min(y0 + 1, height - 1);
  const float fx = x - static_cast<float>(x0);
  const float fy = y - static_cast<float>(y0);
  const float top = image[y0 * width + x0] * (1.0f - fx) + image[y0 * width + x1] * fx;
  const float bottom = image[y1 * width + x0] * (1.0f - fx) + image[y1 * width + x1] * fx;
  return top * (1.0f - fy) + bottom * fy;
}

}  // namespace

// weights, weighted_ref: (P, Q); ref_norm: (P,); sources: (S, H, W); projected_rays: (S, P, Q, 3);
// src_offsets: (S, 3); depth_ratio: (1 or K, P, Q); inverse_depth: (K, P); corners: 4 sample indices.
// Returns (S, K, P) float32.
torch::Tensor slanted_ncc(torch::Tensor weights, torch::Tensor weighted_ref, torch::Tensor ref_norm,
                          torch::Tensor sources, torch::Tensor projected_rays, torch::Tensor src_offsets,
                          torch::Tensor depth_ratio, torch::Tensor inverse_depth, std::vector<int64_t> corners,
                          double min_variance, double min_std) {
  TORCH_CHECK(sources.dtype() == torch::kFloat32, "slanted_ncc: float32 tensors expected");
  weights = weights.contiguous();
  weighted_ref = weighted_ref.contiguous();
  ref_norm = ref_norm.contiguous();
  sources = sources.contiguous();
  projected_rays = projected_rays.contiguous();
  depth_ratio = depth_ratio.contiguous();
  inverse_depth = inverse_depth.contiguous();
  const auto offsets = src_offsets.to(torch::kFloat64).contiguous();
  const int64_t n_src = sources.size(0), height = sources.size(1), width = sources.size(2);
  const int64_t n_hyp = inverse_depth.size(0), n_pix = inverse_depth.size(1), n_q = weights.size(1);
  const bool shared_ratio = depth_ratio.size(0) == 1;
  TORCH_CHECK(corners.size() == 4, "slanted_ncc: four corner indices expected");
  auto out = torch::empty({n_src, n_hyp, n_pix}, sources.options());

  const float* w_ptr = weights.data_ptr<float>();
  const float* ref_ptr = weighted_ref.data_ptr<float>();
  const float* norm_ptr = ref_norm.data_ptr<float>();
  const float* src_ptr = sources.data_ptr<float>();
  const float* rays_ptr = projected_rays.data_ptr<float>();
  const double* off_ptr = offsets.data_ptr<double>();
  const float* ratio_ptr = depth_ratio.data_ptr<float>();
  const float* inv_ptr = inverse_depth.data_ptr<float>();
  float* out_ptr = out.data_ptr<float>();
  const float margin_u = 1.0f - 1.0f / static_cast<float>(width);
  const float margin_v = 1.0f - 1.0f / static_cast<float>(height);

  at::parallel_for(0, n_hyp * n_pix, 64, [&](int64_t begin, int64_t end) {
    for (int64_t item = begin; item < end; ++item) {
      const int64_t k = item / n_pix, p = item % n_pix;
      const float inverse = inv_ptr[k * n_pix + p];
      const float* ratio = ratio_ptr + ((shared_ratio ? 0 : k) * n_pix + p) * n_q;
      bool plane_ok = true;
      for (int64_t c : corners) {
        const float wc = inverse / ratio[c];
        plane_ok = plane_ok && wc > 0.0f && wc < 1e3f;
      }
      const float* weight = w_ptr + p * n_q;
      const float* ref = ref_ptr + p * n_q;
      const float norm = std::max(norm_ptr[p], static_cast<float>(min_std));
      for (int64_t s = 0; s < n_src; ++s) {
        float* score = out_ptr + (s * n_hyp + k) * n_pix + p;
        const float ox = static_cast<float>(off_ptr[s * 3]), oy = static_cast<float>(off_ptr[s * 3 + 1]);
        const float oz = static_cast<float>(off_ptr[s * 3 + 2]);
        const float alpha_x = 2.0f * ox / static_cast<float>(width) - oz;
        const float alpha_y = 2.0f * oy / static_cast<float>(height) - oz;
        const float* rays = rays_ptr + (s * n_pix + p) * n_q * 3;
        bool inside = plane_ok;
        for (int64_t c : corners) {
          const float wc = inverse / ratio[c];
          const float* a = rays + c * 3;
          const float den = a[2] + oz * wc;
          const float gx = (a[0] * (2.0f / width) - a[2] + alpha_x * wc) * (1.0f / den);
          const float gy = (a[1] * (2.0f / height) - a[2] + alpha_y * wc) * (1.0f / den);
          inside = inside && den > 1e-6f * wc && std::abs(gx) <= margin_u && std::abs(gy) <= margin_v;
        }
        if (!inside) {
          *score = -1.0f;
          continue;
        }
        const float* image = src_ptr + s * height * width;
        double mean = 0.0, second = 0.0, cross = 0.0;
        for (int64_t q = 0; q < n_q; ++q) {
          const float wq = inverse / ratio[q];
          const float* a = rays + q * 3;
          const float reciprocal = 1.0f / (a[2] + oz * wq);
          const float gx = (a[0] * (2.0f / width) - a[2] + alpha_x * wq) * reciprocal;
          const float gy = (a[1] * (2.0f / height) - a[2] + alpha_y * wq) * reciprocal;
          const double value = sample_border(image, height, width, gx, gy);
          mean += weight[q] * value;
          second += weight[q] * value * value;
          cross += ref[q] * value;
        }
        const double variance = std::max(second - mean * mean, min_variance);
        const double ncc = cross / (std::sqrt(variance) * norm);
        *score = static_cast<float>(std::min(std::max(ncc, -1.0), 1.0));
      }
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("slanted_ncc", &slanted_ncc, "slanted-window ZNCC (CPU, float32)");
}
