#include "rasterize.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <vector>

#include "conventions.h"
#include "threads.h"

namespace posesplat {
namespace {

constexpr int kPix = kTile * kTile;
constexpr int kLanes = 8;            // pixels evaluated together (one vector of floats)
constexpr int kGradTerms = 9;        // d mean2d (2), d conic (3), d opacity, d colour (3)

// exp for the compositing: float uses a branch-free polynomial the compiler can vectorise
// (relative error ~2e-7); double keeps std::exp so that float64 gradchecks stay exact.
inline float comp_exp(float x) {
  x = std::min(std::max(x, -87.0f), 80.0f);
  const float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest
  const float r = (x - n * 0.693359375f) + n * 2.12194440e-4f;            // |r| <= 0.35
  // Taylor to r^6 (error < 2e-7 relative) in Estrin form: short dependency chains
  const float r2 = r * r, r4 = r2 * r2;
  const float p = (1.0f + r) + r2 * (0.5f + r * (1.0f / 6)) +
                  r4 * ((1.0f / 24 + r * (1.0f / 120)) + r2 * (1.0f / 720));
  const int32_t bits = (int32_t(n) + 127) << 23;
  float s;
  std::memcpy(&s, &bits, sizeof s);
  return p * s;
}
inline double comp_exp(double x) { return std::exp(x); }

template <typename T>
struct Splat {
  T mx, my, A, B, C, o, ey, col[3];
  float row_c, row_k1, row_k2;  // span on row dy: centre mx + row_c dy, half sqrt(k1 - k2 dy^2)
};

template <typename T>
std::vector<Splat<T>> pack(const RasterInputs<T>& in) {
  std::vector<Splat<T>> s(in.n);
  parallel_for(in.n, 4096, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      Splat<T>& p = s[i];
      p.mx = in.means2d[2 * i];
      p.my = in.means2d[2 * i + 1];
      p.A = in.conics[3 * i];
      p.B = in.conics[3 * i + 1];
      p.C = in.conics[3 * i + 2];
      p.o = in.opacities[i];
      p.ey = in.extents[2 * i + 1];
      // A dx^2 + 2 B dy dx + C dy^2 <= q  <=>  |dx + B dy / A| <= sqrt(q / A - (AC - B^2) dy^2 / A^2)
      const double q = p.o > 0 ? 2 * std::log(255.0 * double(p.o)) : 0.0;
      const double A = p.A, B = p.B, C = p.C;
      p.row_c = float(B / A);
      p.row_k1 = float(q / A);
      p.row_k2 = float((A * C - B * B) / (A * A));
      for (int c = 0; c < 3; ++c) p.col[c] = in.colors[3 * i + c];
    }
  });
  return s;
}

struct TileBox {
  int x0, y0, x1, y1;  // pixel range [x0, x1) x [y0, y1)
};

inline TileBox tile_box(int t, int tiles_x, int width, int height) {
  const int tx = t % tiles_x, ty = t / tiles_x;
  return {tx * kTile, ty * kTile, std::min(width, tx * kTile + kTile), std::min(height, ty * kTile + kTile)};
}

struct Span {
  int y, c0, c1;  // tile row, first and last 8-pixel chunk holding the footprint on that row
};

// The rows of the tile the splat's footprint crosses, with the chunks that hold its span on each
// (one pixel of slack each side for rounding; the per-pixel alpha test is what decides).
template <typename T>
inline int footprint_rows(const Splat<T>& s, const TileBox& box, Span* rows) {
  const int ya = std::max(box.y0, int(std::ceil(float(s.my - s.ey) - 0.5f)) - 1);
  const int yb = std::min(box.y1 - 1, int(std::floor(float(s.my + s.ey) - 0.5f)) + 1);
  const float mx = float(s.mx), my = float(s.my);
  const float slack = 1e-3f * s.row_k1 + 1e-6f;  // float rounding of the bound; one pixel more below
  int n = 0;
  for (int y = ya; y <= yb; ++y) {
    const float dy = my - (float(y) + 0.5f);
    const float h2 = s.row_k1 - s.row_k2 * dy * dy;
    if (h2 < -slack) continue;
    const float half = std::sqrt(std::max(h2, 0.0f));
    const float centre = mx + s.row_c * dy;  // pixel centres px with |mx - px + (B/A) dy| <= half
    const int xa = std::max(box.x0, int(std::ceil(centre - half - 0.5f)) - 1);
    const int xb = std::min(box.x1 - 1, int(std::floor(centre + half - 0.5f)) + 1);
    if (xa > xb) continue;
    rows[n++] = {y, (xa - box.x0) / kLanes, (xb - box.x0) / kLanes};
  }
  return n;
}

// Per-row constants of power = -0.5 (A dx^2 + C dy^2) - B dx dy; forward and backward share
// them (and power_at) so that the backward replays the forward's rounding exactly.
template <typename T>
struct RowConst {
  T dy, cdy, bdy;
};

template <typename T>
inline RowConst<T> row_const(const Splat<T>& s, int y) {
  const T dy = s.my - (T(y) + T(0.5));
  return {dy, T(-0.5) * s.C * dy * dy, s.B * dy};
}

template <typename T>
inline T power_at(T A, T bdy, T cdy, T dx) {
  return T(-0.5) * A * dx * dx - bdy * dx + cdy;
}

// Whether this Gaussian reaches a pixel still open (forward and backward share it, as power_at):
// oe = o * exp(power) is tested, not the clamped alpha. The same for every number (the clamp 0.99 >
// 1/255; a NaN oe skips the Gaussian), and a test on the clamped alpha lets the compiler thread it
// through the min into a mask select that AVX2 cannot vectorise.
template <typename T>
inline bool reaches(T oe, T done) {
  return (oe >= T(kAlphaMin)) & (done == T(0));
}

// Forward over one 8-pixel chunk; per-lane counts of stopped and blended pixels are added to
// lane arrays (summed once per Gaussian, not per chunk).
template <typename T>
inline void forward_chunk(T* __restrict Tt, T* __restrict Cr, T* __restrict Cg, T* __restrict Cb,
                          T* __restrict dn, const T mx, const T px0, const T A, const T bdy,
                          const T cdy, const T o, const T cr, const T cg, const T cb,
                          T* __restrict stops, T* __restrict blends) {
  const T amax = T(kAlphaMax);
#pragma omp simd simdlen(8)
  for (int l = 0; l < kLanes; ++l) {
    const T dx = mx - (px0 + T(l));
    const T oe = o * comp_exp(power_at(A, bdy, cdy, dx));
    const T al = std::min(amax, oe);
    const T tp = Tt[l];
    const T nt = tp * (T(1) - al);
    const bool live = reaches(oe, dn[l]);
    const bool stop = live & (nt < T(kTStop));
    const bool blend = live & !stop;
    const T w = blend ? al * tp : T(0);
    Cr[l] += w * cr;
    Cg[l] += w * cg;
    Cb[l] += w * cb;
    Tt[l] = blend ? nt : tp;
    dn[l] = stop ? T(1) : dn[l];
    stops[l] += stop ? T(1) : T(0);
    blends[l] += blend ? T(1) : T(0);
  }
}

// Per-pixel state of the backward's replay of the forward, and the pixel's constants.
template <typename T>
struct BackTile {
  alignas(64) T Tt[kPix], dn[kPix], acc[3][kPix], fin[3][kPix], gi[3][kPix], gT[kPix], Tf[kPix];
};

// Backward over one 8-pixel chunk at offset p0 of the tile; adds lane gradients to ga.
template <typename T>
inline void backward_chunk(BackTile<T>& bt, const int p0, const T mx, const T px0, const T A,
                           const T B, const T C, const T dy, const T bdy, const T cdy, const T o,
                           const T* col, T (*__restrict ga)[kLanes], T* __restrict stops) {
  const T amax = T(kAlphaMax);
  T* __restrict Tt = bt.Tt + p0;
  T* __restrict dn = bt.dn + p0;
  T* __restrict acc0 = bt.acc[0] + p0;
  T* __restrict acc1 = bt.acc[1] + p0;
  T* __restrict acc2 = bt.acc[2] + p0;
  const T* __restrict fin0 = bt.fin[0] + p0;
  const T* __restrict fin1 = bt.fin[1] + p0;
  const T* __restrict fin2 = bt.fin[2] + p0;
  const T* __restrict gi0 = bt.gi[0] + p0;
  const T* __restrict gi1 = bt.gi[1] + p0;
  const T* __restrict gi2 = bt.gi[2] + p0;
  const T* __restrict gT = bt.gT + p0;
  const T* __restrict Tf = bt.Tf + p0;
  const T c0 = col[0], c1 = col[1], c2 = col[2];
#pragma omp simd simdlen(8)
  for (int l = 0; l < kLanes; ++l) {
    const T dx = mx - (px0 + T(l));
    const T e = comp_exp(power_at(A, bdy, cdy, dx));
    const T oe = o * e;
    const T al = std::min(amax, oe);
    const T tp = Tt[l];
    const T nt = tp * (T(1) - al);
    const bool live = reaches(oe, dn[l]);
    const bool stop = live & (nt < T(kTStop));
    const bool blend = live & !stop;
    const T w = blend ? al * tp : T(0);
    const T inv = T(1) / (T(1) - al);
    // S = fin - acc: everything behind this Gaussian, background included
    const T a0 = acc0[l] + w * c0, a1 = acc1[l] + w * c1, a2 = acc2[l] + w * c2;
    acc0[l] = a0;
    acc1[l] = a1;
    acc2[l] = a2;
    T dLda = gi0[l] * (tp * c0 - (fin0[l] - a0) * inv) + gi1[l] * (tp * c1 - (fin1[l] - a1) * inv) +
             gi2[l] * (tp * c2 - (fin2[l] - a2) * inv);
    dLda -= gT[l] * Tf[l] * inv;
    const bool grad_o = blend & (oe < amax);  // the 0.99 clamp has zero gradient
    const T dpw = grad_o ? dLda * al : T(0);
    ga[0][l] += dpw * -(A * dx + B * dy);
    ga[1][l] += dpw * -(B * dx + C * dy);
    ga[2][l] += dpw * (T(-0.5) * dx * dx);
    ga[3][l] += dpw * -(dx * dy);
    ga[4][l] += dpw * (T(-0.5) * dy * dy);
    ga[5][l] += grad_o ? dLda * e : T(0);
    ga[6][l] += gi0[l] * w;
    ga[7][l] += gi1[l] * w;
    ga[8][l] += gi2[l] * w;
    Tt[l] = blend ? nt : tp;
    dn[l] = stop ? T(1) : dn[l];
    stops[l] += stop ? T(1) : T(0);
  }
}

// Tangent state of one tile: dT and d colour per direction and pixel.
template <typename T>
struct JvpTile {
  alignas(64) T dT[kMaxJvpDirs][kPix], dC[3][kMaxJvpDirs][kPix];
};

// One 8-pixel chunk: the forward's replay (as forward_chunk) and then every direction's tangent.
// The splat's numbers come by value, as in forward_chunk: read through a reference, GCC does not
// if-convert the replay and leaves it scalar.
template <typename T>
inline void jvp_chunk(T* __restrict Tt, T* __restrict Cr, T* __restrict Cg, T* __restrict Cb,
                      T* __restrict dn, JvpTile<T>& jt, const int p0,
                      const T mx, const T px0, const T A, const T B, const T C, const T dy,
                      const T bdy, const T cdy, const T o, const T cr, const T cg, const T cb,
                      const T* __restrict ts, const int dirs, T* __restrict stops) {
  const T amax = T(kAlphaMax);
  alignas(64) T kx[kLanes], ky[kLanes], hxx[kLanes], hxy[kLanes], eg[kLanes], oeg[kLanes],
      alb[kLanes], tpl[kLanes], wl[kLanes], st[kLanes];
  const T hyy = T(-0.5) * dy * dy;
#pragma omp simd simdlen(8)
  for (int l = 0; l < kLanes; ++l) {
    const T dx = mx - (px0 + T(l));
    const T e = comp_exp(power_at(A, bdy, cdy, dx));
    const T oe = o * e;
    const T al = std::min(amax, oe);
    const T tp = Tt[l];
    const T nt = tp * (T(1) - al);
    const bool live = reaches(oe, dn[l]);
    const bool stop = live & (nt < T(kTStop));
    const bool blend = live & !stop;
    const bool grad_o = blend & (oe < amax);  // the 0.99 clamp has zero derivative
    const T w = blend ? al * tp : T(0);
    Cr[l] += w * cr;
    Cg[l] += w * cg;
    Cb[l] += w * cb;
    kx[l] = -(A * dx + B * dy);
    ky[l] = -(B * dx + C * dy);
    hxx[l] = T(-0.5) * dx * dx;
    hxy[l] = -(dx * dy);
    eg[l] = grad_o ? e : T(0);
    oeg[l] = grad_o ? oe : T(0);
    alb[l] = blend ? al : T(0);
    tpl[l] = tp;
    wl[l] = w;
    Tt[l] = blend ? nt : tp;
    dn[l] = stop ? T(1) : dn[l];
    st[l] = stop ? T(1) : T(0);
  }
  for (int l = 0; l < kLanes; ++l) stops[l] += st[l];  // apart: inside, GCC leaves the replay scalar
  for (int k = 0; k < dirs; ++k) {
    const T* t = ts + 9 * k;
    const T t0 = t[0], t1 = t[1], t2 = t[2], t3 = t[3], t4 = t[4] * hyy, t5 = t[5], t6 = t[6],
            t7 = t[7], t8 = t[8];
    T* __restrict dT = jt.dT[k] + p0;
    T* __restrict d0 = jt.dC[0][k] + p0;
    T* __restrict d1 = jt.dC[1][k] + p0;
    T* __restrict d2 = jt.dC[2][k] + p0;
#pragma omp simd simdlen(8)
    for (int l = 0; l < kLanes; ++l) {
      const T dpw = kx[l] * t0 + ky[l] * t1 + hxx[l] * t2 + hxy[l] * t3 + t4;
      const T dal = eg[l] * t5 + oeg[l] * dpw;
      const T dtp = dT[l];
      const T dw = dal * tpl[l] + alb[l] * dtp;
      d0[l] += dw * cr + wl[l] * t6;
      d1[l] += dw * cg + wl[l] * t7;
      d2[l] += dw * cb + wl[l] * t8;
      dT[l] = dtp * (T(1) - alb[l]) - tpl[l] * dal;
    }
  }
}

}  // namespace

template <typename T>
void rasterize_forward(const RasterInputs<T>& in, const Binning& bin, T* image, T* t_final,
                       RasterStats* stats) {
  const std::vector<Splat<T>> splats = pack(in);
  const int ntiles = bin.tiles_x * bin.tiles_y;
  const T bg[3] = {in.background ? in.background[0] : T(0), in.background ? in.background[1] : T(0),
                   in.background ? in.background[2] : T(0)};
  std::vector<int64_t> evaluated(stats ? ntiles : 0), blended(stats ? ntiles : 0);
  parallel_for(ntiles, 1, [&](int64_t tb, int64_t te) {
    alignas(64) T Tt[kPix], Cr[kPix], Cg[kPix], Cb[kPix], dn[kPix];
    Span rows[kTile];
    for (int64_t t = tb; t < te; ++t) {
      const TileBox box = tile_box(int(t), bin.tiles_x, in.width, in.height);
      int n_done = 0;
      for (int p = 0; p < kPix; ++p) {
        const bool inside = box.x0 + p % kTile < box.x1 && box.y0 + p / kTile < box.y1;
        Tt[p] = 1;
        Cr[p] = Cg[p] = Cb[p] = 0;
        dn[p] = inside ? T(0) : T(1);  // pixels off the image start done
        n_done += !inside;
      }
      const int n_off = n_done;
      int64_t n_eval = 0;
      alignas(64) T lane_stops[kLanes] = {0}, lane_blends[kLanes] = {0};  // exact counts (< 2^24)
      for (int32_t k = bin.tile_offsets[t]; k < bin.tile_offsets[t + 1] && n_done < kPix; ++k) {
        if (k + 8 < bin.tile_offsets[t + 1]) __builtin_prefetch(&splats[bin.gauss_ids[k + 8]]);
        const Splat<T>& s = splats[bin.gauss_ids[k]];
        const int nrows = footprint_rows(s, box, rows);
        for (int r = 0; r < nrows; ++r) {
          const RowConst<T> rc = row_const(s, rows[r].y);
          for (int c = rows[r].c0; c <= rows[r].c1; ++c) {
            const int p0 = (rows[r].y - box.y0) * kTile + c * kLanes;
            const T px0 = T(box.x0 + c * kLanes) + T(0.5);
            forward_chunk(Tt + p0, Cr + p0, Cg + p0, Cb + p0, dn + p0, s.mx, px0, s.A, rc.bdy,
                          rc.cdy, s.o, s.col[0], s.col[1], s.col[2], lane_stops, lane_blends);
            n_eval += kLanes;
          }
        }
        n_done = n_off;
        for (int l = 0; l < kLanes; ++l) n_done += int(lane_stops[l]);
      }
      if (stats) {
        int64_t n_blend = 0;
        for (int l = 0; l < kLanes; ++l) n_blend += int64_t(lane_blends[l]);
        evaluated[t] = n_eval;
        blended[t] = n_blend;
      }
      for (int y = box.y0; y < box.y1; ++y)
        for (int x = box.x0; x < box.x1; ++x) {
          const int p = (y - box.y0) * kTile + (x - box.x0);
          const int64_t o = int64_t(y) * in.width + x;
          image[3 * o] = Cr[p] + Tt[p] * bg[0];
          image[3 * o + 1] = Cg[p] + Tt[p] * bg[1];
          image[3 * o + 2] = Cb[p] + Tt[p] * bg[2];
          t_final[o] = Tt[p];
        }
    }
  });
  if (stats) {
    stats->pairs_evaluated = stats->pairs_blended = 0;
    for (int t = 0; t < ntiles; ++t) {
      stats->pairs_evaluated += evaluated[t];
      stats->pairs_blended += blended[t];
    }
  }
}

template <typename T>
void rasterize_backward(const RasterInputs<T>& in, const Binning& bin, const RasterGrads<T>& g) {
  const std::vector<Splat<T>> splats = pack(in);
  const int ntiles = bin.tiles_x * bin.tiles_y;
  std::vector<T> slots(size_t(bin.entries()) * kGradTerms, T(0));
  std::vector<double> tile_bg(size_t(ntiles) * 3, 0.0);
  parallel_for(ntiles, 1, [&](int64_t tb, int64_t te) {
    std::unique_ptr<BackTile<T>> btp(new BackTile<T>);
    BackTile<T>& bt = *btp;
    alignas(64) T ga[kGradTerms][kLanes];
    Span rows[kTile];
    for (int64_t t = tb; t < te; ++t) {
      const TileBox box = tile_box(int(t), bin.tiles_x, in.width, in.height);
      int n_done = 0;
      double bgs[3] = {0, 0, 0};
      for (int p = 0; p < kPix; ++p) {
        const int x = box.x0 + p % kTile, y = box.y0 + p / kTile;
        const bool inside = x < box.x1 && y < box.y1;
        bt.Tt[p] = 1;
        bt.dn[p] = inside ? T(0) : T(1);
        n_done += !inside;
        const int64_t o = inside ? int64_t(y) * in.width + x : 0;
        for (int c = 0; c < 3; ++c) {
          bt.acc[c][p] = 0;
          bt.fin[c][p] = inside ? g.image[3 * o + c] : T(0);
          bt.gi[c][p] = inside ? g.g_image[3 * o + c] : T(0);
        }
        bt.Tf[p] = inside ? g.t_final[o] : T(0);
        bt.gT[p] = inside && g.g_tfinal ? g.g_tfinal[o] : T(0);
        if (inside)
          for (int c = 0; c < 3; ++c) bgs[c] += double(bt.gi[c][p]) * double(bt.Tf[p]);
      }
      for (int c = 0; c < 3; ++c) tile_bg[3 * t + c] = bgs[c];
      const int n_off = n_done;
      alignas(64) T lane_stops[kLanes] = {0};
      for (int32_t k = bin.tile_offsets[t]; k < bin.tile_offsets[t + 1] && n_done < kPix; ++k) {
        if (k + 8 < bin.tile_offsets[t + 1]) __builtin_prefetch(&splats[bin.gauss_ids[k + 8]]);
        const Splat<T>& s = splats[bin.gauss_ids[k]];
        for (int j = 0; j < kGradTerms; ++j)
          for (int l = 0; l < kLanes; ++l) ga[j][l] = 0;
        const int nrows = footprint_rows(s, box, rows);
        for (int r = 0; r < nrows; ++r) {
          const RowConst<T> rc = row_const(s, rows[r].y);
          for (int c = rows[r].c0; c <= rows[r].c1; ++c) {
            const int p0 = (rows[r].y - box.y0) * kTile + c * kLanes;
            const T px0 = T(box.x0 + c * kLanes) + T(0.5);
            backward_chunk(bt, p0, s.mx, px0, s.A, s.B, s.C, rc.dy, rc.bdy, rc.cdy, s.o, s.col, ga,
                           lane_stops);
          }
        }
        n_done = n_off;
        for (int l = 0; l < kLanes; ++l) n_done += int(lane_stops[l]);
        T* slot = slots.data() + size_t(k) * kGradTerms;
        for (int j = 0; j < kGradTerms; ++j) {
          T sum = 0;
          for (int l = 0; l < kLanes; ++l) sum += ga[j][l];
          slot[j] = sum;
        }
      }
    }
  });
  // each Gaussian sums its slots in a fixed order (its tiles in raster order)
  parallel_for(in.n, 2048, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      double sum[kGradTerms] = {0};
      for (int32_t k = bin.gauss_offsets[i]; k < bin.gauss_offsets[i + 1]; ++k) {
        const T* slot = slots.data() + size_t(bin.slot_of[k]) * kGradTerms;
        for (int j = 0; j < kGradTerms; ++j) sum[j] += double(slot[j]);
      }
      if (g.means2d) { g.means2d[2 * i] = T(sum[0]); g.means2d[2 * i + 1] = T(sum[1]); }
      if (g.conics) for (int j = 0; j < 3; ++j) g.conics[3 * i + j] = T(sum[2 + j]);
      if (g.opacities) g.opacities[i] = T(sum[5]);
      if (g.colors) for (int j = 0; j < 3; ++j) g.colors[3 * i + j] = T(sum[6 + j]);
    }
  });
  if (g.background) {
    double s[3] = {0, 0, 0};
    for (int t = 0; t < ntiles; ++t)
      for (int c = 0; c < 3; ++c) s[c] += tile_bg[3 * t + c];
    for (int c = 0; c < 3; ++c) g.background[c] = T(s[c]);
  }
}

template <typename T>
void rasterize_jvp(const RasterInputs<T>& in, const Binning& bin, const RasterTangents<T>& tg, T* image,
                   T* t_final) {
  const std::vector<Splat<T>> splats = pack(in);
  const int ntiles = bin.tiles_x * bin.tiles_y;
  const int dirs = tg.dirs;
  const T bg[3] = {in.background ? in.background[0] : T(0), in.background ? in.background[1] : T(0),
                   in.background ? in.background[2] : T(0)};
  const int64_t plane = int64_t(in.width) * in.height * 3;
  parallel_for(ntiles, 1, [&](int64_t tb, int64_t te) {
    std::unique_ptr<JvpTile<T>> jtp(new JvpTile<T>);
    JvpTile<T>& jt = *jtp;
    alignas(64) T Tt[kPix], Cr[kPix], Cg[kPix], Cb[kPix], dn[kPix];
    Span rows[kTile];
    for (int64_t t = tb; t < te; ++t) {
      const TileBox box = tile_box(int(t), bin.tiles_x, in.width, in.height);
      int n_done = 0;
      for (int p = 0; p < kPix; ++p) {
        const bool inside = box.x0 + p % kTile < box.x1 && box.y0 + p / kTile < box.y1;
        Tt[p] = 1;
        Cr[p] = Cg[p] = Cb[p] = 0;
        dn[p] = inside ? T(0) : T(1);
        n_done += !inside;
      }
      for (int k = 0; k < dirs; ++k)
        for (int p = 0; p < kPix; ++p) jt.dT[k][p] = jt.dC[0][k][p] = jt.dC[1][k][p] = jt.dC[2][k][p] = 0;
      const int n_off = n_done;
      alignas(64) T lane_stops[kLanes] = {0};
      for (int32_t k = bin.tile_offsets[t]; k < bin.tile_offsets[t + 1] && n_done < kPix; ++k) {
        const int32_t gid = bin.gauss_ids[k];
        const Splat<T>& s = splats[gid];
        const T* ts = tg.splats + size_t(gid) * dirs * 9;
        const int nrows = footprint_rows(s, box, rows);
        for (int r = 0; r < nrows; ++r) {
          const RowConst<T> rc = row_const(s, rows[r].y);
          for (int c = rows[r].c0; c <= rows[r].c1; ++c) {
            const int p0 = (rows[r].y - box.y0) * kTile + c * kLanes;
            const T px0 = T(box.x0 + c * kLanes) + T(0.5);
            jvp_chunk(Tt + p0, Cr + p0, Cg + p0, Cb + p0, dn + p0, jt, p0, s.mx, px0, s.A, s.B, s.C, rc.dy, rc.bdy, rc.cdy, s.o,
                      s.col[0], s.col[1], s.col[2], ts, dirs, lane_stops);
          }
        }
        n_done = n_off;
        for (int l = 0; l < kLanes; ++l) n_done += int(lane_stops[l]);
      }
      for (int y = box.y0; y < box.y1; ++y)
        for (int x = box.x0; x < box.x1; ++x) {  // as rasterize_forward, bit for bit
          const int p = (y - box.y0) * kTile + (x - box.x0);
          const int64_t o = int64_t(y) * in.width + x;
          image[3 * o] = Cr[p] + Tt[p] * bg[0];
          image[3 * o + 1] = Cg[p] + Tt[p] * bg[1];
          image[3 * o + 2] = Cb[p] + Tt[p] * bg[2];
          t_final[o] = Tt[p];
        }
      for (int k = 0; k < dirs; ++k)
        for (int y = box.y0; y < box.y1; ++y)
          for (int x = box.x0; x < box.x1; ++x) {
            const int p = (y - box.y0) * kTile + (x - box.x0);
            T* o = tg.image + k * plane + 3 * (int64_t(y) * in.width + x);
            for (int c = 0; c < 3; ++c) o[c] = jt.dC[c][k][p] + jt.dT[k][p] * bg[c];
          }
    }
  });
}

template void rasterize_forward<float>(const RasterInputs<float>&, const Binning&, float*, float*, RasterStats*);
template void rasterize_forward<double>(const RasterInputs<double>&, const Binning&, double*, double*, RasterStats*);
template void rasterize_backward<float>(const RasterInputs<float>&, const Binning&, const RasterGrads<float>&);
template void rasterize_backward<double>(const RasterInputs<double>&, const Binning&, const RasterGrads<double>&);
template void rasterize_jvp<float>(const RasterInputs<float>&, const Binning&, const RasterTangents<float>&, float*, float*);
template void rasterize_jvp<double>(const RasterInputs<double>&, const Binning&, const RasterTangents<double>&, double*, double*);

}  // namespace posesplat
