// SSIM map of two images (11x11 Gaussian window, sigma 1.5, reflect padding: kornia's ssim) and
// its gradient with respect to the first image.
#pragma once
#include <cstdint>

namespace posesplat {

constexpr int kSsimWindow = 11;
constexpr double kSsimSigma = 1.5;

// x, y: [H,W,C] row-major in [0,1]; map: [H,W,C]; moments: [5,H,W,C] the blurred x, y, x^2, y^2, xy
// (kept for the backward). H and W must exceed the window's radius (5), as torch's reflect pad needs.
template <typename T>
void ssim_forward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, T* map, T* moments);

// g_map: [H,W,C] dL/dmap; g_x: [H,W,C] dL/dx (y is a constant target).
template <typename T>
void ssim_backward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, const T* moments,
                   const T* g_map, T* g_x);

}  // namespace posesplat
