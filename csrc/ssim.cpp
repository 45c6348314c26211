#include "ssim.h"

#include <cmath>
#include <vector>

#include "threads.h"

namespace posesplat {
namespace {

constexpr int kR = kSsimWindow / 2;
constexpr double kC1 = 0.01 * 0.01, kC2 = 0.03 * 0.03, kEps = 1e-12;  // kornia's, max_val 1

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
  std::vector<int64_t> start;   // [n+1]
  std::vector<int64_t> source;  // output indices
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

}  // namespace

template <typename T>
void ssim_forward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, T* map, T* moments) {
  const Window win;
  const int64_t rowlen = W * C * 5;
  std::vector<T> horiz(size_t(H) * rowlen);
  // horizontal pass: the 5 moments of each pixel, blurred along its row
  parallel_for(H, 8, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r)
      for (int64_t c = 0; c < W; ++c)
        for (int64_t ch = 0; ch < C; ++ch) {
          double acc[5] = {0, 0, 0, 0, 0};
          for (int k = 0; k < kSsimWindow; ++k) {
            const int64_t j = (r * W + reflect(c + k - kR, W)) * C + ch;
            const double a = x[j], bb = y[j], w = win.w[k];
            acc[0] += w * a;
            acc[1] += w * bb;
            acc[2] += w * (a * a);
            acc[3] += w * (bb * bb);
            acc[4] += w * (a * bb);
          }
          T* h = horiz.data() + r * rowlen + (c * C + ch) * 5;
          for (int q = 0; q < 5; ++q) h[q] = T(acc[q]);
        }
  });
  // vertical pass, then the map
  parallel_for(H, 8, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r)
      for (int64_t c = 0; c < W * C; ++c) {
        double m[5] = {0, 0, 0, 0, 0};
        for (int k = 0; k < kSsimWindow; ++k) {
          const T* h = horiz.data() + reflect(r + k - kR, H) * rowlen + c * 5;
          for (int q = 0; q < 5; ++q) m[q] += win.w[k] * double(h[q]);
        }
        T* out = moments + (r * W * C + c) * 5;
        for (int q = 0; q < 5; ++q) out[q] = T(m[q]);
        const double mu1 = m[0], mu2 = m[1];
        const double a1 = 2 * mu1 * mu2 + kC1, a2 = 2 * (m[4] - mu1 * mu2) + kC2;
        const double b1 = mu1 * mu1 + mu2 * mu2 + kC1, b2 = (m[2] - mu1 * mu1) + (m[3] - mu2 * mu2) + kC2;
        map[r * W * C + c] = T(a1 * a2 / (b1 * b2 + kEps));
      }
  });
}

template <typename T>
void ssim_backward(const T* x, const T* y, int64_t H, int64_t W, int64_t C, const T* moments,
                   const T* g_map, T* g_x) {
  const Window win;
  const int64_t n = H * W * C;
  // d map / d (blurred x, blurred x^2, blurred xy) at each pixel, times dL/dmap
  std::vector<double> gm(size_t(n) * 3), gv(size_t(n) * 3);
  parallel_for(H, 8, [&](int64_t b, int64_t e) {
    for (int64_t p = b * W * C; p < e * W * C; ++p) {
      const T* m = moments + p * 5;
      const double mu1 = m[0], mu2 = m[1];
      const double a1 = 2 * mu1 * mu2 + kC1, a2 = 2 * (double(m[4]) - mu1 * mu2) + kC2;
      const double b1 = mu1 * mu1 + mu2 * mu2 + kC1;
      const double b2 = (double(m[2]) - mu1 * mu1) + (double(m[3]) - mu2 * mu2) + kC2;
      const double d = b1 * b2 + kEps, g = g_map[p];
      const double num = a1 * a2;
      // a1, a2, b1, b2 through mu1: 2 mu2, -2 mu2, 2 mu1, -2 mu1; e11 reaches b2, e12 reaches a2
      const double dmu1 = ((2 * mu2 * a2 - 2 * mu2 * a1) * d - num * (2 * mu1 * b2 - 2 * mu1 * b1)) / (d * d);
      gm[3 * p] = g * dmu1;
      gm[3 * p + 1] = g * (-num * b1 / (d * d));
      gm[3 * p + 2] = g * (2 * a1 / d);
    }
  });
  // the vertical filter's adjoint
  const Adjoint av(H, win), ah(W, win);
  const int64_t rl = W * C * 3;
  parallel_for(H, 8, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      double* out = gv.data() + i * rl;
      for (int64_t c = 0; c < rl; ++c) out[c] = 0;
      for (int64_t s = av.start[i]; s < av.start[i + 1]; ++s) {
        const double* src = gm.data() + av.source[s] * rl;
        const double w = av.weight[s];
        for (int64_t c = 0; c < rl; ++c) out[c] += w * src[c];
      }
    }
  });
  // the horizontal filter's adjoint, then the chain through x, x^2 and xy
  parallel_for(H, 8, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r)
      for (int64_t j = 0; j < W; ++j)
        for (int64_t ch = 0; ch < C; ++ch) {
          double acc[3] = {0, 0, 0};
          for (int64_t s = ah.start[j]; s < ah.start[j + 1]; ++s) {
            const double* src = gv.data() + ((r * W + ah.source[s]) * C + ch) * 3;
            for (int q = 0; q < 3; ++q) acc[q] += ah.weight[s] * src[q];
          }
          const int64_t p = (r * W + j) * C + ch;
          g_x[p] = T(acc[0] + 2 * double(x[p]) * acc[1] + double(y[p]) * acc[2]);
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
