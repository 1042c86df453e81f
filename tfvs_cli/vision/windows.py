"""Pixel windows of the fast image paths: rectangles merged while two overlap.

Shared by the windowed dot renderer (:mod:`tfvs_cli.vision.render`) and the windowed blob
tracker (:mod:`tfvs_cli.vision.blobs`); a merged window is processed once, so no pixel is
rendered or measured twice.
"""

from __future__ import annotations


def merge_windows(windows, width: int, height: int) -> list[tuple[tuple[int, int, int, int],
                                                                list[int]]]:
    """Clip rectangles to the image and merge (bounding box) any two that overlap.

    Parameters
    ----------
    windows : sequence of (x0, y0, x1, y1)
        Pixels ``x0 .. x1 - 1``, ``y0 .. y1 - 1``.
    width, height : int
        Image size, px.

    Returns
    -------
    merged : list of ((x0, y0, x1, y1), members)
        Disjoint rectangles and the indices of the input windows each one holds (empty
        inputs after clipping are dropped).
    """
    wins = []
    for k, (x0, y0, x1, y1) in enumerate(windows):
        x0, y0 = max(int(x0), 0), max(int(y0), 0)
        x1, y1 = min(int(x1), width), min(int(y1), height)
        if x1 > x0 and y1 > y0:
            wins.append(((x0, y0, x1, y1), [k]))
    merged = True
    while merged:
        merged = False
        for a in range(len(wins)):
            for b in range(a + 1, len(wins)):
                (A, ka), (B, kb) = wins[a], wins[b]
                if A[0] < B[2] and B[0] < A[2] and A[1] < B[3] and B[1] < A[3]:
                    wins[a] = ((min(A[0], B[0]), min(A[1], B[1]), max(A[2], B[2]),
                                max(A[3], B[3])), ka + kb)
                    del wins[b]
                    merged = True
                    break
            if merged:
                break
    return wins
