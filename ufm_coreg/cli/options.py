"""Options and habits shared by every command: verbosity, progress, ``--co``, ``--json``, the error edge.

The error edge (:func:`run_command`) is where library exceptions become exit codes: a
:class:`~ufm_coreg.errors.UfmError` prints ``ufm-coreg: error: <message>`` (one line, a traceback
only with ``-v``) and exits with its ``exit_code`` (1 failed, 2 bad input, 130 cancelled);
``KeyboardInterrupt`` exits 130. With ``--progress json`` the error is also a JSON line on stderr;
with ``--json`` a summary object (``status`` = ``failed``/``cancelled``) is printed on stdout.
"""
from __future__ import annotations

import contextlib
import json
import logging
import sys
import traceback
from typing import Callable

import click

from ..config import RESAMPLINGS

__all__ = [
    "verbosity_options",
    "output_options",
    "progress_option",
    "parse_creation_options",
    "TqdmReporter",
    "StderrReporter",
    "make_reporter",
    "setup_logging",
    "run_command",
    "print_summary",
    "executor_options",
    "cli_executor",
    "trust_options",
    "trust_overrides",
]


def verbosity_options(f):
    f = click.option("-q", "--quiet", count=True, help="Less output (warnings hidden with -q, errors only).")(f)
    f = click.option("-v", "--verbose", count=True, help="More output (-v info, -vv debug and tracebacks).")(f)
    return f


def progress_option(f):
    return click.option(
        "--progress",
        type=click.Choice(["bar", "json", "none"]),
        default=None,
        help="Progress on stderr: a bar (default when stderr is a terminal), JSON lines (for programs such "
        "as the QGIS plugin) or none (default otherwise).",
    )(f)


def output_options(f):
    f = click.option("--overwrite", "-overwrite", is_flag=True, default=None, help="Replace existing output files.")(f)
    f = click.option("--json", "json_summary", is_flag=True, help="Print a JSON summary on stdout.")(f)
    f = click.option(
        "--co", "-co", "creation_options", multiple=True, metavar="KEY=VAL",
        help="GDAL creation option for the output raster (repeatable), e.g. --co COMPRESS=ZSTD.",
    )(f)
    f = click.option("--of", "-of", "output_format", type=click.Choice(["COG", "GTiff"], case_sensitive=False),
                     default=None, help="Output raster format (default COG).")(f)
    f = click.option("--resampling", "-r", type=click.Choice(RESAMPLINGS),
                     default=None, help="GDAL warp kernel of the output raster, as gdalwarp -r names it "
                     "(default cubic; nearest = near).")(f)
    f = click.option("--no-resample", is_flag=True, default=None,
                     help="Shift/affine only: keep the original pixels and write a corrected geotransform.")(f)
    return f


def rotation_options(f):
    """``--rotation-search`` and ``--rotation-step`` (``MatchingConfig.rotation_search``, :mod:`ufm_coreg.rotation`)."""
    f = click.option("--rotation-step", type=click.FloatRange(1.0, 180.0), default=None,
                     help="Angle step of --rotation-search in degrees (default 90: tries 0/90/180/270; "
                     "30 tries 12 angles and costs three times as much).")(f)
    f = click.option("--rotation-search", is_flag=True, default=None,
                     help="Before matching, also try the moving image rotated in steps of --rotation-step on a "
                     "coarse grid, and read its tiles through the rotation that matches best (for a rotated "
                     "or flipped georeferencing; off by default; the report's rotation_search says what "
                     "was found and its cost in seconds).")(f)
    return f


def executor_options(f):
    """``--executor`` and ``--dask-scheduler`` (used with ``--workers``); see :func:`cli_executor`."""
    f = click.option("--dask-scheduler", default=None, metavar="ADDRESS",
                     help="Match tiles on a running Dask cluster (tcp://host:8786); its workers need the same "
                     "ufm-coreg version, the weights, and read access to the raster paths.")(f)
    f = click.option("--executor", "executor_kind", type=click.Choice(["auto", "in-process", "pool", "dask"]),
                     default=None, help="Where tiles are matched: auto (in-process; a local process pool with "
                     "--workers N > 1), in-process, pool, or dask (a local Dask cluster of --workers processes, "
                     "or the cluster at --dask-scheduler).")(f)
    return f


@contextlib.contextmanager
def cli_executor(kind: str | None, scheduler: str | None, workers: int | None, gdal_cache_mb: int = 64):
    """The executor the options ask for, closed on exit; ``None`` when the engine makes its own
    (``--executor auto`` without a scheduler: in-process, or a pool from ``workers``)."""
    if (kind in (None, "auto")) and not scheduler:
        yield None
        return
    from ..execute import make_executor

    ex = make_executor(workers or 1, gdal_cache_mb, kind or "auto", scheduler)
    try:
        yield ex
    finally:
        ex.close()


def parse_creation_options(values) -> dict:
    """``("COMPRESS=ZSTD", "BLOCKSIZE=256")`` -> ``{"COMPRESS": "ZSTD", "BLOCKSIZE": "256"}``."""
    out = {}
    for v in values or ():
        if "=" not in v or not v.split("=", 1)[0].strip():
            raise click.BadParameter(f"{v!r} is not KEY=VAL (e.g. --co COMPRESS=DEFLATE)", param_hint="--co")
        k, val = v.split("=", 1)
        out[k.strip().upper()] = val.strip()
    return out


def parse_matcher_options(values, option: str = "--matcher-option") -> dict:
    """``("amp=false", "max_side=256")`` -> ``{"amp": False, "max_side": 256}``: values are
    read as true/false, none, an integer, a number, or else kept as text (checked against the
    matcher's own options by the engine). ``option``: the CLI option named in the error."""
    out = {}
    for v in values or ():
        if "=" not in v or not v.split("=", 1)[0].strip():
            raise click.BadParameter(f"{v!r} is not KEY=VAL (e.g. {option} max_side=256)", param_hint=option)
        k, val = (x.strip() for x in v.split("=", 1))
        low = val.lower()
        if low in ("true", "false"):
            out[k] = low == "true"
        elif low in ("none", "null"):
            out[k] = None
        else:
            for cast in (int, float):
                try:
                    out[k] = cast(val)
                    break
                except ValueError:
                    continue
            else:
                out[k] = val
    return out


def matcher_option(f):
    return click.option(
        "--matcher-option", "matcher_options", multiple=True, metavar="KEY=VAL",
        help="Option of the tile matcher (repeatable), e.g. --matcher-option max_side=256 or "
             "--matcher-option preset=pair for UFM (docs/MODEL.md lists them).",
    )(f)


class _StderrHandler(logging.StreamHandler):
    """A handler that writes to the ``sys.stderr`` of the moment (the process's, or a test
    runner's), not to the stream that was current when the handler was made."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


class _LowerLevelFormatter(logging.Formatter):
    """``ufm-coreg: warning: ...``, as the Reporter's lines (not ``WARNING``)."""

    def format(self, record):
        level = record.levelname
        record.levelname = level.lower()
        try:
            return super().format(record)
        finally:
            record.levelname = level


def setup_logging(verbose: int, quiet: int) -> None:
    level = logging.WARNING
    if verbose >= 2:
        level = logging.DEBUG
    elif verbose == 1:
        level = logging.INFO
    elif quiet:
        level = logging.ERROR
    root = logging.getLogger("ufm_coreg")
    root.setLevel(level)
    if not any(getattr(h, "_ufm_cli", False) for h in root.handlers):
        h = _StderrHandler()
        h.setFormatter(_LowerLevelFormatter("ufm-coreg: %(levelname)s: %(message)s"))
        # a record the library also handed to the Reporter (extra=ufm_coreg.api.REPORTED) is printed
        # by the Reporter: each warning once
        h.addFilter(lambda record: not getattr(record, "ufm_reported", False))
        h._ufm_cli = True
        root.addHandler(h)
    for h in root.handlers:
        if getattr(h, "_ufm_cli", False):
            h.setLevel(level)
    # warnings reach the user through the reporter; keep the library logger from repeating them
    root.propagate = False


class StderrReporter:
    """Reports warnings (and info with -v) as lines on stderr; no progress."""

    def __init__(self, verbose: int = 0, quiet: int = 0):
        self.verbose, self.quiet = verbose, quiet

    def progress(self, fraction, message=None):
        pass

    def info(self, message):
        if self.verbose:
            click.echo(f"ufm-coreg: {message}", err=True)

    def warning(self, message):
        if not self.quiet:
            click.echo(f"ufm-coreg: warning: {message}", err=True)

    def is_cancelled(self):
        return False

    def close(self):
        pass


class TqdmReporter(StderrReporter):
    """A tqdm progress bar on stderr (0-100 %); messages are written above the bar."""

    def __init__(self, verbose: int = 0, quiet: int = 0, desc: str = "ufm-coreg"):
        super().__init__(verbose, quiet)
        from tqdm import tqdm

        self._tqdm = tqdm
        self.bar = tqdm(total=100, file=sys.stderr, desc=desc, unit="%", leave=False, dynamic_ncols=True,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")
        self._last = 0.0

    def progress(self, fraction, message=None):
        pct = max(self._last, min(100.0, 100.0 * float(fraction)))
        self.bar.n = round(pct, 1)
        self._last = pct
        if message:
            self.bar.set_postfix_str(message, refresh=False)
        self.bar.refresh()

    def info(self, message):
        if self.verbose:
            self._tqdm.write(f"ufm-coreg: {message}", file=sys.stderr)

    def warning(self, message):
        if not self.quiet:
            self._tqdm.write(f"ufm-coreg: warning: {message}", file=sys.stderr)

    def close(self):
        self.bar.close()


class _JsonReporter:
    def __init__(self):
        from ..progress import JsonLinesReporter

        self.inner = JsonLinesReporter(sys.stderr)

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def error(self, message: str, exit_code: int) -> None:
        self.inner._emit({"event": "error", "message": message, "exit_code": exit_code})

    def close(self):
        pass


def make_reporter(mode: str | None, verbose: int = 0, quiet: int = 0):
    """``bar`` | ``json`` | ``none`` (None: a bar when stderr is a terminal and not ``-q``, else none)."""
    if mode is None:
        mode = "bar" if (sys.stderr.isatty() and not quiet) else "none"
    if mode == "json":
        return _JsonReporter()
    if mode == "bar":
        return TqdmReporter(verbose, quiet)
    return StderrReporter(verbose, quiet)


def _terminate_as_interrupt():
    """Make SIGTERM (how QGIS and other front ends stop a subprocess) raise KeyboardInterrupt, so the
    engine removes its temporary files exactly as for Ctrl-C. Returns the previous handler."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGTERM"):
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):  # pragma: no cover - not in the main thread of the interpreter
        return None


def _restore_signal(previous) -> None:
    import signal

    if previous is not None:
        try:
            signal.signal(signal.SIGTERM, previous)
        except (ValueError, OSError):  # pragma: no cover
            pass


def _failure_summary(status: str, message: str, exit_code: int, result=None) -> dict:
    """The ``--json`` object of a failed run (``status`` = ``failed``/``cancelled``); a refused run's
    result (``exc.result``) adds its verdict (``verdict.status`` = ``refused``), evidence and counts;
    no raster was written, so ``output`` stays None; ``outputs`` lists what a refused run did write (its
    report and tile map)."""
    from ..api import SUMMARY_PROTOCOL

    out = {"protocol": SUMMARY_PROTOCOL, "outputs": {}, "status": status, "output": None, "report": None,
           "transform": None, "n_gcps": 0, "rmse_px": None, "shift_px": None, "verdict": None, "error": message,
           "exit_code": exit_code}
    if result is not None and callable(getattr(result, "summary", None)):
        keep = ("outputs", "report", "transform", "n_gcps", "rmse_px", "shift_px", "verdict")
        out.update({k: v for k, v in result.summary().items() if k in keep})
    return out


def trust_options(f):
    """Masks and the quality verdict: ``--moving-mask``/``--reference-mask``, QA bands,
    ``--cloud-screen``, ``--min-quality``/``--strict``, ``--force``, ``--min-correction``, ``--tile-map``."""
    from ..geo.masks import QA_TYPES
    from .gdal_habits import output_path

    qa_types = click.Choice(list(QA_TYPES))
    opts = [
        click.option("--moving-mask", type=click.Path(path_type=str), default=None,
                     help="Mask raster for the moving image (any CRS): 0 = masked, nonzero = valid."),
        click.option("--reference-mask", type=click.Path(path_type=str), default=None,
                     help="Mask raster for the reference image (any CRS): 0 = masked, nonzero = valid."),
        click.option("--moving-qa", type=click.Path(path_type=str), default=None,
                     help="Quality band of the moving product (Landsat BQA/QA_PIXEL, Sentinel-2 SCL/QA60): "
                     "clouds, cloud shadows, cirrus and snow are masked."),
        click.option("--moving-qa-type", type=qa_types, default=None, help="Layout of --moving-qa (default: from the name)."),
        click.option("--reference-qa", type=click.Path(path_type=str), default=None,
                     help="Quality band of the reference product (as --moving-qa)."),
        click.option("--reference-qa-type", type=qa_types, default=None, help="Layout of --reference-qa."),
        click.option("--qa-classes", default=None, metavar="LIST",
                     help="QA classes to mask, comma-separated (cloud,cloud_shadow,cirrus,snow,water; "
                     "default cloud,cloud_shadow,cirrus,snow)."),
        click.option("--cloud-screen/--no-cloud-screen", default=None,
                     help="Built-in cloud/water screen for optical data without a QA band. Default: on for a "
                     "pair of reflective bands without a QA band or mask file when the pair shows clouds "
                     "(bright in both bands and moving against the ground), and on a reflective/thermal pair "
                     "whose bright areas are cold in the thermal band "
                     "(docs/trust.md); --cloud-screen: on both sides whatever they carry; --no-cloud-screen: off."),
        click.option("--min-quality", type=click.Choice(["aligned", "aligned-with-warnings"]), default=None,
                     help="Lowest verdict whose result is written (default aligned-with-warnings)."),
        click.option("--strict", is_flag=True, default=False, help="Same as --min-quality aligned: any warning refuses."),
        click.option("--force", is_flag=True, default=None,
                     help="Write the output even when the verdict is refused (the exit code is still 1)."),
        click.option("--min-correction", type=float, default=None, metavar="PX",
                     help="Smallest correction applied (RMS, work px); a correction must also exceed 3 of its "
                     "measured standard errors. Below: 'already aligned' (default 0.35 optical bands, 0.5 "
                     "cross-modal; 0: the uncertainty alone decides)."),
        click.option("--tile-map", type=click.Path(path_type=str), default=None, callback=output_path,
                     help="GeoJSON of where matching worked (default: next to the report when the verdict is "
                     "not a plain 'aligned')."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


def trust_overrides(moving_mask=None, reference_mask=None, moving_qa=None, moving_qa_type=None, reference_qa=None,
                    reference_qa_type=None, qa_classes=None, cloud_screen=None, min_quality=None, strict=False,
                    force=None, min_correction=None, tile_map=None) -> dict:
    """Config overrides (flat keys) for the :func:`trust_options` values."""
    classes = tuple(c.strip() for c in qa_classes.split(",") if c.strip()) if qa_classes else None
    return dict(moving_mask=moving_mask, reference_mask=reference_mask, moving_qa=moving_qa,
                moving_qa_type=moving_qa_type, reference_qa=reference_qa, reference_qa_type=reference_qa_type,
                qa_classes=classes, cloud_screen={True: "both", False: "none"}.get(cloud_screen),
                min_quality="aligned" if strict else min_quality, force=force, min_correction_px=min_correction,
                tile_map=tile_map)


def run_command(body: Callable[[object], object], *, progress: str | None, verbose: int, quiet: int,
                json_summary: bool, on_success: Callable[[object], None]) -> None:
    """Run ``body(reporter)`` at the error edge; ``on_success(result)`` prints the result."""
    from ..errors import UfmError

    setup_logging(verbose, quiet)
    reporter = make_reporter(progress, verbose, quiet)
    code, message, status, tb, failed_result = 0, None, None, None, None
    previous = _terminate_as_interrupt()
    try:
        result = body(reporter)
    except UfmError as exc:
        code, message = exc.exit_code, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        status = "cancelled" if code == 130 else "failed"
        failed_result = getattr(exc, "result", None)  # a refused run: its verdict goes into --json
        tb = traceback.format_exc() if verbose >= 1 else None
    except KeyboardInterrupt:
        code, message, status = 130, "interrupted; no output was written", "cancelled"
    except Exception as exc:  # a bug: still one line (the traceback with -v), never a partial output
        code, status = 1, "failed"
        message = (f"unexpected {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}; "
                   "no output was written (run with -v for the traceback and please report it)")
        tb = traceback.format_exc() if verbose >= 1 else None
    finally:
        reporter.close()
        _restore_signal(previous)
    if code:
        if tb:
            click.echo(tb, err=True, nl=False)
        click.echo(f"ufm-coreg: error: {message}", err=True)
        if isinstance(reporter, _JsonReporter):
            reporter.error(message, code)
        if json_summary:
            from ..geo.report import to_jsonable

            click.echo(json.dumps(to_jsonable(_failure_summary(status, message, code, failed_result))))
        sys.exit(code)
    on_success(result)


def print_summary(summary: dict, json_summary: bool, quiet: int, human: str) -> None:
    if json_summary:
        from ..geo.report import to_jsonable

        click.echo(json.dumps(to_jsonable(summary)))
    elif not quiet:
        click.echo(human)
