// The renderer's constants, in one place (mirrored in posesplat/conventions.py; docs/renderer.md).
#pragma once

namespace posesplat {

constexpr int kTile = 16;                   // pixels per tile side
constexpr double kAlphaMin = 1.0 / 255.0;   // a Gaussian below this alpha is skipped at a pixel
constexpr double kAlphaMax = 0.99;          // alpha is clamped to this
constexpr double kTStop = 1e-4;             // stop before a Gaussian taking T below this
constexpr double kCov2dBlur = 0.3;          // px^2 added to the 2D covariance diagonal
constexpr double kFrustumMargin = 0.15;     // J clamp margin beyond each edge, fraction of size

constexpr double kShC0 = 0.28209479177387814;
constexpr double kShC1 = 0.4886025119029199;
constexpr double kShC2[5] = {1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
                             -1.0925484305920792, 0.5462742152960396};
constexpr double kShC3[7] = {-0.5900435899266435, 2.890611442640554, -0.4570457994644658,
                             0.3731763325901154,  -0.4570457994644658, 1.445305721320277,
                             -0.5900435899266435};

}  // namespace posesplat
