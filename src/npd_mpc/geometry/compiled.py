"""Compiled exact narrow phase and MPC row assembly (numba), used when numba is installed.

:func:`prism_distance` and the functions it calls are :mod:`.analytic` written for numba: the
same algorithm, the same operations in the same order, the same first-minimum tie rule, on cores
given as (V, 2) arrays with a vertex count instead of lists. Values agree with the scalar code to
the rounding of ``hypot`` (numba calls the C library's, Python has its own; tests: 1e-9 m).

:func:`stage_pairs` is what the MPC asks per stage point, for many stage points in one call: the
broad phase (bounding circles and heights, conservative), the exact distance of every candidate
(body, obstacle) and platform pair, and for the pairs closer than the cut-off with a horizontal
normal the gradient ``d(distance)/dz = n^T J_p dq/dz`` and the constant of the affine row.
:func:`assemble_rows` selects the K nearest rows per stage interval (and midpoint).

Why numba: the work per MPC step is a few hundred small pair distances, each a few hundred
floating-point operations with data-dependent branches (feature selection, inside tests). Python
pays ~1 us per operation; numpy batch kernels (tried: ``narrowphase`` at commit 0003255) pay
~1-5 us per array operation and need ~300 of them whatever the number of pairs, which ends up no
faster than the per-pair Python code on these sizes; CasADi's SX virtual machine evaluates both
sides of every branch (~7 ns per instruction, measured 1.3 ms for 256 segment-box pairs). Compiled
loops do the same pairs in tens of microseconds. The functions are compiled on first use and
cached on disk (``cache=True``), so a process pays the compilation (~10 s) once per installation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_nb: Any
try:  # pragma: no cover - exercised by the environment
    import numba as _nb

    AVAILABLE = True
except ImportError:  # pragma: no cover
    _nb = None
    AVAILABLE = False

__all__ = ["AVAILABLE", "assemble_rows", "prism_distance", "stage_pairs", "warm_up"]

_TIE = 1e-12
_FACING = 1e-9


def _jit(fn: Any) -> Any:
    if _nb is None:  # pragma: no cover
        return fn
    return _nb.njit(cache=True, nogil=True)(fn)


@_jit
def _closest_disjoint(a, ka, b, kb):  # type: ignore[no-untyped-def]
    best = math.inf
    wax = way = wbx = wby = 0.0
    polygon_b = kb > 2
    facing = np.zeros(max(kb, 1), dtype=np.bool_)
    if kb == 1:
        qx, qy = b[0, 0], b[0, 1]
        for j in range(ka):
            px, py = a[j, 0], a[j, 1]
            d2 = (px - qx) ** 2 + (py - qy) ** 2
            if d2 < best:
                best, wax, way, wbx, wby = d2, px, py, qx, qy
    else:
        for i in range(kb if polygon_b else 1):
            sx, sy = b[i, 0], b[i, 1]
            if i + 1 < kb:
                tx, ty = b[i + 1, 0], b[i + 1, 1]
            else:
                tx, ty = b[0, 0], b[0, 1]
            ex, ey = tx - sx, ty - sy
            ee = ex * ex + ey * ey
            inv = 1.0 / ee if ee > 0.0 else 0.0
            margin = _FACING * math.sqrt(ee) if polygon_b else math.inf
            for j in range(ka):
                px, py = a[j, 0], a[j, 1]
                if ex * (py - sy) - ey * (px - sx) > margin:
                    continue
                if polygon_b:
                    facing[i] = True
                u = ((px - sx) * ex + (py - sy) * ey) * inv
                if u <= 0.0:
                    cx, cy = sx, sy
                elif u >= 1.0:
                    cx, cy = tx, ty
                else:
                    cx, cy = sx + u * ex, sy + u * ey
                d2 = (px - cx) ** 2 + (py - cy) ** 2
                if d2 < best:
                    best, wax, way, wbx, wby = d2, px, py, cx, cy
    if ka > 1:
        polygon_a = ka > 2
        for i in range(ka if polygon_a else 1):
            sx, sy = a[i, 0], a[i, 1]
            if i + 1 < ka:
                tx, ty = a[i + 1, 0], a[i + 1, 1]
            else:
                tx, ty = a[0, 0], a[0, 1]
            ex, ey = tx - sx, ty - sy
            ee = ex * ex + ey * ey
            inv = 1.0 / ee if ee > 0.0 else 0.0
            margin = _FACING * math.sqrt(ee) if polygon_a else math.inf
            for j in range(kb):
                if polygon_b and not (facing[j - 1 if j > 0 else kb - 1] or facing[j]):
                    continue
                px, py = b[j, 0], b[j, 1]
                if ex * (py - sy) - ey * (px - sx) > margin:
                    continue
                u = ((px - sx) * ex + (py - sy) * ey) * inv
                if u <= 0.0:
                    cx, cy = sx, sy
                elif u >= 1.0:
                    cx, cy = tx, ty
                else:
                    cx, cy = sx + u * ex, sy + u * ey
                d2 = (px - cx) ** 2 + (py - cy) ** 2
                if d2 < best:
                    best, wax, way, wbx, wby = d2, cx, cy, px, py
    return math.sqrt(best), wax, way, wbx, wby


@_jit
def _point_polygon(px, py, poly, k, sign):  # type: ignore[no-untyped-def]
    inside = True
    for i in range(k):
        x0, y0 = poly[i, 0], poly[i, 1]
        j = (i + 1) % k
        x1, y1 = poly[j, 0], poly[j, 1]
        if (y1 - y0) * (px - x0) - (x1 - x0) * (py - y0) > 0.0:
            inside = False
            break
    if inside:
        best_pen, best_e = math.inf, 0
        for i in range(k):
            x0, y0 = poly[i, 0], poly[i, 1]
            j = (i + 1) % k
            ex, ey = poly[j, 0] - x0, poly[j, 1] - y0
            h = (ey * (px - x0) - ex * (py - y0)) / math.hypot(ex, ey)
            if -h < best_pen:
                best_pen, best_e = -h, i
        x0, y0 = poly[best_e, 0], poly[best_e, 1]
        j = (best_e + 1) % k
        ex, ey = poly[j, 0] - x0, poly[j, 1] - y0
        inv = 1.0 / math.hypot(ex, ey)
        ux, uy = ey * inv, -ex * inv
        wx, wy = px + best_pen * ux, py + best_pen * uy
        return -best_pen, px, py, wx, wy, sign * ux, sign * uy
    d2, wx, wy, near = math.inf, px, py, 0
    for i in range(k):
        ax, ay = poly[i, 0], poly[i, 1]
        if i + 1 < k:
            bx, by = poly[i + 1, 0], poly[i + 1, 1]
        else:
            bx, by = poly[0, 0], poly[0, 1]
        ex, ey = bx - ax, by - ay
        ee = ex * ex + ey * ey
        t = ((px - ax) * ex + (py - ay) * ey) / ee if ee > 0.0 else 0.0
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        cx, cy = ax + t * ex, ay + t * ey
        e2 = (px - cx) ** 2 + (py - cy) ** 2
        if e2 < d2:
            d2, wx, wy, near = e2, cx, cy, i
    d = math.sqrt(d2)
    if d > 1e-12:
        return d, px, py, wx, wy, sign * (px - wx) / d, sign * (py - wy) / d
    x0, y0 = poly[near, 0], poly[near, 1]
    j = (near + 1) % k
    x1, y1 = poly[j, 0], poly[j, 1]
    inv = 1.0 / math.hypot(x1 - x0, y1 - y0)
    return d, px, py, wx, wy, sign * (y1 - y0) * inv, sign * (x0 - x1) * inv


@_jit
def _separated_one(p, kp, q, kq):  # type: ignore[no-untyped-def]
    if kp < 2:
        return False
    for i in range(kp):
        p0x, p0y = p[i, 0], p[i, 1]
        if i + 1 < kp:
            p1x, p1y = p[i + 1, 0], p[i + 1, 1]
        else:
            p1x, p1y = p[0, 0], p[0, 1]
        ux, uy = p1y - p0y, p0x - p1x
        hp = p0x * ux + p0y * uy
        sep = True
        for j in range(kq):
            if q[j, 0] * ux + q[j, 1] * uy <= hp:
                sep = False
                break
        if sep:
            return True
    return False


@_jit
def core_distance(a, ka, b, kb):  # type: ignore[no-untyped-def]
    """:func:`.analytic.core_distance` (no ``disjoint`` promise): (d, ax, ay, bx, by, nx, ny)."""
    if ka == 1 and kb == 1:
        ax, ay, bx, by = a[0, 0], a[0, 1], b[0, 0], b[0, 1]
        d = math.hypot(ax - bx, ay - by)
        if d > 1e-12:
            return d, ax, ay, bx, by, (ax - bx) / d, (ay - by) / d
        return d, ax, ay, bx, by, 1.0, 0.0
    if ka == 1 and kb >= 3:
        return _point_polygon(a[0, 0], a[0, 1], b, kb, 1.0)
    if kb == 1 and ka >= 3:
        d, bx, by, ax, ay, nx, ny = _point_polygon(b[0, 0], b[0, 1], a, ka, -1.0)
        return d, ax, ay, bx, by, nx, ny
    if _separated_one(a, ka, b, kb) or _separated_one(b, kb, a, ka):
        d, ax, ay, bx, by = _closest_disjoint(a, ka, b, kb)
        if d > 1e-12:
            return d, ax, ay, bx, by, (ax - bx) / d, (ay - by) / d
    best = math.inf
    best_sep = -math.inf
    have = False
    i_owner = i_edge = 0
    i_ux = i_uy = i_qmin = 0.0
    snx, sny = 1.0, 0.0
    for owner in range(2):
        if owner == 0:
            p, kp, q, kq = a, ka, b, kb
        else:
            p, kp, q, kq = b, kb, a, ka
        if kp < 2:
            continue
        for i in range(kp):
            p0x, p0y = p[i, 0], p[i, 1]
            j = (i + 1) % kp
            ex, ey = p[j, 0] - p0x, p[j, 1] - p0y
            inv = 1.0 / math.hypot(ex, ey)
            ux, uy = ey * inv, -ex * inv
            hp = p0x * ux + p0y * uy
            qmin = math.inf
            for m in range(kq):
                v = q[m, 0] * ux + q[m, 1] * uy
                if v < qmin:
                    qmin = v
            pen = hp - qmin
            if pen < best:
                best = pen
                have = True
                i_owner, i_edge, i_ux, i_uy, i_qmin = owner, i, ux, uy, qmin
            if -pen > best_sep:
                best_sep = -pen
                if owner == 0:
                    snx, sny = -ux, -uy
                else:
                    snx, sny = ux, uy
    if have and best > 0.0:
        if i_owner == 0:
            p, kp, q, kq = a, ka, b, kb
        else:
            p, kp, q, kq = b, kb, a, ka
        ux, uy, qmin = i_ux, i_uy, i_qmin
        n_tied = 0
        first = 0
        for m in range(kq):
            if q[m, 0] * ux + q[m, 1] * uy <= qmin + _TIE:
                if n_tied == 0:
                    first = m
                n_tied += 1
        if n_tied == 1:
            wqx, wqy = q[first, 0], q[first, 1]
        else:
            tx, ty = -uy, ux
            j = (i_edge + 1) % kp
            tmin, tmax = math.inf, -math.inf
            for m in range(kq):
                if q[m, 0] * ux + q[m, 1] * uy <= qmin + _TIE:
                    tv = q[m, 0] * tx + q[m, 1] * ty
                    if tv < tmin:
                        tmin = tv
                    if tv > tmax:
                        tmax = tv
            e0 = p[i_edge, 0] * tx + p[i_edge, 1] * ty
            e1 = p[j, 0] * tx + p[j, 1] * ty
            lo = max(tmin, min(e0, e1))
            hi = min(tmax, max(e0, e1))
            if lo <= hi:
                tm = 0.5 * (lo + hi)
            else:
                tm = lo if lo > tmax else hi
            tm = min(max(tm, tmin), tmax)
            s = tm - (q[first, 0] * tx + q[first, 1] * ty)
            wqx, wqy = q[first, 0] + s * tx, q[first, 1] + s * ty
        wpx, wpy = wqx + best * ux, wqy + best * uy
        if i_owner == 0:
            return -best, wpx, wpy, wqx, wqy, -ux, -uy
        return -best, wqx, wqy, wpx, wpy, ux, uy
    d, ax, ay, bx, by = _closest_disjoint(a, ka, b, kb)
    if d > 1e-12:
        return d, ax, ay, bx, by, (ax - bx) / d, (ay - by) / d
    return d, ax, ay, bx, by, snx, sny


@_jit
def _project(core, k, r, px, py):  # type: ignore[no-untyped-def]
    if k >= 3:
        inside = True
        for i in range(k):
            x0, y0 = core[i, 0], core[i, 1]
            j = (i + 1) % k
            if (core[j, 0] - x0) * (py - y0) - (core[j, 1] - y0) * (px - x0) < 0.0:
                inside = False
                break
        if inside:
            return px, py, 0.0
    if k == 1:
        cx, cy = core[0, 0], core[0, 1]
        d2 = (px - cx) ** 2 + (py - cy) ** 2
    else:
        d2, cx, cy = math.inf, px, py
        for i in range(k if k > 2 else 1):
            sx, sy = core[i, 0], core[i, 1]
            j = (i + 1) % k
            ex, ey = core[j, 0] - sx, core[j, 1] - sy
            ee = ex * ex + ey * ey
            t = ((px - sx) * ex + (py - sy) * ey) / ee if ee > 0.0 else 0.0
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
            qx, qy = sx + t * ex, sy + t * ey
            e2 = (px - qx) ** 2 + (py - qy) ** 2
            if e2 < d2:
                d2, cx, cy = e2, qx, qy
    d = math.sqrt(d2)
    if d <= r:
        return px, py, 0.0
    f = r / d
    return cx + f * (px - cx), cy + f * (py - cy), d - r


@_jit
def _common_point(a, ka, ra, b, kb, rb, x, y):  # type: ignore[no-untyped-def]
    for _ in range(200):
        x, y, m1 = _project(a, ka, ra, x, y)
        x, y, m2 = _project(b, kb, rb, x, y)
        if m1 < 1e-13 and m2 < 1e-13:
            break
    return x, y


@_jit
def prism_distance(a, ka, ra, a0, a1, sa, b, kb, rb, b0, b1, sb, out, witness):  # type: ignore[no-untyped-def]
    """:func:`.analytic.prism_distance` into ``out`` (10,): d, p_a (3), p_b (3), n (3). With
    ``witness`` False a vertical normal leaves p_a, p_b as NaN (no alternating projections)."""
    d2, ax, ay, bx, by, nx, ny = core_distance(a, ka, b, kb)
    d2 = d2 - ra - rb
    if ra:
        ax, ay = ax - ra * nx, ay - ra * ny
    if rb:
        bx, by = bx + rb * nx, by + rb * ny
    up = (a0 + a1) >= (b0 + b1)
    g = a0 - b1 if up else b0 - a1
    if g <= 0.0 and d2 >= g:
        zm = 0.5 * (max(a0, b0) + min(a1, b1))
        d = d2
        pa0, pa1, pa2, pb0, pb1, pb2 = ax, ay, zm, bx, by, zm
        n0, n1, n2 = nx, ny, 0.0
    else:
        za, zb = (a0, b1) if up else (a1, b0)
        sz = 1.0 if up else -1.0
        if d2 > 0.0 and g > 0.0:
            d = math.hypot(d2, g)
            pa0, pa1, pa2, pb0, pb1, pb2 = ax, ay, za, bx, by, zb
            n0, n1, n2 = d2 * nx / d, d2 * ny / d, sz * g / d
        else:
            if witness:
                mx, my = _common_point(a, ka, ra, b, kb, rb, 0.5 * (ax + bx), 0.5 * (ay + by))
            else:
                mx = my = math.nan
            d = g
            pa0, pa1, pa2, pb0, pb1, pb2 = mx, my, za, mx, my, zb
            n0, n1, n2 = 0.0, 0.0, sz
    if sa or sb:
        d -= sa + sb
        pa0, pa1, pa2 = pa0 - sa * n0, pa1 - sa * n1, pa2 - sa * n2
        pb0, pb1, pb2 = pb0 + sb * n0, pb1 + sb * n1, pb2 + sb * n2
    out[0] = d
    out[1], out[2], out[3] = pa0, pa1, pa2
    out[4], out[5], out[6] = pb0, pb1, pb2
    out[7], out[8], out[9] = n0, n1, n2


@_jit
def _grad_z(gz, sign, kind, i, nx, ny, px, py, kin, jac, nrob):  # type: ignore[no-untyped-def]
    """Add sign * n^T J_p dq/dz (material point p of a body) to gz (n_z,): ``World._grad_row``
    followed by the product with dq/dz (``jac`` (5N, n_z)). ``kind``: 0 platform, 1 link1,
    2 link2, 3 object; ``kin`` (N, 3, 2): platform centre, elbow, end-effector."""
    nz = gz.shape[0]
    if kind == 3:
        w = sign / nrob
        for j in range(nrob):
            cx, cy = kin[j, 0, 0], kin[j, 0, 1]
            ex, ey = kin[j, 1, 0], kin[j, 1, 1]
            qx, qy = kin[j, 2, 0], kin[j, 2, 1]
            rc = -nx * (qy - cy) + ny * (qx - cx)
            g0, g1, g2 = w * nx, w * ny, w * rc
            g4 = w * (-nx * (qy - ey) + ny * (qx - ex))
            b = 5 * j
            for c in range(nz):
                gz[c] += (g0 * jac[b, c] + g1 * jac[b + 1, c] + g2 * jac[b + 2, c]
                          + g2 * jac[b + 3, c] + g4 * jac[b + 4, c])
        return
    cx, cy = kin[i, 0, 0], kin[i, 0, 1]
    rc = -nx * (py - cy) + ny * (px - cx)
    g0, g1, g2 = sign * nx, sign * ny, sign * rc
    g3 = g2 if kind >= 1 else 0.0
    g4 = 0.0
    if kind == 2:
        ex, ey = kin[i, 1, 0], kin[i, 1, 1]
        g4 = sign * (-nx * (py - ey) + ny * (px - ex))
    b = 5 * i
    for c in range(nz):
        gz[c] += (g0 * jac[b, c] + g1 * jac[b + 1, c] + g2 * jac[b + 2, c]
                  + g3 * jac[b + 3, c] + g4 * jac[b + 4, c])


@_jit
def stage_pairs(todo, cores, bcount, br, bz0, bz1, bs, bkind, brobot, cen, kin, jac, pts,  # type: ignore[no-untyped-def]
                ocores, ocount, o_r, o_z0, o_z1, ocen, thr, vok, pu, pv, do_pairs, pthr,
                cutoff, n_codes):
    """Rows of the stage points ``todo`` (T,): per point, the pairs closer than ``cutoff`` [m]
    with a horizontal normal, as (stage (P,), c (P,), g (P, n_z), code (P,)), ordered by stage,
    then (body, obstacle), then platform pairs (u, v). Row: distance ~ c + g^T z.

    Inputs per stage point (first axis H): body cores (H, B, V, 2), bounding centres (H, B, 2),
    kinematics (H, N, 3, 2), dq/dz (H, 5N, n_z), points (H, n_z), obstacle cores (H or 1, O, V,
    2) and centres (H or 1, O, 2); per body: vertex count, disc radius, z0, z1, ball radius,
    kind, robot; per obstacle: vertex count, disc radius, z0, z1; (B, O) broad-phase thresholds
    and vertical tests; platform pairs: body indices pu, pv and their thresholds."""
    nb = bcount.shape[0]
    no = ocount.shape[0]
    nz = pts.shape[1]
    nrob = kin.shape[1]
    cap = 64
    st = np.empty(cap, dtype=np.int64)
    cc = np.empty(cap)
    gg = np.empty((cap, nz))
    code = np.empty(cap, dtype=np.int64)
    n = 0
    res = np.empty(10)
    gz = np.empty(nz)
    for t in range(todo.shape[0]):
        m = todo[t]
        mo = m if ocores.shape[0] > 1 else 0
        for b in range(nb):
            for o in range(no):
                if not vok[b, o]:
                    continue
                dx = cen[m, b, 0] - ocen[mo, o, 0]
                dy = cen[m, b, 1] - ocen[mo, o, 1]
                if math.hypot(dx, dy) >= thr[b, o]:
                    continue
                prism_distance(cores[m, b], bcount[b], br[b], bz0[b], bz1[b], bs[b],
                               ocores[mo, o], ocount[o], o_r[o], o_z0[o], o_z1[o], 0.0,
                               res, False)
                if not res[0] < cutoff or (res[7] == 0.0 and res[8] == 0.0):
                    continue
                gz[:] = 0.0
                _grad_z(gz, 1.0, bkind[b], brobot[b], res[7], res[8], res[1], res[2], kin[m],
                        jac[m], nrob)
                nn = 0.0
                for c in range(nz):
                    nn += gz[c] * gz[c]
                if not math.sqrt(nn) > 1e-12:
                    continue
                if n == cap:
                    cap *= 2
                    st, cc, gg, code = (_grow(st, cap), _grow(cc, cap), _grow2(gg, cap),
                                        _grow(code, cap))
                dot = 0.0
                for c in range(nz):
                    dot += gz[c] * pts[m, c]
                st[n], cc[n], code[n] = m, res[0] - dot, b * no + o
                gg[n] = gz
                n += 1
        if do_pairs:
            for j in range(pu.shape[0]):
                u, v = pu[j], pv[j]
                dx = kin[m, brobot[u], 0, 0] - kin[m, brobot[v], 0, 0]
                dy = kin[m, brobot[u], 0, 1] - kin[m, brobot[v], 0, 1]
                if math.hypot(dx, dy) >= pthr[j]:
                    continue
                prism_distance(cores[m, u], bcount[u], br[u], bz0[u], bz1[u], bs[u],
                               cores[m, v], bcount[v], br[v], bz0[v], bz1[v], bs[v], res, False)
                if not res[0] < cutoff or (res[7] == 0.0 and res[8] == 0.0):
                    continue
                gz[:] = 0.0
                _grad_z(gz, 1.0, bkind[u], brobot[u], res[7], res[8], res[1], res[2], kin[m],
                        jac[m], nrob)
                _grad_z(gz, -1.0, bkind[v], brobot[v], res[7], res[8], res[4], res[5], kin[m],
                        jac[m], nrob)
                nn = 0.0
                for c in range(nz):
                    nn += gz[c] * gz[c]
                if not math.sqrt(nn) > 1e-12:
                    continue
                if n == cap:
                    cap *= 2
                    st, cc, gg, code = (_grow(st, cap), _grow(cc, cap), _grow2(gg, cap),
                                        _grow(code, cap))
                dot = 0.0
                for c in range(nz):
                    dot += gz[c] * pts[m, c]
                st[n], cc[n] = m, res[0] - dot
                code[n] = n_codes + brobot[u] * nrob + brobot[v]
                gg[n] = gz
                n += 1
    return st[:n].copy(), cc[:n].copy(), gg[:n].copy(), code[:n].copy()


@_jit
def _grow(x, cap):  # type: ignore[no-untyped-def]
    out = np.empty(cap, dtype=x.dtype)
    out[: x.shape[0]] = x
    return out


@_jit
def _grow2(x, cap):  # type: ignore[no-untyped-def]
    out = np.empty((cap, x.shape[1]), dtype=x.dtype)
    out[: x.shape[0]] = x
    return out


@_jit
def _select(dist, idx, n):  # type: ignore[no-untyped-def]
    """Stable insertion sort of idx[:n] by dist[idx]."""
    for x in range(1, n):
        key = idx[x]
        y = x - 1
        while y >= 0 and dist[idx[y]] > dist[key]:
            idx[y + 1] = idx[y]
            y -= 1
        idx[y + 1] = key


@_jit
def assemble_rows(c, g, code, stage, disc_d, disc_g, disc_code, cutoff, points, k_pairs,  # type: ignore[no-untyped-def]
                  midpoints, dist_out, grad_out, off_out, act_out, code_out):
    """The rows of every stage interval: per stage point k (candidates ``stage == k`` in their
    order, then the platform discs closer than ``cutoff``, ``disc_d`` (H, P), ``disc_g`` (P, H,
    n_z)) the K smallest distances c + g^T z_{k+1} (ties: earlier first) into columns 0..K-1;
    with ``midpoints`` also, per interval k, the K smallest of stage k-1's and stage k's rows at
    (z_k + z_{k+1}) / 2 into columns K..2K-1. ``points`` (H+1, n_z)."""
    h = disc_d.shape[0]
    nz = points.shape[1]
    p = c.shape[0]
    nd = disc_d.shape[1]
    # per stage: own candidates, then discs (as one list of (c, g, code))
    cap = p + h * nd
    cc = np.empty(cap)
    gg = np.empty((cap, nz))
    kk = np.empty(cap, dtype=np.int64)
    start = np.zeros(h + 1, dtype=np.int64)
    n = 0
    j = 0
    for k in range(h):
        start[k] = n
        while j < p and stage[j] == k:
            cc[n] = c[j]
            gg[n] = g[j]
            kk[n] = code[j]
            n += 1
            j += 1
        for e in range(nd):
            if disc_d[k, e] < cutoff:
                dot = 0.0
                for q in range(nz):
                    dot += disc_g[e, k, q] * points[k + 1, q]
                cc[n] = disc_d[k, e] - dot
                gg[n] = disc_g[e, k]
                kk[n] = disc_code[e]
                n += 1
    start[h] = n
    dist = np.empty(max(n, 1))
    idx = np.empty(max(2 * n, 1), dtype=np.int64)
    for col in range(2 if midpoints else 1):
        for k in range(h):
            lo = start[k - 1] if (col == 1 and k > 0) else start[k]
            hi = start[k + 1]
            m = 0
            for r in range(lo, hi):
                acc = 0.0
                if col == 0:
                    for q in range(nz):
                        acc += gg[r, q] * points[k + 1, q]
                else:
                    for q in range(nz):
                        acc += gg[r, q] * (0.5 * (points[k, q] + points[k + 1, q]))
                dist[r] = cc[r] + acc
                idx[m] = r
                m += 1
            _select(dist, idx, m)
            base = col * k_pairs
            for r in range(min(k_pairs, m)):
                i = idx[r]
                dist_out[k, base + r] = dist[i]
                for q in range(nz):
                    grad_out[k, base + r, q] = gg[i, q]
                off_out[k, base + r] = cc[i]
                act_out[k, base + r] = True
                code_out[k, base + r] = kk[i]


def warm_up(n_z: int) -> None:
    """Compile (or load from the disk cache) :func:`stage_pairs` and :func:`assemble_rows` for
    the argument types the MPC passes, so that the first MPC step does not pay for it."""
    if not AVAILABLE:  # pragma: no cover
        return
    f, i = np.zeros, np.int64
    stage_pairs(f(0, i), f((1, 1, 1, 2)), f(1, i), f(1), f(1), f(1), f(1), f(1, i), f(1, i),
                f((1, 1, 2)), f((1, 1, 3, 2)), f((1, 5, n_z)), f((1, n_z)), f((1, 1, 1, 2)),
                f(1, i), f(1), f(1), f(1), f((1, 1, 2)), f((1, 1)), f((1, 1), np.bool_),
                f(0, i), f(0, i), False, f(0), 0.5, 0)
    h, r = 1, 2
    assemble_rows(f(0), f((0, n_z)), f(0, i), f(0, i), f((h, 0)), f((0, h, n_z)), f(0, i), 0.5,
                  f((h + 1, n_z)), 1, True, f((h, r)), f((h, r, n_z)), f((h, r)),
                  f((h, r), np.bool_), f((h, r), i))
