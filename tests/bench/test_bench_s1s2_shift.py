"""benchmarks/bench_s1s2_shift.py moves a pair's reference by a known translation and composes the
truth with it: the moved reference shows image0's content where the new truth says."""
from __future__ import annotations

import numpy as np
from _bench import load_benchmark

from ufm_coreg.demo import texture
from ufm_coreg.geo.homography import apply_homography
from ufm_coreg.eval.pairs import EvalPair


def test_shifted_reference_follows_the_composed_truth():
    bench = load_benchmark("bench_s1s2_shift")
    X, Y = np.meshgrid(np.arange(160.0) * 10, np.arange(128.0) * 10)
    img = texture(X, Y, seed=1).astype(np.float32)
    H = np.array([[1.0, 0, 3.0], [0, 1.0, -2.0], [0, 0, 1]])
    # image1(H p) = image0(p): image1 is image0 moved by (3, -2), computed exactly
    img1 = texture(X - 30.0, Y + 20.0, seed=1).astype(np.float32)
    pair = EvalPair("same-grid", bench.CATEGORY, "t", img, img1, H, ("optical", "sar"), None, None)
    moved, valid, H2 = bench.shifted(pair, 20.0, np.random.default_rng(0))
    t = H2[:2, 2] - H[:2, 2]
    assert abs(np.hypot(*t) - 20.0) < 1e-9 and np.allclose(H2[:2, :2], np.eye(2))
    p = np.array([[60.0, 50.0], [90.0, 70.0], [100.0, 60.0]])
    q = apply_homography(H2, p)
    for (x0, y0), (x1, y1) in zip(p, q):
        assert valid[int(round(y1)), int(round(x1))]
        # bilinear sample of the moved reference at the mapped point = image0 at p
        xi, yi = int(np.floor(x1)), int(np.floor(y1))
        fx, fy = x1 - xi, y1 - yi
        v = (moved[yi, xi] * (1 - fx) * (1 - fy) + moved[yi, xi + 1] * fx * (1 - fy)
             + moved[yi + 1, xi] * (1 - fx) * fy + moved[yi + 1, xi + 1] * fx * fy)
        assert abs(v - img[int(y0), int(x0)]) < 0.02
    assert not valid.all()  # the overlap shrinks with the move
