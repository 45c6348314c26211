"""The renderer's constants, in one place (mirrored in csrc/conventions.h; docs/renderer.md)."""

TILE_SIZE = 16  # pixels per tile side in the C++ rasterizer
ALPHA_MIN = 1.0 / 255.0  # a Gaussian with alpha below this is skipped at a pixel
ALPHA_MAX = 0.99  # alpha is clamped to this
T_STOP = 1e-4  # a pixel stops before a Gaussian that would take its transmittance below this
COV2D_BLUR = 0.3  # px^2 added to the 2D covariance's diagonal (3DGS low-pass filter)
FRUSTUM_MARGIN = 0.15  # the J clamp reaches this fraction of the image size beyond each edge
NEAR_PLANE = 0.01  # default near plane (camera z)

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
