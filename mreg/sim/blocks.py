"""Row-block helpers for the simulator's memory-bound per-pixel arithmetic."""

from __future__ import annotations

import numpy as np

BLOCK_PIXELS = 1 << 15  # pixels per row block: the temporaries of a few dozen float32 passes stay in cache


def block_rows(width):
    """Rows per block for images ``width`` pixels wide (at least 1)."""
    return max(1, BLOCK_PIXELS // max(int(width), 1))


def hit_column_span(hit_rows):
    """(c0, c1): the columns c0 <= c < c1 between the first and the last True of a (rows, W) bool block ((0, 0) if none).

    Misses lie mostly beside the scene (the void past the table's edge): per-pixel work over a
    row block can skip the columns outside this span.
    """
    cols = np.flatnonzero(np.asarray(hit_rows).any(axis=0))
    return (int(cols[0]), int(cols[-1]) + 1) if cols.size else (0, 0)
