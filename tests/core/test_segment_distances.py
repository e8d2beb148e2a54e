"""The way checks' point-to-segment distances: against hand calculations, and bit for bit
against the plain formula they were rewritten from (the flights must not change)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gcs_guidance.core.engine import _segment_sq_distances


def _plain(a: np.ndarray, d: np.ndarray, p: np.ndarray) -> np.ndarray:
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(
        (
            (p[None, :, 0] - a[:, None, 0]) * d[:, None, 0]
            + (p[None, :, 1] - a[:, None, 1]) * d[:, None, 1]
        )
        / dd[:, None],
        0.0,
        1.0,
    )
    gx = a[:, None, 0] + t * d[:, None, 0] - p[None, :, 0]
    gy = a[:, None, 1] + t * d[:, None, 1] - p[None, :, 1]
    return np.asarray(gx * gx + gy * gy)


def test_distances_by_hand() -> None:
    a = np.array([[0.0, 0.0], [2.0, 2.0]])
    d = np.array([[10.0, 0.0], [0.0, 0.0]])  # a 10 m segment along x; a single point
    p = np.array([[5.0, 3.0], [13.0, 4.0], [-3.0, -4.0]])
    got = _segment_sq_distances(a, d, p)
    # Beside the segment: 3 m off it. Beyond its end (10, 0): 3, 4 -> 5 m. Before its start.
    assert got[0].tolist() == [9.0, 25.0, 25.0]
    # The zero-length segment is its point (2, 2).
    assert got[1].tolist() == [9.0 + 1.0, 121.0 + 4.0, 25.0 + 36.0]


coords = st.floats(-2000.0, 2000.0, allow_nan=False, width=64)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 12).flatmap(
        lambda s: st.tuples(
            arrays(np.float64, (s, 2), elements=coords),
            arrays(np.float64, (s, 2), elements=coords),
        )
    ),
    st.integers(0, 30).flatmap(lambda m: arrays(np.float64, (m, 2), elements=coords)),
)
def test_bit_for_bit_the_plain_formula(
    segments: tuple[np.ndarray, np.ndarray], p: np.ndarray
) -> None:
    a, d = segments
    got = _segment_sq_distances(a, d, p)
    assert got.shape == (a.shape[0], p.shape[0])
    assert np.array_equal(got, _plain(a, d, p))
    # Views (the callers pass slices of one polyline) give the same as copies.
    poly = np.concatenate([a, a[-1:] + 1.0])
    assert np.array_equal(
        _segment_sq_distances(poly[:-1], poly[1:] - poly[:-1], p),
        _plain(poly[:-1].copy(), (poly[1:] - poly[:-1]).copy(), p),
    )
