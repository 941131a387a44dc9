"""The compiled inner loops of :func:`directfusion.slam.align.align`: one pass over a level's points.

One Gauss-Newton iteration of a level is, per point, a warp, one or two bilinear lookups, a
residual, a robust weight and its share of the normal equations: a few dozen flops on a few
thousand points. Written as numpy array operations it was ~55 calls with a temporary each, and
the calls, not the arithmetic, cost the time; here it is one loop (:func:`photometric_system`) and,
on the levels with the geometric term, a second one (:func:`geometric_system`).

Everything a point computes is float64 (the inputs are float32 arrays): the sums of the normal
equations over thousands of points are not rounded to float32 on the way.

Bilinear sampling follows ``cv2.remap(..., INTER_LINEAR, BORDER_CONSTANT, NaN)`` exactly in what
is valid: pixel centres at integers, NaN when the 2x2 footprint leaves the image (``x >= W - 1``
included, as OpenCV reads the right-hand pixel there even at weight 0), and a NaN pixel in the
footprint makes the sample NaN. NaN then marks an invalid point all the way through: it fails
every comparison, and its weight is 0.
"""

from __future__ import annotations

import math

import numpy as np

from directfusion.jit import kernel

__all__ = ["ROBUST_CODES", "bilinear", "photometric_system", "geometric_system", "t_scale2"]

#: robust weighting of :class:`~directfusion.slam.align.AlignOptions` -> the kernels' code
ROBUST_CODES = {"student_t": 0, "huber": 1, "none": 2}

_NAN = math.nan


@kernel
def bilinear(img, x, y):
    """Bilinear sample of ``img`` ``(H, W)`` at ``(x, y)``, NaN outside (module docstring)."""
    h, w = img.shape
    if not (x >= 0.0 and y >= 0.0 and x < w - 1 and y < h - 1):  # NaN coordinates fail too
        return _NAN
    x0 = int(x)
    y0 = int(y)
    a = x - x0
    c = y - y0
    top = img[y0, x0] * (1.0 - a) + img[y0, x0 + 1] * a
    bottom = img[y0 + 1, x0] * (1.0 - a) + img[y0 + 1, x0 + 1] * a
    return top * (1.0 - c) + bottom * c


@kernel
def t_scale2(rr, n, nu):
    """DVO's fixed point for the Student-t scale over the first ``n`` squared residuals ``rr``:
    ``s^2 = mean((nu + 1) r^2 / (nu + r^2 / s^2))``, five steps from the mean square."""
    if n == 0:
        return 1.0
    s2 = 0.0
    for i in range(n):
        s2 += rr[i]
    s2 = max(s2 / n, 1e-10)
    c = (nu + 1.0) / n
    for _ in range(5):
        acc = 0.0
        inv = 1.0 / s2
        for i in range(n):
            acc += rr[i] * c / (rr[i] * inv + nu)
        s2 = max(acc, 1e-10)
    return s2


@kernel
def photometric_system(P, S, M, min_z, image, map_x, map_y, g, b, robust, nu, huber_k, sigma2, u, v, ud, vd, r, HH):
    """The photometric normal equations of one level at one pose.

    Args:
        P: ``(4, N)`` float32 reference points; S: ``(8, N)`` float32 ``[J (6), I_ref, 1]``
            (``KeyframeLevel.system``).
        M: ``(3, 4)`` float64 ``K T_cur_ref[:3]``; points nearer than ``min_z`` are clamped to it.
        image: ``(H, W)`` float32 current level; with ``map_x, map_y`` ``(H, W)`` float32 (not
            empty) it is the recorded level 0, read through the lens at the maps' positions.
        g, b: brightness ``I_cur ~ g I_ref + b``.
        robust: :data:`ROBUST_CODES`; ``nu``, ``huber_k`` its parameters.
        sigma2: robust scale^2, or <= 0 to estimate it from these residuals (the level's first
            iteration: Student-t fixed point, or Huber's 1.4826 median absolute residual).
        u, v: ``(N,)`` float64 out: the warped level pixels; ud, vd: their lens positions (lensed).
        r: ``(N,)`` float64 out: residuals, NaN where invalid.
        HH: ``(9, 9)`` float64 out: ``sum w s s^T`` over the valid points, ``s = [J, I_ref, 1, r]``.

    Returns ``(n_valid, sigma2)``: the valid points and the scale the weights used. With fewer
    than 10 valid points while estimating, HH is not computed (the caller stops the level).
    """
    n = P.shape[1]
    lensed = map_x.shape[0] > 0
    m00, m01, m02, m03 = M[0, 0], M[0, 1], M[0, 2], M[0, 3]
    m10, m11, m12, m13 = M[1, 0], M[1, 1], M[1, 2], M[1, 3]
    m20, m21, m22, m23 = M[2, 0], M[2, 1], M[2, 2], M[2, 3]
    n_valid = 0
    for i in range(n):
        X = np.float64(P[0, i])
        Y = np.float64(P[1, i])
        Z = np.float64(P[2, i])
        z = max(m20 * X + m21 * Y + m22 * Z + m23, min_z)
        ui = (m00 * X + m01 * Y + m02 * Z + m03) / z
        vi = (m10 * X + m11 * Y + m12 * Z + m13) / z
        u[i] = ui
        v[i] = vi
        if lensed:
            xd = bilinear(map_x, ui, vi)
            yd = bilinear(map_y, ui, vi)
            ud[i] = xd
            vd[i] = yd
            s = bilinear(image, xd, yd)
        else:
            s = bilinear(image, ui, vi)
        ri = s - (S[6, i] * g + b)
        r[i] = ri
        if ri == ri:
            n_valid += 1
    if sigma2 <= 0.0:
        if n_valid < 10:
            return n_valid, 1.0
        vals = np.empty(n_valid)
        k = 0
        for i in range(n):
            if r[i] == r[i]:
                vals[k] = abs(r[i]) if robust == 1 else r[i] * r[i]
                k += 1
        if robust == 1:
            s = np.median(vals) * 1.4826
            sigma2 = max(s * s, 1e-10)
        else:
            sigma2 = t_scale2(vals, n_valid, nu)
    inv_s2 = 1.0 / sigma2
    k_huber = huber_k * math.sqrt(sigma2)
    # the 45 sums of the symmetric 9x9 in locals (registers), not in HH: stores to an output array
    # would be reloaded for every point, as the compiler cannot rule out that HH aliases an input
    h00 = h01 = h02 = h03 = h04 = h05 = h06 = h07 = h08 = 0.0
    h11 = h12 = h13 = h14 = h15 = h16 = h17 = h18 = h22 = 0.0
    h23 = h24 = h25 = h26 = h27 = h28 = h33 = h34 = h35 = 0.0
    h36 = h37 = h38 = h44 = h45 = h46 = h47 = h48 = h55 = 0.0
    h56 = h57 = h58 = h66 = h67 = h68 = h77 = h78 = h88 = 0.0
    for i in range(n):
        ri = r[i]
        if ri != ri:
            continue
        if robust == 0:
            w = 1.0 / (ri * ri * inv_s2 + nu)
        elif robust == 1:
            w = 1.0 / max(abs(ri), k_huber)
        else:
            w = 1.0
        s0, s1, s2 = np.float64(S[0, i]), np.float64(S[1, i]), np.float64(S[2, i])
        s3, s4, s5 = np.float64(S[3, i]), np.float64(S[4, i]), np.float64(S[5, i])
        s6, s7, s8 = np.float64(S[6, i]), np.float64(S[7, i]), ri
        w0 = w * s0
        h00 += w0 * s0; h01 += w0 * s1; h02 += w0 * s2; h03 += w0 * s3; h04 += w0 * s4; h05 += w0 * s5; h06 += w0 * s6; h07 += w0 * s7; h08 += w0 * s8
        w1 = w * s1
        h11 += w1 * s1; h12 += w1 * s2; h13 += w1 * s3; h14 += w1 * s4; h15 += w1 * s5; h16 += w1 * s6; h17 += w1 * s7; h18 += w1 * s8
        w2 = w * s2
        h22 += w2 * s2; h23 += w2 * s3; h24 += w2 * s4; h25 += w2 * s5; h26 += w2 * s6; h27 += w2 * s7; h28 += w2 * s8
        w3 = w * s3
        h33 += w3 * s3; h34 += w3 * s4; h35 += w3 * s5; h36 += w3 * s6; h37 += w3 * s7; h38 += w3 * s8
        w4 = w * s4
        h44 += w4 * s4; h45 += w4 * s5; h46 += w4 * s6; h47 += w4 * s7; h48 += w4 * s8
        w5 = w * s5
        h55 += w5 * s5; h56 += w5 * s6; h57 += w5 * s7; h58 += w5 * s8
        w6 = w * s6
        h66 += w6 * s6; h67 += w6 * s7; h68 += w6 * s8
        w7 = w * s7
        h77 += w7 * s7; h78 += w7 * s8
        w8 = w * s8
        h88 += w8 * s8
    sums = (h00, h01, h02, h03, h04, h05, h06, h07, h08, h11, h12, h13,
             h14, h15, h16, h17, h18, h22, h23, h24, h25, h26, h27, h28,
             h33, h34, h35, h36, h37, h38, h44, h45, h46, h47, h48, h55,
             h56, h57, h58, h66, h67, h68, h77, h78, h88)
    k = 0
    for a in range(9):
        for c in range(a, 9):
            HH[a, c] = HH[c, a] = sums[k]
            k += 1
    return n_valid, sigma2


@kernel
def geometric_system(P, M, recompute, u, v, ud, vd, lens_uv, scale, off, depth, map_x, map_y, B, normals, plane_offset,
                     G, nu, sigma2, HH):
    """The point-to-plane normal equations of one level (:class:`directfusion.slam.align._GeoLevel`).

    Args:
        P, M: as :func:`photometric_system`; with ``recompute`` the level pixels are those of
            ``M`` (the depth image's own pose), points nearer than 0.05 m clamped, and not ``u, v``.
        u, v: ``(N,)`` float64 warped level pixels (:func:`photometric_system`'s); ``ud, vd`` their
            lens positions, used for the depth when ``lens_uv`` (level 0, same pose).
        scale, off: level pixel -> level-0 pixel, ``u0 = u scale + off``.
        depth: ``(H0, W0)`` float32 level-0 depth, NaN = invalid; read through the lens when
            ``map_x, map_y`` are not empty.
        B: ``(4, 3)`` float64: rows ``a, b, e`` of ``n' . ray = a u + b v + e`` and ``f = n' . t``,
            per component of the reference normal.
        normals: ``(3, N)`` float32 (NaN = unknown); plane_offset: ``(N,)`` float32 ``n . P``.
        G: ``(6, N)`` float32 ``[n, P x n]``.
        sigma2: robust scale^2, or <= 0 to estimate it (Student-t fixed point, needing >= 20
            points, else inf: no geometric term on this level).
        HH: ``(7, 7)`` float64 out: ``sum w g g^T``, ``g = [n, P x n, r]``, Student-t weights.

    Returns ``(n_ok, sigma2)``: the points with a residual and the scale the weights used
    (inf: HH not computed).
    """
    n = P.shape[1]
    lensed = map_x.shape[0] > 0
    r = np.empty(n)
    n_ok = 0
    for i in range(n):
        if recompute:
            X = np.float64(P[0, i])
            Y = np.float64(P[1, i])
            Z = np.float64(P[2, i])
            zc = max(M[2, 0] * X + M[2, 1] * Y + M[2, 2] * Z + M[2, 3], 0.05)
            ui = (M[0, 0] * X + M[0, 1] * Y + M[0, 2] * Z + M[0, 3]) / zc
            vi = (M[1, 0] * X + M[1, 1] * Y + M[1, 2] * Z + M[1, 3]) / zc
        else:
            ui = u[i]
            vi = v[i]
        u0 = ui * scale + off
        v0 = vi * scale + off
        if lensed:
            if lens_uv:
                xd = ud[i]
                yd = vd[i]
            else:
                xd = bilinear(map_x, u0, v0)
                yd = bilinear(map_y, u0, v0)
            z = bilinear(depth, xd, yd)
        else:
            z = bilinear(depth, u0, v0)
        n0 = np.float64(normals[0, i])
        n1 = np.float64(normals[1, i])
        n2 = np.float64(normals[2, i])
        ca = B[0, 0] * n0 + B[0, 1] * n1 + B[0, 2] * n2
        cb = B[1, 0] * n0 + B[1, 1] * n1 + B[1, 2] * n2
        ce = B[2, 0] * n0 + B[2, 1] * n1 + B[2, 2] * n2
        cf = B[3, 0] * n0 + B[3, 1] * n1 + B[3, 2] * n2
        ri = (ca * ui + cb * vi + ce) * z - cf - plane_offset[i]
        r[i] = ri
        if ri == ri:
            n_ok += 1
    if sigma2 <= 0.0:
        if n_ok < 20:
            return n_ok, math.inf
        rr = np.empty(n_ok)
        k = 0
        for i in range(n):
            if r[i] == r[i]:
                rr[k] = r[i] * r[i]
                k += 1
        sigma2 = t_scale2(rr, n_ok, nu)
    inv_s2 = 1.0 / sigma2
    h00 = h01 = h02 = h03 = h04 = h05 = h06 = h11 = h12 = 0.0
    h13 = h14 = h15 = h16 = h22 = h23 = h24 = h25 = h26 = 0.0
    h33 = h34 = h35 = h36 = h44 = h45 = h46 = h55 = h56 = 0.0
    h66 = 0.0
    for i in range(n):
        ri = r[i]
        if ri != ri:
            continue
        w = 1.0 / (nu + ri * ri * inv_s2)
        s0, s1, s2 = np.float64(G[0, i]), np.float64(G[1, i]), np.float64(G[2, i])
        s3, s4, s5 = np.float64(G[3, i]), np.float64(G[4, i]), np.float64(G[5, i])
        s6 = ri
        w0 = w * s0
        h00 += w0 * s0; h01 += w0 * s1; h02 += w0 * s2; h03 += w0 * s3; h04 += w0 * s4; h05 += w0 * s5; h06 += w0 * s6
        w1 = w * s1
        h11 += w1 * s1; h12 += w1 * s2; h13 += w1 * s3; h14 += w1 * s4; h15 += w1 * s5; h16 += w1 * s6
        w2 = w * s2
        h22 += w2 * s2; h23 += w2 * s3; h24 += w2 * s4; h25 += w2 * s5; h26 += w2 * s6
        w3 = w * s3
        h33 += w3 * s3; h34 += w3 * s4; h35 += w3 * s5; h36 += w3 * s6
        w4 = w * s4
        h44 += w4 * s4; h45 += w4 * s5; h46 += w4 * s6
        w5 = w * s5
        h55 += w5 * s5; h56 += w5 * s6
        w6 = w * s6
        h66 += w6 * s6
    sums = (h00, h01, h02, h03, h04, h05, h06, h11, h12, h13, h14, h15,
             h16, h22, h23, h24, h25, h26, h33, h34, h35, h36, h44, h45,
             h46, h55, h56, h66)
    k = 0
    for a in range(7):
        for c in range(a, 7):
            HH[a, c] = HH[c, a] = sums[k]
            k += 1
    return n_ok, sigma2
