"""The ``dp`` method's compiled kernels (numba), each beside its numpy reference (tests check they
agree): the per-pixel score combination, the persistent-shadow map, the onset map, the Viterbi
pass."""

from __future__ import annotations

import cv2
import numba
import numpy as np

from lpguide.imaging.edges.common import window_sums


@numba.njit(cache=True)
def combine_compiled(Is: np.ndarray, max_below: np.ndarray, shadow: np.ndarray, bright_ref: float,
                      shadow_pow: float):  # pragma: no cover - compiled
    """``intensity = min(I / bright_ref, 1)``, ``last = clip(I / max(max_below, 1) - 1, 0, 1)``
    and ``score = intensity * shadow ** shadow_pow * last``, in one pass."""
    H, W = Is.shape
    inten = np.empty((H, W), np.float32)
    last = np.empty((H, W), np.float32)
    score = np.empty((H, W), np.float32)
    for v in range(H):
        for u in range(W):
            i = Is[v, u]
            a = min(i / bright_ref, 1.0)
            b = min(max(i / max(max_below[v, u], 1.0) - 1.0, 0.0), 1.0)
            sh = shadow[v, u] if shadow_pow == 1.0 else shadow[v, u] ** shadow_pow
            inten[v, u], last[v, u], score[v, u] = a, b, a * sh * b
    return inten, last, score


def onset_numpy(Is: np.ndarray, g: int, na: int, lo: float, hi: float) -> np.ndarray:
    """The onset term of :func:`bone_score` per pixel (numpy reference):
    ``clip((I / max(above, 1) - lo) / (hi - lo), 0, 1)``, ``above`` the mean of ``Is`` over the
    ``na`` rows ending ``g`` rows above the pixel (rows ``v - g - na .. v - g - 1``); 1 in the top
    ``g + na`` rows, where that window does not fit."""
    H = Is.shape[0]
    # a box mean anchored at its bottom row covers rows r - na + 1 .. r; read it at r = v - g - 1
    box = cv2.boxFilter(Is, cv2.CV_32F, (1, na), anchor=(0, na - 1), normalize=True,
                        borderType=cv2.BORDER_REPLICATE)
    on = np.ones(Is.shape, np.float32)
    top = g + na
    if top < H:
        above = np.maximum(box[na - 1 : H - g - 1], 1.0)
        on[top:] = np.clip((Is[top:] / above - lo) / (hi - lo), 0.0, 1.0)
    return on


@numba.njit(cache=True)
def onset_compiled(Is: np.ndarray, g: int, na: int, lo: float,
                   hi: float):  # pragma: no cover - compiled
    """:func:`onset_numpy` with a running sum down each column, in one pass."""
    H, W = Is.shape
    on = np.ones((H, W), np.float32)
    top = g + na
    inv = 1.0 / (hi - lo)
    s = np.zeros(W, np.float64)  # per column: the sum over rows v - g - na .. v - g - 1
    for v in range(min(na, H)):
        for u in range(W):
            s[u] += Is[v, u]
    for v in range(top, H):
        for u in range(W):
            x = (Is[v, u] / max(s[u] / na, 1.0) - lo) * inv
            on[v, u] = min(max(x, 0.0), 1.0)
            s[u] += Is[v - g, u] - Is[v - g - na, u]
    return on


def shadow_numpy(Is: np.ndarray, g: int, nb: int, na: int, nd: int) -> np.ndarray:
    """The shadow evidence of :func:`bone_score` per pixel (numpy reference).

    ``clip(1 - below / above, 0, 1)`` with ``below`` the mean of ``Is`` over the ``nb`` rows from
    ``g`` below the pixel and ``above`` the mean over the ``na`` rows ending ``g`` above it (0
    where fewer than a quarter of those rows lie in the image: no evidence at the skin or the
    bottom); times ``clip(1 - deep / above, 0, 1)``, ``deep`` the mean over the next ``nd`` rows
    after the ``nb`` (bone's shadow persists; an anechoic pocket such as the CSF under the dura
    is dark for a few mm only), where at least a quarter of those rows lie in the image.
    """
    H, W = Is.shape
    csum = np.zeros((H + 1, W), np.float64)
    np.cumsum(Is, axis=0, out=csum[1:])
    v = np.arange(H)
    s_b, c_b = window_sums(csum, v + g, v + g + nb)
    s_a, c_a = window_sums(csum, v - g - na, v - g)
    below = s_b / np.maximum(c_b, 1)
    above = s_a / np.maximum(c_a, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        shadow = np.clip(1.0 - below / np.maximum(above, 1.0), 0.0, 1.0)
    shadow = np.where((c_b >= nb // 4) & (c_a >= na // 4), shadow, 0.0)
    if nd > 0:
        s_d, c_d = window_sums(csum, v + g + nb, v + g + nb + nd)
        with np.errstate(invalid="ignore", divide="ignore"):
            deep = np.clip(1.0 - (s_d / np.maximum(c_d, 1)) / np.maximum(above, 1.0), 0.0, 1.0)
        shadow = shadow * np.where(c_d >= nd // 4, deep, 1.0)
    return shadow.astype(np.float32)


@numba.njit(cache=True)
def shadow_compiled(Is: np.ndarray, g: int, nb: int, na: int,
                     nd: int) -> np.ndarray:  # pragma: no cover - compiled
    """:func:`_shadow_numpy` compiled (numba), row by row over the columns' cumulative sums."""
    H, W = Is.shape
    out = np.zeros((H, W), np.float32)
    c = np.zeros((H + 1, W))
    for v in range(H):
        for u in range(W):
            c[v + 1, u] = c[v, u] + Is[v, u]
    for v in range(H):
        lo_b, hi_b = min(max(v + g, 0), H), min(max(v + g + nb, 0), H)
        lo_a, hi_a = min(max(v - g - na, 0), H), min(max(v - g, 0), H)
        hi_b, hi_a = max(hi_b, lo_b), max(hi_a, lo_a)
        n_b, n_a = hi_b - lo_b, hi_a - lo_a
        if n_b < nb // 4 or n_a < na // 4:
            continue
        lo_d, hi_d = min(max(v + g + nb, 0), H), min(max(v + g + nb + nd, 0), H)
        hi_d = max(hi_d, lo_d)
        use_deep = nd > 0 and hi_d - lo_d >= nd // 4
        for u in range(W):
            below = (c[hi_b, u] - c[lo_b, u]) / max(n_b, 1)
            above = max((c[hi_a, u] - c[lo_a, u]) / max(n_a, 1), 1.0)
            sh = min(max(1.0 - below / above, 0.0), 1.0)
            if use_deep:
                deep = (c[hi_d, u] - c[lo_d, u]) / max(hi_d - lo_d, 1)
                sh *= min(max(1.0 - deep / above, 0.0), 1.0)
            out[v, u] = sh
    return out


@numba.njit(cache=True)
def _relax(Dp: np.ndarray, step_cost: np.ndarray, best: np.ndarray, prev: np.ndarray,
           K: int) -> None:  # pragma: no cover - compiled
    """The step into each row ``v`` from the rows ``v - K .. v + K`` of the last column
    (``Dp``: its costs with ``K`` rows of inf on both sides): the offsets in order, for all rows
    at once, each row keeping the first strict minimum. A loop over the rows for each offset is
    one the compiler vectorises (the same sums and comparisons as a loop over the offsets for
    each row, 2x faster)."""
    H = len(best)
    for j in range(2 * K + 1):
        sc = step_cost[j]
        off = j - K
        for v in range(H):
            c = Dp[v + j] + sc
            b = best[v]
            take = c < b
            best[v] = c if take else b
            prev[v] = (v + off) if take else prev[v]


@numba.njit(cache=True)
def viterbi_compiled(cost: np.ndarray, K: int, step_cost: np.ndarray, jump_cost: float,
                      switch_cost: float) -> np.ndarray:  # pragma: no cover - compiled
    """:func:`_viterbi_numpy` compiled (numba), the same recursion and the same tie-breaking."""
    H, W = cost.shape
    D = cost[:, 0] + switch_cost
    Dp = np.full(H + 2 * K, np.inf)  # the last column's D, padded: a step out of the image never wins
    best = np.empty(H)
    prev = np.empty(H, np.int64)
    Dn = 0.0
    back = np.empty((H, W), np.int32)
    back_n = np.empty(W, np.int32)
    back[:, 0] = -1
    back_n[0] = -1
    for u in range(1, W):
        imin = 0
        for v in range(1, H):
            if D[v] < D[imin]:
                imin = v
        jump = D[imin] + jump_cost
        from_n = Dn + switch_cost
        leave_b = D[imin] + switch_cost
        Dp[K : K + H] = D
        best[:] = 1e300
        prev[:] = -1
        _relax(Dp, step_cost, best, prev, K)
        for v in range(H):
            b, pv = best[v], prev[v]
            if jump < b:
                b, pv = jump, imin
            if from_n < b:
                b, pv = from_n, -1
            back[v, u] = pv
            D[v] = b + cost[v, u]
        if Dn <= leave_b:
            back_n[u] = -1
        else:
            back_n[u] = imin
            Dn = leave_b
    path = np.full(W, -1, np.int64)
    imin = 0
    for v in range(1, H):
        if D[v] < D[imin]:
            imin = v
    state = imin if D[imin] + switch_cost < Dn else -1
    for u in range(W - 1, -1, -1):
        path[u] = state
        state = back[state, u] if state >= 0 else back_n[u]
    return path


def viterbi(cost: np.ndarray, K: int, step_cost: np.ndarray, jump_cost: float,
             switch_cost: float) -> np.ndarray:
    """Best path over columns of a (H, W) bone cost with a zero-cost "no bone" state.

    Returns (W,) int rows, -1 where the path is in the "no bone" state. Runs the compiled
    recursion (:func:`_viterbi_compiled`, ~1 ms for 1000 x 256); :func:`_viterbi_numpy` is the
    same in numpy (one vectorised step per column), kept as the readable reference.
    """
    return viterbi_compiled(np.ascontiguousarray(cost, np.float64), int(K),
                             np.ascontiguousarray(step_cost, np.float64), float(jump_cost),
                             float(switch_cost))


def viterbi_numpy(cost: np.ndarray, K: int, step_cost: np.ndarray, jump_cost: float,
                   switch_cost: float) -> np.ndarray:
    """Best path over columns of a (H, W) bone cost with a zero-cost "no bone" state (numpy).

    Per column ``u`` and row ``v``: ``D[v] = cost[v, u] + min(D_prev[v + k] + step_cost[k]
    (|k| <= K), min(D_prev) + jump_cost, D_none + switch_cost)``; the "no bone" state costs
    nothing to stay in and ``switch_cost`` to enter or leave (also at the image borders).
    Returns (W,) int rows, -1 where the path is in the "no bone" state.
    """
    H, W = cost.shape
    offs = np.arange(-K, K + 1)
    BIG = np.float64(1e18)
    D = cost[:, 0].astype(np.float64) + switch_cost  # entering bone from "none" at the border
    Dn = 0.0
    back = np.empty((H, W), np.int32)  # previous row, or -1 = from "none"
    back_n = np.empty(W, np.int32)  # previous row for the none state, -1 = from none
    back[:, 0] = -1
    back_n[0] = -1
    rows = np.arange(H)
    for u in range(1, W):
        padded = np.full(H + 2 * K, BIG)
        padded[K : K + H] = D
        # cand[j, v] = D[v + offs[j]] + step_cost[j]
        idx = rows[None, :] + (offs + K)[:, None]
        cand = padded[idx] + step_cost[:, None]
        j = np.argmin(cand, axis=0)
        best = cand[j, rows]
        prev = rows + offs[j]
        imin = int(np.argmin(D))
        jump = D[imin] + jump_cost
        use_j = jump < best
        best = np.where(use_j, jump, best)
        prev = np.where(use_j, imin, prev)
        from_n = Dn + switch_cost
        use_n = from_n < best
        best = np.where(use_n, from_n, best)
        prev = np.where(use_n, -1, prev)
        back[:, u] = prev
        stay_n, leave_b = Dn, D[imin] + switch_cost
        back_n[u] = -1 if stay_n <= leave_b else imin
        Dn = min(stay_n, leave_b)
        D = best + cost[:, u]
    path = np.full(W, -1, np.int64)
    imin = int(np.argmin(D))
    state = imin if D[imin] + switch_cost < Dn else -1  # leaving bone at the border costs too
    for u in range(W - 1, -1, -1):
        path[u] = state
        state = int(back[state, u]) if state >= 0 else int(back_n[u])
    return path


def max_below_numpy(Is: np.ndarray, g: int, nb: int) -> np.ndarray:
    """The largest of ``Is`` over the rows ``v + g .. v + g + nb - 1`` of each pixel's column (0
    past the bottom): :func:`~lpguide.imaging.edges.dp.bone_score`'s ``max_below`` (numpy and
    OpenCV reference; a dilation by a column of ``nb`` anchored at its top)."""
    H, W = Is.shape
    pad = np.concatenate([Is, np.zeros((g + nb, W), np.float32)], axis=0)
    mx = cv2.dilate(pad, np.ones((nb, 1), np.uint8), anchor=(0, 0),
                    borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return mx[g : g + H]


@numba.njit(cache=True)
def max_below_compiled(Is: np.ndarray, g: int, nb: int) -> np.ndarray:  # pragma: no cover - compiled
    """:func:`max_below_numpy` compiled, by van Herk's running maximum: the rows in blocks of
    ``nb``, a block's maxima from its top down to each row (``down``) and from each row down to
    its bottom (``up``); a window of ``nb`` rows spans at most two blocks, and its maximum is
    ``max(up[first row], down[last row])``. Three passes whatever ``nb``; the maxima are exact."""
    H, W = Is.shape
    n = H + g + nb  # the rows with the zeros below, as the reference pads them
    n = -(-n // nb) * nb
    up = np.zeros((n, W), np.float32)
    down = np.zeros((n, W), np.float32)
    for r in range(min(H, n)):
        for u in range(W):
            down[r, u] = Is[r, u]
            up[r, u] = Is[r, u]
    for b0 in range(0, n, nb):
        for r in range(b0 + 1, b0 + nb):
            for u in range(W):
                if down[r - 1, u] > down[r, u]:
                    down[r, u] = down[r - 1, u]
        for r in range(b0 + nb - 2, b0 - 1, -1):
            for u in range(W):
                if up[r + 1, u] > up[r, u]:
                    up[r, u] = up[r + 1, u]
    out = np.empty((H, W), np.float32)
    for v in range(H):
        a, b = v + g, v + g + nb - 1
        for u in range(W):
            out[v, u] = max(up[a, u], down[b, u])
    return out


def pool_rows_numpy(score: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
    """The best of each group of ``f`` rows (the image zero-padded to a whole group) and its row
    in the group (the first, on ties): ``(best (ceil(H / f), W) float32, row (same) int64)``, as
    :func:`~lpguide.imaging.edges.dp.edges_dp` searches its path (numpy reference)."""
    H, W = score.shape
    Hf = -(-H // f)
    padded = np.zeros((Hf * f, W), np.float32)
    padded[:H] = score
    best = padded[0::f].copy()
    best_in_group = np.zeros(best.shape, np.int64)
    for k in range(1, f):
        row_k = padded[k::f]
        better = row_k > best
        best[better] = row_k[better]
        best_in_group[better] = k
    return best, best_in_group


@numba.njit(cache=True)
def pool_rows_compiled(score: np.ndarray, f: int):  # pragma: no cover - compiled
    """:func:`pool_rows_numpy` compiled, in one pass."""
    H, W = score.shape
    Hf = -(-H // f)
    best = np.zeros((Hf, W), np.float32)
    row = np.zeros((Hf, W), np.int64)
    for i in range(Hf):
        for u in range(W):
            best[i, u] = score[i * f, u]
        for k in range(1, f):
            r = i * f + k
            if r >= H:  # the padding's zeros
                for u in range(W):
                    if np.float32(0.0) > best[i, u]:
                        best[i, u], row[i, u] = 0.0, k
                continue
            for u in range(W):
                if score[r, u] > best[i, u]:
                    best[i, u], row[i, u] = score[r, u], k
    return best, row
