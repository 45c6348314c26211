#include "binning.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <stdexcept>

#include "conventions.h"
#include "threads.h"

namespace posesplat {
namespace {

// Minimum over the segment t in [t0, t1] of a t^2 + 2 b t + c (a > 0).
inline double seg_min(double a, double b, double c, double t0, double t1) {
  const double t = std::min(std::max(-b / a, t0), t1);
  return (a * t + 2 * b) * t + c;
}

struct Footprint {
  double mx, my, A, B, C, q;
  int tx0, tx1, ty0, ty1;  // inclusive tile range of the bounding box
};

template <typename T>
bool footprint(int64_t i, const T* means2d, const T* conics, const T* extents, const T* opacities,
               const int32_t* radii, int width, int height, Footprint& f) {
  if (radii[i] == 0) return false;
  f.mx = means2d[2 * i];
  f.my = means2d[2 * i + 1];
  f.A = conics[3 * i];
  f.B = conics[3 * i + 1];
  f.C = conics[3 * i + 2];
  f.q = 2 * std::log(255.0 * double(opacities[i]));
  const double ex = extents[2 * i], ey = extents[2 * i + 1];
  // pixel u is covered when u + 0.5 is within [mx - ex, mx + ex]; one pixel of slack for rounding
  const int x0 = std::max(0, int(std::ceil(f.mx - ex - 0.5)) - 1);
  const int x1 = std::min(width - 1, int(std::floor(f.mx + ex - 0.5)) + 1);
  const int y0 = std::max(0, int(std::ceil(f.my - ey - 0.5)) - 1);
  const int y1 = std::min(height - 1, int(std::floor(f.my + ey - 0.5)) + 1);
  if (x0 > x1 || y0 > y1) return false;
  f.tx0 = x0 / kTile;
  f.tx1 = x1 / kTile;
  f.ty0 = y0 / kTile;
  f.ty1 = y1 / kTile;
  return true;
}

// Does the ellipse d^T Q d <= q reach a pixel centre of the tile? Exact up to a relative slack.
inline bool touches_tile(const Footprint& f, int tx, int ty, int width, int height) {
  const double px0 = tx * kTile + 0.5, px1 = std::min(tx * kTile + kTile, width) - 0.5;
  const double py0 = ty * kTile + 0.5, py1 = std::min(ty * kTile + kTile, height) - 0.5;
  if (f.mx >= px0 && f.mx <= px1 && f.my >= py0 && f.my <= py1) return true;
  // d = mean - pixel: dx in [mx - px1, mx - px0], dy in [my - py1, my - py0]
  const double dx0 = f.mx - px1, dx1 = f.mx - px0, dy0 = f.my - py1, dy1 = f.my - py0;
  double m = 1e300;
  for (double dx : {dx0, dx1})  // vertical edges: minimise over dy
    m = std::min(m, seg_min(f.C, f.B * dx, f.A * dx * dx, dy0, dy1));
  for (double dy : {dy0, dy1})  // horizontal edges: minimise over dx
    m = std::min(m, seg_min(f.A, f.B * dy, f.C * dy * dy, dx0, dx1));
  return m <= f.q * (1 + 1e-4) + 1e-6;
}

}  // namespace

template <typename T>
void bin_gaussians(int64_t n, const T* means2d, const T* conics, const T* extents, const T* depths,
                   const T* opacities, const int32_t* radii, int width, int height, Binning& out) {
  if (n >= INT32_MAX) throw std::length_error("too many Gaussians");
  out.tiles_x = (width + kTile - 1) / kTile;
  out.tiles_y = (height + kTile - 1) / kTile;
  const int ntiles = out.tiles_x * out.tiles_y;
  std::vector<int32_t> counts(n + 1, 0);
  auto for_tiles = [&](int64_t i, auto&& emit) {
    Footprint f;
    if (!footprint(i, means2d, conics, extents, opacities, radii, width, height, f)) return;
    for (int ty = f.ty0; ty <= f.ty1; ++ty)
      for (int tx = f.tx0; tx <= f.tx1; ++tx)
        if (touches_tile(f, tx, ty, width, height)) emit(ty * out.tiles_x + tx);
  };
  parallel_for(n, 1024, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      int32_t c = 0;
      for_tiles(i, [&](int) { ++c; });
      counts[i] = c;
    }
  });
  out.gauss_offsets.assign(n + 1, 0);
  int64_t total = 0;
  for (int64_t i = 0; i < n; ++i) {
    out.gauss_offsets[i] = int32_t(total);
    total += counts[i];
    if (total >= INT32_MAX) throw std::length_error("too many tile intersections");
  }
  out.gauss_offsets[n] = int32_t(total);
  std::vector<int32_t> tile_of(total);
  parallel_for(n, 1024, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      int32_t k = out.gauss_offsets[i];
      for_tiles(i, [&](int t) { tile_of[k++] = t; });
    }
  });
  // depth order of the Gaussians that touch a tile, ties broken by index
  std::vector<int32_t> order;
  order.reserve(n);
  for (int64_t i = 0; i < n; ++i)
    if (counts[i] > 0) order.push_back(int32_t(i));
  std::sort(order.begin(), order.end(), [&](int32_t a, int32_t b) {
    return depths[a] < depths[b] || (depths[a] == depths[b] && a < b);
  });
  // counting sort of entries by tile, visiting Gaussians front to back
  out.tile_offsets.assign(ntiles + 1, 0);
  for (int64_t k = 0; k < total; ++k) ++out.tile_offsets[tile_of[k] + 1];
  for (int t = 0; t < ntiles; ++t) out.tile_offsets[t + 1] += out.tile_offsets[t];
  std::vector<int32_t> cursor(out.tile_offsets.begin(), out.tile_offsets.end() - 1);
  out.gauss_ids.resize(total);
  out.slot_of.resize(total);
  for (int32_t g : order)
    for (int32_t k = out.gauss_offsets[g]; k < out.gauss_offsets[g + 1]; ++k) {
      const int32_t pos = cursor[tile_of[k]]++;
      out.gauss_ids[pos] = g;
      out.slot_of[k] = pos;
    }
}

template void bin_gaussians<float>(int64_t, const float*, const float*, const float*, const float*,
                                   const float*, const int32_t*, int, int, Binning&);
template void bin_gaussians<double>(int64_t, const double*, const double*, const double*,
                                    const double*, const double*, const int32_t*, int, int, Binning&);

}  // namespace posesplat
