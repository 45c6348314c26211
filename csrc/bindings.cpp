// nanobind module posesplat._C: CPU arrays in through DLPack (zero-copy), outputs written into
// arrays the caller allocated. Shapes are checked here; dtype/contiguity by nanobind's types.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/unique_ptr.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <stdexcept>
#include <string>

#include "binning.h"
#include "conventions.h"
#include "project.h"
#include "rasterize.h"
#include "ssim.h"
#include "threads.h"

namespace nb = nanobind;
using namespace posesplat;

namespace {

template <typename T>
using Arr = nb::ndarray<T, nb::device::cpu, nb::c_contig>;
using IArr = nb::ndarray<int32_t, nb::device::cpu, nb::c_contig>;

template <typename A>
void check_shape(const A& a, const char* name, std::initializer_list<int64_t> shape) {
  if (!a.is_valid()) throw std::invalid_argument(std::string(name) + ": missing");
  bool ok = a.ndim() == shape.size();
  size_t d = 0;
  for (int64_t s : shape) {
    if (ok && s >= 0 && int64_t(a.shape(d)) != s) ok = false;
    ++d;
  }
  if (!ok) {
    std::string want = "[", got = "[";
    d = 0;
    for (int64_t s : shape) want += (d++ ? "," : "") + (s < 0 ? std::string("*") : std::to_string(s));
    for (size_t k = 0; k < a.ndim(); ++k) got += (k ? "," : "") + std::to_string(a.shape(k));
    throw std::invalid_argument(std::string(name) + ": expected shape " + want + "], got " + got + "]");
  }
}

template <typename T>
const T* opt(const Arr<T>& a) { return a.is_valid() ? a.data() : nullptr; }
template <typename T>
T* opt_mut(Arr<T>& a) { return a.is_valid() ? a.data() : nullptr; }

template <typename T>
ProjectInputs<T> project_inputs(Arr<T> means, Arr<T> quats, Arr<T> scales, Arr<T> covars,
                                Arr<T> opacities, Arr<T> sh, int sh_degree, Arr<T> viewmat,
                                Arr<T> intrinsics, int width, int height, double near_plane,
                                bool antialiased) {
  check_shape(means, "means", {-1, 3});
  const int64_t n = means.shape(0);
  ProjectInputs<T> in;
  in.n = n;
  in.means = means.data();
  if (covars.is_valid()) {
    check_shape(covars, "covars", {n, 6});
    in.covars = covars.data();
  } else {
    check_shape(quats, "quats", {n, 4});
    check_shape(scales, "scales", {n, 3});
    in.quats = quats.data();
    in.scales = scales.data();
  }
  check_shape(opacities, "opacities", {n});
  in.opacities = opacities.data();
  if (sh.is_valid()) {
    check_shape(sh, "sh", {n, -1, 3});
    in.sh = sh.data();
    in.sh_k = int(sh.shape(1));
    if (sh_degree < 0 || sh_degree > 3 || (sh_degree + 1) * (sh_degree + 1) > in.sh_k)
      throw std::invalid_argument("sh_degree " + std::to_string(sh_degree) + " needs " +
                                  std::to_string((sh_degree + 1) * (sh_degree + 1)) +
                                  " coefficients, colors has " + std::to_string(in.sh_k));
    in.sh_degree = sh_degree;
  }
  check_shape(viewmat, "viewmat", {4, 4});
  check_shape(intrinsics, "intrinsics", {4});
  if (width <= 0 || height <= 0) throw std::invalid_argument("width and height must be positive");
  in.viewmat = viewmat.data();
  in.intrinsics = intrinsics.data();
  in.width = width;
  in.height = height;
  in.near_plane = T(near_plane);
  in.antialiased = antialiased;
  return in;
}

template <typename T>
void bind_project(nb::module_& m) {
  m.def(
      "project_forward",
      [](Arr<T> means, Arr<T> quats, Arr<T> scales, Arr<T> covars, Arr<T> opacities, Arr<T> sh,
         int sh_degree, Arr<T> viewmat, Arr<T> intrinsics, int width, int height, double near_plane,
         bool antialiased, Arr<T> means2d, Arr<T> conics, Arr<T> colors, Arr<T> depths, Arr<T> extents,
         IArr radii, Arr<T> compensation) {
        auto in = project_inputs<T>(means, quats, scales, covars, opacities, sh, sh_degree, viewmat,
                                    intrinsics, width, height, near_plane, antialiased);
        const int64_t n = in.n;
        check_shape(means2d, "means2d", {n, 2});
        check_shape(conics, "conics", {n, 3});
        check_shape(depths, "depths", {n});
        check_shape(extents, "extents", {n, 2});
        check_shape(radii, "radii", {n});
        if (in.sh) check_shape(colors, "colors", {n, 3});
        if (antialiased) check_shape(compensation, "compensation", {n});
        ProjectOutputs<T> out{means2d.data(), conics.data(), in.sh ? colors.data() : nullptr,
                              depths.data(), extents.data(), radii.data(),
                              antialiased ? compensation.data() : nullptr};
        nb::gil_scoped_release release;
        project_forward(in, out);
      },
      nb::arg("means"), nb::arg("quats").none(), nb::arg("scales").none(), nb::arg("covars").none(),
      nb::arg("opacities"), nb::arg("sh").none(), nb::arg("sh_degree"), nb::arg("viewmat"),
      nb::arg("intrinsics"), nb::arg("width"), nb::arg("height"), nb::arg("near_plane"),
      nb::arg("antialiased"), nb::arg("means2d"), nb::arg("conics"), nb::arg("colors").none(),
      nb::arg("depths"), nb::arg("extents"), nb::arg("radii"), nb::arg("compensation").none());
  m.def(
      "project_backward",
      [](Arr<T> means, Arr<T> quats, Arr<T> scales, Arr<T> covars, Arr<T> opacities, Arr<T> sh,
         int sh_degree, Arr<T> viewmat, Arr<T> intrinsics, int width, int height, double near_plane,
         bool antialiased, IArr radii, Arr<T> g_means2d, Arr<T> g_conics, Arr<T> g_colors,
         Arr<T> g_depths, Arr<T> g_compensation, Arr<T> d_means, Arr<T> d_quats, Arr<T> d_scales, Arr<T> d_covars, Arr<T> d_sh,
         Arr<T> d_viewmat, Arr<T> d_intrinsics) {
        auto in = project_inputs<T>(means, quats, scales, covars, opacities, sh, sh_degree, viewmat,
                                    intrinsics, width, height, near_plane, antialiased);
        const int64_t n = in.n;
        check_shape(radii, "radii", {n});
        if (g_compensation.is_valid()) check_shape(g_compensation, "grad compensation", {n});
        if (g_means2d.is_valid()) check_shape(g_means2d, "grad means2d", {n, 2});
        if (g_conics.is_valid()) check_shape(g_conics, "grad conics", {n, 3});
        if (g_colors.is_valid()) check_shape(g_colors, "grad colors", {n, 3});
        if (g_depths.is_valid()) check_shape(g_depths, "grad depths", {n});
        if (d_means.is_valid()) check_shape(d_means, "d_means", {n, 3});
        if (d_quats.is_valid()) check_shape(d_quats, "d_quats", {n, 4});
        if (d_scales.is_valid()) check_shape(d_scales, "d_scales", {n, 3});
        if (d_covars.is_valid()) check_shape(d_covars, "d_covars", {n, 6});
        if (d_sh.is_valid()) check_shape(d_sh, "d_sh", {n, in.sh_k, 3});
        if (d_viewmat.is_valid()) check_shape(d_viewmat, "d_viewmat", {4, 4});
        if (d_intrinsics.is_valid()) check_shape(d_intrinsics, "d_intrinsics", {4});
        ProjectGrads<T> g;
        g.g_means2d = opt(g_means2d);
        g.g_conics = opt(g_conics);
        g.g_colors = opt(g_colors);
        g.g_depths = opt(g_depths);
        g.g_compensation = opt(g_compensation);
        g.radii = radii.data();
        g.means = opt_mut(d_means);
        g.quats = in.covars ? nullptr : opt_mut(d_quats);
        g.scales = in.covars ? nullptr : opt_mut(d_scales);
        g.covars = in.covars ? opt_mut(d_covars) : nullptr;
        g.sh = in.sh ? opt_mut(d_sh) : nullptr;
        g.viewmat = opt_mut(d_viewmat);
        g.intrinsics = opt_mut(d_intrinsics);
        nb::gil_scoped_release release;
        project_backward(in, g);
      },
      nb::arg("means"), nb::arg("quats").none(), nb::arg("scales").none(), nb::arg("covars").none(),
      nb::arg("opacities"), nb::arg("sh").none(), nb::arg("sh_degree"), nb::arg("viewmat"),
      nb::arg("intrinsics"), nb::arg("width"), nb::arg("height"), nb::arg("near_plane"),
      nb::arg("antialiased"), nb::arg("radii"), nb::arg("g_means2d").none(), nb::arg("g_conics").none(),
      nb::arg("g_colors").none(), nb::arg("g_depths").none(), nb::arg("g_compensation").none(),
      nb::arg("d_means").none(),
      nb::arg("d_quats").none(), nb::arg("d_scales").none(), nb::arg("d_covars").none(),
      nb::arg("d_sh").none(), nb::arg("d_viewmat").none(), nb::arg("d_intrinsics").none());
  m.def(
      "project_jvp",
      [](Arr<T> means, Arr<T> quats, Arr<T> scales, Arr<T> covars, Arr<T> opacities, Arr<T> sh,
         int sh_degree, Arr<T> viewmat, Arr<T> intrinsics, int width, int height, double near_plane,
         bool antialiased, IArr radii, Arr<T> camera_tangents, Arr<T> out) {
        auto in = project_inputs<T>(means, quats, scales, covars, opacities, sh, sh_degree, viewmat,
                                    intrinsics, width, height, near_plane, antialiased);
        check_shape(radii, "radii", {in.n});
        check_shape(camera_tangents, "camera tangents", {-1, 16});
        const int dirs = int(camera_tangents.shape(0));
        if (dirs < 1 || dirs > kMaxJvpDirs)
          throw std::invalid_argument("camera tangents: 1 to " + std::to_string(kMaxJvpDirs) + " directions");
        check_shape(out, "splat tangents", {in.n, dirs, 9});
        ProjectTangents<T> tg{dirs, camera_tangents.data(), radii.data(), out.data()};
        nb::gil_scoped_release release;
        project_jvp(in, tg);
      },
      nb::arg("means"), nb::arg("quats").none(), nb::arg("scales").none(), nb::arg("covars").none(),
      nb::arg("opacities"), nb::arg("sh").none(), nb::arg("sh_degree"), nb::arg("viewmat"),
      nb::arg("intrinsics"), nb::arg("width"), nb::arg("height"), nb::arg("near_plane"),
      nb::arg("antialiased"), nb::arg("radii"), nb::arg("camera_tangents"), nb::arg("out"));
}

template <typename T>
RasterInputs<T> raster_inputs(Arr<T> means2d, Arr<T> conics, Arr<T> colors, Arr<T> opacities,
                              Arr<T> extents, Arr<T> background, int width, int height) {
  check_shape(means2d, "means2d", {-1, 2});
  const int64_t n = means2d.shape(0);
  check_shape(conics, "conics", {n, 3});
  check_shape(colors, "colors", {n, 3});
  check_shape(opacities, "opacities", {n});
  check_shape(extents, "extents", {n, 2});
  if (background.is_valid()) check_shape(background, "background", {3});
  if (width <= 0 || height <= 0) throw std::invalid_argument("width and height must be positive");
  RasterInputs<T> in;
  in.n = n;
  in.means2d = means2d.data();
  in.conics = conics.data();
  in.colors = colors.data();
  in.opacities = opacities.data();
  in.extents = extents.data();
  in.background = opt(background);
  in.width = width;
  in.height = height;
  return in;
}

template <typename T>
void bind_raster(nb::module_& m) {
  m.def(
      "rasterize_forward",
      [](Arr<T> means2d, Arr<T> conics, Arr<T> colors, Arr<T> opacities, Arr<T> extents,
         Arr<T> depths, IArr radii, Arr<T> background, int width, int height, Arr<T> image,
         Arr<T> t_final) {
        auto in = raster_inputs<T>(means2d, conics, colors, opacities, extents, background, width, height);
        check_shape(depths, "depths", {in.n});
        check_shape(radii, "radii", {in.n});
        check_shape(image, "image", {height, width, 3});
        check_shape(t_final, "t_final", {height, width});
        auto bin = std::make_unique<Binning>();
        RasterStats stats;
        {
          nb::gil_scoped_release release;
          const auto t0 = std::chrono::steady_clock::now();
          bin_gaussians(in.n, in.means2d, in.conics, in.extents, depths.data(), in.opacities,
                        radii.data(), width, height, *bin);
          const auto t1 = std::chrono::steady_clock::now();
          rasterize_forward(in, *bin, image.data(), t_final.data(), &stats);
          const auto t2 = std::chrono::steady_clock::now();
          if (std::getenv("POSESPLAT_TIMING"))
            std::fprintf(stderr, "posesplat: binning %.2f ms, compositing %.2f ms\n",
                         std::chrono::duration<double, std::milli>(t1 - t0).count(),
                         std::chrono::duration<double, std::milli>(t2 - t1).count());
        }
        return nb::make_tuple(std::move(bin), stats.pairs_evaluated, stats.pairs_blended);
      },
      nb::arg("means2d"), nb::arg("conics"), nb::arg("colors"), nb::arg("opacities"),
      nb::arg("extents"), nb::arg("depths"), nb::arg("radii"), nb::arg("background").none(),
      nb::arg("width"), nb::arg("height"), nb::arg("image"), nb::arg("t_final"));
  m.def(
      "rasterize_backward",
      [](const Binning& bin, Arr<T> means2d, Arr<T> conics, Arr<T> colors, Arr<T> opacities,
         Arr<T> extents, Arr<T> background, int width, int height, Arr<T> image, Arr<T> t_final,
         Arr<T> g_image, Arr<T> g_tfinal, Arr<T> d_means2d, Arr<T> d_conics, Arr<T> d_colors,
         Arr<T> d_opacities, Arr<T> d_background) {
        auto in = raster_inputs<T>(means2d, conics, colors, opacities, extents, background, width, height);
        const int64_t n = in.n;
        if (bin.gauss_offsets.size() != size_t(n + 1) ||
            bin.tiles_x != (width + kTile - 1) / kTile || bin.tiles_y != (height + kTile - 1) / kTile)
          throw std::invalid_argument("binning does not belong to these inputs");
        check_shape(image, "image", {height, width, 3});
        check_shape(t_final, "t_final", {height, width});
        check_shape(g_image, "grad image", {height, width, 3});
        if (g_tfinal.is_valid()) check_shape(g_tfinal, "grad t_final", {height, width});
        check_shape(d_means2d, "d_means2d", {n, 2});
        check_shape(d_conics, "d_conics", {n, 3});
        check_shape(d_colors, "d_colors", {n, 3});
        check_shape(d_opacities, "d_opacities", {n});
        if (d_background.is_valid()) check_shape(d_background, "d_background", {3});
        RasterGrads<T> g;
        g.g_image = g_image.data();
        g.g_tfinal = opt(g_tfinal);
        g.image = image.data();
        g.t_final = t_final.data();
        g.means2d = d_means2d.data();
        g.conics = d_conics.data();
        g.colors = d_colors.data();
        g.opacities = d_opacities.data();
        g.background = opt_mut(d_background);
        nb::gil_scoped_release release;
        rasterize_backward(in, bin, g);
      },
      nb::arg("binning"), nb::arg("means2d"), nb::arg("conics"), nb::arg("colors"),
      nb::arg("opacities"), nb::arg("extents"), nb::arg("background").none(), nb::arg("width"),
      nb::arg("height"), nb::arg("image"), nb::arg("t_final"), nb::arg("g_image"),
      nb::arg("g_tfinal").none(), nb::arg("d_means2d"), nb::arg("d_conics"), nb::arg("d_colors"),
      nb::arg("d_opacities"), nb::arg("d_background").none());
  m.def(
      "rasterize_jvp",
      [](Arr<T> means2d, Arr<T> conics, Arr<T> colors, Arr<T> opacities, Arr<T> extents,
         Arr<T> depths, IArr radii, Arr<T> background, int width, int height, Arr<T> image,
         Arr<T> t_final, Arr<T> splat_tangents, Arr<T> image_tangents) {
        auto in = raster_inputs<T>(means2d, conics, colors, opacities, extents, background, width, height);
        check_shape(depths, "depths", {in.n});
        check_shape(radii, "radii", {in.n});
        check_shape(image, "image", {height, width, 3});
        check_shape(t_final, "t_final", {height, width});
        check_shape(splat_tangents, "splat tangents", {in.n, -1, 9});
        const int dirs = int(splat_tangents.shape(1));
        if (dirs < 1 || dirs > kMaxJvpDirs)
          throw std::invalid_argument("splat tangents: 1 to " + std::to_string(kMaxJvpDirs) + " directions");
        check_shape(image_tangents, "image tangents", {dirs, height, width, 3});
        RasterTangents<T> tg{dirs, splat_tangents.data(), image_tangents.data()};
        nb::gil_scoped_release release;
        Binning bin;
        bin_gaussians(in.n, in.means2d, in.conics, in.extents, depths.data(), in.opacities,
                      radii.data(), width, height, bin);
        rasterize_jvp(in, bin, tg, image.data(), t_final.data());
      },
      nb::arg("means2d"), nb::arg("conics"), nb::arg("colors"), nb::arg("opacities"),
      nb::arg("extents"), nb::arg("depths"), nb::arg("radii"), nb::arg("background").none(),
      nb::arg("width"), nb::arg("height"), nb::arg("image"), nb::arg("t_final"),
      nb::arg("splat_tangents"), nb::arg("image_tangents"));
}

template <typename T>
void bind_ssim(nb::module_& m) {
  m.def(
      "ssim_forward",
      [](Arr<T> x, Arr<T> y, Arr<T> map, Arr<T> moments) {
        check_shape(x, "x", {-1, -1, -1});
        const int64_t H = x.shape(0), W = x.shape(1), C = x.shape(2);
        check_shape(y, "y", {H, W, C});
        check_shape(map, "map", {H, W, C});
        check_shape(moments, "moments", {5, H, W, C});
        if (H <= kSsimWindow / 2 || W <= kSsimWindow / 2)
          throw std::invalid_argument("ssim: the image must be larger than 5x5 (the window's reflect padding)");
        nb::gil_scoped_release release;
        ssim_forward(x.data(), y.data(), H, W, C, map.data(), moments.data());
      },
      nb::arg("x"), nb::arg("y"), nb::arg("map"), nb::arg("moments"));
  m.def(
      "ssim_backward",
      [](Arr<T> x, Arr<T> y, Arr<T> moments, Arr<T> g_map, Arr<T> g_x) {
        check_shape(x, "x", {-1, -1, -1});
        const int64_t H = x.shape(0), W = x.shape(1), C = x.shape(2);
        check_shape(y, "y", {H, W, C});
        check_shape(moments, "moments", {5, H, W, C});
        check_shape(g_map, "grad map", {H, W, C});
        check_shape(g_x, "g_x", {H, W, C});
        if (H <= kSsimWindow / 2 || W <= kSsimWindow / 2)
          throw std::invalid_argument("ssim: the image must be larger than 5x5 (the window's reflect padding)");
        nb::gil_scoped_release release;
        ssim_backward(x.data(), y.data(), H, W, C, moments.data(), g_map.data(), g_x.data());
      },
      nb::arg("x"), nb::arg("y"), nb::arg("moments"), nb::arg("g_map"), nb::arg("g_x"));
}

}  // namespace

NB_MODULE(_C, m) {
  nb::set_leak_warnings(false);  // autograd graphs alive at exit keep Binning objects
  m.doc() = "posesplat's CPU rasterizer (see docs/renderer.md)";
  nb::class_<Binning>(m, "Binning", "Tile lists of one forward pass, kept for its backward")
      .def_prop_ro("entries", [](const Binning& b) { return b.entries(); })
      .def_prop_ro("tiles_x", [](const Binning& b) { return b.tiles_x; })
      .def_prop_ro("tiles_y", [](const Binning& b) { return b.tiles_y; });
  bind_project<float>(m);
  bind_project<double>(m);
  bind_raster<float>(m);
  bind_raster<double>(m);
  bind_ssim<float>(m);
  bind_ssim<double>(m);
  m.def("set_num_threads", &set_num_threads, nb::arg("n"), "Threads used by the kernels");
  m.def("get_num_threads", &num_threads);
  m.attr("TILE_SIZE") = kTile;
  // the widest vector unit the kernels were compiled for (-march=native picks it): their speed
  // depends on it, their bits do not (IEEE, no contraction)
#if defined(__AVX512F__)
  m.attr("SIMD") = "avx512f";
#elif defined(__AVX2__)
  m.attr("SIMD") = "avx2";
#elif defined(__AVX__)
  m.attr("SIMD") = "avx";
#elif defined(__SSE2__)
  m.attr("SIMD") = "sse2";
#elif defined(__ARM_NEON)
  m.attr("SIMD") = "neon";
#else
  m.attr("SIMD") = "none";
#endif
}
