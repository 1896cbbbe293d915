"""lab.fast: a faster `_col2im` for mse2c's transposed convolution, in its place once lab is
imported (the command line, and so the main job and `bench`, run with it). It adds in the same
order as mse2c's plain form, so both give the same bits; a test holds them equal on every small
geometry. mse2c alone keeps the plain form, the one to read."""

import numpy as np

import mse2c


def _span(i, stride, padding, n_windows, n):
    """Window r's offset i sits on pixel r s + i - p of an axis of n pixels: -> the slice (maybe
    empty) of the n_windows windows whose offset i is inside."""
    r0 = max(0, -((i - padding) // stride))
    r1 = min(n_windows, (n - 1 - i + padding) // stride + 1)
    return slice(r0, r1) if r0 < r1 else slice(0, 0)


def col2im(cols, stride, padding, H, W, start):
    """mse2c._col2im (cols, overwritten, (k, k, C, h, w, M); start a bias (C,) or 0 -> (C, H, W,
    M)), faster: offset i puts window r on pixel r s + i - p = s (r + di) + phase_i, (di,
    phase_i) = divmod(i - p, s). Stored phase by phase, an offset's adds are one add of two
    contiguous runs, (di w + dj) M apart; windows on the padding (they would wrap) are zeroed."""
    (k, _, C, h, w, M), s = cols.shape, stride
    row_windows = [_span(i, s, padding, h, H) for i in range(k)]   # those inside
    column_windows = [_span(j, s, padding, w, W) for j in range(k)]
    for i, windows in enumerate(row_windows):                      # the rest: zeroed
        cols[i, :, :, :windows.start] = cols[i, :, :, windows.stop:] = 0
    for j, windows in enumerate(column_windows):
        cols[:, j, :, :, :windows.start] = cols[:, j, :, :, windows.stop:] = 0
    # A phase holds ceil(H / s) x ceil(W / s) pixels: zero windows pad a block to that shape.
    h_phase, w_phase = max(h, -(-H // s)), max(w, -(-W // s))
    if (h_phase, w_phase) != (h, w):
        cols = np.pad(cols, ((0, 0),) * 3 + ((0, h_phase - h), (0, w_phase - w), (0, 0)))
    # Pixel (y, x) of channel c is phases[y % s, x % s, c, y // s, x // s].
    phases = np.empty((s, s, C, h_phase, w_phase, M), dtype=cols.dtype)
    phases[...] = np.reshape(start, (-1, 1, 1, 1))
    flat, n = phases.reshape(s, s, -1), C * h_phase * w_phase * M
    for i, rows in enumerate(row_windows):
        di, phase_i = divmod(i - padding, s)           # window r lands on phase row r + di
        for j, columns in enumerate(column_windows):
            if rows.start == rows.stop or columns.start == columns.stop:
                continue                               # every window is on the padding
            dj, phase_j = divmod(j - padding, s)
            shift, run = (di * w_phase + dj) * M, cols[i, j].reshape(-1)
            if shift >= 0:
                flat[phase_i, phase_j, shift:] += run[:n - shift]
            else:
                flat[phase_i, phase_j, :n + shift] += run[-shift:]
    out = phases.transpose(2, 3, 0, 4, 1, 5).reshape(C, h_phase * s, w_phase * s, M)  # interleave
    return np.ascontiguousarray(out[:, :H, :W])


plain_col2im = mse2c._col2im
mse2c._col2im = col2im
