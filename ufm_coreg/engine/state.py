"""The run state: one object every stage of :mod:`ufm_coreg.engine` reads and fills in.

A stage takes the :class:`RunState`, reads what the earlier stages put there and sets its own
fields; nothing else passes between stages. Fields are grouped by the stage that sets them.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..config import CoregConfig, FitConfig
    from ..execute.tasks import MatcherSpec, TileResult, TileTask
    from ..geo.gcps import GCPSet
    from ..geo.grid import GridSpec
    from ..geo.masks import WorkMasks
    from ..geo.quality import Verdict
    from ..geo.raster import BandSelection, RasterInfo
    from ..geo.tiling import Coverage, Tile
    from ..geo.transforms import Transform
    from ..progress import Reporter

__all__ = ["RunState", "Side", "Timer", "REPORTED", "make_config"]

log = logging.getLogger(__name__)

#: ``extra`` of a log record whose message also went to the Reporter: a front end that shows the
#: Reporter's messages drops these records (ufm_coreg.cli.options.setup_logging), so each warning
#: reaches the user once; Python callers without a Reporter get them through logging
REPORTED = {"ufm_reported": True}


class Timer:
    """Seconds per stage (``lap``), summed when a name repeats; ``done`` adds the total."""

    def __init__(self):
        self.t = {}
        self._start = time.perf_counter()
        self._last = self._start

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.t[name] = round(self.t.get(name, 0.0) + now - self._last, 4)
        self._last = now

    def done(self) -> dict:
        out = dict(self.t)
        out["total"] = round(time.perf_counter() - self._start, 4)
        return out


def make_config(config, overrides) -> "CoregConfig":
    """A :class:`~ufm_coreg.config.CoregConfig` from None, a config or a dict, with flat ``overrides``."""
    from ..config import CoregConfig
    from ..errors import ConfigError

    if config is None:
        cfg = CoregConfig()
    elif isinstance(config, CoregConfig):
        cfg = config
    elif isinstance(config, dict):
        cfg = CoregConfig.from_dict(config)
    else:
        raise ConfigError(f"config must be a CoregConfig or a dict, got {type(config).__name__}")
    return cfg.replace(overrides) if overrides else cfg


@dataclass
class Side:
    """A modality choice of one side: ``name``, ``source`` (``given`` | ``guessed``), ``reason``."""

    name: str
    source: str
    reason: str


@dataclass
class RunState:
    """Everything one :func:`~ufm_coreg.engine.run.coregister` run knows, stage by stage."""

    # the call
    cfg: CoregConfig
    reporter: Reporter
    timer: Timer
    moving_path: Any
    reference_path: Any
    output: Any = None
    executor: Any = None  # an Executor passed in (not closed by the run), or None
    scratch: str | None = None  # a folder for the work-grid mask rasters, removed when the run ends
    #: every warning of the run so far (the verdict's prior warnings)
    warnings: list[str] = field(default_factory=list)

    # plan.open_inputs: rasters, bands, output paths, the fit settings the output allows
    mov: RasterInfo | None = None
    ref: RasterInfo | None = None
    mov_bands: BandSelection | None = None
    ref_bands: BandSelection | None = None
    targets: dict[str, Path] = field(default_factory=dict)
    fit_cfg: FitConfig | None = None

    # plan.plan_tiles: grids, valid coverage, tiles (the tile size is cfg.tiling.tile_size)
    mov_grid: GridSpec | None = None
    ref_grid: GridSpec | None = None
    grid: GridSpec | None = None  # the work grid
    grid_info: dict = field(default_factory=dict)
    coverage: Coverage | None = None
    tiles: list[Tile] = field(default_factory=list)
    selected: list[Tile] = field(default_factory=list)
    statuses: dict = field(default_factory=dict)  # tile id -> (status, valid fraction estimate)

    # plan.choose_matcher: modalities of both sides, the matcher and its specs
    sides: dict[str, Side] = field(default_factory=dict)  # "moving" / "reference"
    matcher_name: str = ""
    matcher_reason: str = ""
    spec: MatcherSpec | None = None  # the scene tiles' matcher
    pair_spec: MatcherSpec | None = None  # the pair-level search's matcher (the matcher's own cascade)

    # masks.prepare_masks
    masks: WorkMasks | None = None
    min_valid_of: dict = field(default_factory=dict)  # tile id -> min_valid with masks ANDed in

    # match.search_offset: rotation and coarse search
    rotation: dict | None = None
    warp: tuple | None = None  # the rotation search's moving warp (2×3), or None
    coarse: dict = field(default_factory=dict)
    offset: tuple = (0, 0)  # whole work px every moving tile is read displaced by

    # match.match_tiles / match.search_pairs
    tasks: list[TileTask] = field(default_factory=list)
    results: dict[int, TileResult] = field(default_factory=dict)
    executor_name: str = ""
    pair_searched: list = field(default_factory=list)

    # gcps.collect_gcps / gcps.filter_gcps
    raw: GCPSet | None = None
    kept: GCPSet | None = None  # after masks, filters, de-duplication and the fit cap
    uncapped: GCPSet | None = None  # before the fit cap
    stages: list = field(default_factory=list)  # the GCP stages' reports (filled once the filters ran)
    dedup: dict = field(default_factory=dict)

    # fit.fit_transform / fit.reject_outliers
    T: Transform | None = None
    fit_rep: dict = field(default_factory=dict)
    final: GCPSet | None = None  # the GCPs the fit kept
    accuracy: dict = field(default_factory=dict)

    # verdict.decide / verdict.refuse_unfitted
    verdict: Verdict | None = None
    applied: Transform | None = None  # what the output is written with (None: nothing)
    tile_rows: list = field(default_factory=list)
    report: dict = field(default_factory=dict)

    # write.write_outputs / write.write_evidence
    written: dict[str, str] = field(default_factory=dict)

    @property
    def modalities(self) -> tuple[str, str]:
        """(moving, reference) modality names."""
        return self.sides["moving"].name, self.sides["reference"].name

    @property
    def n_raw(self) -> int:
        return len(self.raw) if self.raw is not None else 0

    @property
    def refused(self) -> bool:
        """The verdict is ``refused`` and ``--force`` does not write it anyway."""
        return self.verdict is not None and self.verdict.status == "refused" and not self.cfg.quality.force

    def warn(self, msg: str) -> None:
        """A warning of the run: kept for the verdict, logged once, handed to the Reporter."""
        self.warnings.append(msg)
        log.warning(msg, extra=REPORTED)
        self.reporter.warning(msg)
