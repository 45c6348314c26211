#include "ssim.h"

#include <cmath>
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

// out[c] = sum_k w[k] in[reflect(c + k - R)] along a row of W pixels of C channels (flat index
// c * C + ch). In the interior the taps are plain offsets: a loop over the row that vectorises.
void blur_row(const double* in, double* out, int64_t W, int64_t C, const Window& win) {
  const int64_t n = W * C;
  for (int64_t j = 0; j < n; ++j) out[j] = 0;
  const int64_t lo = std::min<int64_t>(kR, W), hi = std::max<int64_t>(lo, W - kR);
  for (int k = 0; k < kSsimWindow; ++k) {
    const double w = win.w[k];
    const int64_t off = (k - kR) * C;
    for (int64_t j = lo * C; j < hi * C; ++j) out[j] += w * in[j + off];
  }
  for (int64_t c = 0; c < W; ++c) {
    if (c >= lo && c < hi) continue;
    for (int64_t ch = 0; ch < C; ++ch) {
      double acc = 0;
      for (int k = 0; k < kSsimWindow; ++k) acc += win.w[k] * in[reflect(c + k - kR, W) * C + ch];
      out[c * C + ch] = acc;
    }
  }
}

}  // namespace

template <typename T>
void ssim_forward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, T* map, T* moments) {
  const Window win;
  const int64_t n = W * C, plane = H * n;
  std::vector<double> horiz(size_t(5) * plane);  // the 5 moments blurred along the rows
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    std::vector<double> q(size_t(5) * n);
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
      for (int m = 0; m < 5; ++m) blur_row(q.data() + m * n, horiz.data() + m * plane + r * n, W, C, win);
    }
  });
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    std::vector<double> v(size_t(5) * n);
    for (int64_t r = b; r < e; ++r) {
      for (int m = 0; m < 5; ++m) {
        double* out = v.data() + m * n;
        for (int64_t j = 0; j < n; ++j) out[j] = 0;
        for (int k = 0; k < kSsimWindow; ++k) {
          const double w = win.w[k];
          const double* src = horiz.data() + m * plane + reflect(r + k - kR, H) * n;
          for (int64_t j = 0; j < n; ++j) out[j] += w * src[j];
        }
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
  std::vector<double> gm(size_t(3) * plane), gv(size_t(3) * plane);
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
        double* out = gv.data() + m * plane + i * n;
        for (int64_t j = 0; j < n; ++j) out[j] = 0;
        for (int64_t s = av.start[i]; s < av.start[i + 1]; ++s) {
          const double w = av.weight[s];
          const double* src = gm.data() + m * plane + av.source[s] * n;
          for (int64_t j = 0; j < n; ++j) out[j] += w * src[j];
        }
      }
  });
  // the horizontal filter's adjoint (the symmetric filter itself away from the edges), then the
  // chain through x, x^2 and xy
  parallel_for(H, kRows, [&](int64_t b, int64_t e) {
    std::vector<double> h(size_t(3) * n);
    const int64_t lo = std::min<int64_t>(2 * kR, W), hi = std::max<int64_t>(lo, W - 2 * kR);
    for (int64_t r = b; r < e; ++r) {
      for (int m = 0; m < 3; ++m) {
        const double* in = gv.data() + m * plane + r * n;
        double* out = h.data() + m * n;
        for (int64_t j = 0; j < n; ++j) out[j] = 0;
        for (int k = 0; k < kSsimWindow; ++k) {
          const double w = win.w[k];
          const int64_t off = (kR - k) * C;
          for (int64_t j = lo * C; j < hi * C; ++j) out[j] += w * in[j + off];
        }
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
