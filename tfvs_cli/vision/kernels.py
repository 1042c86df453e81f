"""Compiled per-dot kernels of the dot renderer and detector (numba, via :mod:`tfvs_cli.jit`).

Each kernel is a loop version of a numpy twin that stays the reference (tests compare them to
1e-10); callers dispatch on :func:`tfvs_cli.jit.available`:

* :func:`coverage_kernel` (:func:`coverage_all_kernel`: every disc in one call): the pixel
  coverage of one ellipse on its bounding box, twin of
  :func:`tfvs_cli.vision.render._coverage_supersample_numpy` (equal: the kernel skips only
  sub-samples whose sign is certain);
* :func:`composite_windows_kernel`: the discs composited in the render windows, twin of the
  numpy loop of :func:`tfvs_cli.vision.render._blurred_dots_windowed`;
* :func:`quantize_kernel`, :func:`quantize_patched_kernel`: ``rint(B + s N)`` clipped to
  8 bits, the frame alone or with its patches in one call, twins of
  :func:`tfvs_cli.vision.render._quantize_numpy` (the noise field N itself is
  ``cv2.randn``'s, :func:`tfvs_cli.vision.render.sensor_noise`);
* :func:`composite_faces_kernel`: the textured faces composited far to near per pixel, twin of
  :func:`tfvs_cli.vision.render._composite_faces_numpy` (the full-frame numpy passes of the
  textured renderer);
* :func:`histogram_kernel` and :func:`otsu_kernel`: the grey-level histogram and Otsu's
  threshold, twins ``cv2.calcHist`` and :func:`tfvs_cli.vision.blobs._otsu_numpy` (both equal
  ``cv2.threshold``'s, tested);
* :func:`component_stats_kernel` (statistics of OpenCV's labels), :func:`label_kernel`
  (labels of a window), :func:`outer_perimeter_kernel`, :func:`dilate_kernel` and
  :func:`moments_kernel` (a blob's intensity-weighted centroid and second moments), gathered
  per region by :func:`measure_blobs_kernel` and per set of windows by
  :func:`measure_windows_kernel`: twins ``cv2.connectedComponentsWithStats``,
  ``cv2.findContours`` + ``cv2.arcLength``, ``cv2.dilate`` and
  :func:`tfvs_cli.vision.blobs._moments_numpy`, in the loop of
  :func:`tfvs_cli.vision.blobs._measure_components`.

The numpy twins vectorise over a few hundred pixels per dot, so their cost is Python overhead
(about 0.1 ms per dot); the loops do the same arithmetic in the same order (no fastmath), so
their results are equal to the twins' (labels, perimeters, dilations, coverages, images bit
for bit) or within a few ulps (the moments' sums are taken in another order).
"""

from __future__ import annotations

import numpy as np

from tfvs_cli import jit


@jit.kernel
def coverage_kernel(M00, M01, M11, x0u, x0v, u0, u1, v0, v1, samples):
    """Coverage of the ellipse ``M00 du^2 + 2 M01 du dv + M11 dv^2 <= 1`` (offsets from the
    centre ``(x0u, x0v)``, px) on pixels ``u0 .. u1``, ``v0 .. v1``; ``samples^2``
    sub-samples on the rim pixels. Returns an array of shape ``(v1 - v0 + 1, u1 - u0 + 1)``.
    """
    h, w = v1 - v0 + 1, u1 - u0 + 1
    # corner classification: F < 0 at the (h + 1) x (w + 1) pixel corners
    inside = np.empty((h + 1, w + 1), np.bool_)
    for r in range(h + 1):
        dv = (v0 + r) - 0.5 - x0v
        for c in range(w + 1):
            du = (u0 + c) - 0.5 - x0u
            inside[r, c] = M00 * du * du + 2.0 * M01 * du * dv + M11 * dv * dv - 1.0 < 0.0
    cov = np.zeros((h, w))
    offs = np.empty(samples)
    for s in range(samples):
        offs[s] = (s + 0.5) / samples - 0.5
    n_tot = samples * samples
    # Sub-samples whose sign is certain are not evaluated: the twin evaluates every one, and
    # F computed in float64 is off by at most ~1e-15 (1 + T), T the largest sum of |terms|
    # on the box, so a bound beyond delta = 1e-9 (1 + T) from 0 decides the sign alike.
    U = max(abs(u0 - 0.5 - x0u), abs(u1 + 0.5 - x0u))
    V = max(abs(v0 - 0.5 - x0v), abs(v1 + 0.5 - x0v))
    delta = 1e-9 * (1.0 + M00 * U * U + 2.0 * abs(M01) * U * V + M11 * V * V)
    omax = 0.5 - 0.5 / samples  # largest |sub-sample offset| from the pixel centre
    for r in range(h):
        pv = (v0 + r) - 0.5 - x0v + 0.5
        for c in range(w):
            n_in = (int(inside[r, c]) + int(inside[r + 1, c]) + int(inside[r, c + 1])
                    + int(inside[r + 1, c + 1]))
            if n_in == 4:
                cov[r, c] = 1.0
                continue
            pu = (u0 + c) - 0.5 - x0u + 0.5
            if n_in == 0:
                Fp = M00 * pu * pu + 2.0 * M01 * pu * pv + M11 * pv * pv - 1.0
                gu = M00 * pu + M01 * pv
                gv = M01 * pu + M11 * pv
                g1 = abs(gu) + abs(gv)  # >= hypot(gu, gv): far pixels skip the hypot
                if abs(Fp) > 1.500001 * (2.0 * g1 + 1e-12):
                    continue
                if not abs(Fp) / (2.0 * np.hypot(gu, gv) + 1e-12) < 1.5:
                    continue
                # F(p + d) >= F(p) - 2 (|gu| + |gv|) max|d| (M is positive definite): no
                # sub-sample inside
                if Fp - 2.0 * g1 * omax > 2.0 * delta:
                    continue
            k = 0
            su_lo, su_hi = pu + offs[0], pu + offs[samples - 1]
            for a in range(samples):
                sv = pv + offs[a]
                # F is convex along the row: inside at both ends (with margin) is inside
                # throughout; outside at its lowest point is outside throughout
                if (M00 * su_lo * su_lo + 2.0 * M01 * su_lo * sv + M11 * sv * sv - 1.0
                        < -2.0 * delta
                        and M00 * su_hi * su_hi + 2.0 * M01 * su_hi * sv + M11 * sv * sv - 1.0
                        < -2.0 * delta):
                    k += samples
                    continue
                s_min = min(max(-M01 * sv / M00, su_lo), su_hi)
                if M00 * s_min * s_min + 2.0 * M01 * s_min * sv + M11 * sv * sv - 1.0 \
                        > 2.0 * delta:
                    continue
                for b in range(samples):
                    su = pu + offs[b]
                    if M00 * su * su + 2.0 * M01 * su * sv + M11 * sv * sv - 1.0 < 0.0:
                        k += 1
            cov[r, c] = k / n_tot
    return cov


@jit.kernel
def coverage_all_kernel(M, x0, boxes, samples):
    """:func:`coverage_kernel` of ``n`` ellipses in one call: ellipse ``k`` has
    ``M[k] = (M00, M01, M11)``, centre ``x0[k]`` and box ``boxes[k] = (u0, u1, v0, v1)``;
    the coverages are returned one after the other (row-major) in one float64 buffer."""
    n = M.shape[0]
    total = 0
    for k in range(n):
        total += (boxes[k, 1] - boxes[k, 0] + 1) * (boxes[k, 3] - boxes[k, 2] + 1)
    out = np.empty(total)
    o = 0
    for k in range(n):
        cov = coverage_kernel(M[k, 0], M[k, 1], M[k, 2], x0[k, 0], x0[k, 1], boxes[k, 0],
                              boxes[k, 1], boxes[k, 2], boxes[k, 3], samples)
        out[o:o + cov.size] = cov.ravel()
        o += cov.size
    return out


@jit.kernel
def moments_kernel(img, labels, lab, win, ring_disc, x0, y0, bg_default, sign, binary):
    """Weighted moments of blob ``lab`` in a ROI (arrays (h, w), top-left pixel ``(x0, y0)``).

    ``img`` holds the grey levels (uint8), ``labels`` the component labels, ``win`` and
    ``ring_disc`` the blob's mask dilated by the window margin and by the ring's outer
    radius (nonzero inside). Other components are left out. The weights are
    ``sign (bg - img)`` on the window, with ``bg`` the median of ``img`` on the ring (the
    ring disc outside the window, ``bg_default`` if empty), or the blob's own mask if
    ``binary``. Returns ``(tot, cu, cv, Suu, Suv, Svv)``; ``tot <= 0`` means no weight.
    """
    h, w = img.shape
    wmask = np.zeros((h, w), np.bool_)
    counts = np.zeros(256, np.int64)
    n = 0
    for r in range(h):
        for c in range(w):
            lv = labels[r, c]
            if binary:
                wmask[r, c] = lv == lab
                continue
            other = lv > 0 and lv != lab
            inside = win[r, c] != 0
            wmask[r, c] = inside and not other
            if ring_disc[r, c] != 0 and not inside and not other:
                counts[img[r, c]] += 1
                n += 1
    bg = bg_default
    if not binary and n > 0:  # the median of integer levels: the middle one, or the mean of two
        lo, hi = (n - 1) // 2, n // 2
        a, b, seen = -1, -1, 0
        for level in range(256):
            seen += counts[level]
            if a < 0 and seen > lo:
                a = level
            if seen > hi:
                b = level
                break
        bg = 0.5 * (a + b)
    tot, su, sv = 0.0, 0.0, 0.0
    for r in range(h):
        for c in range(w):
            if wmask[r, c]:
                wt = 1.0 if binary else sign * (bg - img[r, c])
                tot += wt
                su += wt * (x0 + c)
                sv += wt * (y0 + r)
    if tot <= 0.0:
        return tot, 0.0, 0.0, 0.0, 0.0, 0.0
    cu, cv = su / tot, sv / tot
    suu, suv, svv = 0.0, 0.0, 0.0
    for r in range(h):
        dv = (y0 + r) - cv
        for c in range(w):
            if wmask[r, c]:
                wt = 1.0 if binary else sign * (bg - img[r, c])
                du = (x0 + c) - cu
                suu += wt * du * du
                suv += wt * du * dv
                svv += wt * dv * dv
    return tot, cu, cv, suu / tot, suv / tot, svv / tot


@jit.kernel
def quantize_kernel(B, N, s, out):
    """``out = clip(rint(B + s * N), 0, 255)`` as uint8, in float32 like the twin."""
    h, w = B.shape
    for r in range(h):
        for c in range(w):
            x = np.rint(B[r, c] + s * N[r, c])
            out[r, c] = np.uint8(min(max(x, 0.0), 255.0))  # branch-free: vectorised
    return out


@jit.kernel
def otsu_kernel(hist, eps):
    """Otsu's threshold (grey level) of the int64 histogram ``hist`` (256,), as OpenCV's
    ``getThreshVal_Otsu_8u`` computes it; ``eps`` is FLT_EPSILON."""
    n = 0
    for i in range(256):
        n += hist[i]
    scale = 1.0 / n
    mu = 0.0
    for i in range(256):
        mu += i * float(hist[i])
    mu *= scale
    mu1, q1, max_sigma, max_val = 0.0, 0.0, 0.0, 0
    for i in range(256):
        p_i = hist[i] * scale
        mu1 *= q1
        q1 += p_i
        q2 = 1.0 - q1
        if min(q1, q2) < eps or max(q1, q2) > 1.0 - eps:
            continue
        mu1 = (mu1 + i * p_i) / q1
        mu2 = (mu - q1 * mu1) / q2
        sigma = q1 * q2 * (mu1 - mu2) * (mu1 - mu2)
        if sigma > max_sigma:
            max_sigma, max_val = sigma, i
    return max_val


@jit.kernel
def composite_faces_kernel(abc32, colors, alphas, background, min_depth):
    """Faces composited far to near per pixel (float32 like the twin): face ``f`` has
    inverse depth ``abc32[f] . (u, v, 1)`` (1/m) and counts where ``0 < w`` and
    ``w min_depth < 1``; ``colors``, ``alphas`` (F, H, W) are its warped texture and
    coverage. Ties in depth go to the lower index, as in the twin."""
    F, h, w = colors.shape
    img = np.empty((h, w), np.float32)
    inv = np.empty(F, np.float32)
    alpha = np.empty(F, np.float32)
    rank = np.empty(F, np.int64)
    for r in range(h):
        vf = np.float32(r)
        for c in range(w):
            uf = np.float32(c)
            for f in range(F):
                wf = abc32[f, 0] * uf + abc32[f, 1] * vf + abc32[f, 2]
                a = alphas[f, r, c]
                if not (wf > 0 and wf * min_depth < 1.0):
                    a = np.float32(0.0)
                alpha[f] = a
                inv[f] = wf if a > 0 else -np.inf
            for i in range(F):
                k = 0
                for j in range(F):
                    if j != i and (inv[j] > inv[i] or (inv[j] == inv[i] and j < i)):
                        k += 1
                rank[i] = k
            x = background
            for k in range(F - 1, -1, -1):
                for i in range(F):
                    if rank[i] == k:
                        x = x + alpha[i] * (colors[i, r, c] - x)
            img[r, c] = x
    return img


@jit.kernel
def histogram_kernel(img):
    """The 256-bin histogram (int64) of a C-contiguous uint8 image (H, W), as
    ``cv2.calcHist`` counts it.

    Eight interleaved partial histograms break the store-to-load dependency of repeated grey
    levels (a noisy white background is half 255s): 0.11 ms at 640 x 480, 0.13 with four.
    """
    f = img.reshape(-1)
    n = f.size
    part = np.zeros((8, 256), np.int64)
    i = 0
    while i + 8 <= n:
        for k in range(8):
            part[k, f[i + k]] += 1
        i += 8
    while i < n:
        part[0, f[i]] += 1
        i += 1
    hist = np.zeros(256, np.int64)
    for k in range(8):
        for v in range(256):
            hist[v] += part[k, v]
    return hist


@jit.kernel
def component_stats_kernel(labels, n):
    """Statistics of the components ``1 .. n - 1`` of an int32 label image (H, W), as
    ``cv2.connectedComponentsWithStats`` computes them (7x slower there: measured 2.5 ms vs
    0.27 ms for ``cv2.connectedComponents`` at 640 x 480).

    Returns int64 ``stats`` (n, 7): ``x, y, w, h, area`` (OpenCV's columns) and the sums of
    the pixels' columns and rows (the binary centroid is their ratio to the area, as OpenCV
    divides its integer sums); row 0, the background, is not counted.
    """
    h, w = labels.shape
    stats = np.zeros((n, 7), np.int64)
    for k in range(1, n):
        stats[k, 0], stats[k, 1], stats[k, 2], stats[k, 3] = w, h, -1, -1
    for r in range(h):
        for c in range(w):
            k = labels[r, c]
            if k == 0:
                continue
            stats[k, 0] = min(stats[k, 0], c)
            stats[k, 1] = min(stats[k, 1], r)
            stats[k, 2] = max(stats[k, 2], c)
            stats[k, 3] = max(stats[k, 3], r)
            stats[k, 4] += 1
            stats[k, 5] += c
            stats[k, 6] += r
    for k in range(1, n):
        stats[k, 2] = stats[k, 2] - stats[k, 0] + 1
        stats[k, 3] = stats[k, 3] - stats[k, 1] + 1
    return stats


@jit.kernel
def _root(parent, q):
    """Root of ``q`` in the union-find forest ``parent``, halving the path on the way."""
    while parent[q] != q:
        parent[q] = parent[parent[q]]
        q = parent[q]
    return q


@jit.kernel
def label_kernel(img, level, dark):
    """8-connected components of the thresholded uint8 image (H, W): foreground is
    ``img <= level`` if ``dark`` else ``img > level`` (``level`` an integer grey level, as
    ``cv2.threshold`` takes it for 8-bit images).

    Returns ``(labels, stats)``: int32 labels (H, W), 0 for the background and ``1 .. n`` in
    the raster order of each component's first pixel, and int64 ``stats`` (n + 1, 7) with
    ``x, y, w, h, area`` (``cv2.connectedComponentsWithStats``'s columns) and the sums of the
    pixels' columns and rows (the binary centroid is their ratio to the area); row 0, the
    background, is not counted.

    Works on the rows' runs of foreground pixels: runs of consecutive rows that touch
    (diagonally included) are joined, so the cost beyond one pass over the pixels is per run.
    """
    h, w = img.shape
    cap = h * ((w + 1) // 2)  # at most one run per two pixels of a row
    run_r = np.empty(cap, np.int64)
    run_a = np.empty(cap, np.int64)
    run_b = np.empty(cap, np.int64)  # last pixel of the run
    first = np.zeros(h + 1, np.int64)  # runs of row r: first[r] .. first[r + 1] - 1
    n = 0
    for r in range(h):
        first[r] = n
        c = 0
        while c < w:
            if (img[r, c] <= level) != dark:
                c += 1
                continue
            a = c
            while c < w and (img[r, c] <= level) == dark:
                c += 1
            run_r[n], run_a[n], run_b[n] = r, a, c - 1
            n += 1
    first[h] = n
    parent = np.arange(n)
    for r in range(1, h):
        j, j_end = first[r - 1], first[r]
        for i in range(first[r], first[r + 1]):
            while j < j_end and run_b[j] < run_a[i] - 1:
                j += 1
            k = j
            while k < j_end and run_a[k] <= run_b[i] + 1:  # touches run i
                p, q = _root(parent, i), _root(parent, k)
                if p < q:  # the larger root points to the smaller
                    parent[q] = p
                elif q < p:
                    parent[p] = q
                k += 1
    # roots are the first run of their component, hence numbered in the raster order of the
    # components' first pixels
    final = np.zeros(n, np.int64)
    m = 0
    for i in range(n):
        q = _root(parent, i)
        if q == i:
            m += 1
            final[i] = m
        else:
            final[i] = final[q]
    labels = np.zeros((h, w), np.int32)
    stats = np.zeros((m + 1, 7), np.int64)
    for k in range(1, m + 1):
        stats[k, 0], stats[k, 1] = w, h
    for i in range(n):
        k, r, a, b = final[i], run_r[i], run_a[i], run_b[i]
        for c in range(a, b + 1):
            labels[r, c] = k
        stats[k, 0] = min(stats[k, 0], a)
        stats[k, 1] = min(stats[k, 1], r)
        stats[k, 2] = max(stats[k, 2], b)
        stats[k, 3] = max(stats[k, 3], r)
        stats[k, 4] += b - a + 1
        stats[k, 5] += (a + b) * (b - a + 1) // 2
        stats[k, 6] += r * (b - a + 1)
    for k in range(1, m + 1):
        stats[k, 2] = stats[k, 2] - stats[k, 0] + 1
        stats[k, 3] = stats[k, 3] - stats[k, 1] + 1
    return labels, stats


@jit.kernel
def dilate_kernel(own, half_widths):
    """Binary dilation (uint8 0/1, (h, w)) of ``own`` (nonzero: set) by a symmetric
    structuring element whose row ``i`` (of ``2 r + 1``) spans columns ``r - half_widths[i]
    .. r + half_widths[i]`` (-1: empty row), pixels outside the array being off: what
    ``cv2.dilate`` gives with an ``cv2.MORPH_ELLIPSE`` element. Each run of a row is spread
    over the element's rows by interval end-points, then summed along the rows."""
    h, w = own.shape
    rad = (len(half_widths) - 1) // 2
    ends = np.zeros((h, w + 1), np.int32)
    for r in range(h):
        c = 0
        while c < w:
            if own[r, c] == 0:
                c += 1
                continue
            a = c
            while c < w and own[r, c] != 0:
                c += 1
            for i in range(len(half_widths)):
                hw = half_widths[i]
                r2 = r + i - rad
                if hw < 0 or r2 < 0 or r2 >= h:
                    continue
                ends[r2, max(a - hw, 0)] += 1
                ends[r2, min(c + hw, w)] -= 1
    out = np.empty((h, w), np.uint8)
    for r in range(h):
        acc = 0
        for c in range(w):
            acc += ends[r, c]
            out[r, c] = acc > 0
    return out


@jit.kernel
def blob_moments_kernel(img, labels, lab, hw_win, hw_ring, x0, y0, bg_default, sign, binary):
    """:func:`moments_kernel` of blob ``lab`` in a ROI (arrays (h, w), top-left pixel
    ``(x0, y0)``) with its window and ring masks dilated here (:func:`dilate_kernel`, by the
    elements of half widths ``hw_win`` and ``hw_ring``) instead of by ``cv2.dilate``."""
    h, w = labels.shape
    own = np.zeros((h, w), np.uint8)
    for r in range(h):
        for c in range(w):
            if labels[r, c] == lab:
                own[r, c] = 1
    if binary:
        win, ring_disc = own, own
    else:
        win, ring_disc = dilate_kernel(own, hw_win), dilate_kernel(own, hw_ring)
    return moments_kernel(img, labels, lab, win, ring_disc, x0, y0, bg_default, sign, binary)


#: float32 sqrt(2): the length of a diagonal step in ``cv2.arcLength`` (float arithmetic).
SQRT2_F32 = float(np.sqrt(np.float32(2.0)))


@jit.kernel
def outer_perimeter_kernel(own):
    """Length of the outer border of the one 8-connected set ``own`` (uint8 (h, w), nonzero:
    set; pixels outside the array off), as ``cv2.arcLength`` of the closed contour
    ``cv2.findContours(own, RETR_EXTERNAL, CHAIN_APPROX_NONE)`` gives it.

    The border is followed as OpenCV's Suzuki-Abe tracer does (from the first pixel in raster
    order; the predecessor searched clockwise from the left, each next pixel
    counter-clockwise from the previous one); a step is 1 px along an axis and float32
    sqrt(2) diagonally, and the sum is exact in float64, so the order of the steps does not
    matter. 0 for a single pixel.
    """
    h, w = own.shape
    dr = (0, -1, -1, -1, 0, 1, 1, 1)  # direction s: right, up-right, up, ... (OpenCV's)
    dc = (1, 1, 0, -1, -1, -1, 0, 1)
    r0, c0 = -1, -1
    for r in range(h):
        for c in range(w):
            if own[r, c] != 0:
                r0, c0 = r, c
                break
        if r0 >= 0:
            break
    if r0 < 0:
        return 0.0

    def on(r, c):
        return 0 <= r < h and 0 <= c < w and own[r, c] != 0

    s = 4
    while True:  # the predecessor: clockwise from the left neighbour
        s = (s - 1) & 7
        r1, c1 = r0 + dr[s], c0 + dc[s]
        if on(r1, c1) or s == 4:
            break
    if not on(r1, c1):
        return 0.0
    n_axis, n_diag = 0, 0
    r3, c3 = r0, c0
    while True:
        s_end = s
        r4, c4 = r3, c3
        while s < s_end + 8:  # counter-clockwise from the previous pixel
            s += 1
            r4, c4 = r3 + dr[s & 7], c3 + dc[s & 7]
            if on(r4, c4):
                break
        s &= 7
        if s & 1:
            n_diag += 1
        else:
            n_axis += 1
        if r4 == r0 and c4 == c0 and r3 == r1 and c3 == c1:
            break
        r3, c3 = r4, c4
        s = (s + 4) & 7
    return n_axis + n_diag * SQRT2_F32


@jit.kernel
def measure_blobs_kernel(img, labels, stats, x0r, y0r, x1r, y1r, W, Ht, pad, hw_win, hw_ring,
                         min_area, max_area, bg_default, sign, binary, complete_only):
    """Every component of a labelled region measured in one call: the loop of
    :func:`tfvs_cli.vision.blobs._measure_components` up to the circularity test.

    ``img`` and ``labels`` (h, w) are the region ``x0r .. x1r - 1``, ``y0r .. y1r - 1`` of an
    image ``W x Ht``; ``stats`` (n + 1, >= 5) holds ``x, y, w, h, area`` per label (region
    coordinates; row 0 unused). Each component's ROI is its box grown by ``pad`` and clipped
    to the image. Returns ``(flag, perim, mom)`` of shapes (n + 1,), (n + 1,), (n + 1, 6):
    ``flag`` 0 for measured (``perim`` from :func:`outer_perimeter_kernel`, ``mom`` =
    :func:`blob_moments_kernel`'s ``(tot, cu, cv, Suu, Suv, Svv)``), 1 for an area out of
    ``min_area .. max_area``, 2 for a ROI leaving the region when ``complete_only`` (the
    loop stops there: the caller measures the full image).
    """
    n = stats.shape[0]
    flag = np.ones(n, np.int64)
    perim = np.zeros(n)
    mom = np.zeros((n, 6))
    for lab in range(1, n):
        X, Y = stats[lab, 0] + x0r, stats[lab, 1] + y0r
        rx0, ry0 = max(X - pad, 0), max(Y - pad, 0)
        rx1 = min(X + stats[lab, 2] + pad, W)
        ry1 = min(Y + stats[lab, 3] + pad, Ht)
        if complete_only and (rx0 < x0r or ry0 < y0r or rx1 > x1r or ry1 > y1r):
            flag[lab] = 2
            break
        area = stats[lab, 4]
        if area < min_area or area > max_area:
            continue
        lx0, ly0, lx1, ly1 = rx0 - x0r, ry0 - y0r, rx1 - x0r, ry1 - y0r
        lab_roi = labels[ly0:ly1, lx0:lx1]
        own = np.zeros(lab_roi.shape, np.uint8)
        for r in range(ly1 - ly0):
            for c in range(lx1 - lx0):
                if lab_roi[r, c] == lab:
                    own[r, c] = 1
        perim[lab] = outer_perimeter_kernel(own)
        res = blob_moments_kernel(img[ly0:ly1, lx0:lx1], lab_roi, lab, hw_win, hw_ring, rx0,
                                  ry0, bg_default, sign, binary)
        for k in range(6):
            mom[lab, k] = res[k]
        flag[lab] = 0
    return flag, perim, mom


@jit.kernel
def quantize_patched_kernel(B, N, s, pflat, pmeta, out):
    """:func:`quantize_kernel` of ``B`` (H, W) with patches put on it: patch ``p`` of
    ``pmeta[p] = (i0, j0, h, w, offset)`` replaces ``B[i0:i0 + h, j0:j0 + w]`` by
    ``pflat[offset:offset + h w]`` (row-major). One call for the frame and all its patches."""
    h, w = B.shape
    for r in range(h):
        for c in range(w):
            x = np.rint(B[r, c] + s * N[r, c])
            out[r, c] = np.uint8(min(max(x, 0.0), 255.0))
    for p in range(pmeta.shape[0]):
        i0, j0, ph, pw, off = pmeta[p, 0], pmeta[p, 1], pmeta[p, 2], pmeta[p, 3], pmeta[p, 4]
        for a in range(ph):
            for b in range(pw):
                x = np.rint(pflat[off + a * pw + b] + s * N[i0 + a, j0 + b])
                out[i0 + a, j0 + b] = np.uint8(min(max(x, 0.0), 255.0))
    return out


@jit.kernel
def composite_windows_kernel(cflat, cmeta, wmeta, members, background, dot):
    """The dots composited on the uniform background in each window, float32 like the twin
    (:func:`tfvs_cli.vision.render._blurred_dots_windowed`'s numpy loop).

    Disc ``k``'s coverage (float64, row-major) is ``cflat[o:o + h w]`` with
    ``cmeta[k] = (u0, v0, w, h, o)``; window ``j`` is ``wmeta[j] = (x0, y0, x1, y1, o, m0, m1)``:
    pixels ``x0 .. x1 - 1``, ``y0 .. y1 - 1`` stored row-major at offset ``o`` of the result,
    holding the discs ``members[m0:m1]`` (in compositing order). Returns the flat float32
    buffer of all windows.
    """
    n_win = wmeta.shape[0]
    total = 0
    for j in range(n_win):
        total += (wmeta[j, 2] - wmeta[j, 0]) * (wmeta[j, 3] - wmeta[j, 1])
    buf = np.empty(total, np.float32)
    for j in range(n_win):
        x0, y0, x1, y1, o = wmeta[j, 0], wmeta[j, 1], wmeta[j, 2], wmeta[j, 3], wmeta[j, 4]
        ww = x1 - x0
        for i in range(o, o + ww * (y1 - y0)):
            buf[i] = background
        for m in range(wmeta[j, 5], wmeta[j, 6]):
            k = members[m]
            u0, v0, cw, ch, co = cmeta[k, 0], cmeta[k, 1], cmeta[k, 2], cmeta[k, 3], cmeta[k, 4]
            for a in range(ch):
                row = o + (v0 - y0 + a) * ww + (u0 - x0)
                for b in range(cw):
                    roi = buf[row + b]
                    buf[row + b] = roi + np.float32(cflat[co + a * cw + b]) * (dot - roi)
    return buf


@jit.kernel
def measure_windows_kernel(img, wins, level, dark, W, Ht, pad, hw_win, hw_ring, min_area,
                           max_area, bg_default, sign, binary):
    """:func:`tfvs_cli.vision.blobs.find_blobs_in_windows`' work on every window in one call:
    each window ``wins[j] = (x0, y0, x1, y1)`` of the uint8 image ``img`` (``W x Ht``) is
    thresholded and labelled (:func:`label_kernel`) and its components measured
    (:func:`measure_blobs_kernel`, ``complete_only``).

    Returns ``(whole, rows)``: ``whole`` False when a component's ROI leaves its window (the
    caller detects over the full image), and one row per component of accepted area, in
    window then label order: ``x0, y0`` of its window, ``x, y, w, h, area`` and the sums of
    its columns and rows in window coordinates, its outer perimeter, its moments ``tot, cu,
    cv, Suu, Suv, Svv`` and its label (17 columns, float64: the integers are exact).
    """
    out = np.empty((64, 17))
    n = 0
    for j in range(wins.shape[0]):
        x0, y0, x1, y1 = wins[j, 0], wins[j, 1], wins[j, 2], wins[j, 3]
        # contiguous, as the full image's region: its callees are compiled once
        sub = np.ascontiguousarray(img[y0:y1, x0:x1])
        labels, st = label_kernel(sub, level, dark)
        flag, perim, mom = measure_blobs_kernel(sub, labels, st, x0, y0, x1, y1, W, Ht, pad,
                                                hw_win, hw_ring, min_area, max_area,
                                                bg_default, sign, binary, True)
        for lab in range(1, st.shape[0]):
            if flag[lab] == 2:
                return False, out[:0]
            if flag[lab] != 0:
                continue
            if n == out.shape[0]:  # grow (a list of rows compiles 3x slower)
                grown = np.empty((2 * n, 17))
                grown[:n] = out
                out = grown
            out[n, 0], out[n, 1] = x0, y0
            for q in range(7):
                out[n, 2 + q] = st[lab, q]
            out[n, 9] = perim[lab]
            for q in range(6):
                out[n, 10 + q] = mom[lab, q]
            out[n, 16] = lab
            n += 1
    return True, out[:n]

