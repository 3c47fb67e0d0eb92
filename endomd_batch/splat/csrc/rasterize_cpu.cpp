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

#include "project_cpu.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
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
  // pixel centre of the tile (exact: it could not contribute there). The tests run in parallel
  // over blocks of depth ranks; the blocks are concatenated in rank order (deterministic).
  const T tsf = T(ts);
  const int64_t block = 2048, n_blocks = (M + block - 1) / block;
  std::vector<std::vector<int64_t>> b_tile(n_blocks), b_gauss(n_blocks);
  at::parallel_for(0, n_blocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t bi = b0; bi < b1; ++bi) {
      std::vector<int64_t>& pt = b_tile[bi];
      std::vector<int64_t>& pgv = b_gauss[bi];
      for (int64_t r = bi * block; r < std::min(M, (bi + 1) * block); ++r) {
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
              pt.push_back(ty * n_tx + tx);
              pgv.push_back(g);
            }
          }
        }
      }
    }
  });
  std::vector<int64_t> p_tile, p_gauss;
  {
    size_t n = 0;
    for (const auto& v : b_tile) n += v.size();
    p_tile.reserve(n);
    p_gauss.reserve(n);
    for (int64_t bi = 0; bi < n_blocks; ++bi) {
      p_tile.insert(p_tile.end(), b_tile[bi].begin(), b_tile[bi].end());
      p_gauss.insert(p_gauss.end(), b_gauss[bi].begin(), b_gauss[bi].end());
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

// exp for the blending loops: branch-free so the per-pixel loops vectorise. float: Cody-Waite
// range reduction and a degree-6 polynomial (within 2 ulp of std::exp on [-87, 88]; inputs are
// clamped there, which only affects alphas < 1e-37); double: std::exp.
template <typename T>
inline T blend_exp(T x) { return std::exp(x); }

template <>
inline float blend_exp<float>(float x) {
  x = std::min(std::max(x, -87.0f), 88.0f);
  const float n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest
  const float r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

#define ENDOMD_INLINE inline __attribute__((always_inline))

// One Gaussian of a tile's list: mx, my, a, b, c, log_o, level, r, g, b, z, and the tile rows
// [r0, r1] its cut ellipse can reach (its bounding box, padded against rounding: rows outside
// it cannot count; the per-pixel test decides inside).
template <typename T>
struct GaussRec {
  T mx, my, a, b, c, lo, lev, cr, cg, cb, z;
  int32_t r0, r1;
};

template <typename T>
void gather_tile(int64_t s, int64_t e, const int64_t* pg, const T* m2, const T* con, const T* lo,
                 const T* lev, const T* col, const T* z, const T* ext, int64_t y0, int64_t rows,
                 std::vector<GaussRec<T>>& buf) {
  buf.resize((size_t)(e - s));
  for (int64_t k = 0; k < e - s; ++k) {
    const int64_t g = pg[s + k];
    const double my = m2[2 * g + 1], hy = double(ext[2 * g + 1]) * (1.0 + 1e-3) + 1e-3;
    const double lo_r = std::ceil(my - hy) - double(y0), hi_r = std::floor(my + hy) - double(y0);
    const int32_t r0 = (int32_t)std::max(0.0, std::min(lo_r, double(rows)));
    const int32_t r1 = (int32_t)std::min(double(rows - 1), std::max(hi_r, -1.0));
    buf[k] = {m2[2 * g], m2[2 * g + 1], con[3 * g], con[3 * g + 1], con[3 * g + 2], lo[g], lev[g],
              col[3 * g], col[3 * g + 1], col[3 * g + 2], z[g], r0, r1};
  }
}

// A tile: TS > 0 is its side at compile time (the default 8: fixed-length, vectorised rows),
// TS = 0 a run-time side. Lanes: row-major pixels; T = 0 marks a terminated pixel (or one
// outside the image): it never counts again.
template <int TS>
struct Tile {
  int64_t ts, P, x0, y0, rows, cols;  // rows/cols inside the image
  Tile(int64_t t, int64_t n_tx, int64_t ts_rt, int64_t W, int64_t H)
      : ts(TS > 0 ? TS : ts_rt), P(ts * ts), x0((t % n_tx) * ts), y0((t / n_tx) * ts),
        rows(std::min(ts, H - y0)), cols(std::min(ts, W - x0)) {}
};

// One row of lanes, Gaussian d: alpha (0 where it does not count) and the compositing step,
// w = alpha T unless the lane stops here (T (1 - alpha) <= tmin: w = 0, T = 0 from now on).
// Returns whether a lane of the row is still running.
template <typename T, int TS>
ENDOMD_INLINE bool blend_row(const GaussRec<T>& d, int64_t n, T x0, T py, T* __restrict tr,
                             T* __restrict al_out, T* __restrict w_out, T amax, T tmin) {
  const int64_t len = TS > 0 ? TS : n;
  int any = 0;
  const T dy = py - d.my;
  for (int l = 0; l < (int)len; ++l) {
    const T dx = (x0 + T(l)) - d.mx;
    const T q = d.a * dx * dx + T(2) * d.b * dx * dy + d.c * dy * dy;
    const T e = blend_exp(d.lo - T(0.5) * q);
    const T al = q < d.lev ? std::min(e, amax) : T(0);
    const T Ti = tr[l];
    const T tn = Ti * (T(1) - al);
    const bool stop = tn <= tmin;
    al_out[l] = stop ? T(0) : al;
    w_out[l] = stop ? T(0) : al * Ti;
    tr[l] = stop ? T(0) : tn;
    any |= tr[l] > T(0);
  }
  return any != 0;
}

template <typename T, int TS>
void tile_forward(const Tile<TS>& tl, const GaussRec<T>* buf, int64_t K, T* __restrict out,
                  int64_t W, T amax, T tmin) {
  const int64_t ts = tl.ts, P = tl.P;
  std::vector<T> tr(P, T(0)), acc(5 * P, T(0)), al(ts), w(ts);
  std::vector<char> alive(ts, 0);
  for (int64_t r = 0; r < tl.rows; ++r) {
    for (int64_t c = 0; c < tl.cols; ++c) tr[r * ts + c] = T(1);
    alive[r] = 1;
  }
  int64_t n_alive = tl.rows;
  for (int64_t k = 0; k < K && n_alive > 0; ++k) {
    const GaussRec<T>& d = buf[k];
    for (int64_t r = d.r0; r <= d.r1; ++r) {
      if (!alive[r]) continue;
      T* trr = tr.data() + r * ts;
      const bool run = blend_row<T, TS>(d, ts, T(tl.x0), T(tl.y0 + r), trr, al.data(), w.data(),
                                        amax, tmin);
      T* a = acc.data() + r * ts;
      const int64_t len = TS > 0 ? TS : ts;
      for (int l = 0; l < (int)len; ++l) {
        a[l] += w[l] * d.cr; a[P + l] += w[l] * d.cg; a[2 * P + l] += w[l] * d.cb;
        a[3 * P + l] += w[l] * d.z; a[4 * P + l] += w[l];
      }
      if (!run) {
        alive[r] = 0;
        --n_alive;
      }
    }
  }
  for (int64_t r = 0; r < tl.rows; ++r)
    for (int64_t c = 0; c < tl.cols; ++c) {
      T* op = out + ((tl.y0 + r) * W + tl.x0 + c) * 5;
      for (int j = 0; j < 5; ++j) op[j] = acc[j * P + r * ts + c];
    }
}

// Per-pair gradient row: d/d [mx, my, a, b, c, log_o, r, g, b, z].
constexpr int kR = 10;

// One row of the reverse sweep for Gaussian d: per lane, dL/dalpha from the suffix sum S
// (updated in place) and the lane's terms of the pair's 10 gradient entries, into tq (10 x len).
template <typename T, int TS>
__attribute__((noinline)) void bwd_row(const GaussRec<T>& d, int64_t len_rt,
                                       const T* __restrict al, const T* __restrict Ti,
                                       const T* __restrict g0, int64_t P, T* __restrict Sp,
                                       T* __restrict tq, T x0, T dy, T amax) {
  const int len = TS > 0 ? TS : (int)len_rt;
  const T* __restrict g1 = g0 + P;
  const T* __restrict g2 = g1 + P;
  const T* __restrict g3 = g2 + P;
  const T* __restrict g4 = g3 + P;
  const T mx = d.mx, a2 = d.a, b2 = d.b, c2 = d.c, cr = d.cr, cg = d.cg, cb = d.cb, z = d.z;
  for (int l = 0; l < len; ++l) {
    const T a = al[l], ti = Ti[l];
    const T wl = a * ti;
    const T v = cr * g0[l] + cg * g1[l] + cb * g2[l] + z * g3[l] + g4[l];
    const T dLda = ti * v - Sp[l] / (T(1) - a);
    Sp[l] += wl * v;
    // dL/d(exponent) = dL/dalpha * alpha where alpha was not clamped (0 where a = 0)
    const T G = a < amax ? dLda * a : T(0);
    const T dx = (x0 + T(l)) - mx;
    tq[0 * len + l] = G * (a2 * dx + b2 * dy);
    tq[1 * len + l] = G * (b2 * dx + c2 * dy);
    tq[2 * len + l] = T(-0.5) * G * dx * dx;
    tq[3 * len + l] = -G * dx * dy;
    tq[4 * len + l] = T(-0.5) * G * dy * dy;
    tq[5 * len + l] = G;
    tq[6 * len + l] = wl * g0[l];
    tq[7 * len + l] = wl * g1[l];
    tq[8 * len + l] = wl * g2[l];
    tq[9 * len + l] = wl * g3[l];
  }
}

template <typename T, int TS>
void tile_backward(const Tile<TS>& tl, const GaussRec<T>* buf, int64_t K,
                   const T* __restrict go, T* __restrict rows_out, int64_t W, T amax, T tmin) {
  const int64_t ts = tl.ts, P = tl.P;
  const int64_t len = TS > 0 ? TS : ts;
  // forward again, keeping alpha and T before each (Gaussian, processed row) lane
  std::vector<T> tr(P, T(0)), w(ts), als((size_t)K * P), tis((size_t)K * P);
  std::vector<uint64_t> done_rows(K, 0);  // per Gaussian: the rows processed (bit r)
  std::vector<char> alive(ts, 0);
  for (int64_t r = 0; r < tl.rows; ++r) {
    for (int64_t c = 0; c < tl.cols; ++c) tr[r * ts + c] = T(1);
    alive[r] = 1;
  }
  int64_t n_alive = tl.rows, k_end = 0;
  for (int64_t k = 0; k < K && n_alive > 0; ++k, k_end = k) {
    const GaussRec<T>& d = buf[k];
    for (int64_t r = d.r0; r <= d.r1; ++r) {
      if (!alive[r]) continue;
      T* trr = tr.data() + r * ts;
      std::copy(trr, trr + ts, tis.data() + k * P + r * ts);
      const bool run = blend_row<T, TS>(d, ts, T(tl.x0), T(tl.y0 + r), trr,
                                        als.data() + k * P + r * ts, w.data(), amax, tmin);
      done_rows[k] |= uint64_t(1) << r;
      if (!run) {
        alive[r] = 0;
        --n_alive;
      }
    }
  }
  std::vector<T> g((size_t)5 * P, T(0)), S(P, T(0)), tp((size_t)kR * ts);
  for (int64_t r = 0; r < tl.rows; ++r)
    for (int64_t c = 0; c < tl.cols; ++c) {
      const T* gp = go + ((tl.y0 + r) * W + tl.x0 + c) * 5;
      for (int j = 0; j < 5; ++j) g[j * P + r * ts + c] = gp[j];
    }
  for (int64_t k = k_end - 1; k >= 0; --k) {
    const GaussRec<T>& d = buf[k];
    T part[kR][8] = {};
    for (int64_t r = 0; r < ts; ++r) {
      if (!((done_rows[k] >> r) & 1)) continue;
      const int64_t o = r * ts;
      bwd_row<T, TS>(d, len, als.data() + k * P + o, tis.data() + k * P + o, g.data() + o, P,
                     S.data() + o, tp.data(), T(tl.x0), T(tl.y0 + r) - d.my, amax);
      // fixed-order partial sums (lane mod 8): vectorisable, and the same on every run
      for (int j = 0; j < kR; ++j)
        for (int l = 0; l < (int)len; ++l) part[j][l & 7] += tp[j * ts + l];
    }
    T* rr = rows_out + k * kR;  // this tile's own row for the pair
    for (int j = 0; j < kR; ++j) {
      const T* q = part[j];
      rr[j] = ((q[0] + q[4]) + (q[2] + q[6])) + ((q[1] + q[5]) + (q[3] + q[7]));
    }
  }
}

// The per-Gaussian inputs of a render and its tile binning (pairs sorted by tile, then depth).
struct Binned {
  const at::Tensor &means2d, &conics, &logo, &colors, &depths, &level, &extent, &tile_off,
      &pair_gauss;
  int64_t W, H, ts;
};

// For every tile with Gaussians, in parallel: gather them in depth order and call
// body(tile, gathered, first pair, count). Shared by the forward and the backward pass.
template <typename T, int TS, typename Body>
void for_each_tile(const Binned& b, const Body& body) {
  const int64_t n_tx = (b.W + b.ts - 1) / b.ts, n_ty = (b.H + b.ts - 1) / b.ts;
  const T *m2 = b.means2d.data_ptr<T>(), *con = b.conics.data_ptr<T>();
  const T *lo = b.logo.data_ptr<T>(), *col = b.colors.data_ptr<T>();
  const T *z = b.depths.data_ptr<T>(), *lev = b.level.data_ptr<T>();
  const T* ext = b.extent.data_ptr<T>();
  const int64_t* to = b.tile_off.data_ptr<int64_t>();
  const int64_t* pg = b.pair_gauss.data_ptr<int64_t>();
  parallel_items(n_tx * n_ty, [&](int64_t t) {
    const int64_t s = to[t], e = to[t + 1];
    if (s == e) return;
    Tile<TS> tl(t, n_tx, b.ts, b.W, b.H);
    std::vector<GaussRec<T>> buf;
    gather_tile(s, e, pg, m2, con, lo, lev, col, z, ext, tl.y0, tl.rows, buf);
    body(tl, buf.data(), s, e - s);
  });
}

template <typename T, int TS>
void forward_tiles(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& logo,
                   const at::Tensor& colors, const at::Tensor& depths, const at::Tensor& level,
                   const at::Tensor& extent, const at::Tensor& tile_off,
                   const at::Tensor& pair_gauss, int64_t W, int64_t H, int64_t ts, T amax, T tmin,
                   at::Tensor& out) {
  const Binned b{means2d, conics, logo, colors, depths, level, extent, tile_off, pair_gauss,
                 W, H, ts};
  T* o = out.data_ptr<T>();
  for_each_tile<T, TS>(b, [&](const Tile<TS>& tl, const GaussRec<T>* g, int64_t, int64_t k) {
    tile_forward<T, TS>(tl, g, k, o, W, amax, tmin);
  });
}

template <typename T>
at::Tensor forward_impl(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& logo,
                        const at::Tensor& colors, const at::Tensor& depths, const at::Tensor& level,
                        const at::Tensor& extent, const at::Tensor& tile_off,
                        const at::Tensor& pair_gauss, int64_t W, int64_t H, int64_t ts,
                        double amax, double tmin) {
  at::Tensor out = at::zeros({H, W, 5}, means2d.options());
  if (ts == 8)
    forward_tiles<T, 8>(means2d, conics, logo, colors, depths, level, extent, tile_off,
                        pair_gauss, W, H, ts, T(amax), T(tmin), out);
  else
    forward_tiles<T, 0>(means2d, conics, logo, colors, depths, level, extent, tile_off,
                        pair_gauss, W, H, ts, T(amax), T(tmin), out);
  return out;
}

template <typename T, int TS>
void backward_tiles(const at::Tensor& grad_out, const at::Tensor& means2d,
                    const at::Tensor& conics, const at::Tensor& logo, const at::Tensor& colors,
                    const at::Tensor& depths, const at::Tensor& level, const at::Tensor& extent,
                    const at::Tensor& tile_off, const at::Tensor& pair_gauss, int64_t W,
                    int64_t H, int64_t ts, T amax, T tmin, at::Tensor& rows) {
  const Binned b{means2d, conics, logo, colors, depths, level, extent, tile_off, pair_gauss,
                 W, H, ts};
  const T* go = grad_out.data_ptr<T>();
  T* rw = rows.data_ptr<T>();
  for_each_tile<T, TS>(b, [&](const Tile<TS>& tl, const GaussRec<T>* g, int64_t s,
                              int64_t k) {
    tile_backward<T, TS>(tl, g, k, go, rw + s * kR, W, amax, tmin);
  });
}

template <typename T>
std::vector<at::Tensor> backward_impl(
    const at::Tensor& grad_out, const at::Tensor& means2d, const at::Tensor& conics,
    const at::Tensor& logo, const at::Tensor& colors, const at::Tensor& depths,
    const at::Tensor& level, const at::Tensor& extent, const at::Tensor& tile_off,
    const at::Tensor& pair_gauss, const at::Tensor& gauss_off, const at::Tensor& gauss_pair,
    int64_t W, int64_t H, int64_t ts, double amax, double tmin) {
  TORCH_CHECK(ts <= 64, "tile side must be at most 64");
  const int64_t M = depths.size(0), n_pairs = pair_gauss.size(0);
  at::Tensor rows = at::zeros({n_pairs, kR}, means2d.options());
  if (ts == 8)
    backward_tiles<T, 8>(grad_out, means2d, conics, logo, colors, depths, level, extent, tile_off,
                         pair_gauss, W, H, ts, T(amax), T(tmin), rows);
  else
    backward_tiles<T, 0>(grad_out, means2d, conics, logo, colors, depths, level, extent, tile_off,
                         pair_gauss, W, H, ts, T(amax), T(tmin), rows);
  const T* rw = rows.data_ptr<T>();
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
                   at::Tensor depths, at::Tensor level, at::Tensor extent, at::Tensor tile_off,
                   at::Tensor pair_gauss, int64_t W, int64_t H, int64_t ts, double amax,
                   double tmin) {
  check_inputs(means2d, conics, level);
  at::Tensor r;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "endomd_raster_forward", [&] {
    r = forward_impl<scalar_t>(means2d.contiguous(), conics.contiguous(), logo.contiguous(),
                               colors.contiguous(), depths.contiguous(), level.contiguous(),
                               extent.contiguous(), tile_off.contiguous(),
                               pair_gauss.contiguous(), W, H, ts, amax, tmin);
  });
  return r;
}

std::vector<at::Tensor> backward(at::Tensor grad_out, at::Tensor means2d, at::Tensor conics,
                                 at::Tensor logo, at::Tensor colors, at::Tensor depths,
                                 at::Tensor level, at::Tensor extent, at::Tensor tile_off,
                                 at::Tensor pair_gauss, at::Tensor gauss_off,
                                 at::Tensor gauss_pair, int64_t W, int64_t H, int64_t ts,
                                 double amax, double tmin) {
  check_inputs(means2d, conics, level);
  TORCH_CHECK(grad_out.dim() == 3 && grad_out.size(0) == H && grad_out.size(1) == W &&
              grad_out.size(2) == 5, "grad_out must be (H, W, 5)");
  std::vector<at::Tensor> r;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "endomd_raster_backward", [&] {
    r = backward_impl<scalar_t>(
        grad_out.to(means2d.scalar_type()).contiguous(), means2d.contiguous(),
        conics.contiguous(), logo.contiguous(), colors.contiguous(), depths.contiguous(),
        level.contiguous(), extent.contiguous(), tile_off.contiguous(), pair_gauss.contiguous(),
        gauss_off.contiguous(), gauss_pair.contiguous(), W, H, ts, amax, tmin);
  });
  return r;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "endomd-batch fused CPU rasterizer (projection, binning, blending forward and "
            "backward)";
  m.def("project_forward", &project_forward, "EWA projection of the visible Gaussians");
  m.def("project_backward", &project_backward, "gradients of the projection");
  m.def("bin_tiles", &bin_tiles, "depth-sorted per-tile Gaussian lists");
  m.def("forward", &forward, "front-to-back blending: (H, W, 5) [rgb, z, 1]-weighted sums");
  m.def("backward", &backward, "gradients of the blending w.r.t. means2d, conics, log-opacities, colours, depths");
}
