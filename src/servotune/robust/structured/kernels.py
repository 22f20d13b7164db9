"""The numba kernels of the shaped-loop margin estimate: modal evaluation of the plant and
controller, the small-matrix algebra of ``sigma_max(T_zw)``, a Brent refinement of the peak,
and the fused per-particle estimate (see :mod:`servotune.robust.structured`).
"""

from __future__ import annotations

import numba
import numpy as np

#: nothing public: estimate_kernel is the cost's entry point, the rest its helpers
__all__: list[str] = []


# One fused pass per particle (grid, pole frequencies, golden-section refinement) instead of
# ~20 numpy calls on tiny stacked matrices, where numpy's per-call overhead dominates.

@numba.njit(cache=True)
def _modal_eval(s, lam, Cv, Bv, D):
    p, m = D.shape
    out = D.copy()
    for k in range(lam.shape[0]):
        r = 1.0 / (s - lam[k])
        for i in range(p):
            ci = Cv[i, k] * r
            for j in range(m):
                out[i, j] += ci * Bv[k, j]
    return out


@numba.njit(cache=True)
def _inv_small(A):
    n = A.shape[0]
    if n == 1:
        out = np.empty((1, 1), np.complex128)
        out[0, 0] = 1.0 / A[0, 0]
        return out
    if n == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        out = np.empty((2, 2), np.complex128)
        out[0, 0] = A[1, 1] / det
        out[0, 1] = -A[0, 1] / det
        out[1, 0] = -A[1, 0] / det
        out[1, 1] = A[0, 0] / det
        return out
    return np.linalg.inv(A)


@numba.njit(cache=True)
def _lam_max_small(M):
    p = M.shape[0]
    if p == 1:
        return M[0, 0].real
    if p == 2:
        tr = (M[0, 0] + M[1, 1]).real
        det = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]).real
        disc = tr * tr - 4.0 * det
        return 0.5 * (tr + np.sqrt(max(disc, 0.0)))
    return np.max(np.linalg.eigvals(M).real)


@numba.njit(cache=True)
def _mm(A, B):
    # explicit loops: BLAS calls on 2 x 2 matrices cost more than the arithmetic
    n, k = A.shape
    m = B.shape[1]
    out = np.zeros((n, m), np.complex128)
    for i in range(n):
        for q in range(k):
            a = A[i, q]
            for j in range(m):
                out[i, j] += a * B[q, j]
    return out


@numba.njit(cache=True)
def _gram(A):
    # A^H A
    n, m = A.shape
    out = np.zeros((m, m), np.complex128)
    for i in range(m):
        for j in range(m):
            acc = 0j
            for q in range(n):
                acc += np.conj(A[q, i]) * A[q, j]
            out[i, j] = acc
    return out


@numba.njit(cache=True)
def _s2_point(Gs, W1i, W2i, K):
    p, m = Gs.shape
    Kinf = _mm(_mm(W1i, K), W2i)
    IL = _mm(Gs, Kinf)
    for i in range(p):
        IL[i, i] += 1.0
    S = _inv_small(IL)
    KS = _mm(Kinf, S)
    A1 = np.zeros((p, p), np.complex128)
    for i in range(p):
        for j in range(p):
            acc = 0j
            for q in range(m):
                acc += Gs[i, q] * np.conj(Gs[j, q])
            A1[i, j] = acc
        A1[i, i] += 1.0
    A2 = _gram(S) + _gram(KS)
    return _lam_max_small(_mm(A1, A2))


@numba.njit(cache=True)
def _modal22(s, lam, Cv, Bv, D):
    a, b, c, d = D[0, 0], D[0, 1], D[1, 0], D[1, 1]
    for k in range(lam.shape[0]):
        r = 1.0 / (s - lam[k])
        c0, c1 = Cv[0, k] * r, Cv[1, k] * r
        b0, b1 = Bv[k, 0], Bv[k, 1]
        a += c0 * b0
        b += c0 * b1
        c += c1 * b0
        d += c1 * b1
    return a, b, c, d


@numba.njit(cache=True)
def _s2_22(g, w1, w2, k):
    # the 2 x 2 case of _s2_point in scalars: no allocation in the innermost loop
    g0, g1, g2, g3 = g
    # X = W1i K, Kinf = X W2i
    x0 = w1[0] * k[0] + w1[1] * k[2]
    x1 = w1[0] * k[1] + w1[1] * k[3]
    x2 = w1[2] * k[0] + w1[3] * k[2]
    x3 = w1[2] * k[1] + w1[3] * k[3]
    q0 = x0 * w2[0] + x1 * w2[2]
    q1 = x0 * w2[1] + x1 * w2[3]
    q2 = x2 * w2[0] + x3 * w2[2]
    q3 = x2 * w2[1] + x3 * w2[3]
    l0 = 1.0 + g0 * q0 + g1 * q2
    l1 = g0 * q1 + g1 * q3
    l2 = g2 * q0 + g3 * q2
    l3 = 1.0 + g2 * q1 + g3 * q3
    det = l0 * l3 - l1 * l2
    s0, s1, s2, s3 = l3 / det, -l1 / det, -l2 / det, l0 / det
    t0 = q0 * s0 + q1 * s2
    t1 = q0 * s1 + q1 * s3
    t2 = q2 * s0 + q3 * s2
    t3 = q2 * s1 + q3 * s3
    # A1 = I + G G^H (Hermitian), A2 = S^H S + T^H T (Hermitian)
    a00 = 1.0 + abs(g0) ** 2 + abs(g1) ** 2
    a11 = 1.0 + abs(g2) ** 2 + abs(g3) ** 2
    a01 = g0 * np.conj(g2) + g1 * np.conj(g3)
    b00 = abs(s0) ** 2 + abs(s2) ** 2 + abs(t0) ** 2 + abs(t2) ** 2
    b11 = abs(s1) ** 2 + abs(s3) ** 2 + abs(t1) ** 2 + abs(t3) ** 2
    b01 = (np.conj(s0) * s1 + np.conj(s2) * s3 + np.conj(t0) * t1 + np.conj(t2) * t3)
    # M = A1 A2; trace and determinant
    tr = (a00 * b00 + a11 * b11 + 2.0 * (a01 * np.conj(b01)).real)
    dt = (a00 * a11 - abs(a01) ** 2) * (b00 * b11 - abs(b01) ** 2)
    disc = tr * tr - 4.0 * dt
    return 0.5 * (tr + np.sqrt(max(disc, 0.0)))


@numba.njit(cache=True)
def _sys_eval(s, sd):
    """Fixed system at ``s``: modal sum, or a Hessenberg solve when not diagonalizable."""
    if sd[0] == 0:
        return _modal_eval(s, sd[1], sd[2], sd[3], sd[4])
    H, Bh, Ch = sd[5], sd[6], sd[7]
    n = H.shape[0]
    M = -H.astype(np.complex128)
    for i in range(n):
        M[i, i] += s
    return _mm(Ch, np.linalg.solve(M, Bh)) + sd[4]


@numba.njit(cache=True)
def _sys_eval22(s, sd):
    if sd[0] == 0:
        return _modal22(s, sd[1], sd[2], sd[3], sd[4])
    M = _sys_eval(s, sd)
    return M[0, 0], M[0, 1], M[1, 0], M[1, 1]


@numba.njit(cache=True)
def _s2_at(w, gs, w1, w2, mu, Ckv, Bkv, Dk):
    s = 1j * w
    if gs[4].shape[0] == 2 and gs[4].shape[1] == 2:
        return _s2_22(_sys_eval22(s, gs), _sys_eval22(s, w1), _sys_eval22(s, w2),
                      _modal22(s, mu, Ckv, Bkv, Dk))
    return _s2_point(_sys_eval(s, gs), _sys_eval(s, w1), _sys_eval(s, w2),
                     _modal_eval(s, mu, Ckv, Bkv, Dk))


@numba.njit(cache=True)
def _brent_peak(a, b, x, fx0, maxiter, gs, w1, w2, mu, Ckv, Bkv, Dk):
    """Brent's parabolic/golden search for the peak in log-frequency ``(a, b)`` around the
    sample ``x`` (value ``fx0`` known). Returns the largest value seen."""
    cg = 0.3819660112501051
    best = fx0
    fx = -fx0
    w = v = x
    fw = fv = fx
    d = 0.0
    e = 0.0
    for _ in range(maxiter):
        xm = 0.5 * (a + b)
        tol1 = 1e-5 * abs(x) + 1e-6
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (b - a):
            break
        golden = True
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            etemp = e
            e = d
            if not (abs(p) >= abs(0.5 * q * etemp) or p <= q * (a - x) or p >= q * (b - x)):
                d = p / q
                u = x + d
                if u - a < tol2 or b - u < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (a - x) if x >= xm else (b - x)
            d = cg * e
        u = x + (d if abs(d) >= tol1 else (tol1 if d > 0 else -tol1))
        fu = -_s2_at(np.exp(u), gs, w1, w2, mu, Ckv, Bkv, Dk)
        best = max(best, -fu)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                b = x
            v, w, x = w, x, u
            fv, fw, fx = fw, fx, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, w = w, u
                fv, fw = fw, fu
            elif fu <= fv or v == x or v == w:
                v = u
                fv = fu
    return best


@numba.njit(cache=True)
def estimate_kernel(w_grid, Gs_g, W1_g, W2_g, gs, w1, w2, MU, CKV, BKV, DK, WP, w_lo, w_hi,
                     n_golden, n_peaks, peak_ratio):
    n = MU.shape[0]
    F = w_grid.shape[0]
    npole = WP.shape[1]
    out = np.empty(n)
    ws = np.empty(F + npole)
    vs = np.empty(F + npole)
    sep = np.log(3.0)
    for i in range(n):
        mu, Ckv, Bkv, Dk = MU[i], CKV[i], BKV[i], DK[i]
        two = Gs_g.shape[1] == 2 and Gs_g.shape[2] == 2
        for f in range(F):
            ws[f] = w_grid[f]
            if two:
                G, A, B = Gs_g[f], W1_g[f], W2_g[f]
                vs[f] = _s2_22((G[0, 0], G[0, 1], G[1, 0], G[1, 1]),
                               (A[0, 0], A[0, 1], A[1, 0], A[1, 1]),
                               (B[0, 0], B[0, 1], B[1, 0], B[1, 1]),
                               _modal22(1j * w_grid[f], mu, Ckv, Bkv, Dk))
            else:
                K = _modal_eval(1j * w_grid[f], mu, Ckv, Bkv, Dk)
                vs[f] = _s2_point(Gs_g[f], W1_g[f], W2_g[f], K)
        for f in range(npole):
            ws[F + f] = WP[i, f]
            vs[F + f] = _s2_at(WP[i, f], gs, w1, w2, mu, Ckv, Bkv, Dk)
        order = np.argsort(ws)
        wsort = ws[order]
        vsort = vs[order]
        best = np.max(vsort)
        # refine the n_peaks highest local maxima: when the optimizer equalizes two peaks,
        # refining only the higher sample would under-read the other one
        cand = np.empty(n_peaks, np.int64)
        cval = np.full(n_peaks, -1.0)
        N = F + npole
        for q in range(N):
            v = vsort[q]
            if (q > 0 and vsort[q - 1] > v) or (q < N - 1 and vsort[q + 1] > v):
                continue
            if v < peak_ratio * best:
                continue
            # one candidate per region: a flat plateau gives many numerically-local maxima
            close = -1
            for r in range(n_peaks):
                if cval[r] >= 0 and abs(np.log(wsort[q] / wsort[cand[r]])) < sep:
                    close = r
                    break
            if close >= 0:
                if v <= cval[close]:
                    continue
                for t in range(close, n_peaks - 1):
                    cval[t] = cval[t + 1]
                    cand[t] = cand[t + 1]
                cval[n_peaks - 1] = -1.0
            for r in range(n_peaks):
                if v > cval[r]:
                    for t in range(n_peaks - 1, r, -1):
                        cval[t] = cval[t - 1]
                        cand[t] = cand[t - 1]
                    cval[r] = v
                    cand[r] = q
                    break
        for r in range(n_peaks):
            if cval[r] < 0:
                break
            kbest = cand[r]
            if kbest == 0 or kbest == N - 1:
                # rising towards w -> 0 or w -> inf: the end samples are the limits already
                continue
            wk = wsort[kbest]
            a = np.log(w_lo)
            for q in range(kbest - 1, -1, -1):
                if wsort[q] < wk * (1 - 1e-9):
                    a = np.log(wsort[q])
                    break
            b = np.log(w_hi)
            for q in range(kbest + 1, N):
                if wsort[q] > wk * (1 + 1e-9):
                    b = np.log(wsort[q])
                    break
            best = max(best, _brent_peak(a, b, np.log(wk), cval[r], n_golden, gs, w1, w2,
                                         mu, Ckv, Bkv, Dk))
        # s = infinity: T_zw(inf) from the feedthrough terms alone, exactly
        if two:
            G, A, B = gs[4], w1[4], w2[4]
            vinf = _s2_22((G[0, 0], G[0, 1], G[1, 0], G[1, 1]),
                          (A[0, 0], A[0, 1], A[1, 0], A[1, 1]),
                          (B[0, 0], B[0, 1], B[1, 0], B[1, 1]),
                          (Dk[0, 0], Dk[0, 1], Dk[1, 0], Dk[1, 1]))
        else:
            vinf = _s2_point(gs[4], w1[4], w2[4], Dk)
        out[i] = max(best, vinf)
    return out
