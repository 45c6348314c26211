// Tile intersections and depth order: which Gaussians each 16x16 tile blends, front to back.
#pragma once
#include <cstdint>
#include <vector>

namespace posesplat {

struct Binning {
  int tiles_x = 0, tiles_y = 0;
  std::vector<int32_t> tile_offsets;   // [tiles+1]: tile t's entries are [off[t], off[t+1])
  std::vector<int32_t> gauss_ids;      // [entries]: Gaussian of each entry, by tile then depth
  std::vector<int32_t> gauss_offsets;  // [N+1]: Gaussian g's entries in Gaussian-major order
  std::vector<int32_t> slot_of;        // [entries]: Gaussian-major entry -> position in gauss_ids
  int64_t entries() const { return int64_t(gauss_ids.size()); }
};

// means2d [N,2], conics [N,3], extents [N,2], depths [N], opacities [N], radii [N] (0 = culled).
template <typename T>
void bin_gaussians(int64_t n, const T* means2d, const T* conics, const T* extents, const T* depths,
                   const T* opacities, const int32_t* radii, int width, int height, Binning& out);

}  // namespace posesplat
