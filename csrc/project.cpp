#include "project.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include "conventions.h"
#include "threads.h"

namespace posesplat {
namespace {

constexpr int64_t kGrain = 512;   // Gaussians per parallel work item
constexpr int64_t kBlock = 1024;  // fixed reduction block for camera gradients
constexpr int kCamTerms = 16;     // dR (9), dt (3), dfx, dfy, dcx, dcy

// Per-Gaussian math runs in double whatever the storage type: near-plane Gaussians make J and
// its derivatives (1/z^3) ill-conditioned in float, and this part is cheap next to compositing.
using D = double;

struct Camera {
  D R[3][3], t[3], fx, fy, cx, cy, campos[3];
  D lox, hix, loy, hiy;  // J clamp limits on x/z and y/z
  template <typename T>
  explicit Camera(const ProjectInputs<T>& in) {
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) R[r][c] = in.viewmat[r * 4 + c];
      t[r] = in.viewmat[r * 4 + 3];
    }
    fx = in.intrinsics[0];
    fy = in.intrinsics[1];
    cx = in.intrinsics[2];
    cy = in.intrinsics[3];
    for (int c = 0; c < 3; ++c) campos[c] = -(R[0][c] * t[0] + R[1][c] * t[1] + R[2][c] * t[2]);
    const D m = kFrustumMargin, W = in.width, H = in.height;
    lox = (-m * W - cx) / fx;
    hix = ((1 + m) * W - cx) / fx;
    loy = (-m * H - cy) / fy;
    hiy = ((1 + m) * H - cy) / fy;
  }
};

// Rotation matrix of the normalised quaternion (w,x,y,z).
template <typename T>
void quat_to_rot(const T* qt, D n[4], D& norm, D Rq[3][3]) {
  const D q[4] = {D(qt[0]), D(qt[1]), D(qt[2]), D(qt[3])};
  norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  for (int k = 0; k < 4; ++k) n[k] = q[k] / norm;
  const D w = n[0], x = n[1], y = n[2], z = n[3];
  Rq[0][0] = 1 - 2 * (y * y + z * z);
  Rq[0][1] = 2 * (x * y - w * z);
  Rq[0][2] = 2 * (x * z + w * y);
  Rq[1][0] = 2 * (x * y + w * z);
  Rq[1][1] = 1 - 2 * (x * x + z * z);
  Rq[1][2] = 2 * (y * z - w * x);
  Rq[2][0] = 2 * (x * z - w * y);
  Rq[2][1] = 2 * (y * z + w * x);
  Rq[2][2] = 1 - 2 * (x * x + y * y);
}

template <typename T>
void world_cov(const ProjectInputs<T>& in, int64_t i, D S3[3][3], D M[3][3], D n[4], D& qn,
               D Rq[3][3]) {
  if (in.covars) {
    const T* c = in.covars + 6 * i;
    S3[0][0] = c[0]; S3[0][1] = S3[1][0] = c[1]; S3[0][2] = S3[2][0] = c[2];
    S3[1][1] = c[3]; S3[1][2] = S3[2][1] = c[4]; S3[2][2] = c[5];
    return;
  }
  quat_to_rot(in.quats + 4 * i, n, qn, Rq);
  const T* s = in.scales + 3 * i;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) M[r][c] = Rq[r][c] * D(s[c]);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c)
      S3[r][c] = M[r][0] * M[c][0] + M[r][1] * M[c][1] + M[r][2] * M[c][2];
}

// C = A B (3x3)
template <typename T>
void mul3(const T A[3][3], const T B[3][3], T C[3][3]) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[r][c] = A[r][0] * B[0][c] + A[r][1] * B[1][c] + A[r][2] * B[2][c];
}
// C = A B^T (3x3)
template <typename T>
void mul3t(const T A[3][3], const T B[3][3], T C[3][3]) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[r][c] = A[r][0] * B[c][0] + A[r][1] * B[c][1] + A[r][2] * B[c][2];
}
// C = A^T B (3x3)
template <typename T>
void mult3(const T A[3][3], const T B[3][3], T C[3][3]) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[r][c] = A[0][r] * B[0][c] + A[1][r] * B[1][c] + A[2][r] * B[2][c];
}

// SH basis values (and their derivatives w.r.t. the unit direction when d != null).
template <typename T>
int sh_basis(int degree, T x, T y, T z, T b[16], T d[16][3]) {
  const int nb = (degree + 1) * (degree + 1);
  b[0] = T(kShC0);
  if (d) d[0][0] = d[0][1] = d[0][2] = 0;
  if (degree < 1) return nb;
  const T C1 = T(kShC1);
  b[1] = -C1 * y; b[2] = C1 * z; b[3] = -C1 * x;
  if (d) {
    d[1][0] = 0; d[1][1] = -C1; d[1][2] = 0;
    d[2][0] = 0; d[2][1] = 0; d[2][2] = C1;
    d[3][0] = -C1; d[3][1] = 0; d[3][2] = 0;
  }
  if (degree < 2) return nb;
  const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  T c2[5], c3[7];
  for (int k = 0; k < 5; ++k) c2[k] = T(kShC2[k]);
  for (int k = 0; k < 7; ++k) c3[k] = T(kShC3[k]);
  b[4] = c2[0] * xy;
  b[5] = c2[1] * yz;
  b[6] = c2[2] * (2 * zz - xx - yy);
  b[7] = c2[3] * xz;
  b[8] = c2[4] * (xx - yy);
  if (d) {
    d[4][0] = c2[0] * y; d[4][1] = c2[0] * x; d[4][2] = 0;
    d[5][0] = 0; d[5][1] = c2[1] * z; d[5][2] = c2[1] * y;
    d[6][0] = -2 * c2[2] * x; d[6][1] = -2 * c2[2] * y; d[6][2] = 4 * c2[2] * z;
    d[7][0] = c2[3] * z; d[7][1] = 0; d[7][2] = c2[3] * x;
    d[8][0] = 2 * c2[4] * x; d[8][1] = -2 * c2[4] * y; d[8][2] = 0;
  }
  if (degree < 3) return nb;
  b[9] = c3[0] * y * (3 * xx - yy);
  b[10] = c3[1] * xy * z;
  b[11] = c3[2] * y * (4 * zz - xx - yy);
  b[12] = c3[3] * z * (2 * zz - 3 * xx - 3 * yy);
  b[13] = c3[4] * x * (4 * zz - xx - yy);
  b[14] = c3[5] * z * (xx - yy);
  b[15] = c3[6] * x * (xx - 3 * yy);
  if (d) {
    d[9][0] = 6 * c3[0] * xy; d[9][1] = c3[0] * (3 * xx - 3 * yy); d[9][2] = 0;
    d[10][0] = c3[1] * yz; d[10][1] = c3[1] * xz; d[10][2] = c3[1] * xy;
    d[11][0] = -2 * c3[2] * xy; d[11][1] = c3[2] * (4 * zz - xx - 3 * yy); d[11][2] = 8 * c3[2] * yz;
    d[12][0] = -6 * c3[3] * xz; d[12][1] = -6 * c3[3] * yz; d[12][2] = c3[3] * (6 * zz - 3 * xx - 3 * yy);
    d[13][0] = c3[4] * (4 * zz - 3 * xx - yy); d[13][1] = -2 * c3[4] * xy; d[13][2] = 8 * c3[4] * xz;
    d[14][0] = 2 * c3[5] * xz; d[14][1] = -2 * c3[5] * yz; d[14][2] = c3[5] * (xx - yy);
    d[15][0] = c3[6] * (3 * xx - 3 * yy); d[15][1] = -6 * c3[6] * xy; d[15][2] = 0;
  }
  return nb;
}

// Everything the forward computes for one Gaussian, kept for the backward.
struct Proj {
  bool visible = false;
  D p[3], pc[3];
  D S3[3][3], M[3][3], n[4], qn, Rq[3][3];
  D Sc[3][3];
  D u, v, uc, vc;
  bool clamp_x, clamp_y;
  D J[2][3];
  D a, b, c, det, A, B, C;
  D det0, comp;  // det of S2 without the blur; the antialiased opacity factor (1 otherwise)
  D mx, my;
  D ex, ey;
};

template <typename T>
void project_one(const ProjectInputs<T>& in, const Camera& cam, int64_t i, Proj& P) {
  P.visible = false;
  const D* p = P.p;
  for (int r = 0; r < 3; ++r) P.p[r] = in.means[3 * i + r];
  for (int r = 0; r < 3; ++r)
    P.pc[r] = cam.R[r][0] * p[0] + cam.R[r][1] * p[1] + cam.R[r][2] * p[2] + cam.t[r];
  const D z = P.pc[2];
  if (!(z >= D(in.near_plane))) return;  // also rejects NaN
  D o = in.opacities[i];
  if (!(o >= kAlphaMin)) return;         // can never reach alpha 1/255 (the factor is <= 1)
  world_cov(in, i, P.S3, P.M, P.n, P.qn, P.Rq);
  D tmp[3][3];
  mul3(cam.R, P.S3, tmp);
  mul3t(tmp, cam.R, P.Sc);
  P.u = P.pc[0] / z;
  P.v = P.pc[1] / z;
  P.uc = std::min(std::max(P.u, cam.lox), cam.hix);
  P.vc = std::min(std::max(P.v, cam.loy), cam.hiy);
  P.clamp_x = P.u < cam.lox || P.u > cam.hix;
  P.clamp_y = P.v < cam.loy || P.v > cam.hiy;
  P.J[0][0] = cam.fx / z; P.J[0][1] = 0; P.J[0][2] = -cam.fx * P.uc / z;
  P.J[1][0] = 0; P.J[1][1] = cam.fy / z; P.J[1][2] = -cam.fy * P.vc / z;
  D JS[2][3];
  for (int r = 0; r < 2; ++r)
    for (int c = 0; c < 3; ++c)
      JS[r][c] = P.J[r][0] * P.Sc[0][c] + P.J[r][1] * P.Sc[1][c] + P.J[r][2] * P.Sc[2][c];
  auto s2 = [&](int r, int c) { return JS[r][0] * P.J[c][0] + JS[r][1] * P.J[c][1] + JS[r][2] * P.J[c][2]; };
  P.a = s2(0, 0) + kCov2dBlur;
  P.b = s2(0, 1);
  P.c = s2(1, 1) + kCov2dBlur;
  P.det = P.a * P.c - P.b * P.b;
  if (!(P.det > 0)) return;
  P.comp = 1;
  if (in.antialiased) {
    const D a0 = P.a - kCov2dBlur, c0 = P.c - kCov2dBlur;
    P.det0 = a0 * c0 - P.b * P.b;
    if (!(P.det0 > 0)) return;  // a degenerate footprint has no weight left
    P.comp = std::sqrt(P.det0 / P.det);
    o *= P.comp;
    if (!(o >= kAlphaMin)) return;
  }
  P.A = P.c / P.det;
  P.B = -P.b / P.det;
  P.C = P.a / P.det;
  P.mx = cam.fx * P.u + cam.cx;
  P.my = cam.fy * P.v + cam.cy;
  const D q = 2 * std::log(255 * o);
  P.ex = std::sqrt(q * P.a);
  P.ey = std::sqrt(q * P.c);
  // a pixel u is inside when its centre u + 0.5 lies within [mx - ex, mx + ex]
  // the box is tested on the values the rasterizer receives (storage type T)
  const D mxs = T(P.mx), mys = T(P.my), exs = T(P.ex), eys = T(P.ey);
  const D x_first = std::ceil(mxs - exs - 0.5), x_last = std::floor(mxs + exs - 0.5);
  const D y_first = std::ceil(mys - eys - 0.5), y_last = std::floor(mys + eys - 0.5);
  if (!(std::max(x_first, 0.0) <= std::min(x_last, D(in.width - 1)) &&
        std::max(y_first, 0.0) <= std::min(y_last, D(in.height - 1))))
    return;  // no pixel centre of the image inside the footprint's box
  P.visible = true;
}

inline void view_dir(const Camera& cam, const D* p, D d[3], D& len) {
  D dir[3];
  for (int k = 0; k < 3; ++k) dir[k] = p[k] - cam.campos[k];
  len = std::sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
  for (int k = 0; k < 3; ++k) d[k] = dir[k] / len;
}

}  // namespace

template <typename T>
void project_forward(const ProjectInputs<T>& in, const ProjectOutputs<T>& out) {
  const Camera cam(in);
  parallel_for(in.n, kGrain, [&](int64_t b, int64_t e) {
    Proj P;
    for (int64_t i = b; i < e; ++i) {
      project_one(in, cam, i, P);
      out.depths[i] = P.pc[2];
      if (!P.visible) {
        out.radii[i] = 0;
        out.means2d[2 * i] = out.means2d[2 * i + 1] = 0;
        out.conics[3 * i] = out.conics[3 * i + 1] = out.conics[3 * i + 2] = 0;
        out.extents[2 * i] = out.extents[2 * i + 1] = 0;
        if (out.compensation) out.compensation[i] = 0;
        if (out.colors) out.colors[3 * i] = out.colors[3 * i + 1] = out.colors[3 * i + 2] = 0;
        continue;
      }
      out.means2d[2 * i] = P.mx;
      out.means2d[2 * i + 1] = P.my;
      out.conics[3 * i] = P.A;
      out.conics[3 * i + 1] = P.B;
      out.conics[3 * i + 2] = P.C;
      out.extents[2 * i] = P.ex;
      out.extents[2 * i + 1] = P.ey;
      out.radii[i] = int32_t(std::ceil(std::max(D(T(P.ex)), D(T(P.ey)))));
      if (out.compensation) out.compensation[i] = P.comp;
      if (out.colors) {
        D d[3], len, basis[16];
        view_dir(cam, P.p, d, len);
        const int nb = sh_basis<D>(in.sh_degree, d[0], d[1], d[2], basis, nullptr);
        const T* sh = in.sh + int64_t(in.sh_k) * 3 * i;
        for (int ch = 0; ch < 3; ++ch) {
          D acc = 0;
          for (int k = 0; k < nb; ++k) acc += basis[k] * sh[3 * k + ch];
          out.colors[3 * i + ch] = std::max(acc + D(0.5), D(0));
        }
      }
    }
  });
}

template <typename T>
void project_backward(const ProjectInputs<T>& in, const ProjectGrads<T>& g) {
  const Camera cam(in);
  const int64_t n = in.n;
  const bool want_cam = g.viewmat || g.intrinsics;
  std::vector<double> camterms(want_cam ? size_t(n) * kCamTerms : 0, 0.0);
  parallel_for(n, kGrain, [&](int64_t b, int64_t e) {
    Proj P;
    for (int64_t i = b; i < e; ++i) {
      if (g.means) g.means[3 * i] = g.means[3 * i + 1] = g.means[3 * i + 2] = 0;
      if (g.quats) for (int k = 0; k < 4; ++k) g.quats[4 * i + k] = 0;
      if (g.scales) for (int k = 0; k < 3; ++k) g.scales[3 * i + k] = 0;
      if (g.covars) for (int k = 0; k < 6; ++k) g.covars[6 * i + k] = 0;
      if (g.sh) for (int k = 0; k < 3 * in.sh_k; ++k) g.sh[int64_t(3 * in.sh_k) * i + k] = 0;
      if (g.radii[i] == 0) continue;
      project_one(in, cam, i, P);
      if (!P.visible) continue;
      const D* p = P.p;
      const D z = P.pc[2];
      D gR[3][3] = {{0, 0, 0}, {0, 0, 0}, {0, 0, 0}}, gt[3] = {0, 0, 0}, gp[3] = {0, 0, 0};
      D gfx = 0, gfy = 0, gcx = 0, gcy = 0;
      D gpc[3] = {0, 0, 0};

      // colour: SH through the view direction from the camera centre
      if (g.g_colors && in.sh) {
        D d[3], len, basis[16], db[16][3];
        view_dir(cam, p, d, len);
        const int nb = sh_basis<D>(in.sh_degree, d[0], d[1], d[2], basis, db);
        const T* sh = in.sh + int64_t(in.sh_k) * 3 * i;
        D gc[3];
        for (int ch = 0; ch < 3; ++ch) {
          D acc = 0;
          for (int k = 0; k < nb; ++k) acc += basis[k] * sh[3 * k + ch];
          gc[ch] = (acc + D(0.5) > 0) ? g.g_colors[3 * i + ch] : D(0);  // clamp at 0
        }
        D gd[3] = {0, 0, 0};
        for (int k = 0; k < nb; ++k) {
          const D w = sh[3 * k] * gc[0] + sh[3 * k + 1] * gc[1] + sh[3 * k + 2] * gc[2];
          for (int c = 0; c < 3; ++c) gd[c] += w * db[k][c];
          if (g.sh)
            for (int ch = 0; ch < 3; ++ch) g.sh[int64_t(3 * in.sh_k) * i + 3 * k + ch] = basis[k] * gc[ch];
        }
        const D dot = d[0] * gd[0] + d[1] * gd[1] + d[2] * gd[2];
        D gdir[3];
        for (int c = 0; c < 3; ++c) gdir[c] = (gd[c] - d[c] * dot) / len;
        for (int c = 0; c < 3; ++c) gp[c] += gdir[c];
        // campos = -R^D t, gradient -gdir
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) {
            gR[r][c] += cam.t[r] * gdir[c];
            gt[r] += cam.R[r][c] * gdir[c];
          }
      }

      // conic -> 2D covariance
      const D gA = g.g_conics ? g.g_conics[3 * i] : D(0);
      const D gB = g.g_conics ? g.g_conics[3 * i + 1] : D(0);
      const D gC = g.g_conics ? g.g_conics[3 * i + 2] : D(0);
      const D A = P.A, B = P.B, C = P.C;
      D ga = -A * A * gA - A * B * gB - B * B * gC;
      D gb = -2 * A * B * gA - (A * C + B * B) * gB - 2 * B * C * gC;
      D gc2 = -B * B * gA - B * C * gB - C * C * gC;
      if (in.antialiased && g.g_compensation) {
        // comp = sqrt(det0 / det): d log comp = (d det0 / det0 - d det / det) / 2
        const D h = g.g_compensation[i] * P.comp / 2;
        const D a0 = P.a - kCov2dBlur, c0 = P.c - kCov2dBlur;
        ga += h * (c0 / P.det0 - P.c / P.det);
        gc2 += h * (a0 / P.det0 - P.a / P.det);
        gb += h * (-2 * P.b / P.det0 + 2 * P.b / P.det);
      }
      const D G2[2][2] = {{ga, gb / 2}, {gb / 2, gc2}};
      // S2 = J Sc J^D: dSc = J^D G J, dJ = 2 G J Sc
      D GSc[3][3];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
          D s = 0;
          for (int k = 0; k < 2; ++k)
            for (int l = 0; l < 2; ++l) s += P.J[k][r] * G2[k][l] * P.J[l][c];
          GSc[r][c] = s;
        }
      D GJ[2][3];
      for (int r = 0; r < 2; ++r)
        for (int c = 0; c < 3; ++c) {
          D s = 0;
          for (int k = 0; k < 2; ++k)
            for (int l = 0; l < 3; ++l) s += G2[r][k] * P.J[k][l] * P.Sc[l][c];
          GJ[r][c] = 2 * s;
        }
      // J entries
      gfx += GJ[0][0] / z;
      gpc[2] += -GJ[0][0] * cam.fx / (z * z);
      gfy += GJ[1][1] / z;
      gpc[2] += -GJ[1][1] * cam.fy / (z * z);
      if (P.clamp_x) {  // J02 = -(fx * limit) / z, fx * limit = const - cx
        gpc[2] += GJ[0][2] * (-P.J[0][2] / z);
        gcx += GJ[0][2] / z;
      } else {          // J02 = -fx x / z^2
        gpc[0] += GJ[0][2] * (-cam.fx / (z * z));
        gpc[2] += GJ[0][2] * (2 * cam.fx * P.pc[0] / (z * z * z));
        gfx += GJ[0][2] * (-P.pc[0] / (z * z));
      }
      if (P.clamp_y) {
        gpc[2] += GJ[1][2] * (-P.J[1][2] / z);
        gcy += GJ[1][2] / z;
      } else {
        gpc[1] += GJ[1][2] * (-cam.fy / (z * z));
        gpc[2] += GJ[1][2] * (2 * cam.fy * P.pc[1] / (z * z * z));
        gfy += GJ[1][2] * (-P.pc[1] / (z * z));
      }
      // 2D mean
      const D gmx = g.g_means2d ? g.g_means2d[2 * i] : D(0);
      const D gmy = g.g_means2d ? g.g_means2d[2 * i + 1] : D(0);
      gpc[0] += gmx * cam.fx / z;
      gpc[1] += gmy * cam.fy / z;
      gpc[2] += -gmx * cam.fx * P.pc[0] / (z * z) - gmy * cam.fy * P.pc[1] / (z * z);
      gfx += gmx * P.u;
      gfy += gmy * P.v;
      gcx += gmx;
      gcy += gmy;
      if (g.g_depths) gpc[2] += g.g_depths[i];
      // Sc = R S3 R^D: dS3 = R^D GSc R, dR += 2 GSc R S3
      D tmp[3][3], GS3[3][3], RS3[3][3];
      mult3(cam.R, GSc, tmp);
      mul3(tmp, cam.R, GS3);
      mul3(cam.R, P.S3, RS3);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
          D s = 0;
          for (int k = 0; k < 3; ++k) s += GSc[r][k] * RS3[k][c];
          gR[r][c] += 2 * s;
        }
      // p_c = R p + t
      for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) {
          gp[c] += cam.R[r][c] * gpc[r];
          gR[r][c] += gpc[r] * p[c];
        }
        gt[r] += gpc[r];
      }
      if (g.means)
        for (int c = 0; c < 3; ++c) g.means[3 * i + c] = gp[c];
      if (in.covars) {
        if (g.covars) {
          T* o = g.covars + 6 * i;
          o[0] = GS3[0][0]; o[1] = GS3[0][1] + GS3[1][0]; o[2] = GS3[0][2] + GS3[2][0];
          o[3] = GS3[1][1]; o[4] = GS3[1][2] + GS3[2][1]; o[5] = GS3[2][2];
        }
      } else if (g.quats || g.scales) {
        // S3 = M M^D, M = Rq diag(s): dM = 2 GS3 M
        D GM[3][3];
        mul3(GS3, P.M, GM);
        const T* s = in.scales + 3 * i;
        D gRq[3][3];
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) {
            GM[r][c] *= 2;
            gRq[r][c] = GM[r][c] * s[c];
          }
        if (g.scales)
          for (int c = 0; c < 3; ++c)
            g.scales[3 * i + c] = GM[0][c] * P.Rq[0][c] + GM[1][c] * P.Rq[1][c] + GM[2][c] * P.Rq[2][c];
        if (g.quats) {
          const D w = P.n[0], x = P.n[1], y = P.n[2], zq = P.n[3];
          D gn[4];
          gn[0] = 2 * (-zq * gRq[0][1] + y * gRq[0][2] + zq * gRq[1][0] - x * gRq[1][2] - y * gRq[2][0] + x * gRq[2][1]);
          gn[1] = 2 * (y * gRq[0][1] + zq * gRq[0][2] + y * gRq[1][0] - 2 * x * gRq[1][1] - w * gRq[1][2] +
                       zq * gRq[2][0] + w * gRq[2][1] - 2 * x * gRq[2][2]);
          gn[2] = 2 * (-2 * y * gRq[0][0] + x * gRq[0][1] + w * gRq[0][2] + x * gRq[1][0] + zq * gRq[1][2] -
                       w * gRq[2][0] + zq * gRq[2][1] - 2 * y * gRq[2][2]);
          gn[3] = 2 * (-2 * zq * gRq[0][0] - w * gRq[0][1] + x * gRq[0][2] + w * gRq[1][0] - 2 * zq * gRq[1][1] +
                       y * gRq[1][2] + x * gRq[2][0] + y * gRq[2][1]);
          const D dot = P.n[0] * gn[0] + P.n[1] * gn[1] + P.n[2] * gn[2] + P.n[3] * gn[3];
          for (int k = 0; k < 4; ++k) g.quats[4 * i + k] = (gn[k] - P.n[k] * dot) / P.qn;
        }
      }
      if (want_cam) {
        double* ct = camterms.data() + size_t(i) * kCamTerms;
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) ct[3 * r + c] = double(gR[r][c]);
        for (int r = 0; r < 3; ++r) ct[9 + r] = double(gt[r]);
        ct[12] = double(gfx); ct[13] = double(gfy); ct[14] = double(gcx); ct[15] = double(gcy);
      }
    }
  });
  if (!want_cam) return;
  // Fixed blocks summed in order: the result does not depend on the thread count.
  const int64_t nblocks = (n + kBlock - 1) / kBlock;
  std::vector<double> partial(size_t(nblocks) * kCamTerms, 0.0);
  parallel_for(nblocks, 1, [&](int64_t b, int64_t e) {
    for (int64_t blk = b; blk < e; ++blk) {
      double* acc = partial.data() + size_t(blk) * kCamTerms;
      const int64_t end = std::min(n, (blk + 1) * kBlock);
      for (int64_t i = blk * kBlock; i < end; ++i)
        for (int k = 0; k < kCamTerms; ++k) acc[k] += camterms[size_t(i) * kCamTerms + k];
    }
  });
  double total[kCamTerms] = {0};
  for (int64_t blk = 0; blk < nblocks; ++blk)
    for (int k = 0; k < kCamTerms; ++k) total[k] += partial[size_t(blk) * kCamTerms + k];
  if (g.viewmat) {
    for (int k = 0; k < 16; ++k) g.viewmat[k] = 0;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) g.viewmat[4 * r + c] = T(total[3 * r + c]);
      g.viewmat[4 * r + 3] = T(total[9 + r]);
    }
  }
  if (g.intrinsics)
    for (int k = 0; k < 4; ++k) g.intrinsics[k] = T(total[12 + k]);
}

template <typename T>
void project_jvp(const ProjectInputs<T>& in, const ProjectTangents<T>& tg) {
  const Camera cam(in);
  const int dirs = tg.dirs;
  parallel_for(in.n, kGrain, [&](int64_t b, int64_t e) {
    Proj P;
    for (int64_t i = b; i < e; ++i) {
      T* out = tg.out + size_t(i) * dirs * 9;
      for (int k = 0; k < dirs * 9; ++k) out[k] = 0;
      if (tg.radii[i] == 0) continue;
      project_one(in, cam, i, P);
      if (!P.visible) continue;
      const D* p = P.p;
      const D z = P.pc[2];
      // Sc = R S3 R^T: dSc = X + X^T, X = dR (S3 R^T); S2 = J Sc J^T: dS2 = Y + Y^T + J dSc J^T
      D S3Rt[3][3], ScJt[3][2];
      mul3t(P.S3, cam.R, S3Rt);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 2; ++c) ScJt[r][c] = P.Sc[r][0] * P.J[c][0] + P.Sc[r][1] * P.J[c][1] + P.Sc[r][2] * P.J[c][2];
      // colour: the basis and its direction derivatives, once
      D dir[3] = {0, 0, 0}, len = 1, basis[16], db[16][3];
      int nb = 0;
      bool ch_on[3] = {false, false, false};
      const T* sh = in.sh ? in.sh + int64_t(in.sh_k) * 3 * i : nullptr;
      if (sh) {
        view_dir(cam, p, dir, len);
        nb = sh_basis<D>(in.sh_degree, dir[0], dir[1], dir[2], basis, db);
        for (int ch = 0; ch < 3; ++ch) {
          D acc = 0;
          for (int k = 0; k < nb; ++k) acc += basis[k] * sh[3 * k + ch];
          ch_on[ch] = acc + D(0.5) > 0;  // the clamp at 0
        }
      }
      for (int k = 0; k < dirs; ++k) {
        const T* tc = tg.camera + 16 * k;
        D dR[3][3], dt[3];
        for (int r = 0; r < 3; ++r) {
          for (int c = 0; c < 3; ++c) dR[r][c] = tc[3 * r + c];
          dt[r] = tc[9 + r];
        }
        const D dfx = tc[12], dfy = tc[13], dcx = tc[14], dcy = tc[15];
        D dpc[3];
        for (int r = 0; r < 3; ++r) dpc[r] = dR[r][0] * p[0] + dR[r][1] * p[1] + dR[r][2] * p[2] + dt[r];
        const D dz = dpc[2];
        const D du = (dpc[0] - P.u * dz) / z, dv = (dpc[1] - P.v * dz) / z;
        T* o = out + 9 * k;
        o[0] = T(dfx * P.u + cam.fx * du + dcx);
        o[1] = T(dfy * P.v + cam.fy * dv + dcy);
        D X[3][3], dSc[3][3];
        mul3(dR, S3Rt, X);
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) dSc[r][c] = X[r][c] + X[c][r];
        D dJ[2][3] = {{dfx / z - P.J[0][0] * dz / z, 0, 0}, {0, dfy / z - P.J[1][1] * dz / z, 0}};
        // clamped: J02 = (cx - const) / z; free: J02 = -fx u / z (the same for y)
        dJ[0][2] = P.clamp_x ? dcx / z - P.J[0][2] * dz / z : -(dfx * P.u + cam.fx * du) / z - P.J[0][2] * dz / z;
        dJ[1][2] = P.clamp_y ? dcy / z - P.J[1][2] * dz / z : -(dfy * P.v + cam.fy * dv) / z - P.J[1][2] * dz / z;
        D Y[2][2], Z[2][2];
        for (int r = 0; r < 2; ++r)
          for (int c = 0; c < 2; ++c) {
            Y[r][c] = dJ[r][0] * ScJt[0][c] + dJ[r][1] * ScJt[1][c] + dJ[r][2] * ScJt[2][c];
            D s = 0;
            for (int l = 0; l < 3; ++l)
              for (int m = 0; m < 3; ++m) s += P.J[r][l] * dSc[l][m] * P.J[c][m];
            Z[r][c] = s;
          }
        const D da = 2 * Y[0][0] + Z[0][0], dbb = Y[0][1] + Y[1][0] + Z[0][1], dc = 2 * Y[1][1] + Z[1][1];
        const D ddet = da * P.c + P.a * dc - 2 * P.b * dbb;
        o[2] = T((dc - P.A * ddet) / P.det);
        o[3] = T((-dbb - P.B * ddet) / P.det);
        o[4] = T((da - P.C * ddet) / P.det);
        if (in.antialiased) {  // opacity x comp, comp = sqrt(det0 / det)
          const D a0 = P.a - kCov2dBlur, c0 = P.c - kCov2dBlur;
          const D ddet0 = da * c0 + a0 * dc - 2 * P.b * dbb;
          o[5] = T(D(in.opacities[i]) * P.comp / 2 * (ddet0 / P.det0 - ddet / P.det));
        }
        if (sh) {  // campos = -R^T t; the unit direction to the Gaussian moves with it
          D ddir[3];
          for (int c = 0; c < 3; ++c)
            ddir[c] = dR[0][c] * cam.t[0] + dR[1][c] * cam.t[1] + dR[2][c] * cam.t[2] +
                      cam.R[0][c] * dt[0] + cam.R[1][c] * dt[1] + cam.R[2][c] * dt[2];
          const D dot = dir[0] * ddir[0] + dir[1] * ddir[1] + dir[2] * ddir[2];
          D du3[3];
          for (int c = 0; c < 3; ++c) du3[c] = (ddir[c] - dir[c] * dot) / len;
          for (int ch = 0; ch < 3; ++ch) {
            if (!ch_on[ch]) continue;
            D s = 0;
            for (int kk = 0; kk < nb; ++kk)
              s += sh[3 * kk + ch] * (db[kk][0] * du3[0] + db[kk][1] * du3[1] + db[kk][2] * du3[2]);
            o[6 + ch] = T(s);
          }
        }
      }
    }
  });
}

template void project_forward<float>(const ProjectInputs<float>&, const ProjectOutputs<float>&);
template void project_forward<double>(const ProjectInputs<double>&, const ProjectOutputs<double>&);
template void project_backward<float>(const ProjectInputs<float>&, const ProjectGrads<float>&);
template void project_backward<double>(const ProjectInputs<double>&, const ProjectGrads<double>&);
template void project_jvp<float>(const ProjectInputs<float>&, const ProjectTangents<float>&);
template void project_jvp<double>(const ProjectInputs<double>&, const ProjectTangents<double>&);

}  // namespace posesplat
