"""Dual softmax, match selection and the fine expectation on synthetic inputs with known answers."""
from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from ufm_coreg.model.coarse import (  # noqa: E402
    border_keep,
    cell_centers,
    coarse_matches_blockwise,
    dual_softmax,
    select_matches,
)
from ufm_coreg.model.fine import expectation, gather_windows, window_offsets  # noqa: E402


def test_dual_softmax_known_values():
    sim = torch.tensor([[[10.0, 0.0], [0.0, 10.0]]])
    conf = dual_softmax(sim)
    p = math.exp(10) / (math.exp(10) + 1)
    expected = torch.tensor([[[p * p, (1 - p) ** 2], [(1 - p) ** 2, p * p]]])
    torch.testing.assert_close(conf, expected)
    # a 3x3 case by hand: row softmax times column softmax
    s = torch.tensor([[1.0, 2.0, 0.0], [0.0, 0.0, 3.0], [2.0, 1.0, 1.0]])
    r = s.exp() / s.exp().sum(1, keepdim=True)
    c = s.exp() / s.exp().sum(0, keepdim=True)
    torch.testing.assert_close(dual_softmax(s[None])[0], r * c)


def test_dual_softmax_masks_before_softmax():
    s = torch.tensor([[[1.0, 5.0, 0.0], [0.0, 0.0, 3.0]]])
    mask1 = torch.tensor([[True, False, True]])
    conf = dual_softmax(s, None, mask1)[0]
    assert torch.all(conf[:, 1] == 0)
    # the masked column takes no probability mass: softmax over columns {0, 2} only
    sv = s[0][:, [0, 2]]
    r = sv.exp() / sv.exp().sum(1, keepdim=True)
    c = sv.exp() / sv.exp().sum(0, keepdim=True)
    torch.testing.assert_close(conf[:, [0, 2]], r * c)
    mask0 = torch.tensor([[False, True]])
    conf = dual_softmax(s, mask0, mask1)[0]
    assert torch.all(conf[0] == 0)
    torch.testing.assert_close(conf[1, [0, 2]], torch.softmax(s[0, 1, [0, 2]], 0))


def test_select_matches_threshold_mutual_border():
    # 4x4 grids; centre cells 5, 6, 9, 10 map among themselves, border cells cycle among themselves
    n = 16
    border_cells = [0, 1, 2, 3, 4, 7, 8, 11, 12, 13, 14, 15]
    perm = {5: 10, 10: 5, 6: 9, 9: 6}
    perm.update({a: border_cells[(k + 1) % len(border_cells)] for k, a in enumerate(border_cells)})
    sim = torch.full((1, n, n), -5.0)
    for a, bb in perm.items():
        sim[0, a, bb] = 5.0
    sim[0, 5, 9] = 6.0  # row 5 prefers column 9, which is row 6's partner: (5, 9) is mutual, 6 loses
    conf = dual_softmax(sim)
    b, i, j, c = select_matches(conf, 0.1, (4, 4), (4, 4), border=0)
    expected = {(a, bb) for a, bb in perm.items() if a not in (5, 6)} | {(5, 9)}
    assert set(zip(i.tolist(), j.tolist())) == expected
    assert torch.all(c > 0.1)
    # a threshold above the ambiguous match's confidence removes it
    p59 = float(conf[0, 5, 9])
    assert 0.3 < p59 < 0.9
    b, i, j, c = select_matches(conf, p59 + 0.01, (4, 4), (4, 4), border=0)
    assert set(zip(i.tolist(), j.tolist())) == expected - {(5, 9)}
    # border 1 on a 4x4 grid leaves only the central cells of both images
    b, i, j, c = select_matches(conf, 0.1, (4, 4), (4, 4), border=1)
    assert set(zip(i.tolist(), j.tolist())) == {(5, 9), (9, 6), (10, 5)}
    # the blockwise inference path gives the same matches and confidences
    f0 = torch.randn(2, 64, 8)
    f1 = f0[:, torch.randperm(64)] + 0.2 * torch.randn(2, 64, 8)
    m0, m1 = torch.rand(2, 64) > 0.1, torch.rand(2, 64) > 0.1
    ref = select_matches(dual_softmax(torch.einsum("bnc,bmc->bnm", f0, f1) * 0.7, m0, m1), 0.05, (8, 8), (8, 8), 1, m0, m1)
    fast = coarse_matches_blockwise(f0, f1, 0.7, 0.05, (8, 8), (8, 8), 1, m0, m1, block=24)
    assert len(ref[0]) > 5
    for a, bb in zip(ref[:3], fast[:3]):
        assert torch.equal(a, bb)
    torch.testing.assert_close(ref[3], fast[3])


def test_border_follows_valid_area():
    mask = torch.zeros(1, 4, 6, dtype=torch.bool)
    mask[0, :, :4] = True  # right two columns are padding
    keep = border_keep((4, 6), 1, mask).view(4, 6)
    expected = torch.zeros(4, 6, dtype=torch.bool)
    expected[1:3, 1:3] = True
    assert torch.equal(keep, expected)


def test_cell_centers_convention():
    c = cell_centers(torch.tensor([0, 1, 5, 7]), w_c=5)
    assert c.tolist() == [[3.5, 3.5], [11.5, 3.5], [3.5, 11.5], [19.5, 11.5]]


def test_fine_expectation_two_point_distribution():
    w = 6
    logits = torch.full((1, w * w), -1e4)
    # row 3, columns 2 and 3, probabilities 0.25 and 0.75
    logits[0, 3 * w + 2] = math.log(0.25)
    logits[0, 3 * w + 3] = math.log(0.75)
    mean, var, heat = expectation(logits, w)
    g = torch.arange(w) - (w - 1) / 2  # -2.5 .. 2.5
    ex = 0.25 * g[2] + 0.75 * g[3]
    vx = 0.25 * g[2] ** 2 + 0.75 * g[3] ** 2 - ex**2
    torch.testing.assert_close(mean[0], torch.tensor([float(ex), float(g[3])]))
    torch.testing.assert_close(var[0], torch.tensor(float(vx)))
    assert heat.shape == (1, w, w) and abs(float(heat[0, 3, 3]) - 0.75) < 1e-6


def test_fine_expectation_gaussian_peak_subpixel():
    w = 6
    off = window_offsets(w)
    ox, oy, s = 0.3, -0.4, 0.45
    logits = -(((off[:, 0] - ox) ** 2 + (off[:, 1] - oy) ** 2) / (2 * s * s))[None]
    mean, var, _ = expectation(logits, w)
    # exact discrete answer, computed independently
    import numpy as np

    g = np.arange(w) - (w - 1) / 2
    px = np.exp(-((g - ox) ** 2) / (2 * s * s))
    py = np.exp(-((g - oy) ** 2) / (2 * s * s))
    px, py = px / px.sum(), py / py.sum()
    ex, ey = (px * g).sum(), (py * g).sum()
    vtot = (px * g**2).sum() - ex**2 + (py * g**2).sum() - ey**2
    torch.testing.assert_close(mean[0], torch.tensor([ex, ey], dtype=torch.float32), atol=1e-5, rtol=0)
    torch.testing.assert_close(var[0], torch.tensor(vtot, dtype=torch.float32), atol=1e-5, rtol=0)
    # and it lands near the sub-pixel peak with a variance near the Gaussian's
    assert abs(ex - ox) < 0.06 and abs(ey - oy) < 0.06 and abs(vtot - 2 * s * s) < 0.1
    # masking removes the mass of invalid positions
    valid = torch.ones(1, w * w, dtype=torch.bool)
    valid[0, off[:, 0] > 0] = False
    mean, _, _ = expectation(logits, w, valid)
    assert float(mean[0, 0]) < 0


def test_gather_windows_geometry():
    """Window position k of cell (r, c) is fine pixel 4c + 2 - W/2 + k, i.e. input pixel
    centre + 2 * offset_k; positions outside the image are flagged invalid."""
    hc, wc, w = 3, 4, 6
    hf, wf = 4 * hc, 4 * wc
    ys, xs = torch.meshgrid(torch.arange(hf, dtype=torch.float32), torch.arange(wf, dtype=torch.float32), indexing="ij")
    feat = torch.stack([xs, ys])[None] + 1.0  # +1 so that zero padding is distinguishable
    ids = torch.tensor([0, 6, 11])
    tok, valid = gather_windows(feat, torch.zeros(3, dtype=torch.long), ids, wc, w)
    centres = cell_centers(ids, wc)
    off = window_offsets(w)
    for m in range(3):
        input_px = centres[m][None] + 2 * off  # [W*W, 2]
        fine_px = (input_px - 0.5) / 2
        inside = (fine_px[:, 0] >= 0) & (fine_px[:, 0] < wf) & (fine_px[:, 1] >= 0) & (fine_px[:, 1] < hf)
        assert torch.equal(valid[m], inside)
        torch.testing.assert_close(tok[m][inside] - 1.0, fine_px[inside])
        assert torch.all(tok[m][~inside] == 0)
    # a cell mask marks window positions on invalid coarse cells
    cell_mask = torch.ones(1, hc * wc, dtype=torch.bool)
    cell_mask[0, 7] = False  # right neighbour of cell 6 (row 1, col 2)
    _, valid2 = gather_windows(feat, torch.zeros(1, dtype=torch.long), torch.tensor([6]), wc, w, cell_mask)
    on7 = (tok[1][:, 0] - 1.0 >= 12) & (tok[1][:, 1] - 1.0 >= 4) & (tok[1][:, 1] - 1.0 < 8)
    assert torch.equal(valid2[0], valid[1] & ~on7)
