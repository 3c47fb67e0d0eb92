"""Tile-binned, front-to-back Gaussian rasterizer in pure PyTorch (CPU and CUDA tensors).

The reference backend. Semantics per pixel, Gaussians in increasing camera z:
  alpha_i = min(alpha_max, o_i exp(-d_i^2 / 2)), skipped where alpha_i < alpha_min or
  d_i > cutoff_sigma (d = Mahalanobis distance of the pixel centre);
  a Gaussian is composited with weight w_i = alpha_i T_i, T_i = prod_{j<i} (1 - alpha_j), unless
  T_i (1 - alpha_i) < transmittance_min, where the pixel stops (the CUDA renderers' early exit).
Outputs: rgb = sum w c, depth_sum = sum w z, alpha = sum w.

How it stays fast and bounded (never an N_gaussians x N_pixels tensor):
  * Gaussians are sorted by depth once; (tile, Gaussian) pairs come from each Gaussian's cut
    ellipse, and a pair is dropped when the ellipse misses every pixel centre of the tile (exact:
    the pair could not contribute).
  * Tiles are processed in groups of similar pair counts with padded per-tile lists, walking the
    lists `chunk_gaussians` at a time with the transmittance carried over; at most
    `chunk_elements` (Gaussian x pixel) entries are live at once, and a tile leaves its group as
    soon as all its pixels have terminated (most of the work in dense maps).
  * The Gaussian's exponent is a quadratic form in tile-local pixel coordinates, so one matmul of
    (Gaussians x 6) coefficients by a fixed (6 x pixels) basis evaluates a whole chunk.
  * A custom autograd Function computes the compositing gradient in closed form (suffix sums),
    keeping the forward weights of up to `cache_elements` entries and recomputing the rest, so
    memory stays bounded; the rest of the chain (pair coefficients, projection) is autograd.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from endomd_batch.splat.camera import Camera
from endomd_batch.splat.project import Projected
from endomd_batch.splat.settings import RenderSettings


@dataclass
class _Group:
    """Tiles processed together, in chunks of `kc` list positions."""

    tiles: torch.Tensor  # (B,) tile ids, by decreasing pair count
    starts: torch.Tensor  # (B,) first pair of each tile
    counts: torch.Tensor  # (B,) pairs of each tile
    kc: int


@dataclass
class TileLayout:
    """Pairs of (tile, Gaussian) sorted by tile then depth, and how they are processed."""

    tile_size: int
    n_tx: int
    n_ty: int
    n_pairs: int
    pair_gauss: torch.Tensor  # (n_pairs,) index into the Projected arrays
    pair_tile: torch.Tensor  # (n_pairs,) tile id = ty * n_tx + tx
    groups: list[_Group] = field(default_factory=list)

    @property
    def n_tiles(self) -> int:
        return self.n_tx * self.n_ty


def _rect_hit(x0, x1, y0, y1, a, b, c, rb_c, rb_a, level):
    """Whether min over [x0,x1] x [y0,y1] of a dx^2 + 2 b dx dy + c dy^2 is <= level.

    The quadratic is convex with its minimum at the origin, so over the rectangle the minimum is
    on an edge facing the origin (or 0 when the origin is inside): check the facing x-edge and
    the facing y-edge (a coordinate clamped to 0 stands for "inside that range").
    rb_c = -b/c and rb_a = -b/a locate the minimum along a vertical and a horizontal line.
    """
    xe = torch.maximum(x0, x1.clamp(max=0.0))
    ye = torch.maximum(y0, y1.clamp(max=0.0))
    dy = torch.minimum(torch.maximum(rb_c * xe, y0), y1)
    dx = torch.minimum(torch.maximum(rb_a * ye, x0), x1)
    q1 = xe * (a * xe + 2.0 * b * dy) + c * dy * dy
    q2 = dx * (a * dx + 2.0 * b * ye) + c * ye * ye
    return torch.minimum(q1, q2) <= level


@torch.no_grad()
def bin_tiles(proj: Projected, camera: Camera, settings: RenderSettings) -> TileLayout:
    """Sort Gaussians by depth and list, per tile, the Gaussians whose cut ellipse reaches it."""
    ts = settings.tile_size_px
    W, H = camera.width, camera.height
    n_tx, n_ty = -(-W // ts), -(-H // ts)
    dev = proj.means2d.device
    m = proj.depths.shape[0]
    order = torch.sort(proj.depths.detach(), stable=True).indices
    # depth-ordered per-Gaussian data: mx, my, a, b, c, -b/c, -b/a, level
    con = proj.conics.detach()
    gd = torch.cat([proj.means2d.detach(), con, -con[:, 1:2] / con[:, 2:3],
                    -con[:, 1:2] / con[:, 0:1], proj.level.unsqueeze(1)], dim=1)[order]
    mx, my = gd[:, 0], gd[:, 1]
    hx, hy = proj.extent_px[order].unbind(-1)
    tx0 = ((mx - hx).clamp(0, W - 1) / ts).floor().int()
    tx1 = ((mx + hx).clamp(0, W - 1) / ts).floor().int()
    ty0 = ((my - hy).clamp(0, H - 1) / ts).floor().int()
    ty1 = ((my + hy).clamp(0, H - 1) / ts).floor().int()
    nx = tx1 - tx0 + 1
    n = (nx * (ty1 - ty0 + 1)).long()
    rank = torch.repeat_interleave(torch.arange(m, device=dev), n)
    first = torch.cumsum(n, 0) - n
    ints = torch.stack([tx0, ty0, nx, first.int()], dim=1).index_select(0, rank)
    off = torch.arange(rank.numel(), device=dev, dtype=torch.int32) - ints[:, 3]
    row = torch.div(off, ints[:, 2], rounding_mode="floor")
    ptx = ints[:, 0] + (off - row * ints[:, 2])
    pty = ints[:, 1] + row

    # Exact cull: drop a pair when the cut ellipse misses every pixel centre of the tile.
    mxr, myr, a, b, c, rb_c, rb_a, level = gd.index_select(0, rank).unbind(-1)
    x0 = (ptx * ts).to(gd.dtype) - mxr
    x1 = torch.clamp(ptx * ts + (ts - 1), max=W - 1).to(gd.dtype) - mxr
    y0 = (pty * ts).to(gd.dtype) - myr
    y1 = torch.clamp(pty * ts + (ts - 1), max=H - 1).to(gd.dtype) - myr
    hit = _rect_hit(x0, x1, y0, y1, a, b, c, rb_c, rb_a, level).nonzero().squeeze(1)
    rank = rank.index_select(0, hit)
    tile = (pty * n_tx + ptx).index_select(0, hit)
    # pairs were generated in depth order, so a stable sort by tile keeps depth order per tile
    tile, perm = torch.sort(tile, stable=True)
    pair_gauss = order.index_select(0, rank.index_select(0, perm))
    layout = TileLayout(ts, n_tx, n_ty, int(tile.numel()), pair_gauss, tile)
    _plan_groups(layout, settings.chunk_elements, settings.chunk_gaussians)
    return layout


def _plan_groups(layout: TileLayout, chunk_elements: int, chunk_gaussians: int) -> None:
    """Group tiles of similar list length so a chunk (B tiles x P px x kc pairs) fits the budget."""
    P = layout.tile_size * layout.tile_size
    counts = torch.bincount(layout.pair_tile, minlength=layout.n_tiles)
    starts = torch.cumsum(counts, 0) - counts
    nz = counts.nonzero().squeeze(1)
    srt = torch.sort(counts[nz], descending=True, stable=True)
    tiles = nz[srt.indices]
    cnt = srt.values.tolist()
    i = 0
    while i < len(cnt):
        kc = max(1, min(cnt[i], chunk_gaussians, chunk_elements // P))
        b = max(1, min(chunk_elements // (P * kc), len(cnt) - i))
        tb = tiles[i:i + b]
        layout.groups.append(_Group(tb, starts[tb], counts[tb], kc))
        i += b


def _pixel_basis(ts: int, dtype, device) -> torch.Tensor:
    """(ts*ts, 6) [1, x, y, x^2, xy, y^2] of the tile's pixel centres relative to its centre."""
    r = torch.arange(ts, dtype=dtype, device=device) - 0.5 * (ts - 1)
    y, x = torch.meshgrid(r, r, indexing="ij")
    x, y = x.reshape(-1), y.reshape(-1)
    return torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y], dim=-1)


def _chunk_forward(basis_t, coef_b, scale_b, t0, amax, tmin):
    """alpha_raw, alpha, 1 - alpha, thresholded T_incl and weights, each (B, K, P), of a chunk.

    Layout (B tiles, K pairs in depth order, P pixels): pixels contiguous, so scans along K
    vectorise over pixels and the products with the 5 features are wide matmuls.
    coef_b (B, K, 6): the exponent minus the per-pair threshold, so `ps > 0` marks pixels where
    the Gaussian counts; scale_b (B, K, 1) = exp(threshold); t0 (B, 1, P): transmittance in.
    """
    b, k, _ = coef_b.shape
    ps = torch.mm(coef_b.reshape(b * k, 6), basis_t).view(b, k, -1)
    # exp of far-negative numbers takes a slow path: clamp first, then zero where ps <= 0
    e = ps.clamp_min_(-30.0).exp_()
    alpha_raw = F.threshold(e, 1.0, 0.0, inplace=True).mul_(scale_b)
    alpha = alpha_raw.clamp_max(amax)
    om = torch.rsub(alpha, 1.0)
    t_incl = torch.cumprod(om, 1)
    if t0 is not None:
        t_incl.mul_(t0)
    F.threshold(t_incl, tmin, 0.0, inplace=True)  # early termination: T stays 0 afterwards
    w = torch.div(t_incl, om).mul_(alpha)  # alpha * T_excl
    return alpha_raw, alpha, om, t_incl, w


def _gather(idx, coef_p, scale_p, feat_p):
    """Per-chunk (B,K,6) coefficients, (B,K,1) scales and (B,K,5) features of the pairs idx."""
    b, k = idx.shape
    flat = idx.reshape(-1)
    return (coef_p.index_select(0, flat).view(b, k, 6),
            scale_p.index_select(0, flat).view(b, k, 1),
            feat_p.index_select(0, flat).view(b, k, 5))


@dataclass
class _Record:
    """One processed chunk, as backward needs it."""

    tiles: torch.Tensor  # (B,) tile ids
    idx: torch.Tensor  # (B, kc) pair indices (n_pairs = padding)
    t0: torch.Tensor | None  # (B, 1, P) transmittance carried in (None: 1)
    cache: tuple[torch.Tensor, ...] | None = None  # (-alpha_raw unclamped, 1 - alpha, T, w, feat)


class _TileComposite(torch.autograd.Function):
    """(pair coefficients, pair features) -> per-tile [rgb, z, 1]-weighted sums (n_tiles, 5, P).

    Each group of tiles walks its depth-sorted lists chunk by chunk, carrying the transmittance;
    tiles whose pixels have all terminated (or whose lists are done) leave the group.
    """

    @staticmethod
    def forward(ctx, coef_p, feat_p, scale_p, layout: TileLayout, consts):
        amax, tmin, cache_left = consts
        if not (ctx.needs_input_grad[0] or ctx.needs_input_grad[1]):
            cache_left = 0
        ts = layout.tile_size
        P = ts * ts
        dev = coef_p.device
        basis_t = _pixel_basis(ts, coef_p.dtype, dev).T.contiguous()  # (6, P)
        out = coef_p.new_zeros(layout.n_tiles, 5, P)
        records: list[_Record] = []
        for g in layout.groups:
            tiles, starts, counts, kc = g.tiles, g.starts, g.counts, g.kc
            k0, t = 0, None
            k_max = int(counts[0])
            while True:
                k = min(kc, k_max - k0)
                ar = torch.arange(k0, k0 + k, device=dev)
                idx = torch.where(ar < counts.unsqueeze(1), starts.unsqueeze(1) + ar, layout.n_pairs)
                cb, sb, fb = _gather(idx, coef_p, scale_p, feat_p)
                alpha_raw, _, om, t_incl, w = _chunk_forward(basis_t, cb, sb, t, amax, tmin)
                out.index_add_(0, tiles, torch.bmm(fb.transpose(1, 2), w))  # (B, 5, P)
                rec = _Record(tiles, idx, t)
                if cache_left >= w.numel():
                    cache_left -= w.numel()
                    neg_ac = F.threshold(alpha_raw.neg_(), -amax, 0.0, inplace=True)
                    rec.cache = (neg_ac, om, t_incl, w, fb)
                records.append(rec)
                k0 += k
                if k0 >= k_max:
                    break
                t = t_incl[:, -1:, :]
                alive = t.flatten(1).any(dim=1) & (counts > k0)
                if not bool(alive.all()):
                    sel = alive.nonzero().squeeze(1)
                    if sel.numel() == 0:
                        break  # every pixel of these tiles has terminated
                    tiles, starts, counts, t = tiles[sel], starts[sel], counts[sel], t[sel]
                    k_max = int(counts[0])
                t = t.contiguous()
        ctx.save_for_backward(coef_p, feat_p, scale_p)
        ctx.layout = layout
        ctx.consts = consts
        ctx.records = records
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        coef_p, feat_p, scale_p = ctx.saved_tensors
        amax, tmin, _ = ctx.consts
        layout = ctx.layout
        P = layout.tile_size * layout.tile_size
        basis_t = _pixel_basis(layout.tile_size, coef_p.dtype, coef_p.device).T.contiguous()
        grad_out = grad_out.contiguous()
        # per pixel of each tile: sum of w * v over the chunks after the current one
        suffix_after = grad_out.new_zeros(layout.n_tiles, 1, P)
        idxs, g_coefs, g_feats = [], [], []
        for rec in reversed(ctx.records):
            idx = rec.idx
            g5t = grad_out.index_select(0, rec.tiles)  # (B, 5, P)
            if rec.cache is not None:
                neg_ac, om, t_incl, w, f = rec.cache  # read-only below
            else:
                cb, sb, f = _gather(idx, coef_p, scale_p, feat_p)
                alpha_raw, _, om, t_incl, w = _chunk_forward(basis_t, cb, sb, rec.t0, amax, tmin)
                # -alpha_raw where alpha was not clamped, else 0 (no gradient through the clamp)
                neg_ac = F.threshold(alpha_raw.neg_(), -amax, 0.0, inplace=True)
            v = torch.bmm(f, g5t)  # (B, K, P): dL/dw per (Gaussian, pixel)
            cwv = torch.mul(w, v).cumsum_(1)
            total = cwv[:, -1:, :] + suffix_after.index_select(0, rec.tiles)
            suffix = torch.sub(total, cwv)  # sum over later Gaussians of w v
            suffix_after.index_copy_(0, rec.tiles, total)
            # dL/dalpha = (T_incl v - suffix) / (1 - alpha); dalpha/dexponent = alpha_raw
            gp = suffix.sub_(v.mul_(t_incl)).mul_(neg_ac).div_(om)
            idxs.append(idx.reshape(-1))
            g_coefs.append(torch.mm(basis_t, gp.view(-1, P).t()))  # (6, B*K)
            g_feats.append(torch.bmm(g5t, w.transpose(1, 2)).transpose(1, 2).reshape(-1, 5))
        g_coef_t = coef_p.new_zeros(6, coef_p.shape[0])
        g_feat = torch.zeros_like(feat_p)
        if idxs:
            idx = torch.cat(idxs)
            # each real pair occurs once; the padding row collects junk and is dropped
            g_coef_t.index_copy_(1, idx, torch.cat(g_coefs, dim=1))
            g_feat.index_copy_(0, idx, torch.cat(g_feats))
        return g_coef_t.t(), g_feat, None, None, None


def rasterize_torch(proj: Projected, camera: Camera, settings: RenderSettings,
                    layout: TileLayout | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rasterize projected Gaussians: rgb (H,W,3), depth_sum = sum w z (H,W), alpha (H,W)."""
    H, W = camera.height, camera.width
    ref = proj.means2d
    if proj.depths.shape[0] == 0:
        zero = (proj.means2d.sum() + proj.colors.sum() + proj.depths.sum()) * 0.0
        img = ref.new_zeros(H, W, 5) + zero
        return img[..., :3], img[..., 3], img[..., 4]
    if layout is None:
        layout = bin_tiles(proj, camera, settings)
    ts = layout.tile_size
    m = proj.depths.shape[0]
    logo = proj.log_opacities.unsqueeze(1)
    # per Gaussian geometry [mean (2), conic (3), log-opacity, cut level] and features
    # [rgb (3), z, 1 (alpha)], plus one padding row (index m) that never counts: the pair lists
    # are padded with pair n_pairs, which maps to it. (Whole-tensor gathers and unbind: slicing
    # columns would cost a zero-filled copy each in backward.)
    geo = torch.cat([
        torch.cat([proj.means2d, proj.conics, logo, proj.level.unsqueeze(1)], dim=1),
        logo.new_tensor([[0.0, 0.0, 0.0, 0.0, 0.0, -1.0e4, -2.0e4]]),  # exponent - thr = -1e4
    ])
    feat = torch.cat([
        torch.cat([proj.colors, proj.depths.unsqueeze(1), torch.ones_like(logo)], dim=1),
        logo.new_zeros(1, 5),
    ])
    g = torch.cat([layout.pair_gauss, layout.pair_gauss.new_tensor([m])])
    mx, my, a, b, c, logo, level = geo.index_select(0, g).unbind(1)
    tile = torch.cat([layout.pair_tile, layout.pair_tile.new_zeros(1)])
    half = 0.5 * (ts - 1)
    cx = (tile % layout.n_tx).to(mx.dtype) * ts + half
    cy = torch.div(tile, layout.n_tx, rounding_mode="floor").to(mx.dtype) * ts + half
    mlx = mx - cx
    mly = my - cy
    amx = a * mlx
    cmy = c * mly
    bmx = b * mlx
    bmy = b * mly
    # the exponent minus the per-pair threshold thr = log(o) - level/2 (alpha_min, cutoff_sigma),
    # so that "counts" is "> 0"; thr is a constant, log(o) keeps its gradient
    thr = logo.detach() - 0.5 * level
    coef = torch.stack(
        [logo - thr - 0.5 * (amx * mlx + 2.0 * bmx * mly + cmy * mly),
         amx + bmy, cmy + bmx, -0.5 * a, -b, -0.5 * c],
        dim=1,
    )
    consts = (settings.alpha_max, settings.transmittance_min, settings.cache_elements)
    out = _TileComposite.apply(coef, feat.index_select(0, g), thr.exp(), layout, consts)
    img = (out.view(layout.n_ty, layout.n_tx, 5, ts, ts).permute(0, 3, 1, 4, 2)
           .reshape(layout.n_ty * ts, layout.n_tx * ts, 5)[:H, :W])
    return img[..., :3], img[..., 3], img[..., 4]
