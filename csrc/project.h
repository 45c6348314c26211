// Per-Gaussian projection (EWA splatting) and SH colour: forward and backward.
#pragma once
#include <cstdint>

namespace posesplat {

template <typename T>
struct ProjectInputs {
  int64_t n = 0;
  const T* means = nullptr;      // [N,3] world positions
  const T* quats = nullptr;      // [N,4] (w,x,y,z), any norm; null when covars is given
  const T* scales = nullptr;     // [N,3] linear standard deviations; null when covars is given
  const T* covars = nullptr;     // [N,6] world covariance (xx,xy,xz,yy,yz,zz) or null
  const T* opacities = nullptr;  // [N] in [0,1]
  const T* sh = nullptr;         // [N,K,3] SH coefficients, or null: colours are not computed
  int sh_k = 0;                  // K coefficients stored per channel
  int sh_degree = 0;             // degree used, (degree+1)^2 <= K
  const T* viewmat = nullptr;    // [4,4] world-to-camera, row-major
  const T* intrinsics = nullptr; // [4] fx, fy, cx, cy (pixels)
  int width = 0, height = 0;
  T near_plane = T(0.01);
  // opacity times sqrt(det S2 / det(S2 + blur I)) (Mip-Splatting's 2D filter): the blur keeps a
  // Gaussian's integrated weight, so a render at 1/s the size is close to an area-downsampled one
  bool antialiased = false;
};

template <typename T>
struct ProjectOutputs {
  T* means2d = nullptr;   // [N,2] pixels
  T* conics = nullptr;    // [N,3] inverse 2D covariance (A, B, C)
  T* colors = nullptr;    // [N,3] (only with sh)
  T* depths = nullptr;    // [N] camera z
  T* extents = nullptr;   // [N,2] half extents of the alpha >= 1/255 footprint (pixels)
  int32_t* radii = nullptr;  // [N] screen radius, 0 when culled
  T* compensation = nullptr;  // [N] the antialiased opacity factor (only when antialiased), 0 when culled
};

template <typename T>
void project_forward(const ProjectInputs<T>& in, const ProjectOutputs<T>& out);

template <typename T>
struct ProjectGrads {
  // incoming (any may be null = zero)
  const T* g_means2d = nullptr;  // [N,2]
  const T* g_conics = nullptr;   // [N,3]
  const T* g_colors = nullptr;   // [N,3]
  const T* g_depths = nullptr;   // [N]
  const T* g_compensation = nullptr;  // [N] (antialiased only)
  const int32_t* radii = nullptr;  // [N] from the forward
  // outgoing (null = not wanted)
  T* means = nullptr;      // [N,3]
  T* quats = nullptr;      // [N,4]
  T* scales = nullptr;     // [N,3]
  T* covars = nullptr;     // [N,6]
  T* sh = nullptr;         // [N,K,3]
  T* viewmat = nullptr;    // [16]
  T* intrinsics = nullptr; // [4]
};

template <typename T>
void project_backward(const ProjectInputs<T>& in, const ProjectGrads<T>& g);

// Forward-mode derivative of the projection along `dirs` camera directions (the splats held).
template <typename T>
struct ProjectTangents {
  int dirs = 0;
  const T* camera = nullptr;       // [dirs,16]: dR (9, row-major), dt (3), dfx, dfy, dcx, dcy
  const int32_t* radii = nullptr;  // [N] from the forward
  T* out = nullptr;  // [N,dirs,9]: d(mx, my, A, B, C, opacity as rasterized, r, g, b); 0 if culled
};

template <typename T>
void project_jvp(const ProjectInputs<T>& in, const ProjectTangents<T>& t);

}  // namespace posesplat
