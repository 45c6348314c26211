// Per-tile alpha compositing of projected Gaussians: forward and backward.
#pragma once
#include <cstdint>

#include "binning.h"

namespace posesplat {

template <typename T>
struct RasterInputs {
  int64_t n = 0;
  const T* means2d = nullptr;    // [N,2] pixels
  const T* conics = nullptr;     // [N,3] (A, B, C)
  const T* colors = nullptr;     // [N,3]
  const T* opacities = nullptr;  // [N]
  const T* extents = nullptr;    // [N,2] footprint half extents (pixels)
  const T* background = nullptr; // [3] or null (black)
  int width = 0, height = 0;
};

struct RasterStats {
  int64_t pairs_evaluated = 0;  // (Gaussian, pixel) pairs whose alpha was computed
  int64_t pairs_blended = 0;    // pairs that were blended
};

// image [H,W,3] = colour + T * background; t_final [H,W] final transmittance.
template <typename T>
void rasterize_forward(const RasterInputs<T>& in, const Binning& bin, T* image, T* t_final,
                       RasterStats* stats);

template <typename T>
struct RasterGrads {
  const T* g_image = nullptr;    // [H,W,3]
  const T* g_tfinal = nullptr;   // [H,W] or null
  const T* image = nullptr;      // forward outputs
  const T* t_final = nullptr;
  T* means2d = nullptr;          // [N,2]
  T* conics = nullptr;           // [N,3]
  T* colors = nullptr;           // [N,3]
  T* opacities = nullptr;        // [N]
  T* background = nullptr;       // [3] or null
};

template <typename T>
void rasterize_backward(const RasterInputs<T>& in, const Binning& bin, const RasterGrads<T>& g);

constexpr int kMaxJvpDirs = 16;

// Forward-mode derivative of the image along `dirs` (<= kMaxJvpDirs) directions, given each
// Gaussian's tangents; the background is held. The forward's branches (clamp, skip, stop) are
// kept, so this is the derivative of the piecewise-smooth image where it has one.
template <typename T>
struct RasterTangents {
  int dirs = 0;
  const T* splats = nullptr;  // [N,dirs,9]: d(mx, my, A, B, C, opacity, r, g, b)
  T* image = nullptr;         // [dirs,H,W,3]
};

// Also writes the image and final transmittance, bit for bit those of rasterize_forward.
template <typename T>
void rasterize_jvp(const RasterInputs<T>& in, const Binning& bin, const RasterTangents<T>& t, T* image,
                   T* t_final);

}  // namespace posesplat
