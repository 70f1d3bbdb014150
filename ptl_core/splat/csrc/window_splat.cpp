// Additive 2D Gaussian splatting on windows: the forward and backward of ptl_core.splat.raster's
// "windows" renderer, compiled on first use by ptl_core/splat/compiled.py into a plain shared library
// (C ABI, loaded with ctypes; no Python or torch headers).
//
//   out[c, y, x] = sum_i amp[i, c] * exp(-0.5 q_i) * [q_i <= cutoff],
//   q_i = (a dx^2 + c dy^2) + (2 b dy) dx,   (dx, dy) = (x, y) - mean_i      (float32, this order)
//
// Window of Gaussian i (as _window_bins / _window_geometry in raster.py): rounded centre (half to even,
// like torch.round), half-width r = the smallest bin >= half_width + 0.5 (the largest bin if none is),
// clipped to the image; invisible Gaussians are skipped. Inside that window only the pixels near the
// q <= cutoff ellipse are visited (per-row column spans from the conic, for a cutoff raised by a margin
// that covers float32 rounding of q), so the result is that of the whole window while the work follows
// the ellipse's area, not the bin's square (about 6x fewer pixels for 20k Gaussians at 256x192). q is
// computed exactly as the PyTorch reference does, so both make the same cut decisions and differ only by
// exp rounding (2 ulp) and summation order.
//
// All arrays are float32, C-contiguous: means (N, 2) as (x, y), conic (N, 3) as (a, b, c), amps (N, C),
// half_width (N,), out and grad_out (C, H, W). Work is split over `threads` std::threads by chunks of
// Gaussians (no OpenMP: no second runtime beside torch's, no spinning workers on a shared machine).
// Functions return 0, or 2 if a bin is larger than this file supports (nothing is then written); if a
// worker thread cannot be started the work is done on the calling thread.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <memory>
#include <thread>
#include <vector>

namespace {

struct Inputs {
    const float* means;
    const float* conic;
    const float* amps;
    const float* half_width;
    int64_t n, channels, height, width;
    const int32_t* bins;
    int64_t n_bins;
    float cutoff;
};

constexpr int64_t kMaxBin = 128;                  // supported() checks the bins passed in against this
constexpr int64_t kMaxSpan = 2 * kMaxBin + 1;      // longest row of a window
constexpr int64_t kMaxRows = kMaxSpan;
constexpr int64_t kMaxPixels = kMaxSpan * kMaxSpan;
constexpr double kEdge = 1e-3;  // px: spans are widened by this against the double-precision roots' error

// Where Gaussian i is evaluated: rows y0..y1 and, per row, columns from row_span().
struct Footprint {
    int64_t y0, y1, x0, x1;  // the bin window clipped to the image (rows narrowed to the ellipse)
    bool ellipse;            // positive-definite conic: per-row spans; otherwise the whole window
    double a, b, det, qmax, inv_a;  // conic (double) and the widened cutoff the spans are computed for
    float mx, my, ca, cb, cc;
};

// Rounds half to even, as torch.round (std::nearbyint does too, but is a libm call without SSE4.1):
// adding 2^23 to 0 <= x < 2^23 leaves no fraction bits, so the addition rounds; larger floats are integers.
inline float round_even(float x) {
    constexpr float k = 8388608.0f;
    if (!(std::fabs(x) < k)) return x;
    return x >= 0.0f ? (x + k) - k : (x - k) + k;
}

bool footprint(const Inputs& in, int64_t i, Footprint& f) {
    f.mx = in.means[2 * i];
    f.my = in.means[2 * i + 1];
    const float cx = round_even(f.mx), cy = round_even(f.my);
    const float need = in.half_width[i] + 0.5f;
    const float last_x = static_cast<float>(in.width - 1), last_y = static_cast<float>(in.height - 1);
    if (!(cx + need >= 0.0f && cx - need <= last_x && cy + need >= 0.0f && cy - need <= last_y)) {
        return false;  // also false for NaN means or half-widths, which the reference skips too
    }
    int64_t k = 0;  // torch.bucketize(need, bins) clamped to the last bin
    while (k < in.n_bins - 1 && !(need <= static_cast<float>(in.bins[k]))) ++k;
    const double r = in.bins[k];
    const double lo_x = std::max(0.0, double(cx) - r), hi_x = std::min(double(last_x), double(cx) + r);
    const double lo_y = std::max(0.0, double(cy) - r), hi_y = std::min(double(last_y), double(cy) + r);
    if (lo_x > hi_x || lo_y > hi_y) return false;  // a Gaussian larger than the last bin, cut off-image
    f.x0 = static_cast<int64_t>(lo_x);
    f.x1 = static_cast<int64_t>(hi_x);
    f.y0 = static_cast<int64_t>(lo_y);
    f.y1 = static_cast<int64_t>(hi_y);
    f.ca = in.conic[3 * i];
    f.cb = in.conic[3 * i + 1];
    f.cc = in.conic[3 * i + 2];
    f.a = f.ca;
    f.b = f.cb;
    const double c = f.cc;
    f.det = f.a * c - f.b * f.b;
    f.ellipse = f.a > 0.0 && c > 0.0 && f.det > 0.0 && std::isfinite(f.det);
    if (f.ellipse) {
        // float32 q can exceed the exact value by a few ulps of its terms (at most about R^2 (|a| + |c| +
        // 2|b|) inside the window); 1e-5 of that is ~40x the rounding, so no pixel the reference keeps is
        // missed.
        const double R = r + 1.0;
        f.qmax = in.cutoff + 1e-5 * R * R * (std::fabs(f.a) + std::fabs(c) + 2.0 * std::fabs(f.b));
        f.inv_a = 1.0 / f.a;
        const double ey = std::sqrt(f.qmax * f.a / f.det);  // the ellipse's y half-extent
        f.y0 = static_cast<int64_t>(std::max(double(f.y0), std::ceil(f.my - ey - kEdge)));
        f.y1 = static_cast<int64_t>(std::min(double(f.y1), std::floor(f.my + ey + kEdge)));
    }
    return f.y0 <= f.y1;
}

// Columns [x0, x1] of row offset dy that can hold q <= cutoff; false if none.
inline bool row_span(const Footprint& f, float dy, int64_t& x0, int64_t& x1) {
    if (!f.ellipse) {
        x0 = f.x0;
        x1 = f.x1;
        return true;
    }
    const double d = double(dy);
    const double disc = f.a * f.qmax - f.det * d * d;  // roots of a dx^2 + 2 b d dx + c d^2 = qmax
    if (disc < 0.0) return false;
    const double s = std::sqrt(disc), mid = -f.b * d;
    // Clamped into the window first, so that both are >= 0 and truncation is floor (no libm call).
    const double lo = std::max(double(f.mx) + (mid - s) * f.inv_a - kEdge, double(f.x0));
    const double hi = std::min(double(f.mx) + (mid + s) * f.inv_a + kEdge, double(f.x1));
    if (!(lo <= hi)) return false;
    x0 = static_cast<int64_t>(lo);
    x0 += double(x0) < lo;  // ceil
    x1 = static_cast<int64_t>(hi);
    return x0 <= x1;
}

// exp(x) for float32: Cody-Waite range reduction and Cephes' degree-6 polynomial, within 1 ulp of the
// exact value on [-87, 88] (measured against double exp; torch's own vectorised expf is also a 1-ulp one).
// Unlike std::exp it auto-vectorises (SSE2 is the x86-64 baseline), which makes the pixel loop fast.
inline float exp_f32(float x) {
    x = x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x);
    const float t = x * 1.44269504088896341f + 12582912.0f;  // 1.5 * 2^23: rounds x / ln 2 into the low bits
    const float n = t - 12582912.0f;
    int32_t bits;
    std::memcpy(&bits, &t, sizeof bits);
    const int32_t ni = bits - 0x4B400000;
    float r = x - n * 0.693359375f;  // ln 2 in two parts; n * 0.693359375 is exact
    r = r - n * -2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * (r * r) + r + 1.0f;
    const int32_t sbits = (ni + 127) << 23;
    float scale;
    std::memcpy(&scale, &sbits, sizeof scale);
    return p * scale;
}

// The rows of one Gaussian's footprint and its pixels' dx and weight g, contiguous (one vector loop).
struct Workspace {
    struct Row {
        int64_t y, x0, len, off;
        float dy;
    };
    std::unique_ptr<Row[]> rows{new Row[kMaxRows]};  // not zeroed: fill() writes before anything reads
    std::unique_ptr<float[]> g{new float[kMaxPixels]}, dx{new float[kMaxPixels]};
    int64_t n_rows = 0;

    // Fills rows[0, n_rows), dx and g = exp(-0.5 q) [q <= cutoff]; returns the number of pixels.
    int64_t fill(const Footprint& f, float cutoff) {
        n_rows = 0;
        int64_t total = 0;
        for (int64_t y = f.y0; y <= f.y1; ++y) {
            const float dy = static_cast<float>(y) - f.my;
            int64_t x0, x1;
            if (!row_span(f, dy, x0, x1)) continue;
            const int64_t len = x1 - x0 + 1;
            rows[n_rows++] = {y, x0, len, total, dy};
            // q exactly as the PyTorch reference computes it: (a dx^2 + c dy^2) + (2 b dy) dx
            const float cdy2 = f.cc * (dy * dy), bdy = (2.0f * f.cb) * dy, mx = f.mx, ca = f.ca;
            const float fx0 = static_cast<float>(x0);  // pixel x = fx0 + k exactly (well below 2^24)
            float* qs = g.get() + total;
            float* ds = dx.get() + total;
            for (int32_t k = 0; k < static_cast<int32_t>(len); ++k) {  // int32 k: vectorisable conversion
                const float d = (fx0 + static_cast<float>(k)) - mx;
                ds[k] = d;
                qs[k] = (ca * (d * d) + cdy2) + bdy * d;
            }
            total += len;
        }
        float* gs = g.get();
        if (f.ellipse) {  // q is finite here
            for (int64_t k = 0; k < total; ++k) {
                const float q = gs[k], e = exp_f32(-0.5f * q);
                gs[k] = q > cutoff ? 0.0f : e;
            }
        } else {  // any conic: NaN q gives NaN, as the reference's exp(-q/2) * mask
            for (int64_t k = 0; k < total; ++k) gs[k] = gs[k] > cutoff ? 0.0f : std::exp(-0.5f * gs[k]);
        }
        return total;
    }
};

void forward_range(const Inputs& in, int64_t begin, int64_t end, float* out, Workspace& ws) {
    const int64_t hw = in.height * in.width;
    Footprint f;
    for (int64_t i = begin; i < end; ++i) {
        if (!footprint(in, i, f)) continue;
        ws.fill(f, in.cutoff);
        const float* amp = in.amps + i * in.channels;
        for (int64_t r = 0; r < ws.n_rows; ++r) {
            const auto& row = ws.rows[r];
            const float* g = ws.g.get() + row.off;
            float* dst0 = out + row.y * in.width + row.x0;
            for (int64_t ch = 0; ch < in.channels; ++ch) {
                const float av = amp[ch];
                float* dst = dst0 + ch * hw;
                for (int64_t k = 0; k < row.len; ++k) dst[k] += av * g[k];
            }
        }
    }
}

void backward_range(const Inputs& in, const float* grad_out, int64_t begin, int64_t end, float* grad_means,
                    float* grad_conic, float* grad_amps, Workspace& ws) {
    const int64_t hw = in.height * in.width, nc = in.channels;
    std::vector<float> dg_buf(kMaxSpan);
    float* dg = dg_buf.data();
    std::vector<double> ga(static_cast<size_t>(nc));
    Footprint f;
    for (int64_t i = begin; i < end; ++i) {
        std::fill(ga.begin(), ga.end(), 0.0);
        double sxx = 0, sxy = 0, syy = 0, sx = 0, sy = 0, a = 0, b = 0, c = 0;
        const float* amp = in.amps + i * nc;
        if (footprint(in, i, f)) {  // an invisible Gaussian's gradients are all zero
            a = f.ca;
            b = f.cb;
            c = f.cc;
            ws.fill(f, in.cutoff);
            for (int64_t r = 0; r < ws.n_rows; ++r) {
                const auto& row = ws.rows[r];
                const float* g = ws.g.get() + row.off;
                const float* dxs = ws.dx.get() + row.off;
                const float* src0 = grad_out + row.y * in.width + row.x0;
                const int64_t len = row.len;
                std::fill(dg, dg + len, 0.0f);
                for (int64_t ch = 0; ch < nc; ++ch) {  // dL/damp and dL/dg = sum_c G_c amp_c
                    const float* src = src0 + ch * hw;
                    const float av = amp[ch];
                    float acc = 0.0f;
                    for (int64_t k = 0; k < len; ++k) {
                        acc += src[k] * g[k];
                        dg[k] += src[k] * av;
                    }
                    ga[ch] += acc;
                }
                float u0 = 0.0f, u1 = 0.0f, u2 = 0.0f;  // this row's sums of u, u dx, u dx^2; u = dL/dq
                for (int64_t k = 0; k < len; ++k) {
                    const float u = (-0.5f * g[k]) * dg[k], dx = dxs[k];
                    u0 += u;
                    u1 += u * dx;
                    u2 += u * dx * dx;
                }
                const double d = row.dy;
                sxx += u2;
                sx += u1;
                sxy += d * u1;
                sy += d * u0;
                syy += d * d * u0;
            }
        }
        for (int64_t ch = 0; ch < nc; ++ch) grad_amps[i * nc + ch] = static_cast<float>(ga[ch]);
        grad_conic[3 * i] = static_cast<float>(sxx);
        grad_conic[3 * i + 1] = static_cast<float>(2.0 * sxy);
        grad_conic[3 * i + 2] = static_cast<float>(syy);
        grad_means[2 * i] = static_cast<float>(-2.0 * (a * sx + b * sy));
        grad_means[2 * i + 1] = static_cast<float>(-2.0 * (b * sx + c * sy));
    }
}

// Runs body(worker, begin, end) over [0, n) in chunks on `threads` threads (the caller is worker 0).
template <class Body>
bool parallel_chunks(int64_t n, int64_t threads, Body body) {
    constexpr int64_t kChunk = 256;
    threads = std::max<int64_t>(1, std::min<int64_t>(threads, (n + kChunk - 1) / kChunk));
    std::atomic<int64_t> next{0};
    auto work = [&](int64_t worker) {
        for (int64_t s; (s = next.fetch_add(kChunk)) < n;) body(worker, s, std::min(n, s + kChunk));
    };
    std::vector<std::thread> pool;
    try {
        for (int64_t t = 1; t < threads; ++t) pool.emplace_back(work, t);
    } catch (const std::exception&) {
        next.store(n);  // stop the started ones before they take work; the caller reruns single-threaded
        for (auto& th : pool) th.join();
        return false;
    }
    work(0);
    for (auto& th : pool) th.join();
    return true;
}

bool supported(const Inputs& in) {
    for (int64_t k = 0; k < in.n_bins; ++k) {
        if (in.bins[k] < 0 || in.bins[k] > kMaxBin) return false;
    }
    return in.n_bins > 0;
}

}  // namespace

extern "C" {

int ptl_splat_abi_version() { return 1; }

// out (C, H, W) is overwritten. Returns 0, or 2 if a bin is larger than this library supports.
int ptl_splat_forward(const float* means, const float* conic, const float* amps, const float* half_width,
                      int64_t n, int64_t channels, int64_t height, int64_t width, const int32_t* bins,
                      int64_t n_bins, float cutoff, int64_t threads, float* out) {
    const Inputs in{means, conic, amps, half_width, n, channels, height, width, bins, n_bins, cutoff};
    if (!supported(in)) return 2;
    const int64_t size = channels * height * width;
    std::fill(out, out + size, 0.0f);
    if (threads <= 1 || n < 1024) {
        Workspace ws;
        forward_range(in, 0, n, out, ws);
        return 0;
    }
    // Each extra worker accumulates into its own image, summed at the end (no atomics in the hot loop).
    std::vector<std::vector<float>> images(static_cast<size_t>(threads));
    std::vector<Workspace> spaces(static_cast<size_t>(threads));
    auto body = [&](int64_t worker, int64_t s, int64_t e) {
        float* dst = out;
        if (worker > 0) {
            auto& buf = images[static_cast<size_t>(worker)];
            if (buf.empty()) buf.assign(static_cast<size_t>(size), 0.0f);
            dst = buf.data();
        }
        forward_range(in, s, e, dst, spaces[static_cast<size_t>(worker)]);
    };
    if (!parallel_chunks(n, threads, body)) {  // no thread could be started: do it all here
        std::fill(out, out + size, 0.0f);
        forward_range(in, 0, n, out, spaces[0]);
        return 0;
    }
    for (const auto& buf : images) {
        if (buf.empty()) continue;
        for (int64_t k = 0; k < size; ++k) out[k] += buf[static_cast<size_t>(k)];
    }
    return 0;
}

// grad_means (N, 2), grad_conic (N, 3), grad_amps (N, C) are overwritten. Returns as ptl_splat_forward.
int ptl_splat_backward(const float* means, const float* conic, const float* amps, const float* half_width,
                       int64_t n, int64_t channels, int64_t height, int64_t width, const int32_t* bins,
                       int64_t n_bins, float cutoff, int64_t threads, const float* grad_out,
                       float* grad_means, float* grad_conic, float* grad_amps) {
    const Inputs in{means, conic, amps, half_width, n, channels, height, width, bins, n_bins, cutoff};
    if (!supported(in)) return 2;
    threads = std::max<int64_t>(1, n < 1024 ? 1 : threads);
    std::vector<Workspace> spaces(static_cast<size_t>(threads));
    auto body = [&](int64_t worker, int64_t s, int64_t e) {
        backward_range(in, grad_out, s, e, grad_means, grad_conic, grad_amps, spaces[static_cast<size_t>(worker)]);
    };
    if (threads == 1 || !parallel_chunks(n, threads, body)) {
        backward_range(in, grad_out, 0, n, grad_means, grad_conic, grad_amps, spaces[0]);
    }
    return 0;
}

}  // extern "C"
