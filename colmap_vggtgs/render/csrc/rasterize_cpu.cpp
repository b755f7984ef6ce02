// Fused CPU tile rasterizer: gsplat's compositing rules, forward and backward.
//
// The C++ twin of colmap_vggtgs/render/rasterize_torch.py (its module docstring states the
// rules). Layout of the work:
//
// * bin():      Gaussian-tile pairs sorted by (view, tile, depth, Gaussian index), exactly
//               rasterize_torch.tile_intersections: each view's Gaussians are sorted once by
//               (depth, index) and appended to their tiles in that order. For every pair it
//               also records the pair's slot in its Gaussian's own list of tiles, so that the
//               backward pass reduces gradients without atomics, in a fixed order.
// * forward():  one OpenMP task per tile (largest first, dynamic schedule). The tile keeps
//               each pixel's transmittance and colour sum; its Gaussians are visited front to
//               back and each one only touches the pixels of its own ellipse
//               {sigma <= log(255 o)} (with a rounding margin): every other pixel of the tile
//               would skip it anyway (alpha < 1/255), so the image is that of evaluating
//               every pixel of the tile, as rasterize_torch does.
// * backward(): the same front-to-back replay per tile records the contributing
//               (pixel, Gaussian) events (alpha, exp(-sigma), transmittance before it); a
//               back-to-front pass over the events then accumulates, per pixel, the exact
//               suffix S_k = sum_{j>k} w_j f_j.g + T_final bg.g. No transmittance is rebuilt by
//               division and no suffix by subtracting prefix sums, so float32 stays accurate
//               in deep opaque stacks. Each tile writes its pairs' gradients into a pair
//               buffer laid out Gaussian-major (no two tiles write one row; one view at a
//               time, to bound its size); each Gaussian then sums its contiguous rows in tile
//               order. Results do not depend on the thread count.
//
// Arithmetic that decides the image (sigma, alpha, transmittance, the stop test) and the
// colour sums run in the input precision, in the torch twin's operation order; all gradient
// arithmetic runs in double.

#include <torch/extension.h>

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <type_traits>
#include <vector>

namespace {

constexpr double kAlphaThreshold = 1.0 / 255.0;  // smallest alpha that contributes
constexpr double kAlphaMax = 0.999;              // alpha clamp (no gradient when clamped)
constexpr double kTransmittanceMin = 1e-4;       // stop before T would fall to this
constexpr double kPixelOffset = 0.5;             // OpenCV -> gsplat pixel coordinates
// Pairs with sigma > log(255 o) + kSigmaMargin have alpha < 1/255 whatever the rounding of
// exp and of o * exp; pairs below take the exact test in the input precision.
constexpr double kSigmaMargin = 1e-3;
// Ellipse spans are widened by this (pixels) against the rounding of the span arithmetic.
constexpr double kSpanPad = 1e-6;
// Beyond this relative rounding bound on sigma (very elongated conics) a Gaussian visits
// every pixel of its tiles instead of its ellipse.
constexpr double kMaxSigmaRelError = 1e-2;
constexpr int kGradCols = 6;  // mean x, y, conic a, b, c, opacity (then D feature columns)

constexpr int64_t kMaxTileSize = 256;  // pixels within a tile are indexed by uint16

struct Grid {
  int64_t C, N, W, H, ts, TW, TH, TT;
  Grid(int64_t C_, int64_t N_, int64_t W_, int64_t H_, int64_t ts_)
      : C(C_), N(N_), W(W_), H(H_), ts(ts_) {
    TORCH_CHECK(ts >= 1 && ts <= kMaxTileSize, "tile_size must be in [1, 256], got ", ts);
    TORCH_CHECK(W >= 0 && H >= 0, "image size must be non-negative, got ", W, " x ", H);
    TW = (W + ts - 1) / ts;
    TH = (H + ts - 1) / ts;
    TT = TW * TH;
  }
};

int threads() { return std::max(1, at::get_num_threads()); }

// Tile rectangle [x0, x1) x [y0, y1) of one Gaussian, in tile_intersections' arithmetic.
template <typename scalar_t>
inline bool tile_rect(const scalar_t* m, const int32_t* r, const Grid& g, int64_t& x0,
                      int64_t& x1, int64_t& y0, int64_t& y1) {
  if (!(r[0] > 0 && r[1] > 0)) return false;
  const scalar_t ts = static_cast<scalar_t>(g.ts);
  const scalar_t mx = (m[0] + static_cast<scalar_t>(kPixelOffset)) / ts;
  const scalar_t my = (m[1] + static_cast<scalar_t>(kPixelOffset)) / ts;
  const scalar_t rx = static_cast<scalar_t>(r[0]) / ts;
  const scalar_t ry = static_cast<scalar_t>(r[1]) / ts;
  const scalar_t lo_x = std::floor(mx - rx), hi_x = std::ceil(mx + rx);
  const scalar_t lo_y = std::floor(my - ry), hi_y = std::ceil(my + ry);
  if (std::isnan(lo_x) || std::isnan(hi_x) || std::isnan(lo_y) || std::isnan(hi_y)) return false;
  auto clampi = [](scalar_t v, int64_t hi) {
    return static_cast<int64_t>(std::min<scalar_t>(std::max<scalar_t>(v, 0), hi));
  };
  x0 = clampi(lo_x, g.TW);
  x1 = clampi(hi_x, g.TW);
  y0 = clampi(lo_y, g.TH);
  y1 = clampi(hi_y, g.TH);
  return x1 > x0 && y1 > y0;
}

// Tiles in decreasing work order (the dynamic schedule then balances the tail).
std::vector<int64_t> tile_order(const int64_t* counts, int64_t n) {
  std::vector<int64_t> order(n);
  for (int64_t i = 0; i < n; ++i) order[i] = i;
  std::stable_sort(order.begin(), order.end(),
                   [counts](int64_t a, int64_t b) { return counts[a] > counts[b]; });
  return order;
}

struct Rect {
  int32_t x0, x1, y0, y1;  // tiles [x0, x1) x [y0, y1)
};

// Order-preserving unsigned key of a depth: torch.sort's order (-0 == +0, NaN last).
inline uint64_t depth_key(double d) {
  if (std::isnan(d)) return ~uint64_t(0);
  if (d == 0) d = 0.0;  // -0 -> +0
  uint64_t u;
  std::memcpy(&u, &d, sizeof u);
  return (u >> 63) ? ~u : (u | (uint64_t(1) << 63));
}

// Indices 0..n-1 sorted by key, ties in index order (LSD radix sort: stable), as torch's
// stable sort. Passes whose digit is the same for every key are skipped.
void stable_sort_by_key(const std::vector<uint64_t>& key, std::vector<int32_t>& idx) {
  const size_t n = key.size();
  constexpr int kBits = 11, kBuckets = 1 << kBits, kPasses = (64 + kBits - 1) / kBits;
  std::vector<uint32_t> hist(size_t(kPasses) * kBuckets, 0);
  for (size_t i = 0; i < n; ++i)
    for (int q = 0; q < kPasses; ++q)
      ++hist[q * kBuckets + ((key[i] >> (q * kBits)) & (kBuckets - 1))];
  idx.resize(n);
  for (size_t i = 0; i < n; ++i) idx[i] = int32_t(i);
  std::vector<int32_t> tmp(n);
  for (int q = 0; q < kPasses; ++q) {
    uint32_t* h = hist.data() + q * kBuckets;
    if (n == 0 || h[(key[0] >> (q * kBits)) & (kBuckets - 1)] == n) continue;  // one bucket
    uint32_t sum = 0;
    for (int b = 0; b < kBuckets; ++b) {
      const uint32_t c = h[b];
      h[b] = sum;
      sum += c;
    }
    for (size_t i = 0; i < n; ++i) {
      const int32_t j = idx[i];
      tmp[h[(key[j] >> (q * kBits)) & (kBuckets - 1)]++] = j;
    }
    idx.swap(tmp);
  }
}

template <typename scalar_t>
std::vector<torch::Tensor> bin_impl(const torch::Tensor& means2d, const torch::Tensor& radii,
                                    const torch::Tensor& depths, const Grid& g) {
  const int64_t G = g.C * g.N, n_tiles = g.C * g.TT;
  const scalar_t* m = means2d.data_ptr<scalar_t>();
  const int32_t* r = radii.data_ptr<int32_t>();
  const double* d = depths.data_ptr<double>();
  auto i64 = torch::TensorOptions().dtype(torch::kInt64);
  std::vector<Rect> rects(G);
  torch::Tensor tile_counts = torch::zeros({n_tiles}, i64);
  int64_t* tc = tile_counts.data_ptr<int64_t>();
  // First pair of each Gaussian in the Gaussian-major order (for the gradient reduction).
  torch::Tensor gauss_starts = torch::empty({G + 1}, i64);
  int64_t* gs = gauss_starts.data_ptr<int64_t>();
  const int nt = threads();

#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t k = 0; k < G; ++k) {
    int64_t x0, x1, y0, y1;
    if (tile_rect(m + 2 * k, r + 2 * k, g, x0, x1, y0, y1))
      rects[k] = Rect{int32_t(x0), int32_t(x1), int32_t(y0), int32_t(y1)};
    else
      rects[k] = Rect{0, 0, 0, 0};
  }
  gs[0] = 0;
  for (int64_t k = 0; k < G; ++k)
    gs[k + 1] = gs[k] + int64_t(rects[k].x1 - rects[k].x0) * (rects[k].y1 - rects[k].y0);
  // Views own disjoint tiles: one task per view counts its tiles' pairs.
#pragma omp parallel for schedule(dynamic, 1) num_threads(nt)
  for (int64_t c = 0; c < g.C; ++c) {
    int64_t* tcc = tc + c * g.TT;
    for (int64_t k = c * g.N; k < (c + 1) * g.N; ++k) {
      const Rect& q = rects[k];
      for (int64_t ty = q.y0; ty < q.y1; ++ty)
        for (int64_t tx = q.x0; tx < q.x1; ++tx) ++tcc[ty * g.TW + tx];
    }
  }
  torch::Tensor tile_starts = torch::empty({n_tiles}, i64);
  int64_t* ts = tile_starts.data_ptr<int64_t>();
  int64_t M = 0;
  for (int64_t t = 0; t < n_tiles; ++t) {
    ts[t] = M;
    M += tc[t];
  }
  torch::Tensor flat_ids = torch::empty({M}, i64);
  torch::Tensor slot_of = torch::empty({M}, i64);  // pair index -> Gaussian-major slot
  int64_t* fid = flat_ids.data_ptr<int64_t>();
  int64_t* so = slot_of.data_ptr<int64_t>();
  // Each view sorts its Gaussians by (depth, index) once and appends them to their tiles.
#pragma omp parallel for schedule(dynamic, 1) num_threads(nt)
  for (int64_t c = 0; c < g.C; ++c) {
    std::vector<int32_t> members;  // Gaussians of this view that touch a tile
    members.reserve(g.N);
    for (int64_t n = 0; n < g.N; ++n)
      if (gs[c * g.N + n + 1] > gs[c * g.N + n]) members.push_back(int32_t(n));
    std::vector<uint64_t> keys(members.size());
    for (size_t i = 0; i < members.size(); ++i) keys[i] = depth_key(d[c * g.N + members[i]]);
    std::vector<int32_t> order;
    stable_sort_by_key(keys, order);
    std::vector<int64_t> cursor(ts + c * g.TT, ts + (c + 1) * g.TT);
    for (const int32_t i : order) {
      const int64_t k = c * g.N + members[i];
      const Rect& q = rects[k];
      int64_t slot = gs[k];
      for (int64_t ty = q.y0; ty < q.y1; ++ty)
        for (int64_t tx = q.x0; tx < q.x1; ++tx) {
          const int64_t p = cursor[ty * g.TW + tx]++;
          fid[p] = k;
          so[p] = slot++;
        }
    }
  }
  return {flat_ids, tile_starts, tile_counts, gauss_starts, slot_of};
}

// What the compositing needs of one Gaussian in one view, computed once per call.
template <typename scalar_t>
struct Splat {
  scalar_t mx, my;  // mean in gsplat pixel coordinates (means2d + 0.5)
  scalar_t a, b, c;  // conic: sigma = 0.5 (a dx^2 + c dy^2) + b dx dy
  scalar_t op;       // opacity
  // Pairs with sigma > thr are skipped for sure (alpha < 1/255); -inf: the Gaussian never
  // contributes (opacity <= 0 or NaN).
  double thr;
  // Ellipse walk (when bounded): rows |dy| <= ey; in a row, px - (mx - 0.5 + b_a dy) lies
  // within sqrt(two_aL - det dy^2) / a.
  double two_aL, det, inv_a, b_a, ey;
  bool bounded;
};

template <typename scalar_t>
Splat<scalar_t> make_splat(const scalar_t* m, const scalar_t* con, scalar_t o) {
  Splat<scalar_t> s;
  s.mx = m[0] + static_cast<scalar_t>(kPixelOffset);
  s.my = m[1] + static_cast<scalar_t>(kPixelOffset);
  s.a = con[0];
  s.b = con[1];
  s.c = con[2];
  s.op = o;
  const double od = static_cast<double>(o);
  s.thr = od > 0 ? std::log(od / kAlphaThreshold) + kSigmaMargin
                 : -std::numeric_limits<double>::infinity();
  const double a = s.a, b = s.b, c = s.c;
  s.det = a * c - b * b;
  const double lmin = 0.5 * ((a + c) - std::sqrt((a - c) * (a - c) + 4 * b * b));
  // |computed - exact sigma| <= 32 eps (a + c) / lmin * exact sigma: a generous bound on the
  // roundings of dx, dy and the five products and sums, for a positive definite conic.
  const double rel = 32.0 * std::numeric_limits<scalar_t>::epsilon() * (a + c) / lmin;
  s.bounded = a > 0 && s.det > 0 && lmin > 0 && rel < kMaxSigmaRelError &&
              std::isfinite(s.det) && std::isfinite(s.thr) && std::isfinite(double(s.mx)) &&
              std::isfinite(double(s.my));
  if (s.bounded) {
    // Every pixel where the computed sigma <= thr has exact sigma <= L.
    const double L = std::max(0.0, s.thr) / (1 - rel) * (1 + 1e-12) + 1e-12;
    s.two_aL = 2 * a * L;
    s.inv_a = 1 / a;
    s.b_a = b / a;
    s.ey = std::sqrt(s.two_aL / s.det) + kSpanPad;
  }
  return s;
}

// The Splats of every Gaussian that touches a tile, as a byte tensor [G * sizeof(Splat)]
// (the forward pass hands it to the backward pass).
template <typename scalar_t>
torch::Tensor make_splats(const torch::Tensor& means2d, const torch::Tensor& conics,
                          const torch::Tensor& opac, const int64_t* gauss_starts, int64_t G) {
  torch::Tensor blob = torch::empty({G * int64_t(sizeof(Splat<scalar_t>))},
                                    torch::TensorOptions().dtype(torch::kUInt8));
  auto* splats = reinterpret_cast<Splat<scalar_t>*>(blob.data_ptr<uint8_t>());
  const scalar_t* means = means2d.data_ptr<scalar_t>();
  const scalar_t* con = conics.data_ptr<scalar_t>();
  const scalar_t* op = opac.data_ptr<scalar_t>();
#pragma omp parallel for schedule(static) num_threads(threads())
  for (int64_t k = 0; k < G; ++k)
    if (gauss_starts[k + 1] > gauss_starts[k])
      splats[k] = make_splat(means + 2 * k, con + 3 * k, op[k]);
  return blob;
}

// floor(v) clamped to [lo, hi] (lo >= -1; NaN -> lo).
inline int64_t floor_clamp(double v, int64_t lo, int64_t hi) {
  if (!(v >= static_cast<double>(lo))) return lo;
  if (v >= static_cast<double>(hi)) return hi;
  return static_cast<int64_t>(v);  // v >= -1: truncation is floor up to the -1 boundary
}

// Calls row(py, c0, c1) for the pixel runs [c0, c1) x {py} of [x0, x1) x [y0, y1) where the
// computed sigma may be <= thr: the ellipse 0.5 d^T Q d <= L, widened for rounding. Every
// pixel left out would skip this Gaussian anyway. Conics that are not positive definite, or
// too ill-conditioned for the rounding bound, visit the whole rectangle.
template <typename scalar_t, typename RowFn>
inline void for_each_row(const Splat<scalar_t>& s, int64_t x0, int64_t x1, int64_t y0,
                         int64_t y1, RowFn&& row) {
  if (!(s.thr >= 0)) return;  // sigma >= 0 > thr: nothing passes
  if (!s.bounded) {
    for (int64_t py = y0; py < y1; ++py) row(py, x0, x1);
    return;
  }
  const double mx = static_cast<double>(s.mx) - kPixelOffset;  // px of dx = 0
  const double my = static_cast<double>(s.my) - kPixelOffset;
  const int64_t r0 = floor_clamp(my - s.ey, y0, y1);
  const int64_t r1 = floor_clamp(my + s.ey, y0 - 1, y1 - 1) + 1;
  for (int64_t py = r0; py < r1; ++py) {
    const double dy = my - static_cast<double>(py);
    const double disc = s.two_aL - s.det * dy * dy;
    if (disc < 0) continue;
    const double half = std::sqrt(disc) * s.inv_a + kSpanPad;
    const double centre = mx + s.b_a * dy;
    const int64_t c0 = floor_clamp(centre - half, x0, x1);
    const int64_t c1 = floor_clamp(centre + half, x0 - 1, x1 - 1) + 1;
    if (c0 < c1) row(py, c0, c1);
  }
}

// sigma and alpha of a pair in the torch twin's operation order; false when skipped.
// cdy2 = c dy dy of the row; vis = exp(-sigma).
template <typename scalar_t>
inline bool eval_alpha(const Splat<scalar_t>& s, scalar_t dx, scalar_t dy, scalar_t cdy2,
                       scalar_t& alpha, scalar_t& vis) {
  const scalar_t sigma = static_cast<scalar_t>(0.5) * (s.a * dx * dx + cdy2) + s.b * dx * dy;
  if (!(sigma >= 0) || static_cast<double>(sigma) > s.thr) return false;
  vis = std::exp(-sigma);
  alpha = std::min(s.op * vis, static_cast<scalar_t>(kAlphaMax));
  return alpha >= static_cast<scalar_t>(kAlphaThreshold);
}

// The tile rectangle in pixels.
struct TileBox {
  int64_t c, X0, Y0, X1, Y1, tw, npix;
  TileBox(int64_t t, const Grid& g) {
    c = t / g.TT;
    const int64_t local = t % g.TT;
    X0 = (local % g.TW) * g.ts;
    Y0 = (local / g.TW) * g.ts;
    X1 = std::min(g.W, X0 + g.ts);
    Y1 = std::min(g.H, Y0 + g.ts);
    tw = X1 - X0;
    npix = tw * (Y1 - Y0);
  }
};

constexpr int64_t kPrefetch = 4;  // Gaussians fetched ahead in a tile's list

template <typename scalar_t>
inline void prefetch_splat(const Splat<scalar_t>* s) {
  __builtin_prefetch(s);
  __builtin_prefetch(reinterpret_cast<const char*>(s) + sizeof(Splat<scalar_t>) - 1);
}

// Front to back over one tile's Gaussians: on_pair(k, p, px, py, alpha, vis, T_before) for
// every contribution (p = pixel within the tile). T [npix] starts at 1 and ends as each
// pixel's final transmittance; done [npix] marks pixels that stopped (or take no part);
// active counts the others.
template <typename scalar_t, typename OnPair>
inline void composite_tile(const TileBox& tb, const Splat<scalar_t>* splats,
                           const int64_t* ids, int64_t K, const scalar_t* feats, int64_t D,
                           std::vector<scalar_t>& T,
                           std::vector<uint8_t>& done, int64_t active, OnPair&& on_pair) {
  const scalar_t t_min = static_cast<scalar_t>(kTransmittanceMin);
  const scalar_t half = static_cast<scalar_t>(kPixelOffset);
  scalar_t* Tp = T.data();
  uint8_t* dp = done.data();
  for (int64_t k = 0; k < K && active > 0; ++k) {
    // The tile's Gaussians are scattered in memory (depth order): fetch ahead.
    if (k + kPrefetch < K) {
      prefetch_splat(splats + ids[k + kPrefetch]);
      __builtin_prefetch(feats + ids[k + kPrefetch] * D);
    }
    const Splat<scalar_t>& s = splats[ids[k]];
    for_each_row(s, tb.X0, tb.X1, tb.Y0, tb.Y1, [&](int64_t py, int64_t c0, int64_t c1) {
      const scalar_t dy = s.my - (static_cast<scalar_t>(py) + half);
      const scalar_t cdy2 = s.c * dy * dy;
      int64_t p = (py - tb.Y0) * tb.tw + (c0 - tb.X0);
      for (int64_t px = c0; px < c1; ++px, ++p) {
        if (dp[p]) continue;
        const scalar_t dx = s.mx - (static_cast<scalar_t>(px) + half);
        scalar_t alpha, vis;
        if (!eval_alpha(s, dx, dy, cdy2, alpha, vis)) continue;
        const scalar_t next_T = Tp[p] * (1 - alpha);
        if (next_T <= t_min) {
          dp[p] = 1;
          --active;
          continue;
        }
        on_pair(k, p, px, py, alpha, vis, Tp[p]);
        Tp[p] = next_T;
      }
    });
  }
}

template <typename scalar_t>
struct Event {
  uint16_t lx, ly;         // pixel within the tile
  scalar_t alpha, vis, T;  // alpha, exp(-sigma), transmittance before this Gaussian
};

// Kernels take the feature count as a template argument when it is small and common (the
// renderer's D = 4: loops unroll, sums stay in registers); DC = 0 reads it at run time.
template <typename scalar_t, int DC>
void forward_impl(const Splat<scalar_t>* splats, const torch::Tensor& feats,
                  const torch::Tensor& bg, const torch::Tensor& flat_ids,
                  const torch::Tensor& tile_starts, const torch::Tensor& tile_counts,
                  const Grid& g, torch::Tensor& img, torch::Tensor& alpha_out) {
  const int64_t D = DC > 0 ? DC : feats.size(2);
  const scalar_t* fp = feats.data_ptr<scalar_t>();
  const scalar_t* bp = bg.data_ptr<scalar_t>();
  const int64_t* fid = flat_ids.data_ptr<int64_t>();
  const int64_t* ts = tile_starts.data_ptr<int64_t>();
  const int64_t* tc = tile_counts.data_ptr<int64_t>();
  scalar_t* out = img.data_ptr<scalar_t>();
  scalar_t* aout = alpha_out.data_ptr<scalar_t>();
  const int64_t n_tiles = g.C * g.TT;
  const int nt = threads();
  const std::vector<int64_t> order = tile_order(tc, n_tiles);

#pragma omp parallel num_threads(nt)
  {
    std::vector<scalar_t> T;
    std::vector<uint8_t> done;
    std::vector<scalar_t> acc;  // colour sums (in the input precision, as the torch twin)
#pragma omp for schedule(dynamic, 1)
    for (int64_t i = 0; i < n_tiles; ++i) {
      const int64_t t = order[i];
      const TileBox tb(t, g);
      const int64_t* ids = fid + ts[t];
      T.assign(tb.npix, 1);
      done.assign(tb.npix, 0);
      acc.assign(tb.npix * D, 0);
      scalar_t* ap = acc.data();
      composite_tile(tb, splats, ids, tc[t], fp, D, T, done, tb.npix,
                     [&](int64_t k, int64_t p, int64_t, int64_t, scalar_t alpha, scalar_t,
                         scalar_t Tk) {
                       const scalar_t w = alpha * Tk;
                       const scalar_t* f = fp + ids[k] * D;
                       scalar_t* a = ap + p * D;
                       for (int64_t j = 0; j < D; ++j) a[j] += w * f[j];
                     });
      const scalar_t* bgc = bp + tb.c * D;
      for (int64_t p = 0; p < tb.npix; ++p) {
        const int64_t pix = (tb.c * g.H + tb.Y0 + p / tb.tw) * g.W + tb.X0 + p % tb.tw;
        for (int64_t j = 0; j < D; ++j) out[pix * D + j] = ap[p * D + j] + T[p] * bgc[j];
        aout[pix] = 1 - T[p];
      }
    }
  }
}

template <typename scalar_t, int DC>
void backward_impl(const Splat<scalar_t>* splats, const torch::Tensor& feats,
                   const torch::Tensor& bg, const torch::Tensor& flat_ids,
                   const torch::Tensor& tile_starts,
                   const torch::Tensor& tile_counts, const torch::Tensor& gauss_starts,
                   const torch::Tensor& slot_of, const Grid& g, const torch::Tensor& g_img,
                   const torch::Tensor& g_alpha, torch::Tensor& g_means,
                   torch::Tensor& g_conics, torch::Tensor& g_feats, torch::Tensor& g_opac,
                   torch::Tensor& g_bg) {
  const int64_t D = DC > 0 ? DC : feats.size(2);
  const int64_t cols = kGradCols + D;
  const scalar_t* fp = feats.data_ptr<scalar_t>();
  const scalar_t* bp = bg.data_ptr<scalar_t>();
  const int64_t* fid = flat_ids.data_ptr<int64_t>();
  const int64_t* ts = tile_starts.data_ptr<int64_t>();
  const int64_t* tc = tile_counts.data_ptr<int64_t>();
  const int64_t* gs = gauss_starts.data_ptr<int64_t>();
  const int64_t* so = slot_of.data_ptr<int64_t>();
  const scalar_t* gi = g_img.data_ptr<scalar_t>();
  const scalar_t* ga = g_alpha.data_ptr<scalar_t>();
  const int64_t n_tiles = g.C * g.TT;
  const int nt = threads();
  // Views take turns: the pair buffer holds one view's gradient rows (Gaussian-major, each
  // written once by its tile: no initialisation needed).
  int64_t max_rows = 0;
  std::vector<std::vector<int64_t>> orders(g.C);
  for (int64_t c = 0; c < g.C; ++c) {
    max_rows = std::max(max_rows, gs[(c + 1) * g.N] - gs[c * g.N]);
    orders[c] = tile_order(tc + c * g.TT, g.TT);
  }
  std::unique_ptr<double[]> pair_grad(new double[static_cast<size_t>(max_rows) * cols]);
  std::vector<double> tile_bg(static_cast<size_t>(n_tiles) * D, 0.0);
  const scalar_t a_max = static_cast<scalar_t>(kAlphaMax);
  const scalar_t half = static_cast<scalar_t>(kPixelOffset);

#pragma omp parallel num_threads(nt)
  {
    std::vector<Event<scalar_t>> events;
    std::vector<int64_t> ev_begin;
    std::vector<scalar_t> T;
    std::vector<uint8_t> done;
    // gout: upstream gradient per tile pixel; R = S - g_alpha T_final, where
    // S = sum over the pixel's later contributors of w f.g + T_final bg.g.
    std::vector<double> gout, R;
    std::vector<double> fsum_heap(DC > 0 ? 0 : D);
    std::vector<double> sum(cols);
    for (int64_t view = 0; view < g.C; ++view) {
      const int64_t row0 = gs[view * g.N];  // the view's first row in the Gaussian-major order
#pragma omp for schedule(dynamic, 1)
      for (int64_t i = 0; i < g.TT; ++i) {
        const int64_t t = view * g.TT + orders[view][i];
        const TileBox tb(t, g);
        const int64_t K = tc[t];
        const int64_t* ids = fid + ts[t];
        const scalar_t* bgc = bp + tb.c * D;
        double* gbg = tile_bg.data() + t * D;
        gout.resize(tb.npix * D);
        R.resize(tb.npix);
        T.resize(tb.npix);
        done.resize(tb.npix);
        int64_t active = 0;  // pixels with upstream gradient (the others are marked done)
        for (int64_t p = 0; p < tb.npix; ++p) {
          const int64_t pix = (tb.c * g.H + tb.Y0 + p / tb.tw) * g.W + tb.X0 + p % tb.tw;
          bool any = ga[pix] != 0;
          for (int64_t j = 0; j < D; ++j) {
            gout[p * D + j] = static_cast<double>(gi[pix * D + j]);
            any = any || gi[pix * D + j] != 0;
          }
          done[p] = !any;
          active += any;
        }
        if (active == 0) {
          // No upstream gradient in this tile: every pair's gradient is zero.
          for (int64_t k = 0; k < K; ++k) {
            double* row = pair_grad.get() + (so[ts[t] + k] - row0) * cols;
            for (int64_t j = 0; j < cols; ++j) row[j] = 0;
          }
          continue;
        }
        // Front to back: replay the forward decisions, record the contributions by Gaussian.
        std::fill(T.begin(), T.end(), scalar_t(1));
        events.clear();
        ev_begin.assign(K + 1, -1);
        composite_tile(tb, splats, ids, K, fp, D, T, done, active,
                       [&](int64_t k, int64_t, int64_t px, int64_t py, scalar_t alpha,
                           scalar_t vis, scalar_t Tk) {
                         if (ev_begin[k] < 0) ev_begin[k] = static_cast<int64_t>(events.size());
                         events.push_back(Event<scalar_t>{static_cast<uint16_t>(px - tb.X0),
                                                          static_cast<uint16_t>(py - tb.Y0), alpha,
                                                          vis, Tk});
                       });
        ev_begin[K] = static_cast<int64_t>(events.size());
        for (int64_t k = K - 1; k >= 0; --k)
          if (ev_begin[k] < 0) ev_begin[k] = ev_begin[k + 1];
        for (int64_t p = 0; p < tb.npix; ++p) {
          const double Tf = static_cast<double>(T[p]);
          double bg_g = 0;
          for (int64_t j = 0; j < D; ++j) {
            bg_g += static_cast<double>(bgc[j]) * gout[p * D + j];
            gbg[j] += Tf * gout[p * D + j];
          }
          const int64_t pix = (tb.c * g.H + tb.Y0 + p / tb.tw) * g.W + tb.X0 + p % tb.tw;
          R[p] = Tf * bg_g - static_cast<double>(ga[pix]) * Tf;
        }
        // Back to front over the events, one Gaussian at a time:
        // dL/dalpha_k = T_k f_k.g - (S_k - g_alpha T_final) / (1 - alpha_k).
        double* Rp = R.data();
        const double* gop = gout.data();
        for (int64_t k = K - 1; k >= 0; --k) {
          const Splat<scalar_t>& s = splats[ids[k]];
          const scalar_t* f = fp + ids[k] * D;
          double fd[DC > 0 ? DC : 1];
          double fsum_local[DC > 0 ? DC : 1];
          double* fsum = DC > 0 ? fsum_local : fsum_heap.data();
          for (int64_t j = 0; j < D; ++j) fsum[j] = 0;
          if (DC > 0)
            for (int64_t j = 0; j < D; ++j) fd[j] = static_cast<double>(f[j]);
          double g_mx = 0, g_my = 0, g_a = 0, g_b = 0, g_c = 0, g_o = 0;
          const double a = s.a, b = s.b, c = s.c;
          for (int64_t e = ev_begin[k + 1] - 1; e >= ev_begin[k]; --e) {
            const Event<scalar_t>& ev = events[e];
            const int64_t p = int64_t(ev.ly) * tb.tw + ev.lx;
            const double* gp = gop + p * D;
            const double alpha = static_cast<double>(ev.alpha);
            const double Tk = static_cast<double>(ev.T);
            const double w = alpha * Tk;
            double fg = 0;
            for (int64_t j = 0; j < D; ++j) {
              fg += (DC > 0 ? fd[j] : static_cast<double>(f[j])) * gp[j];
              fsum[j] += w * gp[j];
            }
            if (ev.alpha < a_max) {
              const double d_alpha = Tk * fg - Rp[p] / (1 - alpha);
              const double d_sigma = -alpha * d_alpha;
              const double dx = static_cast<double>(
                  s.mx - (static_cast<scalar_t>(tb.X0 + ev.lx) + half));
              const double dy = static_cast<double>(
                  s.my - (static_cast<scalar_t>(tb.Y0 + ev.ly) + half));
              g_mx += d_sigma * (a * dx + b * dy);
              g_my += d_sigma * (c * dy + b * dx);
              g_a += d_sigma * dx * dx;
              g_b += d_sigma * dx * dy;
              g_c += d_sigma * dy * dy;
              g_o += d_alpha * static_cast<double>(ev.vis);
            }
            Rp[p] += w * fg;
          }
          double* row = pair_grad.get() + (so[ts[t] + k] - row0) * cols;
          row[0] = g_mx;
          row[1] = g_my;
          row[2] = 0.5 * g_a;
          row[3] = g_b;
          row[4] = 0.5 * g_c;
          row[5] = g_o;
          for (int64_t j = 0; j < D; ++j) row[kGradCols + j] = fsum[j];
        }
      }

      // Each Gaussian of the view sums its pairs (stored Gaussian-major) in tile order.
      scalar_t* gm = g_means.data_ptr<scalar_t>();
      scalar_t* gc = g_conics.data_ptr<scalar_t>();
      scalar_t* gf = g_feats.data_ptr<scalar_t>();
      scalar_t* go = g_opac.data_ptr<scalar_t>();
#pragma omp for schedule(static)
      for (int64_t k = view * g.N; k < (view + 1) * g.N; ++k) {
        std::fill(sum.begin(), sum.end(), 0.0);
        for (const double* row = pair_grad.get() + (gs[k] - row0) * cols;
             row < pair_grad.get() + (gs[k + 1] - row0) * cols; row += cols)
          for (int64_t j = 0; j < cols; ++j) sum[j] += row[j];
        gm[2 * k] = static_cast<scalar_t>(sum[0]);
        gm[2 * k + 1] = static_cast<scalar_t>(sum[1]);
        gc[3 * k] = static_cast<scalar_t>(sum[2]);
        gc[3 * k + 1] = static_cast<scalar_t>(sum[3]);
        gc[3 * k + 2] = static_cast<scalar_t>(sum[4]);
        go[k] = static_cast<scalar_t>(sum[5]);
        for (int64_t j = 0; j < D; ++j) gf[k * D + j] = static_cast<scalar_t>(sum[kGradCols + j]);
      }  // (the barrier here keeps the next view from overwriting rows still being read)
    }
  }
  scalar_t* gb = g_bg.data_ptr<scalar_t>();
  for (int64_t c = 0; c < g.C; ++c)
    for (int64_t j = 0; j < D; ++j) {
      double s = 0;
      for (int64_t t = c * g.TT; t < (c + 1) * g.TT; ++t) s += tile_bg[t * D + j];
      gb[c * D + j] = static_cast<scalar_t>(s);
    }
}

// Calls f(std::integral_constant<int, DC>) with DC = D for the common feature counts, else 0.
template <typename F>
void dispatch_features(int64_t D, F&& f) {
  switch (D) {
    case 1: f(std::integral_constant<int, 1>()); break;
    case 3: f(std::integral_constant<int, 3>()); break;
    case 4: f(std::integral_constant<int, 4>()); break;
    default: f(std::integral_constant<int, 0>()); break;
  }
}

void check_inputs(const torch::Tensor& means2d, const torch::Tensor& conics,
                  const torch::Tensor& feats, const torch::Tensor& opac, const torch::Tensor& bg) {
  TORCH_CHECK(means2d.dim() == 3 && means2d.size(2) == 2, "means2d must be [C, N, 2]");
  const int64_t C = means2d.size(0), N = means2d.size(1);
  TORCH_CHECK(conics.sizes() == torch::IntArrayRef({C, N, 3}), "conics must be [C, N, 3]");
  TORCH_CHECK(feats.dim() == 3 && feats.size(0) == C && feats.size(1) == N,
              "features must be [C, N, D]");
  TORCH_CHECK(opac.sizes() == torch::IntArrayRef({C, N}), "opacities must be [C, N]");
  TORCH_CHECK(bg.sizes() == torch::IntArrayRef({C, feats.size(2)}), "background must be [C, D]");
  for (const torch::Tensor* t : {&means2d, &conics, &feats, &opac, &bg}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() &&
                    t->scalar_type() == means2d.scalar_type(),
                "inputs must be contiguous CPU tensors of one floating dtype");
  }
}

void check_bins(const Grid& g, const torch::Tensor& flat_ids, const torch::Tensor& tile_starts,
                const torch::Tensor& tile_counts, const torch::Tensor& gauss_starts,
                const torch::Tensor& slot_of) {
  for (const torch::Tensor* t : {&flat_ids, &tile_starts, &tile_counts, &gauss_starts, &slot_of})
    TORCH_CHECK(t->scalar_type() == torch::kInt64 && t->is_contiguous() && t->dim() == 1,
                "binning tensors must be contiguous int64 vectors (from bin())");
  TORCH_CHECK(tile_counts.numel() == g.C * g.TT && tile_starts.numel() == g.C * g.TT,
              "tile_counts do not match the tile grid");
  TORCH_CHECK(gauss_starts.numel() == g.C * g.N + 1, "gauss_starts do not match the Gaussians");
  TORCH_CHECK(slot_of.numel() == flat_ids.numel(), "slot_of does not match flat_ids");
}

}  // namespace

std::vector<torch::Tensor> bin(torch::Tensor means2d, torch::Tensor radii, torch::Tensor depths,
                               int64_t width, int64_t height, int64_t tile_size) {
  TORCH_CHECK(means2d.dim() == 3 && means2d.size(2) == 2 && means2d.is_contiguous() &&
                  means2d.device().is_cpu() && radii.device().is_cpu() &&
                  depths.device().is_cpu(),
              "means2d must be contiguous [C, N, 2] (CPU tensors)");
  const int64_t C = means2d.size(0), N = means2d.size(1);
  TORCH_CHECK(radii.sizes() == torch::IntArrayRef({C, N, 2}) &&
                  radii.scalar_type() == torch::kInt32 && radii.is_contiguous(),
              "radii must be contiguous int32 [C, N, 2]");
  TORCH_CHECK(depths.sizes() == torch::IntArrayRef({C, N}) &&
                  depths.scalar_type() == torch::kFloat64 && depths.is_contiguous(),
              "depths must be contiguous float64 [C, N]");
  TORCH_CHECK(N < std::numeric_limits<int32_t>::max(), "too many Gaussians per view");
  const Grid g(C, N, width, height, tile_size);
  std::vector<torch::Tensor> res;
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "rasterize_cpu_bin",
                             [&] { res = bin_impl<scalar_t>(means2d, radii, depths, g); });
  return res;
}

std::vector<torch::Tensor> forward(torch::Tensor means2d, torch::Tensor conics,
                                   torch::Tensor feats, torch::Tensor opac, torch::Tensor bg,
                                   torch::Tensor flat_ids, torch::Tensor tile_starts,
                                   torch::Tensor tile_counts, torch::Tensor gauss_starts,
                                   int64_t width, int64_t height, int64_t tile_size) {
  check_inputs(means2d, conics, feats, opac, bg);
  const int64_t C = means2d.size(0), N = means2d.size(1), D = feats.size(2);
  const Grid g(C, N, width, height, tile_size);
  check_bins(g, flat_ids, tile_starts, tile_counts, gauss_starts, flat_ids);
  torch::Tensor img = torch::empty({C, height, width, D}, feats.options());
  torch::Tensor alpha = torch::empty({C, height, width}, feats.options());
  torch::Tensor splats;
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "rasterize_cpu_forward", [&] {
    splats = make_splats<scalar_t>(means2d, conics, opac, gauss_starts.data_ptr<int64_t>(), C * N);
    dispatch_features(D, [&](auto dc) {
      forward_impl<scalar_t, decltype(dc)::value>(
          reinterpret_cast<const Splat<scalar_t>*>(splats.data_ptr<uint8_t>()), feats, bg,
          flat_ids, tile_starts, tile_counts, g, img, alpha);
    });
  });
  return {img, alpha, splats};
}

std::vector<torch::Tensor> backward(torch::Tensor splats, torch::Tensor feats, torch::Tensor bg,
                                    torch::Tensor flat_ids, torch::Tensor tile_starts,
                                    torch::Tensor tile_counts, torch::Tensor gauss_starts,
                                    torch::Tensor slot_of, int64_t width, int64_t height,
                                    int64_t tile_size, torch::Tensor g_img,
                                    torch::Tensor g_alpha) {
  TORCH_CHECK(feats.dim() == 3 && feats.device().is_cpu() && feats.is_contiguous(),
              "features must be contiguous CPU [C, N, D]");
  const int64_t C = feats.size(0), N = feats.size(1), D = feats.size(2);
  TORCH_CHECK(bg.sizes() == torch::IntArrayRef({C, D}) && bg.is_contiguous() &&
                  bg.scalar_type() == feats.scalar_type(),
              "background must be contiguous [C, D] of the features' dtype");
  const Grid g(C, N, width, height, tile_size);
  check_bins(g, flat_ids, tile_starts, tile_counts, gauss_starts, slot_of);
  TORCH_CHECK(g_img.sizes() == torch::IntArrayRef({C, height, width, D}) &&
                  g_img.is_contiguous() && g_img.scalar_type() == feats.scalar_type(),
              "grad of the image must be contiguous [C, H, W, D] of the input dtype");
  TORCH_CHECK(g_alpha.sizes() == torch::IntArrayRef({C, height, width}) &&
                  g_alpha.is_contiguous() && g_alpha.scalar_type() == feats.scalar_type(),
              "grad of alpha must be contiguous [C, H, W] of the input dtype");
  auto opt = feats.options();
  torch::Tensor g_means = torch::empty({C, N, 2}, opt);
  torch::Tensor g_conics = torch::empty({C, N, 3}, opt);
  torch::Tensor g_feats = torch::empty_like(feats);
  torch::Tensor g_opac = torch::empty({C, N}, opt);
  torch::Tensor g_bg = torch::empty_like(bg);
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "rasterize_cpu_backward", [&] {
    TORCH_CHECK(splats.scalar_type() == torch::kUInt8 && splats.is_contiguous() &&
                    splats.numel() == C * N * int64_t(sizeof(Splat<scalar_t>)),
                "splats must be the forward pass's byte tensor for these inputs");
    dispatch_features(D, [&](auto dc) {
      backward_impl<scalar_t, decltype(dc)::value>(
          reinterpret_cast<const Splat<scalar_t>*>(splats.data_ptr<uint8_t>()), feats, bg,
          flat_ids, tile_starts, tile_counts, gauss_starts, slot_of, g, g_img, g_alpha,
          g_means, g_conics, g_feats, g_opac, g_bg);
    });
  });
  return {g_means, g_conics, g_feats, g_opac, g_bg};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "Fused CPU tile rasterizer (gsplat's compositing rules), forward and backward";
  m.def("bin", &bin, "Gaussian-tile pairs sorted by (view, tile, depth, index)");
  m.def("forward", &forward,
        "Composite image [C,H,W,D] and alpha [C,H,W] (and the per-Gaussian data for backward)");
  m.def("backward", &backward, "Gradients for means2d, conics, features, opacities, background");
}
