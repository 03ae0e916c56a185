"""Compiled kernels (numba) of :func:`capture.tag_pattern.fit_tag_patterns`: one tag at a time.

The same algorithm as the array code of :mod:`capture.tag_pattern` (which stays the reference:
tests/capture/test_tag_pattern.py checks that both agree), with two savings that do not change
the result beyond 1e-6 px: each tag uses the pixels of its own box (the array code pads every tag to the
largest box of the call), and a pixel evaluates only the cells within 8 blur widths of it
(the others are 0 or 1 to within ``Phi(-5)`` = 2.9e-7 of the contrast), with the normal
distribution from one exponential (Abramowitz & Stegun 7.1.26, within 1e-7).
"""

from __future__ import annotations

import math

import numpy as np

try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None

_EPS = 1e-3          # finite-difference step of a corner coordinate, pixels (as the array code)
_SQRT_HALF = math.sqrt(0.5)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_REACH = 5.0         # blur widths beyond which a cell edge is a step (Phi(-5) = 2.9e-7)


def _homography_source(c, H):
    """H (3, 3) maps the unit square onto the quadrilateral c (4, 2) (Heckbert 1989)."""
    x0, x1, x2, x3 = c[0, 0], c[1, 0], c[2, 0], c[3, 0]
    y0, y1, y2, y3 = c[0, 1], c[1, 1], c[2, 1], c[3, 1]
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    H[0, 0], H[0, 1], H[0, 2] = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    H[1, 0], H[1, 1], H[1, 2] = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    H[2, 0], H[2, 1], H[2, 2] = g, h, 1.0


def _inverse_source(c, G, H):
    """G (3, 3) = inverse of the homography of corners c (H is scratch)."""
    _homography(c, H)
    a, b, cc = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 0], H[1, 1], H[1, 2]
    g, h, i = H[2, 0], H[2, 1], H[2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + cc * C
    G[0, 0], G[1, 0], G[2, 0] = A / det, B / det, C / det
    G[0, 1], G[1, 1], G[2, 1] = -(b * i - cc * h) / det, (a * i - cc * g) / det, -(a * h - b * g) / det
    G[0, 2], G[1, 2], G[2, 2] = (b * f - cc * e) / det, -(a * f - cc * d) / det, (a * e - b * d) / det


def _normal_source(z):
    """Phi(z) and phi(z), the normal distribution and density, from one exponential: Phi by
    Abramowitz & Stegun 7.1.26 (absolute error under 1e-7)."""
    e = math.exp(-0.5 * z * z)
    t = 1.0 / (1.0 + 0.3275911 * abs(z) * _SQRT_HALF)
    tail = 0.5 * t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027
                                                                             + t * 1.061405429)))) * e
    return (1.0 - tail if z >= 0 else tail), e * _INV_SQRT_2PI


def _axis_source(t, s, n, X, Xt, Xs):
    """Cell weights along one axis at tag coordinate t (modules), blur s: X, dX/dt, dX/ds of the
    n + 2 cells in the returned range [lo, hi), and the sum of all cells with its derivatives."""
    lo = max(0, int(math.floor(t - _REACH * s)) + 1)
    hi = min(n + 2, int(math.ceil(t + _REACH * s + 1.0)))
    prev_P = prev_t = prev_s = 0.0
    for i in range(lo, hi + 1):          # cell edge i - 1 for i = lo .. hi
        z = (i - 1.0 - t) / s
        if z > _REACH or z < -_REACH:
            P = 1.0 if z > 0 else 0.0
            d_t = d_s = 0.0
        else:
            P, density = _normal(z)
            d_t = -density / s
            d_s = d_t * z
        if i > lo:
            X[i - 1], Xt[i - 1], Xs[i - 1] = P - prev_P, d_t - prev_t, d_s - prev_s
        prev_P, prev_t, prev_s = P, d_t, d_s
    tot = tot_t = tot_s = 0.0
    sign = 1.0
    for e in (n + 1.0, -1.0):
        z = (e - t) / s
        if z > _REACH or z < -_REACH:
            tot += sign * (1.0 if z > 0 else 0.0)
        else:
            P, density = _normal(z)
            d_t = -density / s
            tot += sign * P
            tot_t += sign * d_t
            tot_s += sign * d_t * z
        sign = -1.0
    return lo, max(lo, hi), tot, tot_t, tot_s


def _axis_value_source(t, s, n, X):
    """As :func:`_axis_source` without the derivatives: X over [lo, hi) and the sum of all cells."""
    lo = max(0, int(math.floor(t - _REACH * s)) + 1)
    hi = min(n + 2, int(math.ceil(t + _REACH * s + 1.0)))
    prev = 0.0
    for i in range(lo, hi + 1):
        z = (i - 1.0 - t) / s
        P = (1.0 if z > 0 else 0.0) if (z > _REACH or z < -_REACH) else _normal(z)[0]
        if i > lo:
            X[i - 1] = P - prev
        prev = P
    tot = 0.0
    sign = 1.0
    for e in (n + 1.0, -1.0):
        z = (e - t) / s
        tot += sign * ((1.0 if z > 0 else 0.0) if (z > _REACH or z < -_REACH) else _normal(z)[0])
        sign = -1.0
    return lo, max(lo, hi), tot


def _pixel_value_source(G, x, y, n, sigma, light, X, Y):
    """The model's S and L at one pixel (no derivatives)."""
    u, v, gu, gv = _coords(G, x, y, n)
    ilo, ihi, Xt = _axis_value(u, max(sigma * gu, 1e-3), n, X)
    jlo, jhi, Yt = _axis_value(v, max(sigma * gv, 1e-3), n, Y)
    L = 0.0
    for i in range(ilo, ihi):
        py = 0.0
        for j in range(jlo, jhi):
            py += light[i, j] * Y[j]
        L += X[i] * py
    return Xt * Yt, L


def _residual_rms_source(c, sigma, lev, light, n, xs, ys, vals, w, m, Gs, H, X, Y, limit):
    """RMS residual over the pixels of weight w; with `limit` > 0, first sets w to 0 where the
    residual exceeds it (and the RMS is then over the others)."""
    _inverse(c, Gs[0], H)
    ssr = sw = 0.0
    for p in range(m):
        if w[p] == 0.0:
            continue
        S, L = _pixel_value(Gs[0], xs[p], ys[p], n, sigma, light, X, Y)
        r = vals[p] - (lev[0] + lev[1] * S + lev[2] * L)
        if limit > 0 and abs(r) > limit:
            w[p] = 0.0
            continue
        ssr += w[p] * r * r
        sw += w[p]
    return math.sqrt(ssr / max(sw, 1.0))


def _coords_source(G, x, y, n):
    """Tag coordinates (u, v) in modules of pixel (x, y) and |grad u|, |grad v|."""
    w0 = G[0, 0] * x + G[0, 1] * y + G[0, 2]
    w1 = G[1, 0] * x + G[1, 1] * y + G[1, 2]
    w2 = G[2, 0] * x + G[2, 1] * y + G[2, 2]
    u, v = w0 / w2, w1 / w2
    gu = n * math.hypot(G[0, 0] - u * G[2, 0], G[0, 1] - u * G[2, 1]) / abs(w2)
    gv = n * math.hypot(G[1, 0] - v * G[2, 0], G[1, 1] - v * G[2, 1]) / abs(w2)
    return n * u, n * v, gu, gv


def _uv_source(G, x, y, n):
    """Tag coordinates (u, v) in modules of pixel (x, y)."""
    w2 = G[2, 0] * x + G[2, 1] * y + G[2, 2]
    return (n * (G[0, 0] * x + G[0, 1] * y + G[0, 2]) / w2,
            n * (G[1, 0] * x + G[1, 1] * y + G[1, 2]) / w2)


def _pixel_source(G, x, y, n, sigma, light, X, Xu, Xs, Y, Yv, Ys):
    """Model terms at one pixel: S, L, u, v and dI/du, dI/dv, dI/dsigma as coefficient pairs
    (for the steps a of S and b of L)."""
    u, v, gu, gv = _coords(G, x, y, n)
    su = max(sigma * gu, 1e-3)
    sv = max(sigma * gv, 1e-3)
    ilo, ihi, Xt, Xt_u, Xt_s = _axis(u, su, n, X, Xu, Xs)
    jlo, jhi, Yt, Yt_v, Yt_s = _axis(v, sv, n, Y, Yv, Ys)
    L = L_u = L_v = L_s = 0.0
    for i in range(ilo, ihi):
        py = py_v = py_s = 0.0
        for j in range(jlo, jhi):
            b = light[i, j]
            py += b * Y[j]
            py_v += b * Yv[j]
            py_s += b * Ys[j]
        L += X[i] * py
        L_u += Xu[i] * py
        L_v += X[i] * py_v
        L_s += Xs[i] * py * gu + X[i] * py_s * gv
    S = Xt * Yt
    return (S, L, u, v, Xt_u * Yt, L_u, Xt * Yt_v, L_v, Xt_s * gu * Yt + Xt * Yt_s * gv, L_s)


def _pass_source(c, sigma, lev, light, n, xs, ys, vals, w, m, Gs, H, X, Xu, Xs, Y, Yv, Ys,
                 N, g, rms_out):
    """One pass over a tag's pixels: the residual RMS (weights w) and the normal equations
    N (12, 12) (upper triangle), g (12,) of a Gauss-Newton step."""
    _inverse(c, Gs[0], H)
    cp = c.copy()
    for k in range(8):
        cp[:, :] = c
        cp[k // 2, k % 2] += _EPS
        _inverse(cp, Gs[k + 1], H)
    N[:, :] = 0.0
    g[:] = 0.0
    J = np.empty(12)
    ssr = sw = 0.0
    for p in range(m):
        if w[p] == 0.0:
            continue
        x, y = xs[p], ys[p]
        S, L, u, v, S_u, L_u, S_v, L_v, S_s, L_s = _pixel(Gs[0], x, y, n, sigma, light,
                                                         X, Xu, Xs, Y, Yv, Ys)
        r = vals[p] - (lev[0] + lev[1] * S + lev[2] * L)
        ssr += w[p] * r * r
        sw += w[p]
        I_u = lev[1] * S_u + lev[2] * L_u
        I_v = lev[1] * S_v + lev[2] * L_v
        for k in range(8):
            up, vp = _uv(Gs[k + 1], x, y, n)
            J[k] = I_u * (up - u) / _EPS + I_v * (vp - v) / _EPS
        J[8] = lev[1] * S_s + lev[2] * L_s
        J[9], J[10], J[11] = 1.0, S, L
        for a in range(12):
            wa = w[p] * J[a]
            g[a] += wa * r
            for b in range(a, 12):
                N[a, b] += wa * J[b]
    rms_out[0] = math.sqrt(ssr / max(sw, 1.0))


def _cholesky_solve_source(N, g):
    """Solve N x = g for a symmetric positive definite N (lower triangle used; overwritten by
    its Cholesky factor), without LAPACK; NaN when N is not positive definite."""
    m = g.shape[0]
    x = g.copy()
    for j in range(m):
        d = N[j, j]
        for k in range(j):
            d -= N[j, k] * N[j, k]
        if not d > 0.0:
            x[:] = np.nan
            return x
        d = math.sqrt(d)
        N[j, j] = d
        for i in range(j + 1, m):
            t = N[i, j]
            for k in range(j):
                t -= N[i, k] * N[j, k]
            N[i, j] = t / d
    for i in range(m):                      # L y = g
        t = x[i]
        for k in range(i):
            t -= N[i, k] * x[k]
        x[i] = t / N[i, i]
    for i in range(m - 1, -1, -1):          # L^T x = y
        t = x[i]
        for k in range(i + 1, m):
            t -= N[k, i] * x[k]
        x[i] = t / N[i, i]
    return x


def _solve_source(N, g, damping):
    """Damped normal equations (upper triangle of N filled) -> the step (12,)."""
    for a in range(12):
        for b in range(a):
            N[a, b] = N[b, a]
    for a in range(12):
        N[a, a] += damping * (N[a, a] + 1e-12)
    return _cholesky_solve(N, g)


def _pixels_source(grey, c, n, max_box, xs, ys, vals, w):
    """The tag's pixels (its box over the quiet zone) within the quiet zone: their count."""
    H = np.empty((3, 3))
    G = np.empty((3, 3))
    _homography(c, H)
    lo_x = lo_y = 1e300
    hi_x = hi_y = -1e300
    for a, b in ((-1.0, -1.0), (n + 1.0, -1.0), (n + 1.0, n + 1.0), (-1.0, n + 1.0)):
        q0 = H[0, 0] * a / n + H[0, 1] * b / n + H[0, 2]
        q1 = H[1, 0] * a / n + H[1, 1] * b / n + H[1, 2]
        q2 = H[2, 0] * a / n + H[2, 1] * b / n + H[2, 2]
        lo_x, hi_x = min(lo_x, q0 / q2), max(hi_x, q0 / q2)
        lo_y, hi_y = min(lo_y, q1 / q2), max(hi_y, q1 / q2)
    x0, y0 = int(math.floor(lo_x)), int(math.floor(lo_y))
    side = min(max_box, max(1, max(int(math.ceil(hi_x)) - x0, int(math.ceil(hi_y)) - y0) + 1))
    _inverse(c, G, H)
    m = 0
    height, width = grey.shape
    for dy in range(side):
        for dx in range(side):
            x, y = x0 + dx, y0 + dy
            if x < 0 or x >= width or y < 0 or y >= height:
                continue
            u, v = _uv(G, float(x), float(y), n)
            if u > -0.9 and u < n + 0.9 and v > -0.9 and v < n + 0.9:
                xs[m], ys[m], vals[m], w[m] = x, y, grey[y, x], 1.0
                m += 1
    return m


def _fit_source(grey, corners, light, sigma0, iterations, tol_px, max_shift_modules, max_box,
                min_contrast, out, sigma_out):
    """Every tag: the Gauss-Newton fit of its pattern (see capture.tag_pattern), into `out`
    (K, 4, 2) and `sigma_out` (K,). Nothing is returned: boxing arrays runs Python code inside
    the call, where a Ctrl-C's KeyboardInterrupt would surface as a SystemError."""
    K = corners.shape[0]
    n = light.shape[1] - 2
    cap = max_box * max_box
    xs, ys, vals, w = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
    Gs, H = np.empty((9, 3, 3)), np.empty((3, 3))
    X, Xu, Xs = np.zeros(n + 2), np.zeros(n + 2), np.zeros(n + 2)
    Y, Yv, Ys = np.zeros(n + 2), np.zeros(n + 2), np.zeros(n + 2)
    N, g, rms = np.empty((12, 12)), np.empty(12), np.empty(1)
    for k in range(K):
        c0 = corners[k]
        out[k] = c0
        sigma_out[k] = np.nan
        m = _pixels(grey, c0, n, max_box, xs, ys, vals, w)
        if m < 12 * n:
            continue
        c = c0.copy()
        sigma = sigma0
        lev = _start_levels(c, sigma, light[k], n, xs, ys, vals, m, Gs, H, X, Y)
        rms0 = -1.0
        for it in range(iterations):
            if it == 3:       # robust pass: pixels far off the model are left out
                now = _residual_rms(c, sigma, lev, light[k], n, xs, ys, vals, w, m, Gs, H, X, Y, -1.0)
                _residual_rms(c, sigma, lev, light[k], n, xs, ys, vals, w, m, Gs, H, X, Y,
                              max(now, 0.5) * 3.0)
            _pass(c, sigma, lev, light[k], n, xs, ys, vals, w, m, Gs, H, X, Xu, Xs,
                  Y, Yv, Ys, N, g, rms)
            if rms0 < 0:
                rms0 = rms[0]
            step = _solve(N, g, 1e-6)
            if not math.isfinite(step[0]):      # a degenerate tag: not kept
                c[0, 0] = np.nan
                break
            move = 0.0
            for a in range(8):
                c[a // 2, a % 2] += step[a]
                move = max(move, abs(step[a]))
            sigma = max(sigma + step[8], 0.15)
            lev[0] += step[9]
            lev[1] += step[10]
            lev[2] += step[11]
            if move < tol_px:
                break
        _accept(c0, c, sigma, lev, light[k], n, xs, ys, vals, w, m, rms0, max_shift_modules,
                min_contrast, Gs, H, X, Y, out, sigma_out, k)


def _start_levels_source(c, sigma, light, n, xs, ys, vals, m, Gs, H, X, Y):
    """Levels (surround, step of the tag, step of the light cells) by linear least squares."""
    _inverse(c, Gs[0], H)
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for p in range(m):
        S, L = _pixel_value(Gs[0], xs[p], ys[p], n, sigma, light, X, Y)
        row = (1.0, S, L)
        for i in range(3):
            b[i] += row[i] * vals[p]
            for j in range(3):
                A[i, j] += row[i] * row[j]
    for i in range(3):
        A[i, i] += 1e-9 * (A[i, i] + 1e-12)
    return _cholesky_solve(A, b)


def _accept_source(c0, c, sigma, lev, light, n, xs, ys, vals, w, m, rms0, max_shift_modules,
                   min_contrast, Gs, H, X, Y, out, sigma_out, k):
    """Keep the fit of tag k when it is finite, near its start, contrasted, not too blurred and
    explains the image at least as well as the start (residual RMS over every pixel)."""
    w[:m] = 1.0
    rms = _residual_rms(c, sigma, lev, light, n, xs, ys, vals, w, m, Gs, H, X, Y, -1.0)
    module = 0.0
    shift = 0.0
    for i in range(4):
        j = (i + 1) % 4
        module += math.hypot(c0[i, 0] - c0[j, 0], c0[i, 1] - c0[j, 1]) / (4.0 * n)
        shift = max(shift, math.hypot(c[i, 0] - c0[i, 0], c[i, 1] - c0[i, 1]))
    finite = True
    for i in range(4):
        finite = finite and math.isfinite(c[i, 0]) and math.isfinite(c[i, 1])
    if (finite and shift <= max_shift_modules * module and abs(lev[2]) >= min_contrast
            and sigma <= 1.5 * module and rms <= rms0):
        out[k] = c
        sigma_out[k] = sigma


if _numba is not None:  # pragma: no branch
    _opts = dict(nogil=True, error_model="numpy", fastmath=True)
    _inline = dict(_opts, inline="always")
    _homography = _numba.njit(**_opts)(_homography_source)
    _inverse = _numba.njit(**_opts)(_inverse_source)
    _normal = _numba.njit(**_inline)(_normal_source)
    _axis = _numba.njit(**_opts)(_axis_source)
    _coords = _numba.njit(**_inline)(_coords_source)
    _uv = _numba.njit(**_inline)(_uv_source)
    _pixel = _numba.njit(**_inline)(_pixel_source)
    _axis_value = _numba.njit(**_opts)(_axis_value_source)
    _pixel_value = _numba.njit(**_inline)(_pixel_value_source)
    _residual_rms = _numba.njit(**_opts)(_residual_rms_source)
    _pass = _numba.njit(**_opts)(_pass_source)
    _cholesky_solve = _numba.njit(**_opts)(_cholesky_solve_source)
    _solve = _numba.njit(**_opts)(_solve_source)
    _pixels = _numba.njit(**_opts)(_pixels_source)
    _start_levels = _numba.njit(**_opts)(_start_levels_source)
    _accept = _numba.njit(**_opts)(_accept_source)
    fit_kernel = _numba.njit(cache=True, **_opts)(_fit_source)
else:  # pragma: no cover
    fit_kernel = None
