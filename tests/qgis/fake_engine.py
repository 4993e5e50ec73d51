"""A stand-in for the ``ufm-coreg`` CLI that speaks its protocol (DESIGN.md, "CLI contract").

Used only to test the QGIS engine bridge's plumbing (progress, messages, errors, cancel) without the
real engine; the acceptance tests in test_qgis_coregister.py run the real one. Behaviour is chosen
by the environment variable FAKE_UFM_MODE:

  ok            progress 0..100 (with one out-of-order value), info, warning, a noise line,
                writes -o OUTPUT (via a temporary file + rename) and the optional files, --json summary
  coded         like ok, but the verdict is aligned-with-warnings with coded warnings (CODED_WARNINGS:
                codes the plugin words, one it does not know, "other", one whose data fit no
                wording) and a tile map next to the --report (as the engine writes one then)
  already       like ok, but the verdict says "already aligned" (identity applied; the reason is also
                sent as an info event, as the engine does)
  refused       a refused verdict (exit 1): writes a partial -o OUTPUT and --gcps file (which the
                bridge must remove), the --report and its <stem>.tiles.geojson, or the --tile-map
                (which it must keep), the error event + one-line message and the failure --json
                summary with the verdict
  forced        a refused verdict with --force (exit 1, as the engine): writes every output, warns
                "forced: ...", prints the summary (status "refused", applied "fitted") and no error
                line (the real engine sends none in this case), only a plain-text warning line
  error         the engine's no-overlap error: JSON error event + one-line message, the failure
                --json summary (no verdict, no outputs), exit 2
  fail          a co-registration failure (exit 1) with only the plain one-line message
  crash         a Python traceback and exit 1 (no JSON error event)
  hang          one progress line, a temporary output file, then waits; SIGINT removes the
                temporary file and exits 130 (like the real engine)
  hang-stubborn like hang but ignores SIGINT and SIGTERM (only SIGKILL stops it)

Every summary carries ``protocol`` (FAKE_UFM_PROTOCOL: the version, default 1; ``none``: neither
``protocol`` nor ``outputs``, the layout of a failure summary that lists no outputs; its report still
lists them; ``nosummary``: no summary at all) and ``outputs`` (kind -> path, links resolved as the engine gives them, of every file the
run wrote and nothing else); the verdict carries ``reason_codes`` / ``warning_codes``.
FAKE_UFM_STRAY_TILE_MAP=1 makes ok rewrite the ``<report stem>.tiles.geojson`` next to the --report
without listing it (a file the run did not claim: the plugin must not load it). ``--version`` prints
``ufm-coreg, version 0.0.1-fake``.
FAKE_UFM_LOG, when set, is a file where the fake appends its argv (one JSON list per line) and pid.
"""
import json
import os
import signal
import sys
import time


ALREADY_REASON = "already aligned: the fitted correction is not significant; the identity is applied"
REFUSED_REASONS = ["fake: no match in 9 tiles", "fake: the GCPs cover 1 % of the overlap"]
REFUSED_SUGGESTIONS = ["fake: try another band (--moving-band / --reference-band)",
                       "fake: give --tile-overlap and set the modalities (--moving-modality)"]
FORCED_REASON = "warnings are not accepted (--strict): only 8 independent GCPs"
#: (engine message, code object) of the "coded" mode's warnings
CODED_WARNINGS = [
    ("only 7 independent GCPs: the fit rests on little evidence",
     {"code": "limited_independent_gcps", "n": 7, "recommended": 12}),
    ("no GCP in the north-east, south-west quadrant(s) of the overlap",
     {"code": "empty_quadrants", "quadrants": ["north-east", "south-west"]}),
    ("fake: a code the plugin does not know (--tile-size)", {"code": "fake_unknown_code", "n": 3}),
    ("fake: a message without a code of its own", {"code": "other"}),
    ("fake: coded, but without the data the wording needs", {"code": "limited_independent_gcps"}),
]


def emit(obj):
    sys.stderr.write(json.dumps(obj) + "\n")
    sys.stderr.flush()


def opt(argv, name):
    return argv[argv.index(name) + 1] if name in argv else None


def next_to_report(report):
    stem = os.path.basename(report)
    stem = stem[:-len(".report.json")] if stem.endswith(".report.json") else os.path.splitext(stem)[0]
    return os.path.join(os.path.dirname(report), stem + ".tiles.geojson")


def write_tile_map(argv, report=None, written=None):
    """The --tile-map, else <report stem>.tiles.geojson when a report is given (as the engine)."""
    path = opt(argv, "--tile-map")
    if path is None and report:
        path = next_to_report(report)
    if path:
        with open(path, "w") as f:
            json.dump({"type": "FeatureCollection", "features": []}, f)
        if written is not None:
            written["tile_map"] = os.path.realpath(path)


def write(written, kind, path, text):
    with open(path, "w") as f:
        f.write(text)
    written[kind] = os.path.realpath(path)


def summary(obj, written):
    """The --json object with the protocol fields (FAKE_UFM_PROTOCOL)."""
    version = os.environ.get("FAKE_UFM_PROTOCOL", "1")
    if version == "none":
        return obj
    return {"protocol": int(version), "outputs": dict(written), **obj}


def say(obj, written):
    """Print the --json summary (FAKE_UFM_PROTOCOL=nosummary: print none)."""
    if os.environ.get("FAKE_UFM_PROTOCOL") != "nosummary":
        print(json.dumps(summary(obj, written)))


def codes(messages):
    return [{"code": "other"} for _ in messages]


def main(argv):
    mode = os.environ.get("FAKE_UFM_MODE", "ok")
    log = os.environ.get("FAKE_UFM_LOG")
    if log:
        with open(log, "a", encoding="utf-8") as f:
            f.write(json.dumps({"argv": argv, "pid": os.getpid()}) + "\n")
    output = opt(argv, "-o")
    tmp = None
    if output:
        folder, base = os.path.split(os.path.abspath(output))
        stem, suffix = os.path.splitext(base)
        tmp = os.path.join(folder, f".{stem}.ufm-tmp-fake{suffix}")  # the engine's naming

    if argv == ["--version"]:
        print("ufm-coreg, version 0.0.1-fake")
        return 0
    written = {}
    kinds = {"-o": "raster", "--points": "points", "--gcps": "gcps", "--report": "report"}
    if mode in ("ok", "already", "coded"):
        for pct, msg in ((0, "opening rasters"), (20, "matching tiles"), (10, "late line"),
                         (60, "fitting"), (100, "done")):
            emit({"event": "progress", "progress": pct, "message": msg})
            time.sleep(0.02)
        emit({"event": "info", "message": "fake: 12 GCPs kept"})
        if mode == "already":
            emit({"event": "info", "message": ALREADY_REASON})
        emit({"event": "warning", "message": "fake: low texture in 2 tiles"})
        sys.stderr.write("a stray line that is not JSON\n")
        with open(tmp, "w") as f:
            f.write("raster")
        os.replace(tmp, output)
        written["raster"] = os.path.realpath(output)
        for name in ("--points", "--gcps", "--report"):
            if opt(argv, name):
                write(written, kinds[name], opt(argv, name), "{}" if name == "--report" else "x")
        # a plain "aligned" verdict: only an explicit --tile-map; with warnings, also next to the report
        write_tile_map(argv, opt(argv, "--report") if mode == "coded" else None, written)
        if os.environ.get("FAKE_UFM_STRAY_TILE_MAP") and opt(argv, "--report"):
            with open(next_to_report(opt(argv, "--report")), "w") as f:
                json.dump({"type": "FeatureCollection", "features": []}, f)
        already = mode == "already"
        reasons = [ALREADY_REASON] if already else []
        warnings = [m for m, _ in CODED_WARNINGS] if mode == "coded" else ["fake: uneven residuals"]
        say({
            "status": "aligned-with-warnings" if mode == "coded" else "aligned", "output": output,
            "report": opt(argv, "--report"), "transform": "shift", "n_gcps": 12, "rmse_px": 0.25,
            "shift_px": [2.5, -1.5],
            "verdict": {"status": "aligned-with-warnings" if mode == "coded" else "aligned",
                        "reasons": reasons, "warnings": warnings,
                        "reason_codes": codes(reasons),
                        "warning_codes": [c for _, c in CODED_WARNINGS] if mode == "coded" else codes(warnings),
                        "already_aligned": already,
                        "applied": "identity" if already else "fitted",
                        "suggestions": ["fake: check the north-east corner"],
                        "evidence": {}}}, written)
        return 0
    if mode == "refused":
        emit({"event": "progress", "progress": 0, "message": "opening rasters"})
        emit({"event": "progress", "progress": 75, "message": "matched 9/9 tiles"})
        for name in ("-o", "--gcps"):  # partial files a broken engine might leave (and not list)
            if opt(argv, name):
                with open(opt(argv, name), "w") as f:
                    f.write("partial")
        report = opt(argv, "--report")
        verdict = {"status": "refused", "reasons": REFUSED_REASONS, "warnings": ["fake: clustered GCPs"],
                   "reason_codes": codes(REFUSED_REASONS), "warning_codes": codes(["fake: clustered GCPs"]),
                   "already_aligned": False, "applied": "none", "suggestions": REFUSED_SUGGESTIONS,
                   "evidence": {"gcps": {"n_raw": 0}}}
        write_tile_map(argv, report, written)
        if report:
            written["report"] = os.path.realpath(report)
            with open(report, "w") as f:
                json.dump({"status": "refused", "verdict": verdict, "outputs": written}, f)
        msg = "refused: " + REFUSED_REASONS[0] + "; next: " + REFUSED_SUGGESTIONS[0]
        emit({"event": "error", "message": msg, "exit_code": 1})
        sys.stderr.write("ufm-coreg: error: " + msg + "\n")
        say({"status": "failed", "output": None, "report": report, "transform": None,
                                  "n_gcps": 0, "rmse_px": None, "shift_px": None, "verdict": verdict,
                                  "error": msg, "exit_code": 1}, written)
        return 1
    if mode == "forced":
        emit({"event": "progress", "progress": 0, "message": "opening rasters"})
        sys.stderr.write("ufm-coreg: WARNING: only 8 independent GCPs\n")
        emit({"event": "warning", "message": "only 8 independent GCPs"})
        emit({"event": "warning", "message": "forced: the output is written although the verdict is "
                                              "refused (--force)"})
        for name in ("-o", "--points", "--gcps", "--report"):
            if opt(argv, name):
                write(written, kinds[name], opt(argv, name), "forced")
        write_tile_map(argv, opt(argv, "--report"), written)
        emit({"event": "progress", "progress": 100, "message": "done"})
        warnings = ["only 8 independent GCPs", "forced: the output is written although the verdict is refused "
                    "(--force)"]
        verdict = {"status": "refused", "reasons": [FORCED_REASON], "warnings": warnings,
                   "reason_codes": [{"code": "warnings_not_accepted", "warnings": ["limited_independent_gcps",
                                                                                    "other"]}],
                   "warning_codes": [{"code": "limited_independent_gcps", "n": 8, "recommended": 12},
                                     {"code": "other"}],
                   "already_aligned": False, "applied": "fitted",
                   "suggestions": ["review the warnings above; run without --strict to accept them"],
                   "evidence": {"forced": True}}
        say({"status": "refused", "output": output, "report": opt(argv, "--report"),
                                  "transform": "shift", "n_gcps": 8, "rmse_px": 0.01, "shift_px": [2.3, -1.6],
                                  "verdict": verdict, "applied": "fitted"}, written)
        return 1
    if mode == "error":
        msg = ("the rasters do not overlap: moving.tif and reference.tif share no area; "
               "check that both are georeferenced in the right place")
        emit({"event": "progress", "progress": 0, "message": "opening rasters"})
        emit({"event": "error", "message": msg, "exit_code": 2})
        sys.stderr.write("ufm-coreg: error: " + msg + "\n")
        say({"status": "failed", "output": None, "report": None, "transform": None,
                                  "n_gcps": 0, "rmse_px": None, "shift_px": None, "verdict": None,
                                  "error": msg, "exit_code": 2}, written)
        return 2
    if mode == "fail":
        sys.stderr.write("ufm-coreg: error: too few GCPs: 2 kept, 3 needed; use a larger "
                         "--tile-size or --matcher ufm\n")
        return 1
    if mode == "crash":
        sys.stderr.write("Traceback (most recent call last):\n  File \"x.py\", line 1\n"
                         "ZeroDivisionError: division by zero\n")
        return 1
    if mode in ("hang", "hang-stubborn"):
        if mode == "hang-stubborn":
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        with open(tmp, "w") as f:
            f.write("partial")
        emit({"event": "progress", "progress": 5, "message": "matching tiles"})
        try:
            time.sleep(120)
        except KeyboardInterrupt:
            os.remove(tmp)
            sys.stderr.write("ufm-coreg: interrupted; no output was written\n")
            return 130
        return 0
    raise SystemExit(f"unknown FAKE_UFM_MODE {mode}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
