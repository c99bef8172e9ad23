// Fused multi-resolution hash-grid encoding for the CPU: one pass per point and level, no
// intermediate (level, corner, point) index or weight tensors.
//
// Indexing is the same as sparsecraft/fields/hash_grid.py (tiny-cuda-nn's HashGrid):
//   position = x * scale_l + 0.5, cell = floor(position), fraction = position - cell;
//   dense levels:  (cx + cy*res + cz*res^2) mod 2^32 mod size_l + offset_l;
//   hashed levels: (cx*1 ^ cy*2654435761 ^ cz*805459861) mod 2^32 mod size_l + offset_l.
// The table is entry-major, (n_entries, F), as the torch module stores it: one vertex, one cache line.
//
// Forward runs over chunks of points, all levels per chunk. Backward scatters into the table, so two
// threads must never handle the same level: it runs over levels, striped across threads so that every
// thread gets coarse (cache-resident) and fine (random-access) levels alike.
//
// Compile with -ffp-contract=off: a fused multiply-add in x * scale + 0.5 would round differently from
// the torch reference and move points that sit on a cell boundary into the neighbouring cell.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;
constexpr int64_t kPointChunk = 2048;
// Points whose table entries one level's pass requests before it touches any of them, on levels whose
// table is larger than a core's L2 cache (the official DTU grid: 4 MB a level, 1.3-1.8x faster forward,
// 1.5-2.2x faster backward). Smaller levels (the demo's 512 KB) were no faster for it.
constexpr int64_t kPrefetchBlock = 32;
constexpr int64_t kPrefetchMinBytes = int64_t(1) << 20;
// Feature counts above this need the torch encoder (the forward keeps one sum per feature on the stack).
constexpr int kMaxFeatures = 16;

struct LevelLayout {
  std::vector<double> scales;
  std::vector<uint32_t> resolutions;
  std::vector<int64_t> offsets;
  std::vector<uint32_t> sizes;
  int64_t n_dense = 0;
};

template <typename scalar_t>
struct Corners {
  int64_t index[8];
  scalar_t weight[8];
};

// The 8 table entries and trilinear weights around one point at one level; corner order (dx, dy, dz)
// with dz fastest, as the torch reference.
template <typename scalar_t>
inline void level_corners(const scalar_t* point, scalar_t scale, bool dense, uint32_t resolution,
                          uint32_t size, int64_t offset, Corners<scalar_t>& out) {
  uint32_t cell[3];
  scalar_t fraction[3];
  for (int axis = 0; axis < 3; ++axis) {
    const scalar_t position = point[axis] * scale + scalar_t(0.5);
    // floor by truncation: std::floor is a libm call without SSE4.1, the largest cost of a lookup.
    int64_t lower = static_cast<int64_t>(position);
    lower -= static_cast<scalar_t>(lower) > position;
    fraction[axis] = position - static_cast<scalar_t>(lower);
    // Low 32 bits of the int64 cell: the same wrap-around as tcnn's uint32 arithmetic.
    cell[axis] = static_cast<uint32_t>(lower);
  }
  uint32_t axis_term[3][2];
  if (dense) {
    const uint32_t strides[3] = {1u, resolution, resolution * resolution};
    for (int axis = 0; axis < 3; ++axis) {
      axis_term[axis][0] = cell[axis] * strides[axis];
      axis_term[axis][1] = (cell[axis] + 1u) * strides[axis];
    }
  } else {
    const uint32_t primes[3] = {1u, kPrime1, kPrime2};
    for (int axis = 0; axis < 3; ++axis) {
      axis_term[axis][0] = cell[axis] * primes[axis];
      axis_term[axis][1] = (cell[axis] + 1u) * primes[axis];
    }
  }
  const bool power_of_two = (size & (size - 1u)) == 0u;
  int corner = 0;
  for (int dx = 0; dx < 2; ++dx) {
    const scalar_t wx = dx ? fraction[0] : scalar_t(1) - fraction[0];
    for (int dy = 0; dy < 2; ++dy) {
      const scalar_t wxy = wx * (dy ? fraction[1] : scalar_t(1) - fraction[1]);
      for (int dz = 0; dz < 2; ++dz, ++corner) {
        const uint32_t key = dense ? axis_term[0][dx] + axis_term[1][dy] + axis_term[2][dz]
                                   : axis_term[0][dx] ^ axis_term[1][dy] ^ axis_term[2][dz];
        // Dense keys only exceed the size at the upper faces, so the division is rarely paid.
        const uint32_t slot = power_of_two ? (key & (size - 1u)) : (key < size ? key : key % size);
        out.index[corner] = offset + static_cast<int64_t>(slot);
        out.weight[corner] = wxy * (dz ? fraction[2] : scalar_t(1) - fraction[2]);
      }
    }
  }
}

LevelLayout read_layout(const torch::Tensor& scales, const torch::Tensor& resolutions,
                        const torch::Tensor& offsets, const torch::Tensor& sizes, int64_t n_dense) {
  LevelLayout layout;
  auto scales_cpu = scales.to(torch::kFloat64).contiguous();
  auto resolutions_cpu = resolutions.to(torch::kInt64).contiguous();
  auto offsets_cpu = offsets.to(torch::kInt64).contiguous();
  auto sizes_cpu = sizes.to(torch::kInt64).contiguous();
  const int64_t n_levels = scales_cpu.numel();
  for (int64_t level = 0; level < n_levels; ++level) {
    layout.scales.push_back(scales_cpu.data_ptr<double>()[level]);
    layout.resolutions.push_back(static_cast<uint32_t>(resolutions_cpu.data_ptr<int64_t>()[level]));
    layout.offsets.push_back(offsets_cpu.data_ptr<int64_t>()[level]);
    layout.sizes.push_back(static_cast<uint32_t>(sizes_cpu.data_ptr<int64_t>()[level]));
  }
  layout.n_dense = n_dense;
  return layout;
}

void check_inputs(const torch::Tensor& points, const torch::Tensor& table, int64_t n_levels,
                  const torch::Tensor& scales) {
  TORCH_CHECK(points.device().is_cpu() && table.device().is_cpu(), "fused hash grid: CPU tensors only");
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "fused hash grid: points must be (P, 3)");
  TORCH_CHECK(table.dim() == 2, "fused hash grid: table must be (n_entries, F)");
  TORCH_CHECK(points.scalar_type() == table.scalar_type(), "fused hash grid: points and table dtypes differ");
  TORCH_CHECK(n_levels >= 0 && n_levels <= scales.numel(), "fused hash grid: n_levels out of range");
  TORCH_CHECK(table.size(1) <= kMaxFeatures, "fused hash grid: at most ", kMaxFeatures, " features per level");
}

// out_row (F,) = the trilinear sum of one point's 8 corner entries at one level.
template <typename scalar_t, int kFeatures>
inline void interpolate(const Corners<scalar_t>& corners, const scalar_t* table, int64_t features,
                        scalar_t* out_row) {
  scalar_t sum[kFeatures > 0 ? kFeatures : kMaxFeatures] = {};
  for (int c = 0; c < 8; ++c) {
    const scalar_t* entry = table + corners.index[c] * features;
    for (int64_t f = 0; f < features; ++f) sum[f] += corners.weight[c] * entry[f];
  }
  for (int64_t f = 0; f < features; ++f) out_row[f] = sum[f];
}

// The 8 corner entries of one point at one level += their weights times grad_row (F,).
template <typename scalar_t>
inline void scatter(const Corners<scalar_t>& corners, const scalar_t* grad_row, scalar_t* grad_table,
                    int64_t features) {
  for (int c = 0; c < 8; ++c) {
    scalar_t* entry = grad_table + corners.index[c] * features;
    for (int64_t f = 0; f < features; ++f) entry[f] += corners.weight[c] * grad_row[f];
  }
}

inline bool level_prefetched(const LevelLayout& layout, int64_t level, int64_t bytes_per_entry) {
  return static_cast<int64_t>(layout.sizes[level]) * bytes_per_entry > kPrefetchMinBytes;
}

// One chunk of points, all levels [0, n_levels): out (P, row), level-major. kFeatures > 0 fixes the
// feature count at compile time, so the per-corner loop keeps its sums in registers.
template <typename scalar_t, int kFeatures>
void forward_chunk(const LevelLayout& layout, const scalar_t* points, const scalar_t* table, scalar_t* out,
                   int64_t begin, int64_t end, int64_t n_levels, int64_t n_features, int64_t row) {
  const int64_t features = kFeatures > 0 ? kFeatures : n_features;
  Corners<scalar_t> corners[kPrefetchBlock];
  for (int64_t level = 0; level < n_levels; ++level) {
    const scalar_t scale = static_cast<scalar_t>(layout.scales[level]);
    const bool dense = level < layout.n_dense;
    const uint32_t resolution = layout.resolutions[level], size = layout.sizes[level];
    const int64_t offset = layout.offsets[level];
    if (!level_prefetched(layout, level, features * int64_t(sizeof(scalar_t)))) {
      for (int64_t p = begin; p < end; ++p) {
        level_corners(points + 3 * p, scale, dense, resolution, size, offset, corners[0]);
        interpolate<scalar_t, kFeatures>(corners[0], table, features, out + p * row + level * features);
      }
      continue;
    }
    // First a block's corners, each entry's cache line requested as soon as its index is known, then
    // the sums: a large level's reads miss the caches, and issued together their latencies overlap
    // instead of adding up one point after another.
    for (int64_t block = begin; block < end; block += kPrefetchBlock) {
      const int64_t block_size = std::min<int64_t>(kPrefetchBlock, end - block);
      for (int64_t i = 0; i < block_size; ++i) {
        level_corners(points + 3 * (block + i), scale, dense, resolution, size, offset, corners[i]);
        for (int c = 0; c < 8; ++c) __builtin_prefetch(table + corners[i].index[c] * features);
      }
      for (int64_t i = 0; i < block_size; ++i) {
        interpolate<scalar_t, kFeatures>(corners[i], table, features, out + (block + i) * row + level * features);
      }
    }
  }
}

// Levels stripe, stripe + n_stripes, ... for all points: grad_table (n_entries, F) += weights * grad.
// grad is level-major, (L, P, F): one level's upstream gradients are read as one contiguous stream, and
// one level's table, not all of them, is the working set while its points are scattered.
template <typename scalar_t, int kFeatures>
void backward_stripe(const LevelLayout& layout, const scalar_t* points, const scalar_t* grad,
                     scalar_t* grad_table, int64_t n_points, int64_t stripe, int64_t n_stripes,
                     int64_t n_levels, int64_t n_features) {
  const int64_t features = kFeatures > 0 ? kFeatures : n_features;
  Corners<scalar_t> corners[kPrefetchBlock];
  for (int64_t level = stripe; level < n_levels; level += n_stripes) {
    const scalar_t scale = static_cast<scalar_t>(layout.scales[level]);
    const bool dense = level < layout.n_dense;
    const uint32_t resolution = layout.resolutions[level], size = layout.sizes[level];
    const int64_t offset = layout.offsets[level];
    const scalar_t* level_grad = grad + level * n_points * features;
    if (!level_prefetched(layout, level, features * int64_t(sizeof(scalar_t)))) {
      for (int64_t p = 0; p < n_points; ++p) {
        level_corners(points + 3 * p, scale, dense, resolution, size, offset, corners[0]);
        scatter(corners[0], level_grad + p * features, grad_table, features);
      }
      continue;
    }
    // As in the forward, the block's entries are requested (for writing) before any is updated; the
    // updates keep the points' order, so the sums are the same.
    for (int64_t block = 0; block < n_points; block += kPrefetchBlock) {
      const int64_t block_size = std::min<int64_t>(kPrefetchBlock, n_points - block);
      for (int64_t i = 0; i < block_size; ++i) {
        level_corners(points + 3 * (block + i), scale, dense, resolution, size, offset, corners[i]);
        for (int c = 0; c < 8; ++c) __builtin_prefetch(grad_table + corners[i].index[c] * features, 1);
      }
      for (int64_t i = 0; i < block_size; ++i) {
        scatter(corners[i], level_grad + (block + i) * features, grad_table, features);
      }
    }
  }
}

// Calls body.template operator()<kFeatures>() with the feature count fixed where it is a common one.
template <typename Body>
void dispatch_features(int64_t n_features, Body&& body) {
  switch (n_features) {
    case 1: body.template operator()<1>(); break;
    case 2: body.template operator()<2>(); break;
    case 4: body.template operator()<4>(); break;
    case 8: body.template operator()<8>(); break;
    default: body.template operator()<0>(); break;
  }
}

}  // namespace

// points (P, 3) in [0, 1]^3, table (n_entries, F) -> features (P, total_levels * F), level-major; levels
// >= n_levels are zero.
torch::Tensor hash_grid_forward(torch::Tensor points, torch::Tensor table, torch::Tensor scales,
                                torch::Tensor resolutions, torch::Tensor offsets, torch::Tensor sizes,
                                int64_t n_dense, int64_t n_levels) {
  check_inputs(points, table, n_levels, scales);
  const LevelLayout layout = read_layout(scales, resolutions, offsets, sizes, n_dense);
  points = points.contiguous();
  table = table.contiguous();
  const int64_t n_points = points.size(0);
  const int64_t n_features = table.size(1);
  const int64_t total_levels = scales.numel();
  const int64_t row = total_levels * n_features;
  // Only the inactive levels need zeros; the active ones are written in full.
  auto out = n_levels == total_levels ? torch::empty({n_points, row}, table.options())
                                      : torch::zeros({n_points, row}, table.options());
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hash_grid_forward", [&] {
    const scalar_t* point_data = points.data_ptr<scalar_t>();
    const scalar_t* table_data = table.data_ptr<scalar_t>();
    scalar_t* out_data = out.data_ptr<scalar_t>();
    dispatch_features(n_features, [&]<int kFeatures>() {
      at::parallel_for(0, n_points, kPointChunk, [&](int64_t begin, int64_t end) {
        forward_chunk<scalar_t, kFeatures>(layout, point_data, table_data, out_data, begin, end, n_levels,
                                           n_features, row);
      });
    });
  });
  return out;
}

// grad_out (P, total_levels * F) -> grad_table (n_entries, F); levels >= n_levels get no gradient.
torch::Tensor hash_grid_backward(torch::Tensor grad_out, torch::Tensor points, int64_t n_entries,
                                 torch::Tensor scales, torch::Tensor resolutions, torch::Tensor offsets,
                                 torch::Tensor sizes, int64_t n_dense, int64_t n_levels) {
  const LevelLayout layout = read_layout(scales, resolutions, offsets, sizes, n_dense);
  points = points.contiguous();
  const int64_t n_points = points.size(0);
  const int64_t total_levels = scales.numel();
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == n_points && grad_out.size(1) % total_levels == 0,
              "fused hash grid: grad_out must be (P, L * F)");
  const int64_t n_features = grad_out.size(1) / total_levels;
  // (P, L * F) -> (n_levels, P, F), level-major; one pass over the upstream gradient.
  auto level_major = grad_out.to(points.scalar_type())
                         .view({n_points, total_levels, n_features})
                         .narrow(1, 0, n_levels)
                         .transpose(0, 1)
                         .contiguous();
  auto grad_table = torch::zeros({n_entries, n_features}, points.options());
  const int64_t n_stripes = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_levels));
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "hash_grid_backward", [&] {
    const scalar_t* point_data = points.data_ptr<scalar_t>();
    const scalar_t* grad_data = level_major.data_ptr<scalar_t>();
    scalar_t* grad_table_data = grad_table.data_ptr<scalar_t>();
    dispatch_features(n_features, [&]<int kFeatures>() {
      at::parallel_for(0, n_stripes, 1, [&](int64_t begin, int64_t end) {
        for (int64_t stripe = begin; stripe < end; ++stripe) {
          backward_stripe<scalar_t, kFeatures>(layout, point_data, grad_data, grad_table_data, n_points,
                                               stripe, n_stripes, n_levels, n_features);
        }
      });
    });
  });
  return grad_table;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &hash_grid_forward, "fused hash-grid encoding, forward");
  m.def("backward", &hash_grid_backward, "fused hash-grid encoding, gradient of the table");
  m.attr("max_features") = kMaxFeatures;
}
