"""The co-registration engine: one run is a pipeline of named stages over one run state.

``engine.run.coregister`` calls, in order (each a function taking the
:class:`~ufm_coreg.engine.state.RunState` and filling in its part of it):

1. ``plan.open_inputs``      rasters opened and checked, band choice, every output path validated
2. ``plan.plan_tiles``       work grid over the overlap, valid coverage, tiles (``cfg.tiling.tile_size``)
3. ``plan.choose_matcher``   modality of each side (given or guessed), the matcher and its options
4. ``masks.prepare_masks``   mask files, QA bands, cloud screen on the work grid
5. ``match.search_offset``   rotation search (on request) or coarse search: one displacement for the overlap
6. ``match.match_tiles``     tile tasks through the executor (in-process, local pool, Dask)
7. ``match.search_pairs``    pair-level search of the tiles that found too little (UFM)
8. ``gcps.collect_gcps``     matches -> GCPs on the work grid
9. ``gcps.filter_gcps``      masked GCPs dropped, staged filters, de-duplication, fit cap
10. ``fit.fit_transform``    ``T``: the kind asked for, or the cross-validated choice (``auto``)
11. ``fit.reject_outliers``  model-based rejection, refit, accuracy
12. ``verdict.decide``       the verdict (aligned / aligned-with-warnings / refused) and what is applied
13. ``write.write_outputs``  raster, exports, tile map and report, atomically

A run refused before stage 11 or at stage 12 writes only its evidence (``write.write_evidence``) and
raises (``verdict.refusal_error``). The public entry points are re-exported by :mod:`ufm_coreg.api`.
"""
from __future__ import annotations

from .result import SUMMARY_PROTOCOL, CoregResult
from .run import apply_solution, coregister
from .state import RunState

__all__ = ["coregister", "apply_solution", "CoregResult", "SUMMARY_PROTOCOL", "RunState"]
