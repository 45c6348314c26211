#include "ssim.h"

#include <cmath>
#include <memory>
#include <vector>

#include "threads.h"

namespace posesplat {
namespace {

constexpr int kR = kSsimWindow / 2;
constexpr double kC1 = 0.01 * 0.01, kC2 = 0.03 * 0.03, kEps = 1e-12;  // kornia's, max_val 1
constexpr int64_t kRows = 4;  // rows per parallel work item

struct Window {
  double w[kSsimWindow];
  Window() {
    double s = 0;
    for (int k = 0; k < kSsimWindow; ++k) {
      const double d = k - kR;
      w[k] = std::exp(-d * d / (2 * kSsimSigma * kSsimSigma));
      s += w[k];
    }
    for (double& v : w) v /= s;
  }
};

inline int64_t reflect(int64_t i, int64_t n) { return i < 0 ? -i : (i >= n ? 2 * (n - 1) - i : i); }

// For each input index i of a line of n, the (output index, weight) pairs of the reflect-padded
// filter that read it: the filter's adjoint as a gather, so every output sums in a fixed order.
struct Adjoint {
  std::vector<int64_t> start, source;
  std::vector<double> weight;
  Adjoint(int64_t n, const Window& win) : start(n + 1, 0) {
    std::vector<std::vector<std::pair<int64_t, double>>> lists(n);
    for (int64_t o = 0; o < n; ++o)
      for (int k = 0; k < kSsimWindow; ++k) lists[reflect(o + k - kR, n)].push_back({o, win.w[k]});
    for (int64_t i = 0; i < n; ++i) {
      start[i + 1] = start[i] + int64_t(lists[i].size());
      for (auto& [o, w] : lists[i]) {
        source.push_back(o);
        weight.push_back(w);
      }
    }
  }
};

// out[j] = sum_k w[k] src_k[j] for j in [j0, j1), summed in k order from 0 (the order every
// filter here keeps, so that the result does not depend on how a loop is arranged): each output
// is accumulated in a register, the taps unrolled, the loop over j vectorised.
inline void taps(const double* const* src, const double* w, double* out, int64_t j0, int64_t j1) {
  const double *s0 = src[0], *s1 = src[1], *s2 = src[2], *s3 = src[3], *s4 = src[4], *s5 = src[5],
               *s6 = src[6], *s7 = src[7], *s8 = src[8], *s9 = src[9], *s10 = src[10];
  const double w0 = w[0], w1 = w[1], w2 = w[2], w3 = w[3], w4 = w[4], w5 = w[5], w6 = w[6], w7 = w[7],
               w8 = w[8], w9 = w[9], w10 = w[10];
#pragma omp simd
  for (int64_t j = j0; j < j1; ++j) {
    double acc = 0;
    acc += w0 * s0[j];
    acc += w1 * s1[j];
    acc += w2 * s2[j];
    acc += w3 * s3[j];
    acc += w4 * s4[j];
    acc += w5 * s5[j];
    acc += w6 * s6[j];
    acc += w7 * s7[j];
    acc += w8 * s8[j];
    acc += w9 * s9[j];
    acc += w10 * s10[j];
    out[j] = acc;
  }
}
static_assert(kSsimWindow == 11, "taps() is unrolled for an 11-tap window");

// out[c] = sum_k w[k] in[reflect(c + k - R)] along a row of W pixels of C channels (flat index
// c * C + ch).
void blur_row(const double* in, double* out, int64_t W, int64_t C, const Window& win) {
  const int64_t lo = std::min<int64_t>(kR, W), hi = std::max<int64_t>(lo, W - kR);
  const double* src[kSsimWindow];
  for (int k = 0; k < kSsimWindow; ++k) src[k] = in + (k - kR) * C;
  taps(src, win.w, out, lo * C, hi * C);
  for (int64_t c = 0; c < W; ++c) {
    if (c >= lo && c < hi) continue;
    for (int64_t ch = 0; ch < C; ++ch) {
      double acc = 0;
      for (int k = 0; k < kSsimWindow; ++k) acc += win.w[k] * in[reflect(c + k - kR, W) * C + ch];
      out[c * C + ch] = acc;
    }
  }
}

// A scratch buffer without the zeroing (and first-touch faults) of a fresh std::vector per call;
// every element is written before it is read.
inline std::unique_ptr<double[]> scratch(size_t n) { return std::unique_ptr<double[]>(new double[n]); }

}  // namespace

template <typename T>
void ssim_forward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, T* map, T* moments) {
  const Window win;
  const int64_t n = W * C, plane = H * n;
  const auto horiz = scratch(size_t(5) * plane);  // the 5 moments blurred along the rows
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    const auto q = scratch(size_t(5) * n);
    for (int64_t r = b; r < e; ++r) {
      const T* xr = x + r * n;
      const T* yr = y + r * n;
      for (int64_t j = 0; j < n; ++j) {
        const double a = xr[j], bb = yr[j];
        q[j] = a;
        q[n + j] = bb;
        q[2 * n + j] = a * a;
        q[3 * n + j] = bb * bb;
        q[4 * n + j] = a * bb;
      }
      for (int m = 0; m < 5; ++m) blur_row(q.get() + m * n, horiz.get() + m * plane + r * n, W, C, win);
    }
  });
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    const auto v = scratch(size_t(5) * n);
    const double* src[kSsimWindow];
    for (int64_t r = b; r < e; ++r) {
      for (int m = 0; m < 5; ++m) {
        double* out = v.get() + m * n;
        for (int k = 0; k < kSsimWindow; ++k) src[k] = horiz.get() + m * plane + reflect(r + k - kR, H) * n;
        taps(src, win.w, out, 0, n);
        T* dst = moments + m * plane + r * n;
        for (int64_t j = 0; j < n; ++j) dst[j] = T(out[j]);
      }
      for (int64_t j = 0; j < n; ++j) {
        const double mu1 = v[j], mu2 = v[n + j];
        const double a1 = 2 * mu1 * mu2 + kC1, a2 = 2 * (v[4 * n + j] - mu1 * mu2) + kC2;
        const double b1 = mu1 * mu1 + mu2 * mu2 + kC1;
        const double b2 = (v[2 * n + j] - mu1 * mu1) + (v[3 * n + j] - mu2 * mu2) + kC2;
        map[r * n + j] = T(a1 * a2 / (b1 * b2 + kEps));
      }
    }
  });
}

template <typename T>
void ssim_backward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, const T* moments,
                   const T* g_map, T* g_x) {
  const Window win;
  const int64_t n = W * C, plane = H * n;
  // d map / d (blurred x, blurred x^2, blurred xy) at each pixel, times dL/dmap
  const auto gm_buf = scratch(size_t(3) * plane), gv_buf = scratch(size_t(3) * plane);
  double* const gm = gm_buf.get();
  double* const gv = gv_buf.get();
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    for (int64_t p = b * n; p < e * n; ++p) {
      const double mu1 = moments[p], mu2 = moments[plane + p];
      const double a1 = 2 * mu1 * mu2 + kC1, a2 = 2 * (double(moments[4 * plane + p]) - mu1 * mu2) + kC2;
      const double b1 = mu1 * mu1 + mu2 * mu2 + kC1;
      const double b2 = (double(moments[2 * plane + p]) - mu1 * mu1) + (double(moments[3 * plane + p]) - mu2 * mu2) + kC2;
      const double d = b1 * b2 + kEps, g = g_map[p], num = a1 * a2;
      // a1, a2, b1, b2 through mu1: 2 mu2, -2 mu2, 2 mu1, -2 mu1; e11 reaches b2, e12 reaches a2
      gm[p] = g * (((2 * mu2 * a2 - 2 * mu2 * a1) * d - num * (2 * mu1 * b2 - 2 * mu1 * b1)) / (d * d));
      gm[plane + p] = g * (-num * b1 / (d * d));
      gm[2 * plane + p] = g * (2 * a1 / d);
    }
  });
  const Adjoint av(H, win), ah(W, win);
  // the vertical filter's adjoint: rows gathered in a fixed order
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i)
      for (int m = 0; m < 3; ++m) {
        double* out = gv + m * plane + i * n;
        const int64_t s0 = av.start[i], taken = av.start[i + 1] - s0;
        if (taken == kSsimWindow) {  // every row but those near the edges: 11 rows, 11 weights
          const double* src[kSsimWindow];
          for (int k = 0; k < kSsimWindow; ++k) src[k] = gm + m * plane + av.source[s0 + k] * n;
          taps(src, av.weight.data() + s0, out, 0, n);
          continue;
        }
        for (int64_t j = 0; j < n; ++j) out[j] = 0;
        for (int64_t s = s0; s < s0 + taken; ++s) {
          const double w = av.weight[s];
          const double* src = gm + m * plane + av.source[s] * n;
          for (int64_t j = 0; j < n; ++j) out[j] += w * src[j];
        }
      }
  });
  // the horizontal filter's adjoint (the symmetric filter itself away from the edges), then the
  // chain through x, x^2 and xy
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    const auto h = scratch(size_t(3) * n);
    const int64_t lo = std::min<int64_t>(2 * kR, W), hi = std::max<int64_t>(lo, W - 2 * kR);
    const double* src[kSsimWindow];
    for (int64_t r = b; r < e; ++r) {
      for (int m = 0; m < 3; ++m) {
        const double* in = gv + m * plane + r * n;
        double* out = h.get() + m * n;
        for (int k = 0; k < kSsimWindow; ++k) src[k] = in + (kR - k) * C;
        taps(src, win.w, out, lo * C, hi * C);
        for (int64_t c = 0; c < W; ++c) {
          if (c >= lo && c < hi) continue;
          for (int64_t ch = 0; ch < C; ++ch) {
            double acc = 0;
            for (int64_t s = ah.start[c]; s < ah.start[c + 1]; ++s) acc += ah.weight[s] * in[ah.source[s] * C + ch];
            out[c * C + ch] = acc;
          }
        }
      }
      for (int64_t j = 0; j < n; ++j) {
        const int64_t p = r * n + j;
        g_x[p] = T(h[j] + 2 * double(x[p]) * h[n + j] + double(y[p]) * h[2 * n + j]);
      }
    }
  });
}

template void ssim_forward<float>(const float*, const float*, int64_t, int64_t, int64_t, float*, float*);
template void ssim_forward<double>(const double*, const double*, int64_t, int64_t, int64_t, double*, double*);
template void ssim_backward<float>(const float*, const float*, int64_t, int64_t, int64_t, const float*,
                                   const float*, float*);
template void ssim_backward<double>(const double*, const double*, int64_t, int64_t, int64_t, const double*,
                                    const double*, double*);

}  // namespace posesplat
