// Fused CPU rasterizer: tile binning, front-to-back blending and its backward pass.
//
// The same semantics as the PyTorch reference (endomd_batch/splat/raster_torch.py), per pixel
// centre (u, v), Gaussians in increasing camera z (stable: ties by index):
//   q_i = a dx^2 + 2 b dx dy + c dy^2 (dx = u - mx, dy = v - my), counted where q_i < level_i;
//   alpha_i = min(alpha_max, exp(log_o_i - q_i / 2)); T_1 = 1, T_{i+1} = T_i (1 - alpha_i);
//   the pixel stops at the first counted Gaussian with T_{i+1} <= transmittance_min (it and all
//   later ones get weight 0); w_i = alpha_i T_i; out = sum w [r, g, b, z, 1].
// Backward (closed form, as the reference): with v_i = dL/dw_i and S_i = sum_{j>i} w_j v_j,
//   dL/dalpha_i = T_i v_i - S_i / (1 - alpha_i), 0 through the clamp (alpha_raw >= alpha_max).
//
// Parallel over tiles through ATen's parallel_for (torch's OpenMP pool, torch.set_num_threads):
// a tile is handed out whole to one thread and processed serially, every (tile, Gaussian) pair
// has its own gradient row, and the rows are summed per Gaussian in a fixed order, so forward and
// backward are bit-identical for any thread count (no float atomics).
#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <numeric>
#include <vector>

namespace {

// Run fn(i) for i in [0, n), items handed out one at a time (tiles differ widely in cost).
template <typename Fn>
void parallel_items(int64_t n, const Fn& fn) {
  const int64_t nt = std::min<int64_t>(at::get_num_threads(), n);
  if (nt <= 1) {
    for (int64_t i = 0; i < n; ++i) fn(i);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, nt, 1, [&](int64_t, int64_t) {
    for (int64_t i = next.fetch_add(1); i < n; i = next.fetch_add(1)) fn(i);
  });
}

void check_inputs(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& level) {
  TORCH_CHECK(means2d.device().is_cpu(), "the fused rasterizer runs on CPU tensors");
  TORCH_CHECK(means2d.dim() == 2 && means2d.size(1) == 2, "means2d must be (M, 2)");
  TORCH_CHECK(conics.dim() == 2 && conics.size(1) == 3, "conics must be (M, 3)");
  TORCH_CHECK(level.dim() == 1 && level.size(0) == means2d.size(0), "level must be (M,)");
}

// Whether min over [x0,x1] x [y0,y1] of a dx^2 + 2 b dx dy + c dy^2 is <= lev (the reference's
// _rect_hit: the convex quadratic's minimum over the rectangle lies on an edge facing the origin).
template <typename T>
inline bool rect_hit(T x0, T x1, T y0, T y1, T a, T b, T c, T rb_c, T rb_a, T lev) {
  const T xe = std::max(x0, std::min(x1, T(0)));
  const T ye = std::max(y0, std::min(y1, T(0)));
  const T dy = std::min(std::max(rb_c * xe, y0), y1);
  const T dx = std::min(std::max(rb_a * ye, x0), x1);
  const T q1 = xe * (a * xe + T(2) * b * dy) + c * dy * dy;
  const T q2 = dx * (a * dx + T(2) * b * ye) + c * ye * ye;
  return std::min(q1, q2) <= lev;
}

template <typename T>
std::vector<at::Tensor> bin_impl(const at::Tensor& means2d, const at::Tensor& conics,
                                 const at::Tensor& level, const at::Tensor& extent,
                                 const at::Tensor& depths, int64_t W, int64_t H, int64_t ts) {
  const int64_t M = depths.size(0);
  const int64_t n_tx = (W + ts - 1) / ts, n_ty = (H + ts - 1) / ts, n_tiles = n_tx * n_ty;
  const T* m2 = means2d.data_ptr<T>();
  const T* con = conics.data_ptr<T>();
  const T* lev = level.data_ptr<T>();
  const T* ext = extent.data_ptr<T>();
  const T* z = depths.data_ptr<T>();
  std::vector<int64_t> order(M);
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [z](int64_t i, int64_t j) { return z[i] < z[j]; });

  // (tile, Gaussian) pairs in depth order; a pair is dropped when the cut ellipse misses every
  // pixel centre of the tile (exact: it could not contribute there).
  std::vector<int64_t> p_tile, p_gauss;
  p_tile.reserve(4 * M);
  p_gauss.reserve(4 * M);
  const T tsf = T(ts);
  for (int64_t r = 0; r < M; ++r) {
    const int64_t g = order[r];
    const T mx = m2[2 * g], my = m2[2 * g + 1];
    const T a = con[3 * g], b = con[3 * g + 1], c = con[3 * g + 2];
    const T rb_c = -b / c, rb_a = -b / a, lv = lev[g];
    const T hx = ext[2 * g], hy = ext[2 * g + 1];
    auto clampf = [](T v, T lo, T hi) { return std::min(std::max(v, lo), hi); };
    const int64_t tx0 = (int64_t)std::floor(clampf(mx - hx, T(0), T(W - 1)) / tsf);
    const int64_t tx1 = (int64_t)std::floor(clampf(mx + hx, T(0), T(W - 1)) / tsf);
    const int64_t ty0 = (int64_t)std::floor(clampf(my - hy, T(0), T(H - 1)) / tsf);
    const int64_t ty1 = (int64_t)std::floor(clampf(my + hy, T(0), T(H - 1)) / tsf);
    for (int64_t ty = ty0; ty <= ty1; ++ty) {
      const T y0 = T(ty * ts) - my, y1 = T(std::min(ty * ts + ts - 1, H - 1)) - my;
      for (int64_t tx = tx0; tx <= tx1; ++tx) {
        const T x0 = T(tx * ts) - mx, x1 = T(std::min(tx * ts + ts - 1, W - 1)) - mx;
        if (rect_hit(x0, x1, y0, y1, a, b, c, rb_c, rb_a, lv)) {
          p_tile.push_back(ty * n_tx + tx);
          p_gauss.push_back(g);
        }
      }
    }
  }
  const int64_t n_pairs = (int64_t)p_tile.size();
  auto lopt = at::TensorOptions().dtype(at::kLong);
  at::Tensor tile_off = at::zeros({n_tiles + 1}, lopt);
  at::Tensor pair_gauss = at::empty({n_pairs}, lopt);
  at::Tensor gauss_off = at::zeros({M + 1}, lopt);
  at::Tensor gauss_pair = at::empty({n_pairs}, lopt);
  int64_t* to = tile_off.data_ptr<int64_t>();
  int64_t* pg = pair_gauss.data_ptr<int64_t>();
  int64_t* go = gauss_off.data_ptr<int64_t>();
  int64_t* gp = gauss_pair.data_ptr<int64_t>();
  // stable counting sort by tile: each tile's list stays in depth order
  for (int64_t p = 0; p < n_pairs; ++p) ++to[p_tile[p] + 1];
  for (int64_t t = 0; t < n_tiles; ++t) to[t + 1] += to[t];
  {
    std::vector<int64_t> fill(to, to + n_tiles);
    for (int64_t p = 0; p < n_pairs; ++p) pg[fill[p_tile[p]]++] = p_gauss[p];
  }
  // per Gaussian, its pairs in increasing pair index: the fixed order gradients are summed in
  for (int64_t p = 0; p < n_pairs; ++p) ++go[pg[p] + 1];
  for (int64_t g = 0; g < M; ++g) go[g + 1] += go[g];
  {
    std::vector<int64_t> fill(go, go + M);
    for (int64_t p = 0; p < n_pairs; ++p) gp[fill[pg[p]]++] = p;
  }
  return {tile_off, pair_gauss, gauss_off, gauss_pair};
}

// One tile's Gaussians, gathered contiguously: mx, my, a, b, c, log_o, level, r, g, b, z.
constexpr int kG = 11;

template <typename T>
void gather_tile(int64_t s, int64_t e, const int64_t* pg, const T* m2, const T* con, const T* lo,
                 const T* lev, const T* col, const T* z, std::vector<T>& buf) {
  buf.resize((size_t)(e - s) * kG);
  for (int64_t k = 0; k < e - s; ++k) {
    const int64_t g = pg[s + k];
    T* d = buf.data() + k * kG;
    d[0] = m2[2 * g]; d[1] = m2[2 * g + 1];
    d[2] = con[3 * g]; d[3] = con[3 * g + 1]; d[4] = con[3 * g + 2];
    d[5] = lo[g]; d[6] = lev[g];
    d[7] = col[3 * g]; d[8] = col[3 * g + 1]; d[9] = col[3 * g + 2];
    d[10] = z[g];
  }
}

template <typename T>
at::Tensor forward_impl(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& logo,
                        const at::Tensor& colors, const at::Tensor& depths, const at::Tensor& level,
                        const at::Tensor& tile_off, const at::Tensor& pair_gauss, int64_t W,
                        int64_t H, int64_t ts, double amax_d, double tmin_d) {
  const int64_t n_tx = (W + ts - 1) / ts, n_ty = (H + ts - 1) / ts;
  at::Tensor out = at::zeros({H, W, 5}, means2d.options());
  T* o = out.data_ptr<T>();
  const T *m2 = means2d.data_ptr<T>(), *con = conics.data_ptr<T>(), *lo = logo.data_ptr<T>();
  const T *col = colors.data_ptr<T>(), *z = depths.data_ptr<T>(), *lev = level.data_ptr<T>();
  const int64_t* to = tile_off.data_ptr<int64_t>();
  const int64_t* pg = pair_gauss.data_ptr<int64_t>();
  const T amax = T(amax_d), tmin = T(tmin_d);
  parallel_items(n_tx * n_ty, [&](int64_t t) {
    const int64_t s = to[t], e = to[t + 1];
    if (s == e) return;
    std::vector<T> buf;
    gather_tile(s, e, pg, m2, con, lo, lev, col, z, buf);
    const int64_t K = e - s;
    const int64_t x0 = (t % n_tx) * ts, y0 = (t / n_tx) * ts;
    for (int64_t py = y0; py < std::min(y0 + ts, H); ++py) {
      for (int64_t px = x0; px < std::min(x0 + ts, W); ++px) {
        T Tr = 1, acc[5] = {0, 0, 0, 0, 0};
        for (int64_t k = 0; k < K; ++k) {
          const T* d = buf.data() + k * kG;
          const T dx = T(px) - d[0], dy = T(py) - d[1];
          const T q = d[2] * dx * dx + T(2) * d[3] * dx * dy + d[4] * dy * dy;
          if (!(q < d[6])) continue;
          const T al = std::min(std::exp(d[5] - T(0.5) * q), amax);
          const T Tn = Tr * (T(1) - al);
          if (Tn <= tmin) break;
          const T w = al * Tr;
          acc[0] += w * d[7]; acc[1] += w * d[8]; acc[2] += w * d[9];
          acc[3] += w * d[10]; acc[4] += w;
          Tr = Tn;
        }
        T* op = o + (py * W + px) * 5;
        for (int j = 0; j < 5; ++j) op[j] = acc[j];
      }
    }
  });
  return out;
}

// Per-pair gradient row: d/d [mx, my, a, b, c, log_o, r, g, b, z].
constexpr int kR = 10;

template <typename T>
std::vector<at::Tensor> backward_impl(
    const at::Tensor& grad_out, const at::Tensor& means2d, const at::Tensor& conics,
    const at::Tensor& logo, const at::Tensor& colors, const at::Tensor& depths,
    const at::Tensor& level, const at::Tensor& tile_off, const at::Tensor& pair_gauss,
    const at::Tensor& gauss_off, const at::Tensor& gauss_pair, int64_t W, int64_t H, int64_t ts,
    double amax_d, double tmin_d) {
  const int64_t n_tx = (W + ts - 1) / ts, n_ty = (H + ts - 1) / ts;
  const int64_t M = depths.size(0), n_pairs = pair_gauss.size(0);
  const T *m2 = means2d.data_ptr<T>(), *con = conics.data_ptr<T>(), *lo = logo.data_ptr<T>();
  const T *col = colors.data_ptr<T>(), *z = depths.data_ptr<T>(), *lev = level.data_ptr<T>();
  const T* go = grad_out.data_ptr<T>();
  const int64_t* to = tile_off.data_ptr<int64_t>();
  const int64_t* pg = pair_gauss.data_ptr<int64_t>();
  const T amax = T(amax_d), tmin = T(tmin_d);
  at::Tensor rows = at::zeros({n_pairs, kR}, means2d.options());
  T* rw = rows.data_ptr<T>();
  parallel_items(n_tx * n_ty, [&](int64_t t) {
    const int64_t s = to[t], e = to[t + 1];
    if (s == e) return;
    std::vector<T> buf;
    gather_tile(s, e, pg, m2, con, lo, lev, col, z, buf);
    const int64_t K = e - s;
    T* tr = rw + s * kR;  // this tile's own rows
    std::vector<int64_t> ks;
    std::vector<T> st;  // per contributor: alpha_raw, alpha, T
    ks.reserve(K);
    st.reserve(3 * K);
    const int64_t x0 = (t % n_tx) * ts, y0 = (t / n_tx) * ts;
    for (int64_t py = y0; py < std::min(y0 + ts, H); ++py) {
      for (int64_t px = x0; px < std::min(x0 + ts, W); ++px) {
        const T* g = go + (py * W + px) * 5;
        if (g[0] == 0 && g[1] == 0 && g[2] == 0 && g[3] == 0 && g[4] == 0) continue;
        ks.clear();
        st.clear();
        T Tr = 1;
        for (int64_t k = 0; k < K; ++k) {
          const T* d = buf.data() + k * kG;
          const T dx = T(px) - d[0], dy = T(py) - d[1];
          const T q = d[2] * dx * dx + T(2) * d[3] * dx * dy + d[4] * dy * dy;
          if (!(q < d[6])) continue;
          const T ar = std::exp(d[5] - T(0.5) * q);
          const T al = std::min(ar, amax);
          const T Tn = Tr * (T(1) - al);
          if (Tn <= tmin) break;
          ks.push_back(k);
          st.push_back(ar); st.push_back(al); st.push_back(Tr);
          Tr = Tn;
        }
        T S = 0;
        for (int64_t j = (int64_t)ks.size() - 1; j >= 0; --j) {
          const int64_t k = ks[j];
          const T* d = buf.data() + k * kG;
          const T ar = st[3 * j], al = st[3 * j + 1], Ti = st[3 * j + 2];
          const T w = al * Ti;
          const T v = d[7] * g[0] + d[8] * g[1] + d[9] * g[2] + d[10] * g[3] + g[4];
          const T dLda = Ti * v - S / (T(1) - al);
          S += w * v;
          T* r = tr + k * kR;
          r[6] += w * g[0]; r[7] += w * g[1]; r[8] += w * g[2]; r[9] += w * g[3];
          if (ar < amax) {
            const T G = dLda * ar;  // dL/d(exponent)
            const T dx = T(px) - d[0], dy = T(py) - d[1];
            r[0] += G * (d[2] * dx + d[3] * dy);
            r[1] += G * (d[3] * dx + d[4] * dy);
            r[2] -= T(0.5) * G * dx * dx;
            r[3] -= G * dx * dy;
            r[4] -= T(0.5) * G * dy * dy;
            r[5] += G;
          }
        }
      }
    }
  });
  // per Gaussian, its pairs' rows summed in increasing pair index
  at::Tensor gsum = at::zeros({M, kR}, means2d.options());
  T* gs = gsum.data_ptr<T>();
  const int64_t* gof = gauss_off.data_ptr<int64_t>();
  const int64_t* gpp = gauss_pair.data_ptr<int64_t>();
  at::parallel_for(0, M, 256, [&](int64_t b, int64_t e) {
    for (int64_t g = b; g < e; ++g) {
      T* dst = gs + g * kR;
      for (int64_t i = gof[g]; i < gof[g + 1]; ++i) {
        const T* src = rw + gpp[i] * kR;
        for (int j = 0; j < kR; ++j) dst[j] += src[j];
      }
    }
  });
  using namespace at::indexing;
  return {gsum.index({Slice(), Slice(0, 2)}), gsum.index({Slice(), Slice(2, 5)}),
          gsum.index({Slice(), 5}), gsum.index({Slice(), Slice(6, 9)}),
          gsum.index({Slice(), 9})};
}

std::vector<at::Tensor> bin_tiles(at::Tensor means2d, at::Tensor conics, at::Tensor level,
                                  at::Tensor extent, at::Tensor depths, int64_t W, int64_t H,
                                  int64_t ts) {
  check_inputs(means2d, conics, level);
  means2d = means2d.contiguous(); conics = conics.contiguous(); level = level.contiguous();
  extent = extent.contiguous(); depths = depths.contiguous();
  std::vector<at::Tensor> r;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "endomd_bin_tiles", [&] {
    r = bin_impl<scalar_t>(means2d, conics, level, extent, depths, W, H, ts);
  });
  return r;
}

at::Tensor forward(at::Tensor means2d, at::Tensor conics, at::Tensor logo, at::Tensor colors,
                   at::Tensor depths, at::Tensor level, at::Tensor tile_off, at::Tensor pair_gauss,
                   int64_t W, int64_t H, int64_t ts, double amax, double tmin) {
  check_inputs(means2d, conics, level);
  at::Tensor r;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "endomd_raster_forward", [&] {
    r = forward_impl<scalar_t>(means2d.contiguous(), conics.contiguous(), logo.contiguous(),
                               colors.contiguous(), depths.contiguous(), level.contiguous(),
                               tile_off.contiguous(), pair_gauss.contiguous(), W, H, ts, amax,
                               tmin);
  });
  return r;
}

std::vector<at::Tensor> backward(at::Tensor grad_out, at::Tensor means2d, at::Tensor conics,
                                 at::Tensor logo, at::Tensor colors, at::Tensor depths,
                                 at::Tensor level, at::Tensor tile_off, at::Tensor pair_gauss,
                                 at::Tensor gauss_off, at::Tensor gauss_pair, int64_t W, int64_t H,
                                 int64_t ts, double amax, double tmin) {
  check_inputs(means2d, conics, level);
  TORCH_CHECK(grad_out.dim() == 3 && grad_out.size(0) == H && grad_out.size(1) == W &&
              grad_out.size(2) == 5, "grad_out must be (H, W, 5)");
  std::vector<at::Tensor> r;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "endomd_raster_backward", [&] {
    r = backward_impl<scalar_t>(
        grad_out.to(means2d.scalar_type()).contiguous(), means2d.contiguous(),
        conics.contiguous(), logo.contiguous(), colors.contiguous(), depths.contiguous(),
        level.contiguous(), tile_off.contiguous(), pair_gauss.contiguous(),
        gauss_off.contiguous(), gauss_pair.contiguous(), W, H, ts, amax, tmin);
  });
  return r;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "endomd-batch fused CPU rasterizer (binning, blending forward and backward)";
  m.def("bin_tiles", &bin_tiles, "depth-sorted per-tile Gaussian lists");
  m.def("forward", &forward, "front-to-back blending: (H, W, 5) [rgb, z, 1]-weighted sums");
  m.def("backward", &backward, "gradients of the blending w.r.t. means2d, conics, log-opacities, colours, depths");
}
