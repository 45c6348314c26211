#include "binning.h"

#include <algorithm>
#include <cstring>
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

// Order-preserving unsigned key of a float / double (negative values too).
inline uint32_t sort_key(float f) {
  uint32_t u;
  std::memcpy(&u, &f, sizeof u);
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}
inline uint64_t sort_key(double f) {
  uint64_t u;
  std::memcpy(&u, &f, sizeof u);
  return (u & 0x8000000000000000ull) ? ~u : (u | 0x8000000000000000ull);
}

// Stable LSD radix sort of ids by key (8-bit digits); equal keys keep their input order.
template <typename K>
void radix_sort(std::vector<K>& keys, std::vector<int32_t>& ids) {
  const size_t n = keys.size();
  std::vector<K> k2(n);
  std::vector<int32_t> i2(n);
  for (int shift = 0; shift < int(8 * sizeof(K)); shift += 8) {
    size_t count[257] = {0};
    for (size_t i = 0; i < n; ++i) ++count[((keys[i] >> shift) & 0xff) + 1];
    if (count[((keys.empty() ? 0 : (keys[0] >> shift) & 0xff)) + 1] == n) continue;  // one digit
    for (int d = 0; d < 256; ++d) count[d + 1] += count[d];
    for (size_t i = 0; i < n; ++i) {
      const size_t pos = count[(keys[i] >> shift) & 0xff]++;
      k2[pos] = keys[i];
      i2[pos] = ids[i];
    }
    keys.swap(k2);
    ids.swap(i2);
  }
}

}  // namespace

template <typename T>
void bin_gaussians(int64_t n, const T* means2d, const T* conics, const T* extents, const T* depths,
                   const T* opacities, const int32_t* radii, int width, int height, Binning& out) {
  if (n >= INT32_MAX) throw std::length_error("too many Gaussians");
  out.tiles_x = (width + kTile - 1) / kTile;
  out.tiles_y = (height + kTile - 1) / kTile;
  const int ntiles = out.tiles_x * out.tiles_y;
  // pass 1: the bounding rectangle of tiles bounds each Gaussian's count
  std::vector<int64_t> bound_off(n + 1, 0);
  std::vector<Footprint> fps(n);
  parallel_for(n, 4096, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      Footprint& f = fps[i];
      bound_off[i + 1] = footprint(i, means2d, conics, extents, opacities, radii, width, height, f)
                             ? int64_t(f.tx1 - f.tx0 + 1) * (f.ty1 - f.ty0 + 1) : 0;
    }
  });
  for (int64_t i = 0; i < n; ++i) bound_off[i + 1] += bound_off[i];
  // pass 2: the tiles each Gaussian's ellipse really reaches, into its bounded region
  std::vector<int32_t> scratch(bound_off[n]);
  std::vector<int32_t> counts(n, 0);
  parallel_for(n, 1024, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      if (bound_off[i + 1] == bound_off[i]) continue;
      const Footprint& f = fps[i];
      int32_t* dst = scratch.data() + bound_off[i];
      int32_t c = 0;
      for (int ty = f.ty0; ty <= f.ty1; ++ty)
        for (int tx = f.tx0; tx <= f.tx1; ++tx)
          if (touches_tile(f, tx, ty, width, height)) dst[c++] = ty * out.tiles_x + tx;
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
  // depth order of the Gaussians that touch a tile, ties broken by index (the sort is stable)
  using Key = decltype(sort_key(T(0)));
  std::vector<int32_t> order;
  std::vector<Key> keys;
  order.reserve(n);
  keys.reserve(n);
  for (int64_t i = 0; i < n; ++i)
    if (counts[i] > 0) {
      order.push_back(int32_t(i));
      keys.push_back(sort_key(depths[i]));
    }
  radix_sort(keys, order);
  // counting sort of entries by tile, visiting Gaussians front to back
  out.tile_offsets.assign(ntiles + 1, 0);
  for (int64_t i = 0; i < n; ++i)
    for (int32_t c = 0; c < counts[i]; ++c) ++out.tile_offsets[scratch[bound_off[i] + c] + 1];
  for (int t = 0; t < ntiles; ++t) out.tile_offsets[t + 1] += out.tile_offsets[t];
  std::vector<int32_t> cursor(out.tile_offsets.begin(), out.tile_offsets.end() - 1);
  out.gauss_ids.resize(total);
  out.slot_of.resize(total);
  for (int32_t g : order) {
    const int32_t* tiles = scratch.data() + bound_off[g];
    for (int32_t c = 0; c < counts[g]; ++c) {
      const int32_t pos = cursor[tiles[c]]++;
      out.gauss_ids[pos] = g;
      out.slot_of[out.gauss_offsets[g] + c] = pos;
    }
  }
}

template void bin_gaussians<float>(int64_t, const float*, const float*, const float*, const float*,
                                   const float*, const int32_t*, int, int, Binning&);
template void bin_gaussians<double>(int64_t, const double*, const double*, const double*,
                                    const double*, const double*, const int32_t*, int, int, Binning&);

}  // namespace posesplat
