// Fused CPU EWA projection of 3D Gaussians (forward and closed-form backward).
//
// The same operations as the PyTorch projection (endomd_batch/splat/project.py, what this is
// tested against), per Gaussian i with camera-frame mean p = R m + t:
//   kept when near < z < far and log sigmoid(logit) >= log alpha_min (before any division by z);
//   (u, v) = (fx x / z + cx, fy y / z + cy); J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]] with
//   tx = clamp(x/z), ty = clamp(y/z) (1.3x the field of view); 2D covariance J R Σ Rᵀ Jᵀ (Σ =
//   s² I for isotropic Gaussians, Rq diag(s²) Rqᵀ otherwise) plus the low-pass on the diagonal;
//   conic = its inverse; cut level = min(2 (log o - log alpha_min), cutoff²) and half extents
//   sqrt(level cxx), sqrt(level cyy) (no gradient); the Gaussian stays when its cut ellipse
//   reaches the image's pixel centres.
// The backward recomputes these per visible Gaussian and applies the chain rule by hand; the
// pose gradient is summed over fixed chunks of Gaussians in a fixed order, so the result is
// bit-identical for any thread count.
#include "project_cpu.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

template <typename T>
struct Proj {
  T R[9], t[3];
  T fx, fy, cx, cy, W1, H1;  // W1, H1: the last pixel centre (width - 1, height - 1)
  T near_mm, far_mm, lowpass, log_amin, cutoff2, lim_xn, lim_xp, lim_yn, lim_yp;
};

template <typename T>
Proj<T> make_proj(const at::Tensor& w2c, const std::vector<double>& c) {
  TORCH_CHECK(c.size() == 15, "project: 15 constants expected");
  at::Tensor m = w2c.contiguous();
  const T* a = m.data_ptr<T>();
  Proj<T> p;
  for (int r = 0; r < 3; ++r) {
    for (int k = 0; k < 3; ++k) p.R[3 * r + k] = a[4 * r + k];
    p.t[r] = a[4 * r + 3];
  }
  p.fx = T(c[0]); p.fy = T(c[1]); p.cx = T(c[2]); p.cy = T(c[3]);
  p.W1 = T(c[4] - 1); p.H1 = T(c[5] - 1);
  p.near_mm = T(c[6]); p.far_mm = T(c[7]); p.lowpass = T(c[8]); p.log_amin = T(c[9]);
  p.cutoff2 = T(c[10]); p.lim_xn = T(c[11]); p.lim_xp = T(c[12]); p.lim_yn = T(c[13]);
  p.lim_yp = T(c[14]);
  return p;
}

template <typename T>
inline T log_sigmoid(T x) {  // log(1 / (1 + e^-x)), stable for any x
  return std::min(x, T(0)) - std::log1p(std::exp(-std::abs(x)));
}

template <typename T>
inline void quat_rot(const T* q4, T* Rq, T* qn) {  // normalised (w, x, y, z) and its rotation
  const T n = std::sqrt(q4[0] * q4[0] + q4[1] * q4[1] + q4[2] * q4[2] + q4[3] * q4[3]);
  const T w = q4[0] / n, x = q4[1] / n, y = q4[2] / n, z = q4[3] / n;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z; qn[4] = n;
  Rq[0] = 1 - 2 * (y * y + z * z); Rq[1] = 2 * (x * y - w * z); Rq[2] = 2 * (x * z + w * y);
  Rq[3] = 2 * (x * y + w * z); Rq[4] = 1 - 2 * (x * x + z * z); Rq[5] = 2 * (y * z - w * x);
  Rq[6] = 2 * (x * z - w * y); Rq[7] = 2 * (y * z + w * x); Rq[8] = 1 - 2 * (x * x + y * y);
}

// Everything the forward computes for one Gaussian, kept for its backward.
template <typename T>
struct One {
  T p[3], inv_z, tx, ty, J[6];  // J row-major 2x3
  bool tx_in, ty_in;
  T s[3], Rq[9], qn[5], N[6];   // anisotropic: scales, rotation, normalised quat (+ norm), J R Rq
  T cxx, cxy, cyy, det, A, B, C, logo;
};

// The forward of Gaussian i up to its conic; false when culled by depth or opacity.
template <typename T>
bool project_one(const Proj<T>& P, const T* m, const T* ls, int64_t n_ls, const T* q,
                 T logit, One<T>& o) {
  for (int r = 0; r < 3; ++r)
    o.p[r] = P.R[3 * r] * m[0] + P.R[3 * r + 1] * m[1] + P.R[3 * r + 2] * m[2] + P.t[r];
  o.logo = log_sigmoid(logit);
  const T z = o.p[2];
  if (!(z > P.near_mm && z < P.far_mm && o.logo >= P.log_amin)) return false;
  o.inv_z = T(1) / z;
  const T rx = o.p[0] * o.inv_z, ry = o.p[1] * o.inv_z;
  o.tx_in = rx >= -P.lim_xn && rx <= P.lim_xp;
  o.ty_in = ry >= -P.lim_yn && ry <= P.lim_yp;
  o.tx = std::min(std::max(rx, -P.lim_xn), P.lim_xp);
  o.ty = std::min(std::max(ry, -P.lim_yn), P.lim_yp);
  const T J[6] = {P.fx * o.inv_z, T(0), -P.fx * o.tx * o.inv_z,
                  T(0), P.fy * o.inv_z, -P.fy * o.ty * o.inv_z};
  std::copy(J, J + 6, o.J);
  if (q == nullptr) {  // s² J Jᵀ
    const T s2 = std::exp(T(2) * ls[0]);
    o.s[0] = s2;
    o.cxx = s2 * (J[0] * J[0] + J[2] * J[2]);
    o.cxy = s2 * (J[2] * J[5]);
    o.cyy = s2 * (J[4] * J[4] + J[5] * J[5]);
  } else {  // M = J R Rq diag(s), cov = M Mᵀ
    for (int k = 0; k < 3; ++k) o.s[k] = std::exp(ls[n_ls == 1 ? 0 : k]);
    quat_rot(q, o.Rq, o.qn);
    T JR[6];
    for (int i = 0; i < 2; ++i)
      for (int a = 0; a < 3; ++a)
        JR[3 * i + a] = J[3 * i] * P.R[a] + J[3 * i + 1] * P.R[3 + a] + J[3 * i + 2] * P.R[6 + a];
    T M[6];
    for (int i = 0; i < 2; ++i)
      for (int b = 0; b < 3; ++b) {
        o.N[3 * i + b] = JR[3 * i] * o.Rq[b] + JR[3 * i + 1] * o.Rq[3 + b] +
                         JR[3 * i + 2] * o.Rq[6 + b];
        M[3 * i + b] = o.N[3 * i + b] * o.s[b];
      }
    o.cxx = M[0] * M[0] + M[1] * M[1] + M[2] * M[2];
    o.cxy = M[0] * M[3] + M[1] * M[4] + M[2] * M[5];
    o.cyy = M[3] * M[3] + M[4] * M[4] + M[5] * M[5];
  }
  o.cxx += P.lowpass;
  o.cyy += P.lowpass;
  o.det = o.cxx * o.cyy - o.cxy * o.cxy;
  const T inv_det = T(1) / o.det;
  o.A = o.cyy * inv_det;
  o.B = -o.cxy * inv_det;
  o.C = o.cxx * inv_det;
  return true;
}

struct Inputs {
  const at::Tensor &means, &log_scales, &quats, &logits, &colors;
  bool aniso() const { return quats.numel() > 0; }
};

template <typename T>
std::vector<at::Tensor> forward_impl(const Inputs& in, const Proj<T>& P) {
  const int64_t N = in.means.size(0), n_ls = in.log_scales.size(1);
  const T *m = in.means.data_ptr<T>(), *ls = in.log_scales.data_ptr<T>();
  const T* q = in.aniso() ? in.quats.data_ptr<T>() : nullptr;
  const T *lg = in.logits.data_ptr<T>(), *col = in.colors.data_ptr<T>();
  // per Gaussian: u, v, A, B, C, z, log o, level, hx, hy; and whether it is visible
  constexpr int kF = 10;
  std::vector<T> all((size_t)N * kF);
  std::vector<char> ok(N, 0);
  at::parallel_for(0, N, 1024, [&](int64_t b, int64_t e) {
    One<T> o;
    for (int64_t i = b; i < e; ++i) {
      if (!project_one(P, m + 3 * i, ls + n_ls * i, n_ls, q ? q + 4 * i : nullptr, lg[i], o))
        continue;
      T* f = all.data() + i * kF;
      f[0] = P.fx * o.p[0] * o.inv_z + P.cx;
      f[1] = P.fy * o.p[1] * o.inv_z + P.cy;
      f[2] = o.A; f[3] = o.B; f[4] = o.C; f[5] = o.p[2]; f[6] = o.logo;
      const T level = std::min(T(2) * (o.logo - P.log_amin), P.cutoff2);
      const T hx = std::sqrt(level * o.cxx), hy = std::sqrt(level * o.cyy);
      f[7] = level; f[8] = hx; f[9] = hy;
      ok[i] = o.det > 0 && level > 0 && f[0] + hx >= 0 && f[0] - hx <= P.W1 && f[1] + hy >= 0 &&
              f[1] - hy <= P.H1 && std::isfinite(f[0]) && std::isfinite(f[1]) &&
              std::isfinite(hx) && std::isfinite(hy);
    }
  });
  int64_t M = 0;
  for (int64_t i = 0; i < N; ++i) M += ok[i];
  auto opt = in.means.options();
  at::Tensor index = at::empty({M}, opt.dtype(at::kLong));
  at::Tensor means2d = at::empty({M, 2}, opt), conics = at::empty({M, 3}, opt);
  at::Tensor depths = at::empty({M}, opt), logo = at::empty({M}, opt);
  at::Tensor colors = at::empty({M, 3}, opt), level = at::empty({M}, opt);
  at::Tensor extent = at::empty({M, 2}, opt);
  int64_t* ix = index.data_ptr<int64_t>();
  T *o2 = means2d.data_ptr<T>(), *oc = conics.data_ptr<T>(), *oz = depths.data_ptr<T>();
  T *ol = logo.data_ptr<T>(), *ocol = colors.data_ptr<T>(), *olev = level.data_ptr<T>();
  T* oe = extent.data_ptr<T>();
  for (int64_t i = 0, j = 0; i < N; ++i) {
    if (!ok[i]) continue;
    const T* f = all.data() + i * kF;
    ix[j] = i;
    o2[2 * j] = f[0]; o2[2 * j + 1] = f[1];
    oc[3 * j] = f[2]; oc[3 * j + 1] = f[3]; oc[3 * j + 2] = f[4];
    oz[j] = f[5]; ol[j] = f[6]; olev[j] = f[7];
    oe[2 * j] = f[8]; oe[2 * j + 1] = f[9];
    for (int k = 0; k < 3; ++k) ocol[3 * j + k] = col[3 * i + k];
    ++j;
  }
  return {index, means2d, conics, depths, logo, colors, level, extent};
}

// The backward of Gaussian i: its parameter gradients, and its terms of the pose gradient
// (dR row-major 3x3, then dt) added to `pose`.
template <typename T>
void backward_one(const Proj<T>& P, const One<T>& o, const T* m, const T* g2, const T* gc,
                  T gz, T glogo, T logit, int64_t n_ls, T* gm, T* gls, T* gq, T* glogit,
                  T* pose) {
  // conic = inverse of [[cxx, cxy], [cxy, cyy]]
  const T A = o.A, B = o.B, C = o.C;
  const T g_xx = -gc[0] * A * A - gc[1] * A * B - gc[2] * B * B;
  const T g_yy = -gc[0] * B * B - gc[1] * B * C - gc[2] * C * C;
  const T g_xy = -T(2) * gc[0] * A * B - gc[1] * (A * C + B * B) - T(2) * gc[2] * B * C;
  const T* J = o.J;
  T gJ[6] = {0, 0, 0, 0, 0, 0};
  if (gq == nullptr) {
    const T s2 = o.s[0];
    gls[0] = T(2) * s2 * (g_xx * (J[0] * J[0] + J[2] * J[2]) + g_xy * (J[2] * J[5]) +
                          g_yy * (J[4] * J[4] + J[5] * J[5]));
    gJ[0] = T(2) * s2 * g_xx * J[0];
    gJ[2] = s2 * (T(2) * g_xx * J[2] + g_xy * J[5]);
    gJ[4] = T(2) * s2 * g_yy * J[4];
    gJ[5] = s2 * (g_xy * J[2] + T(2) * g_yy * J[5]);
  } else {
    T M[6], dM[6], dN[6];
    for (int b = 0; b < 6; ++b) M[b] = o.N[b] * o.s[b % 3];
    for (int b = 0; b < 3; ++b) {  // dL/dM = [[2 gxx, gxy], [gxy, 2 gyy]] M
      dM[b] = T(2) * g_xx * M[b] + g_xy * M[3 + b];
      dM[3 + b] = g_xy * M[b] + T(2) * g_yy * M[3 + b];
    }
    T gs[3];
    for (int b = 0; b < 3; ++b) {
      gs[b] = (dM[b] * o.N[b] + dM[3 + b] * o.N[3 + b]) * o.s[b];  // d/d log s_b
      dN[b] = dM[b] * o.s[b];
      dN[3 + b] = dM[3 + b] * o.s[b];
    }
    if (n_ls == 1) gls[0] = gs[0] + gs[1] + gs[2];
    else for (int b = 0; b < 3; ++b) gls[b] = gs[b];
    T JR[6], dRq[9], dT[6];
    for (int i = 0; i < 2; ++i)
      for (int a = 0; a < 3; ++a)
        JR[3 * i + a] = J[3 * i] * P.R[a] + J[3 * i + 1] * P.R[3 + a] + J[3 * i + 2] * P.R[6 + a];
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) dRq[3 * a + b] = JR[a] * dN[b] + JR[3 + a] * dN[3 + b];
    for (int i = 0; i < 2; ++i)
      for (int a = 0; a < 3; ++a)
        dT[3 * i + a] = dN[3 * i] * o.Rq[3 * a] + dN[3 * i + 1] * o.Rq[3 * a + 1] +
                        dN[3 * i + 2] * o.Rq[3 * a + 2];
    for (int i = 0; i < 2; ++i)  // T = J R: dJ = dT Rᵀ, dR += Jᵀ dT
      for (int c = 0; c < 3; ++c)
        gJ[3 * i + c] = dT[3 * i] * P.R[3 * c] + dT[3 * i + 1] * P.R[3 * c + 1] +
                        dT[3 * i + 2] * P.R[3 * c + 2];
    for (int c = 0; c < 3; ++c)
      for (int a = 0; a < 3; ++a) pose[3 * c + a] += J[c] * dT[a] + J[3 + c] * dT[3 + a];
    const T w = o.qn[0], x = o.qn[1], y = o.qn[2], z = o.qn[3], n = o.qn[4];
    const T* d = dRq;
    const T dw = 2 * (-z * d[1] + y * d[2] + z * d[3] - x * d[5] - y * d[6] + x * d[7]);
    const T dx = 2 * (y * d[1] + z * d[2] + y * d[3] - 2 * x * d[4] - w * d[5] + z * d[6] +
                      w * d[7] - 2 * x * d[8]);
    const T dy = 2 * (-2 * y * d[0] + x * d[1] + w * d[2] + x * d[3] + z * d[5] - w * d[6] +
                      z * d[7] - 2 * y * d[8]);
    const T dz = 2 * (-2 * z * d[0] - w * d[1] + x * d[2] + w * d[3] - 2 * z * d[4] + y * d[5] +
                      x * d[6] + y * d[7]);
    const T dot = w * dw + x * dx + y * dy + z * dz;  // through q / |q|
    gq[0] = (dw - w * dot) / n; gq[1] = (dx - x * dot) / n;
    gq[2] = (dy - y * dot) / n; gq[3] = (dz - z * dot) / n;
  }
  // J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]] and (u, v) = (fx x/z + cx, fy y/z + cy)
  const T iz = o.inv_z, x = o.p[0], y = o.p[1];
  T g_iz = P.fx * gJ[0] + P.fy * gJ[4] - P.fx * o.tx * gJ[2] - P.fy * o.ty * gJ[5];
  const T g_tx = -P.fx * iz * gJ[2], g_ty = -P.fy * iz * gJ[5];
  T gp[3] = {P.fx * iz * g2[0], P.fy * iz * g2[1], T(0)};
  g_iz += P.fx * x * g2[0] + P.fy * y * g2[1];
  if (o.tx_in) { gp[0] += g_tx * iz; g_iz += g_tx * x; }
  if (o.ty_in) { gp[1] += g_ty * iz; g_iz += g_ty * y; }
  gp[2] = gz - g_iz * iz * iz;
  for (int k = 0; k < 3; ++k) {  // p = R m + t
    gm[k] = P.R[k] * gp[0] + P.R[3 + k] * gp[1] + P.R[6 + k] * gp[2];
    for (int r = 0; r < 3; ++r) pose[3 * r + k] += gp[r] * m[k];
    pose[9 + k] += gp[k];
  }
  *glogit = glogo / (T(1) + std::exp(logit));  // d log sigmoid(x) / dx = sigmoid(-x)
}

template <typename T>
std::vector<at::Tensor> backward_impl(const Inputs& in, const Proj<T>& P, const at::Tensor& index,
                                      const at::Tensor& g_m2, const at::Tensor& g_con,
                                      const at::Tensor& g_z, const at::Tensor& g_logo,
                                      const at::Tensor& g_col) {
  const int64_t N = in.means.size(0), n_ls = in.log_scales.size(1), M = index.size(0);
  const bool aniso = in.aniso();
  auto opt = in.means.options();
  at::Tensor gm = at::zeros({N, 3}, opt), gls = at::zeros({N, n_ls}, opt);
  at::Tensor gq = aniso ? at::zeros({N, 4}, opt) : at::zeros({0}, opt);
  at::Tensor glg = at::zeros({N}, opt), gcol = at::zeros({N, 3}, opt);
  const T *m = in.means.data_ptr<T>(), *ls = in.log_scales.data_ptr<T>();
  const T* q = aniso ? in.quats.data_ptr<T>() : nullptr;
  const T* lg = in.logits.data_ptr<T>();
  const int64_t* ix = index.data_ptr<int64_t>();
  const T *a2 = g_m2.data_ptr<T>(), *ac = g_con.data_ptr<T>(), *az = g_z.data_ptr<T>();
  const T *al = g_logo.data_ptr<T>(), *acol = g_col.data_ptr<T>();
  T *om = gm.data_ptr<T>(), *ols = gls.data_ptr<T>(), *olg = glg.data_ptr<T>();
  T* oq = aniso ? gq.data_ptr<T>() : nullptr;
  T* ocol = gcol.data_ptr<T>();
  // pose terms per fixed chunk of visible Gaussians, then the chunks in order: deterministic
  constexpr int64_t kChunk = 512;
  const int64_t n_chunks = (M + kChunk - 1) / kChunk;
  std::vector<T> part((size_t)n_chunks * 12, T(0));
  at::parallel_for(0, n_chunks, 1, [&](int64_t c0, int64_t c1) {
    One<T> o;
    for (int64_t c = c0; c < c1; ++c) {
      T* pose = part.data() + c * 12;
      for (int64_t j = c * kChunk; j < std::min(M, (c + 1) * kChunk); ++j) {
        const int64_t i = ix[j];
        const T* qi = q ? q + 4 * i : nullptr;
        project_one(P, m + 3 * i, ls + n_ls * i, n_ls, qi, lg[i], o);
        backward_one(P, o, m + 3 * i, a2 + 2 * j, ac + 3 * j, az[j], al[j], lg[i], n_ls,
                     om + 3 * i, ols + n_ls * i, oq ? oq + 4 * i : nullptr, olg + i, pose);
        for (int k = 0; k < 3; ++k) ocol[3 * i + k] = acol[3 * j + k];
      }
    }
  });
  at::Tensor gw = at::zeros({4, 4}, opt);
  T* w = gw.data_ptr<T>();
  for (int64_t c = 0; c < n_chunks; ++c) {
    const T* p = part.data() + c * 12;
    for (int r = 0; r < 3; ++r) {
      for (int k = 0; k < 3; ++k) w[4 * r + k] += p[3 * r + k];
      w[4 * r + 3] += p[9 + r];
    }
  }
  return {gm, gls, gq, glg, gcol, gw};
}

void check(const at::Tensor& means, const at::Tensor& log_scales, const at::Tensor& quats,
           const at::Tensor& logits, const at::Tensor& colors, const at::Tensor& w2c) {
  TORCH_CHECK(means.device().is_cpu(), "the fused projection runs on CPU tensors");
  const int64_t N = means.size(0);
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "means must be (N, 3)");
  TORCH_CHECK(log_scales.dim() == 2 && log_scales.size(0) == N &&
              (log_scales.size(1) == 1 || log_scales.size(1) == 3), "log_scales must be (N, 1|3)");
  TORCH_CHECK(quats.numel() == 0 || (quats.dim() == 2 && quats.size(0) == N && quats.size(1) == 4),
              "quats must be (N, 4) or empty");
  TORCH_CHECK(quats.numel() > 0 || log_scales.size(1) == 1,
              "Gaussians without quaternions must have isotropic (N, 1) log-scales");
  TORCH_CHECK(logits.dim() == 1 && logits.size(0) == N, "logit_opacities must be (N,)");
  TORCH_CHECK(colors.dim() == 2 && colors.size(0) == N && colors.size(1) == 3,
              "colors must be (N, 3)");
  TORCH_CHECK(w2c.dim() == 2 && w2c.size(0) == 4 && w2c.size(1) == 4, "world_to_camera 4x4");
  for (const at::Tensor* t : {&log_scales, &quats, &logits, &colors, &w2c})
    TORCH_CHECK(t->numel() == 0 || t->scalar_type() == means.scalar_type(),
                "the fused projection needs one floating dtype for all inputs");
}

}  // namespace

std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor log_scales, at::Tensor quats,
                                        at::Tensor logits, at::Tensor colors, at::Tensor w2c,
                                        std::vector<double> consts) {
  check(means, log_scales, quats, logits, colors, w2c);
  means = means.contiguous(); log_scales = log_scales.contiguous(); quats = quats.contiguous();
  logits = logits.contiguous(); colors = colors.contiguous();
  const Inputs in{means, log_scales, quats, logits, colors};
  std::vector<at::Tensor> r;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "endomd_project_forward", [&] {
    r = forward_impl<scalar_t>(in, make_proj<scalar_t>(w2c, consts));
  });
  return r;
}

std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor log_scales,
                                         at::Tensor quats, at::Tensor logits, at::Tensor colors,
                                         at::Tensor w2c, std::vector<double> consts,
                                         at::Tensor index, at::Tensor g_means2d,
                                         at::Tensor g_conics, at::Tensor g_depths,
                                         at::Tensor g_logo, at::Tensor g_colors) {
  check(means, log_scales, quats, logits, colors, w2c);
  means = means.contiguous(); log_scales = log_scales.contiguous(); quats = quats.contiguous();
  logits = logits.contiguous(); colors = colors.contiguous();
  const Inputs in{means, log_scales, quats, logits, colors};
  const auto dt = means.scalar_type();
  std::vector<at::Tensor> r;
  AT_DISPATCH_FLOATING_TYPES(dt, "endomd_project_backward", [&] {
    r = backward_impl<scalar_t>(in, make_proj<scalar_t>(w2c, consts), index.contiguous(),
                                g_means2d.to(dt).contiguous(), g_conics.to(dt).contiguous(),
                                g_depths.to(dt).contiguous(), g_logo.to(dt).contiguous(),
                                g_colors.to(dt).contiguous());
  });
  return r;
}
