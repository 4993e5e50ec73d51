"""The engine's coarse search, called by :func:`ufm_coreg.api.coregister` before the tiles are matched.

Every tile matcher searches a bounded displacement: the network was trained on pairs at most 24 px
apart, the structural and classical matchers search ± ``max_shift`` (16 px by default) around zero.
A scene whose georeferencing is off by more (a few hundred metres on 10-m data) would leave every
tile unmatched and the run refused. So before tiling, both rasters are read once onto a coarse
version of the work grid (at most ``COARSE_MAX_PX`` pixels a side and coarse enough for the search
to span at most ``COARSE_MAX_SEARCH_PX`` of its pixels; GDAL's ``average`` resampling)
and the structural matcher (:class:`~ufm_coreg.matching.structural.StructuralMatcher`: CFOG features,
modality-independent; its template vote searches ± ``search`` px) estimates one displacement for the
whole overlap. When the estimate is confident (at least ``MIN_AGREEING`` templates, and
``MIN_AGREEMENT`` of those matched, agree on it within ``AGREE_PX`` coarse px) and at least
``APPLY_MIN_PX`` work px, every
tile task reads the moving raster displaced by it, rounded to whole work pixels
(:attr:`ufm_coreg.execute.tasks.TileTask.moving_offset`), and the GCPs are moved back; everything
after the matching (filters, fit, verdict, warp) runs in the original frame. A smaller displacement
is left to the tile matchers, which search it themselves, so a pair that is nearly aligned is
matched exactly as without this stage.

A thermal band against a reflective one whose clouds the cloud screen masked (a ``screened`` pair,
:func:`ufm_coreg.engine.masks.screened_pair`) gets one more step, :func:`screened_offset`: the whole
overlap's displacement by masked correlation over the pixels clear in both, ±
:data:`~ufm_coreg.matching.structural.SCREENED_TILE_SHIFT` work px around the coarse estimate (when
applied), always applied: its tiles search only ± SCREENED_RADIUS px around it. The whole scene
decides because single tiles of a cloud field do not: on the cloudy Landsat-8 subset the two
upper 512-px tiles correlate best at the clouds' displacement, the whole overlap at the ground's.

The default search is ± ``SEARCH_FRACTION`` of the overlap's shorter side, within ``SEARCH_MIN_PX``
and ``SEARCH_MAX_PX``; ``--max-shift`` sets it; ``coarse_search="off"`` (``--coarse-search off``)
skips the stage. The run's masks (mask files, QA bands, the cloud screen; :mod:`ufm_coreg.geo.masks`)
apply here too, decimated so that a coarse pixel is masked when any of its work pixels is: on the
cloudy Landsat-8 subset the unmasked thermal and red bands agree on the cloud field's parallax, about
12 px away from the ground, and the vote follows it.
"""
from __future__ import annotations

import logging
import math
import time

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["coarse_offset", "screened_offset", "search_radius", "COARSE_MAX_PX", "COARSE_MAX_SEARCH_PX", "SEARCH_FRACTION",
           "SEARCH_MIN_PX", "SEARCH_MAX_PX", "APPLY_MIN_PX", "AGREE_PX", "MIN_AGREEING", "MIN_AGREEMENT"]

#: the coarse grid has at most this many pixels on its longer side ...
COARSE_MAX_PX = 512
#: ... and is coarse enough for the search to span at most this many of its pixels (memory and time
#: of the template vote grow with the square of the search window)
COARSE_MAX_SEARCH_PX = 96
#: default search radius: this share of the overlap's shorter side (work px), within
#: [SEARCH_MIN_PX, SEARCH_MAX_PX] (2.56 km on 10-m data; --max-shift searches farther)
SEARCH_FRACTION = 0.2
SEARCH_MIN_PX = 64.0
SEARCH_MAX_PX = 256.0
#: the structural matcher's templates on the coarse grid: side, spacing (px) and the share of their
#: pixels (and of their search windows') that must be valid
TEMPLATE_PX = 64
TEMPLATE_STEP = 32
TEMPLATE_MIN_VALID = 0.5
#: a displacement below this (work px) is left to the tile matchers
APPLY_MIN_PX = 16.0
#: matches within this many coarse px of the estimate agree with it
AGREE_PX = 2.0
#: fewest templates that agree with the estimate, and their least share of the matched templates
MIN_AGREEING = 8
MIN_AGREEMENT = 0.75


def search_radius(grid, max_shift: float | None) -> float:
    """The radius the coarse search covers, in work px: ``max_shift`` when given, else
    ``SEARCH_FRACTION`` of the grid's shorter side within [``SEARCH_MIN_PX``, ``SEARCH_MAX_PX``]."""
    if max_shift is not None:
        return float(max_shift)
    return min(SEARCH_MAX_PX, max(SEARCH_MIN_PX, SEARCH_FRACTION * min(grid.width, grid.height)))


def _read(path, bands, cgrid):
    import rasterio
    from rasterio.windows import Window

    from .geo.raster import read_on_grid, warped_vrt

    with rasterio.open(path) as src, warped_vrt(src, cgrid, "average") as vrt:
        return read_on_grid(vrt, bands, Window(0, 0, cgrid.width, cgrid.height), src, cgrid)


def _coarse_mask(path, cgrid) -> np.ndarray:
    """(h, w) bool valid of a work-grid mask raster on the coarse grid: a coarse pixel is valid only
    when every work pixel it covers is (the coarse grid has the work grid's extent)."""
    import rasterio
    from rasterio.crs import CRS
    from rasterio.enums import Resampling
    from rasterio.vrt import WarpedVRT

    with rasterio.open(path) as src, WarpedVRT(src, crs=CRS.from_wkt(cgrid.crs_wkt), transform=cgrid.affine,
                                               width=cgrid.width, height=cgrid.height,
                                               resampling=Resampling.min) as vrt:
        return vrt.read(1) > 0


def coarse_offset(moving, reference, grid, modalities, max_shift: float | None = None, mode: str = "auto",
                  masks=None) -> dict:
    """The coarse search's finding, a dict for the report:

    ``offset`` [dx, dy] the whole work px every moving tile is read displaced by ([0, 0] when not
    applied), ``applied``, ``estimate_px`` [dx, dy] (work px, None when nothing was found),
    ``confident``, ``reason``, ``search_px``, ``factor`` (work px per coarse px), ``coarse_size``
    [w, h], ``vote_agreement``, ``n_matches``, ``n_agreeing``, ``seconds``.

    ``moving``/``reference``: (path, :class:`~ufm_coreg.geo.raster.BandSelection`); ``grid``: the
    work grid; ``modalities``: (moving, reference); ``mode``: ``"auto"`` or ``"off"``; ``masks``: the
    run's :class:`~ufm_coreg.geo.masks.WorkMasks` or None.
    """
    t0 = time.perf_counter()
    out = {"mode": mode, "applied": False, "offset": [0, 0], "estimate_px": None, "confident": False,
           "reason": "", "search_px": None, "factor": None, "coarse_size": None, "vote_agreement": None,
           "n_matches": 0, "n_agreeing": 0, "seconds": 0.0}
    radius = search_radius(grid, max_shift)
    if mode == "off" or radius <= APPLY_MIN_PX:
        out["reason"] = "off" if mode == "off" else f"--max-shift {radius:g} px is below {APPLY_MIN_PX:g} px"
        return out
    from .geo.tiling import coarse_grid
    from .matching.structural import StructuralMatcher

    cgrid, _ = coarse_grid(grid, max(1.0, max(grid.width, grid.height) / COARSE_MAX_PX, radius / COARSE_MAX_SEARCH_PX))
    fx, fy = grid.width / cgrid.width, grid.height / cgrid.height
    f = max(fx, fy)
    out.update(search_px=round(radius, 2), factor=round(f, 4), coarse_size=[cgrid.width, cgrid.height])
    # both rasters at once (GDAL releases the GIL while it decodes; one dataset handle per thread),
    # with the caller's GDAL options (rasterio keeps them per thread)
    import rasterio
    from concurrent.futures import ThreadPoolExecutor

    try:
        options = dict(rasterio.env.getenv())
    except rasterio.errors.EnvError:  # no rasterio.Env active
        options = {}

    def read(side):
        with rasterio.Env(**options):
            return _read(side[0], side[1], cgrid)

    with ThreadPoolExecutor(max_workers=2) as pool:
        (m_img, m_valid), (r_img, r_valid) = pool.map(read, (moving, reference))
    if masks is not None and masks.any():
        with rasterio.Env(**options):
            if masks.path("moving"):
                m_valid = m_valid & _coarse_mask(masks.path("moving"), cgrid)
            if masks.path("reference"):
                r_valid = r_valid & _coarse_mask(masks.path("reference"), cgrid)
    # 64-px templates every 32 coarse px, half of each valid enough (a clouded scene keeps few fully
    # clear 64² windows at this scale): the estimate is their median, a denser lattice adds only time
    matcher = StructuralMatcher(template_size=TEMPLATE_PX, step=TEMPLATE_STEP, max_shift=max(1.0, radius / f),
                                min_valid=TEMPLATE_MIN_VALID)
    res = matcher.match(m_img, r_img, modalities=modalities, mask0=m_valid, mask1=r_valid)
    ex = res.extras or {}
    out["vote_agreement"] = ex.get("global_distinctiveness") if ex.get("global_method") == "template vote" else None
    out["n_matches"] = len(res)
    if not len(res):
        out.update(reason=f"no match on the coarse grid ({ex.get('reason', 'nothing found')})",
                   seconds=round(time.perf_counter() - t0, 3))
        return out
    d = res.keypoints0 - res.keypoints1          # moving minus reference, coarse px
    med = np.median(d, axis=0)
    agree = np.abs(d - med).max(axis=1) <= AGREE_PX
    n_agree = int(agree.sum())
    est = med * np.array([fx, fy])
    out.update(estimate_px=[round(float(est[0]), 2), round(float(est[1]), 2)], n_agreeing=n_agree)
    # the test is the templates' agreement after the local search around the vote's estimate (± 8
    # coarse px): around a right estimate the clear templates peak on one displacement, around a wrong
    # one on scattered ones. The vote's own agreement is reported, not required: on a clouded scene
    # most of its wide-search templates see cloud edges (13-44 % agreeing on the Landsat-8 subset with
    # its clouds masked, every estimate within 0.3 px of the truth). Measured: on the pairs of
    # benchmarks/bench_coarse_search.py 96-100 % of the matched templates agree (its JSON rows), on the
    # 24 unmatchable pairs of tests/trust/test_refusals.py at most 57 % (8 of 14)
    why = []
    if n_agree < MIN_AGREEING or n_agree < MIN_AGREEMENT * len(res):
        why.append(f"{n_agree} of {len(res)} templates agree within {AGREE_PX:g} px "
                   f"(need {MIN_AGREEING} and {MIN_AGREEMENT:.0%})")
    out["confident"] = not why
    size = float(math.hypot(*est))
    if why:
        out["reason"] = "not confident: " + "; ".join(why)
    elif size < APPLY_MIN_PX:
        out["reason"] = f"{size:.1f} px, below {APPLY_MIN_PX:g} px: left to the tile matchers"
    else:
        off = [int(np.rint(est[0])), int(np.rint(est[1]))]
        out.update(applied=True, offset=off,
                   reason=f"{size:.1f} px found on the coarse grid: the moving tiles are read displaced by {off}")
    out["seconds"] = round(time.perf_counter() - t0, 3)
    log.info("coarse search: %s", out["reason"])
    return out


def screened_offset(moving, reference, grid, modalities, masks, coarse: dict) -> dict:
    """The displacement of a screened pair (module doc) for the report's ``coarse_search``:
    ``coarse`` (:func:`coarse_offset`'s finding) updated with ``offset`` (whole work px, applied
    unless nothing overlaps enough) and ``screened`` = ``{"estimate_px", "ncc", "distinctiveness",
    "reason"}``."""
    from .geo.tiling import coarse_grid
    from .matching.structural import SCREENED_GROW_PX, SCREENED_TILE_SHIFT, cfog_features, hide_masked, masked_shift
    from .modalities import normalize

    t0 = time.perf_counter()
    cgrid, _ = coarse_grid(grid, max(1.0, max(grid.width, grid.height) / COARSE_MAX_PX))
    fx, fy = grid.width / cgrid.width, grid.height / cgrid.height
    f = max(fx, fy)
    feats = []
    for side, role, mod in ((moving, "moving", modalities[0]), (reference, "reference", modalities[1])):
        img, ok = _read(side[0], side[1], cgrid)
        clear = _coarse_mask(masks.path(role), cgrid) if masks is not None and masks.path(role) else None
        feats.append(hide_masked(cfog_features(normalize(img, mod, ok), ok), clear,
                                 max(1, int(math.ceil(SCREENED_GROW_PX / f)))))
    centre = np.array(coarse["estimate_px"] if coarse.get("applied") else (0.0, 0.0), float) / [fx, fy]
    d, ncc, distinct = masked_shift(feats[0], feats[1], SCREENED_TILE_SHIFT / f, centre=tuple(centre))
    out = dict(coarse)
    if not np.isfinite(d).all():
        out["screened"] = {"estimate_px": None, "reason": "too little of the overlap clear in both images"}
        return out
    est = d * [fx, fy]
    off = [int(np.rint(est[0])), int(np.rint(est[1]))]
    out.update(applied=True, offset=off)
    out["screened"] = {"estimate_px": [round(float(v), 2) for v in est], "ncc": round(float(ncc), 4),
                       "distinctiveness": round(float(distinct), 4), "seconds": round(time.perf_counter() - t0, 3),
                       "reason": f"masked correlation over the pixels clear in both: ({est[0]:.2f}, {est[1]:.2f}) px; "
                                 f"the moving tiles are read displaced by {off}"}
    out["reason"] = out["screened"]["reason"]
    return out
