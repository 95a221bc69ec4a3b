"""Compiled per-pixel kernels of the depth-warp renderer (numba); :mod:`vo_data.render` wraps them.

OpenCV has no z-buffered forward splat, no depth-tested backward warp and no compiled rigid flow,
and numpy versions of these loops cost 30-100 ms per 640x640 frame, so they are written here.
Each kernel walks the rows and splits a row into straight-line passes that LLVM vectorises
(projection, tests, blending) and short scalar passes for the memory gathers and the z-buffer
scatter, which do not vectorise. Written as one scalar loop, the backward warp costs about 14 ms
per 640x640 frame; split, about 3-4 ms.

The kernels are single-threaded on purpose: the upsample stage runs in parallel over
trajectories (one process per worker), and numba's OpenMP threads spin-wait, which on a busy or
shared machine made each kernel launch cost milliseconds of CPU, whatever the image size.

Conventions: ``R, t`` always map points of the camera whose pixels are iterated into the other
camera; depths are z-depths in metres, ``inf`` marks "no surface"; pixel centres at integer
coordinates, inside the image when ``-0.5 <= u < W-0.5`` and ``-0.5 <= v < H-0.5``.
Nothing here uses fast-math: results do not depend on the vector width.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from vo_data.geometry import FlowMask

# numba freezes module-level ints into the kernels as constants
_VALID = int(FlowMask.VALID)
_OUT_OF_VIEW = int(FlowMask.OUT_OF_VIEW)

#: Status codes of :func:`warp_points` (per candidate).
OK, NO_DEPTH, OUT_OF_VIEW, OCCLUDED = 0, 1, 2, 3


@njit(cache=True, nogil=True, error_model="numpy")
def splat_depth(depths, h, w, fx, fy, cx, cy, Rs, ts, zbufs):
    """Forward-splat source depths into a target view, nearest z per target pixel.

    Args:
        depths: (S, H*W) float32 source z-depths, row-major.
        Rs, ts: (S,3,3), (S,3) map each source camera's points into the target camera.
        zbufs: (S, H*W) float32 filled with inf; source s writes only zbufs[s] (one thread each).
    """
    n_src = depths.shape[0]
    for s in range(n_src):
        R = Rs[s]
        t = ts[s]
        idx = np.empty(w, np.int64)
        zrow = np.empty(w, np.float64)
        for v in range(h):
            ry = (v - cy) / fy
            for u in range(w):
                d = np.float64(depths[s, v * w + u])
                good = (d > 0.0) & (d < np.inf)
                d = d if good else 1.0
                x = (u - cx) / fx * d
                y = ry * d
                z = R[2, 0] * x + R[2, 1] * y + R[2, 2] * d + t[2]
                good = good & (z > 1e-9)
                iz = 1.0 / (z if z > 1e-9 else 1.0)
                ut = fx * (R[0, 0] * x + R[0, 1] * y + R[0, 2] * d + t[0]) * iz + cx
                vt = fy * (R[1, 0] * x + R[1, 1] * y + R[1, 2] * d + t[1]) * iz + cy
                good = good & (ut >= -0.5) & (ut < w - 0.5) & (vt >= -0.5) & (vt < h - 0.5)
                ui = int(min(max(ut + 0.5, 0.0), w - 1.0))
                vi = int(min(max(vt + 0.5, 0.0), h - 1.0))
                idx[u] = vi * w + ui if good else -1
                zrow[u] = z
            for u in range(w):
                k = idx[u]
                if k >= 0 and zrow[u] < zbufs[s, k]:
                    zbufs[s, k] = zrow[u]


@njit(cache=True, nogil=True, error_model="numpy")
def merge_close_cracks(zbufs, h, w, rel_tol, min_count, out):
    """Minimum over sources, then close cracks: (S, H*W) float32 -> out (H,W) float32.

    A pixel with at least ``min_count`` of its 8 neighbours closer than ``d * (1 - rel_tol)``
    (any finite neighbour when it is empty) takes the mean of those neighbours: a 1-px gap
    in a magnified surface, or background showing through one.
    """
    pad = np.full((h + 2, w + 2), np.inf, np.float32)
    n_src = zbufs.shape[0]
    for v in range(h):
        for u in range(w):
            m = zbufs[0, v * w + u]
            for s in range(1, n_src):
                m = min(m, zbufs[s, v * w + u])
            pad[v + 1, u + 1] = m
    for v in range(h):
        for u in range(w):
            d = pad[v + 1, u + 1]
            limit = d * (1.0 - rel_tol)
            n = 0
            acc = 0.0
            for dv in range(3):
                for du in range(3):
                    dn = pad[v + dv, u + du]
                    closer = (dn < limit) & ((dv != 1) | (du != 1))
                    n += 1 if closer else 0
                    acc += dn if closer else 0.0
            out[v, u] = acc / n if n >= min_count else d


@njit(cache=True, nogil=True, error_model="numpy")
def warp_points(pu, pv, pd, n, depth_src, h, w, fx, fy, cx, cy, R, t, rel_tol, edge_rel,
                status, z_out, u_out, v_out, scratch, idx):
    """Test ``n`` (pixel, candidate depth) pairs of the target against one source.

    The candidate point ``pd * K^-1 (pu, pv, 1)`` is moved into the source camera and projected.
    It is visible there when it lands inside the image, in front of the camera, and one of the 4
    bilinear taps of the source depth is within ``rel_tol`` of its z. A patch whose taps spread
    less than ``edge_rel`` (relative) is a smooth surface, not a depth edge: there the spread is
    added to the tolerance (it absorbs the splat's half-pixel quantisation on slanted surfaces)
    and the depth is read bilinearly; at an edge the matching tap is used. That source depth gives
    the refined target depth (one fixed-point step), and the ray at that depth gives the sampling
    position.

    Args:
        pu, pv: (n,) float64 target pixel coordinates; pd: (n,) float64 candidate depths.
        depth_src: (H*W,) float32 source depth, row-major.
        scratch: (7, >= n) float64 and idx (>= n,) int64 workspace.
    Writes status (n,) int8 (OK, NO_DEPTH, OUT_OF_VIEW, OCCLUDED), z_out refined target depth,
    u_out/v_out source sampling position (n,) float64.
    """
    zs_a = scratch[0]
    us_a = scratch[1]
    vs_a = scratch[2]
    taps = scratch[3:7]
    for i in range(n):
        rx = (pu[i] - cx) / fx
        ry = (pv[i] - cy) / fy
        d = pd[i]
        has = (d > 0.0) & (d < np.inf)
        d = d if has else 1.0
        zs = (R[2, 0] * rx + R[2, 1] * ry + R[2, 2]) * d + t[2]
        front = zs > 1e-9
        izs = 1.0 / (zs if front else 1.0)
        us = fx * ((R[0, 0] * rx + R[0, 1] * ry + R[0, 2]) * d + t[0]) * izs + cx
        vs = fy * ((R[1, 0] * rx + R[1, 1] * ry + R[1, 2]) * d + t[1]) * izs + cy
        inside = front & (us >= -0.5) & (us < w - 0.5) & (vs >= -0.5) & (vs < h - 0.5)
        uc = min(max(us, 0.0), w - 1.0)
        vc = min(max(vs, 0.0), h - 1.0)
        u0 = min(int(uc), max(w - 2, 0))
        v0 = min(int(vc), max(h - 2, 0))
        idx[i] = v0 * w + u0 if (has & inside) else 0
        status[i] = OK if (has & inside) else (NO_DEPTH if not has else OUT_OF_VIEW)
        zs_a[i] = zs
        us_a[i] = us
        vs_a[i] = vs
    dx = 1 if w > 1 else 0
    dy = w if h > 1 else 0
    for i in range(n):
        k = idx[i]
        taps[0, i] = depth_src[k]
        taps[1, i] = depth_src[k + dx]
        taps[2, i] = depth_src[k + dy]
        taps[3, i] = depth_src[k + dy + dx]
    for i in range(n):
        rx = (pu[i] - cx) / fx
        ry = (pv[i] - cy) / fy
        zs = zs_a[i]
        us = us_a[i]
        vs = vs_a[i]
        uc = min(max(us, 0.0), w - 1.0)
        vc = min(max(vs, 0.0), h - 1.0)
        a = uc - min(int(uc), max(w - 2, 0))
        b = vc - min(int(vc), max(h - 2, 0))
        d00 = taps[0, i]
        d01 = taps[1, i]
        d10 = taps[2, i]
        d11 = taps[3, i]
        lo = min(min(d00, d01), min(d10, d11))
        hi = max(max(d00, d01), max(d10, d11))
        smooth = hi - lo <= edge_rel * zs
        tol = rel_tol * zs + (hi - lo if smooth else 0.0)
        e00 = abs(d00 - zs)
        e01 = abs(d01 - zs)
        e10 = abs(d10 - zs)
        e11 = abs(d11 - zs)
        best = d00 if e00 <= e01 else d01
        err = min(e00, e01)
        best = best if err <= e10 else d10
        err = min(err, e10)
        best = best if err <= e11 else d11
        err = min(err, e11)
        seen = err <= tol
        bil = (d00 * (1.0 - a) + d01 * a) * (1.0 - b) + (d10 * (1.0 - a) + d11 * a) * b
        ds = bil if smooth else best
        # The source's surface point back in the target camera: its z is the refined depth.
        px = (us - cx) / fx * ds - t[0]
        py = (vs - cy) / fy * ds - t[1]
        pz = ds - t[2]
        zt = R[0, 2] * px + R[1, 2] * py + R[2, 2] * pz
        zt_ok = (zt > 1e-9) & (zt < np.inf)
        zt = zt if zt_ok else 1.0
        zs2 = (R[2, 0] * rx + R[2, 1] * ry + R[2, 2]) * zt + t[2]
        front = zs2 > 1e-9
        izs = 1.0 / (zs2 if front else 1.0)
        u_out[i] = fx * ((R[0, 0] * rx + R[0, 1] * ry + R[0, 2]) * zt + t[0]) * izs + cx
        v_out[i] = fy * ((R[1, 0] * rx + R[1, 1] * ry + R[1, 2]) * zt + t[1]) * izs + cy
        z_out[i] = zt
        visible = seen & zt_ok & front
        if status[i] == OK and not visible:
            status[i] = OCCLUDED


@njit(cache=True, nogil=True, error_model="numpy")
def backward_warp(depth_tgt, depth_src, h, w, fx, fy, cx, cy, R, t, rel_tol, edge_rel,
                  map_x, map_y, depth_out, valid):
    """Warp one source into the target view at the target depth (see :func:`warp_points`).

    A pixel whose own depth is missing or names a surface this source does not see retries its
    8 neighbours' depths and keeps the nearest one the source confirms: that recovers gaps left
    by the splat at the image border and next to depth edges, and never invents a surface the
    source has not seen.

    Args:
        depth_tgt: (H,W) float32 target depth (inf: none). depth_src: (H*W,) float32.
    Writes map_x, map_y (H,W) float32 (-1 where invalid), depth_out (H,W) float32 (0 where
    invalid), valid (H,W) bool.
    """
    pu = np.arange(w).astype(np.float64)
    pv = np.empty(w, np.float64)
    pd = np.empty(w, np.float64)
    st = np.empty(w, np.int8)
    zr = np.empty(w, np.float64)
    ur = np.empty(w, np.float64)
    vr = np.empty(w, np.float64)
    scratch = np.empty((7, 8 * w), np.float64)
    idx = np.empty(8 * w, np.int64)
    cu = np.empty(8 * w, np.float64)
    cv = np.empty(8 * w, np.float64)
    cd = np.empty(8 * w, np.float64)
    owner = np.empty(8 * w, np.int64)
    cst = np.empty(8 * w, np.int8)
    cz = np.empty(8 * w, np.float64)
    cur = np.empty(8 * w, np.float64)
    cvr = np.empty(8 * w, np.float64)
    for v in range(h):
        for u in range(w):
            pv[u] = v
            pd[u] = depth_tgt[v, u]
        warp_points(pu, pv, pd, w, depth_src, h, w, fx, fy, cx, cy, R, t, rel_tol, edge_rel,
                    st, zr, ur, vr, scratch, idx)
        m = 0
        for u in range(w):
            if st[u] != NO_DEPTH and st[u] != OCCLUDED:
                continue
            for dv in range(-1, 2):
                vv = v + dv
                for du in range(-1, 2):
                    uu = u + du
                    if (dv == 0 and du == 0) or vv < 0 or vv >= h or uu < 0 or uu >= w:
                        continue
                    dn = depth_tgt[vv, uu]
                    if dn < np.inf:
                        cu[m] = u
                        cv[m] = v
                        cd[m] = dn
                        owner[m] = u
                        m += 1
        if m > 0:
            warp_points(cu, cv, cd, m, depth_src, h, w, fx, fy, cx, cy, R, t, rel_tol,
                        edge_rel, cst, cz, cur, cvr, scratch, idx)
            for j in range(m):
                u = owner[j]
                if cst[j] == OK and (st[u] != OK or cz[j] < zr[u]):
                    st[u] = OK
                    zr[u] = cz[j]
                    ur[u] = cur[j]
                    vr[u] = cvr[j]
        for u in range(w):
            ok = st[u] == OK
            valid[v, u] = ok
            map_x[v, u] = ur[u] if ok else -1.0
            map_y[v, u] = vr[u] if ok else -1.0
            depth_out[v, u] = zr[u] if ok else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def blend(rgb0, rgb1, valid0, valid1, depth0, depth1, alpha, rel_tol, rgb_out, depth_out,
          valid_out):
    """Blend two warped sources with weights ``1-alpha`` and ``alpha`` where each is valid.

    Where both are valid but see surfaces more than ``rel_tol`` apart, the nearer one wins.
    Args: rgb0, rgb1 (H, W*3) uint8 (rows flattened), valid (H,W) bool, depth (H,W) float32.
    Writes rgb_out (H, W*3) uint8 (rounded), depth_out (H,W) float32, valid_out (H,W) bool.
    """
    h, w = valid0.shape
    wa = np.empty(w, np.float64)
    wb = np.empty(w, np.float64)
    for v in range(h):
        for u in range(w):
            d0 = np.float64(depth0[v, u])
            d1 = np.float64(depth1[v, u])
            w0 = (1.0 - alpha) if valid0[v, u] else 0.0
            w1 = alpha if valid1[v, u] else 0.0
            both = (w0 > 0.0) & (w1 > 0.0)
            w1n = 0.0 if both & (d0 * (1.0 + rel_tol) < d1) else w1
            w0n = 0.0 if both & (d1 * (1.0 + rel_tol) < d0) else w0
            s = w0n + w1n
            ok = s > 0.0
            inv = 1.0 / s if ok else 0.0
            w0n *= inv
            w1n *= inv
            valid_out[v, u] = ok
            depth_out[v, u] = w0n * d0 + w1n * d1
            wa[u] = w0n
            wb[u] = w1n
        for u in range(w):  # weights sum to 1 or 0: the sum stays in [0, 255.5)
            p = wa[u]
            q = wb[u]
            k = 3 * u
            rgb_out[v, k] = np.uint8(p * rgb0[v, k] + q * rgb1[v, k] + 0.5)
            rgb_out[v, k + 1] = np.uint8(p * rgb0[v, k + 1] + q * rgb1[v, k + 1] + 0.5)
            rgb_out[v, k + 2] = np.uint8(p * rgb0[v, k + 2] + q * rgb1[v, k + 2] + 0.5)


@njit(cache=True, nogil=True)
def fill_holes(rgb, depth, valid):
    """Onion-peel fill where ``valid`` is False: RGB mean, depth maximum of filled neighbours.

    Each pass fills the holes touching known pixels from the state before the pass, so the
    result does not depend on visiting order. Works in place; returns the number of passes
    (0 when no pixel is valid and nothing could be filled).
    """
    h, w = valid.shape
    known = valid.copy()
    n = 0
    for v in range(h):
        for u in range(w):
            if not known[v, u]:
                n += 1
    if n == h * w:
        return 0
    todo_v = np.empty(n, np.int64)
    todo_u = np.empty(n, np.int64)
    k = 0
    for v in range(h):
        for u in range(w):
            if not known[v, u]:
                todo_v[k] = v
                todo_u[k] = u
                k += 1
    new_rgb = np.zeros((n, 3), np.float64)
    new_d = np.zeros(n, np.float64)
    got = np.zeros(n, np.bool_)
    passes = 0
    while n > 0:
        passes += 1
        for k in range(n):
            v = todo_v[k]
            u = todo_u[k]
            cnt = 0
            r = 0.0
            g = 0.0
            b = 0.0
            dmax = 0.0
            for vv in range(max(v - 1, 0), min(v + 2, h)):
                for uu in range(max(u - 1, 0), min(u + 2, w)):
                    if known[vv, uu]:
                        cnt += 1
                        r += rgb[vv, uu, 0]
                        g += rgb[vv, uu, 1]
                        b += rgb[vv, uu, 2]
                        dmax = max(dmax, depth[vv, uu])
            got[k] = cnt > 0
            if cnt > 0:
                new_rgb[k, 0] = r / cnt
                new_rgb[k, 1] = g / cnt
                new_rgb[k, 2] = b / cnt
                new_d[k] = dmax
        m = 0
        for k in range(n):
            v = todo_v[k]
            u = todo_u[k]
            if got[k]:
                for c in range(3):
                    rgb[v, u, c] = np.uint8(min(new_rgb[k, c] + 0.5, 255.0))
                depth[v, u] = new_d[k]
                known[v, u] = True
            else:
                todo_v[m] = v
                todo_u[m] = u
                new_rgb[m] = new_rgb[k]
                m += 1
        n = m
    return passes


@njit(cache=True, nogil=True, error_model="numpy")
def rigid_flow(depth0, h, w, fx, fy, cx, cy, R, t, depth1, has_depth1, rel_tol, flow, mask):
    """Compiled ``vo_data.geometry.rigid_flow`` (same formula, tests and codes).

    Args:
        depth0: (H,W) float32/64 depth of frame 0. depth1: (H*W,) depth of frame 1.
        R, t: frame-0 camera points into frame 1. Writes flow (H,W,2) float32, mask (H,W) uint8.
    """
    land = np.empty(w, np.int64)
    z1s = np.empty(w, np.float64)
    fus = np.empty(w, np.float32)
    fvs = np.empty(w, np.float32)
    codes = np.empty(w, np.uint8)
    for v in range(h):
        for u in range(w):
            d = np.float64(depth0[v, u])
            x = (u - cx) / fx * d
            y = (v - cy) / fy * d
            x1 = x * R[0, 0] + y * R[0, 1] + d * R[0, 2] + t[0]
            y1 = x * R[1, 0] + y * R[1, 1] + d * R[1, 2] + t[1]
            z1 = x * R[2, 0] + y * R[2, 1] + d * R[2, 2] + t[2]
            front = z1 > 0.0
            iz = 1.0 / (z1 if front else 1.0)
            u1 = fx * x1 * iz + cx
            v1 = fy * y1 * iz + cy
            fu = u1 - u
            fv = v1 - v
            fu_ok = front & (fu == fu) & (abs(fu) < np.inf)
            fv_ok = front & (fv == fv) & (abs(fv) < np.inf)
            fus[u] = np.float32(fu if fu_ok else 0.0)
            fvs[u] = np.float32(fv if fv_ok else 0.0)
            inside = (front & (u1 >= -0.5) & (u1 < w - 0.5) & (v1 >= -0.5) & (v1 < h - 0.5)
                      & (abs(d) < np.inf))
            ui = min(max(np.rint(u1), 0.0), w - 1.0)  # rint: ties to even, as numpy's
            vi = min(max(np.rint(v1), 0.0), h - 1.0)
            land[u] = np.int64(vi * w + ui) if inside else -1
            z1s[u] = z1
            codes[u] = _VALID if inside else _OUT_OF_VIEW
        if has_depth1:
            for u in range(w):
                k = land[u]
                if k >= 0 and z1s[u] > np.float64(depth1[k]) * (1.0 + rel_tol):
                    codes[u] = 10
        for u in range(w):
            flow[v, u, 0] = fus[u]
            flow[v, u, 1] = fvs[u]
            mask[v, u] = codes[u]
