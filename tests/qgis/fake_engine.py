"""A stand-in for the ``ufm-coreg`` CLI that speaks its protocol (DESIGN.md, "CLI contract").

Used only to test the QGIS engine bridge's plumbing (progress, messages, errors, cancel) without the
real engine; the acceptance tests in test_qgis_coregister.py run the real one. Behaviour is chosen
by the environment variable FAKE_UFM_MODE:

  ok            progress 0..100 (with one out-of-order value), info, warning, a noise line,
                writes -o OUTPUT (via a temporary file + rename) and the optional files, --json summary
  already       like ok, but the verdict says "already aligned" (identity applied; the reason is also
                sent as an info event, as the engine does)
  refused       a refused verdict (exit 1): writes a partial -o OUTPUT and --gcps file (which the
                bridge must remove), the --report and its <stem>.tiles.geojson, or the --tile-map
                (which it must keep), the error event + one-line message and the failure --json
                summary with the verdict
  forced        a refused verdict with --force (exit 1, as the engine): writes every output, warns
                "forced: ...", prints the summary (status "refused", applied "fitted") and no error
                line (the real engine sends none in this case), only a plain-text warning line
  error         the engine's no-overlap error: JSON error event + one-line message, exit 2
  fail          a co-registration failure (exit 1) with only the plain one-line message
  crash         a Python traceback and exit 1 (no JSON error event)
  hang          one progress line, a temporary output file, then waits; SIGINT removes the
                temporary file and exits 130 (like the real engine)
  hang-stubborn like hang but ignores SIGINT and SIGTERM (only SIGKILL stops it)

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


def emit(obj):
    sys.stderr.write(json.dumps(obj) + "\n")
    sys.stderr.flush()


def opt(argv, name):
    return argv[argv.index(name) + 1] if name in argv else None


def write_tile_map(argv, report=None):
    """The --tile-map, else <report stem>.tiles.geojson when a report is given (as the engine)."""
    path = opt(argv, "--tile-map")
    if path is None and report:
        stem = os.path.basename(report)
        stem = stem[:-len(".report.json")] if stem.endswith(".report.json") else os.path.splitext(stem)[0]
        path = os.path.join(os.path.dirname(report), stem + ".tiles.geojson")
    if path:
        with open(path, "w") as f:
            json.dump({"type": "FeatureCollection", "features": []}, f)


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

    if mode in ("ok", "already"):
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
        for name in ("--points", "--gcps", "--report"):
            if opt(argv, name):
                with open(opt(argv, name), "w") as f:
                    f.write("{}" if name == "--report" else "x")
        write_tile_map(argv)  # a plain "aligned" verdict: only an explicit --tile-map
        already = mode == "already"
        print(json.dumps({"status": "aligned", "output": output, "report": opt(argv, "--report"),
                          "transform": "shift", "n_gcps": 12, "rmse_px": 0.25,
                          "shift_px": [2.5, -1.5],
                          "verdict": {"status": "aligned", "reasons": [ALREADY_REASON] if already else [],
                                      "warnings": ["fake: uneven residuals"],
                                      "already_aligned": already,
                                      "applied": "identity" if already else "fitted",
                                      "suggestions": ["fake: check the north-east corner"],
                                      "evidence": {}}}))
        return 0
    if mode == "refused":
        emit({"event": "progress", "progress": 0, "message": "opening rasters"})
        emit({"event": "progress", "progress": 75, "message": "matched 9/9 tiles"})
        for name in ("-o", "--gcps"):  # partial files a broken engine might leave
            if opt(argv, name):
                with open(opt(argv, name), "w") as f:
                    f.write("partial")
        report = opt(argv, "--report")
        verdict = {"status": "refused", "reasons": REFUSED_REASONS, "warnings": ["fake: clustered GCPs"],
                   "already_aligned": False, "applied": "none", "suggestions": REFUSED_SUGGESTIONS,
                   "evidence": {"gcps": {"n_raw": 0}}}
        if report:
            with open(report, "w") as f:
                json.dump({"status": "refused", "verdict": verdict}, f)
        write_tile_map(argv, report)
        msg = "refused: " + REFUSED_REASONS[0] + "; next: " + REFUSED_SUGGESTIONS[0]
        emit({"event": "error", "message": msg, "exit_code": 1})
        sys.stderr.write("ufm-coreg: error: " + msg + "\n")
        print(json.dumps({"status": "failed", "output": None, "report": report, "transform": None,
                          "n_gcps": 0, "rmse_px": None, "shift_px": None, "verdict": verdict,
                          "error": msg, "exit_code": 1}))
        return 1
    if mode == "forced":
        emit({"event": "progress", "progress": 0, "message": "opening rasters"})
        sys.stderr.write("ufm-coreg: WARNING: only 8 independent GCPs\n")
        emit({"event": "warning", "message": "only 8 independent GCPs"})
        emit({"event": "warning", "message": "forced: the output is written although the verdict is "
                                              "refused (--force)"})
        for name in ("-o", "--points", "--gcps", "--report"):
            if opt(argv, name):
                with open(opt(argv, name), "w") as f:
                    f.write("forced")
        write_tile_map(argv, opt(argv, "--report"))
        emit({"event": "progress", "progress": 100, "message": "done"})
        verdict = {"status": "refused", "reasons": [FORCED_REASON],
                   "warnings": ["only 8 independent GCPs", "forced: the output is written although the "
                                "verdict is refused (--force)"],
                   "already_aligned": False, "applied": "fitted",
                   "suggestions": ["review the warnings above; run without --strict to accept them"],
                   "evidence": {"forced": True}}
        print(json.dumps({"status": "refused", "output": output, "report": opt(argv, "--report"),
                          "transform": "shift", "n_gcps": 8, "rmse_px": 0.01, "shift_px": [2.3, -1.6],
                          "verdict": verdict, "applied": "fitted"}))
        return 1
    if mode == "error":
        msg = ("the rasters do not overlap: moving.tif and reference.tif share no area; "
               "check that both are georeferenced in the right place")
        emit({"event": "progress", "progress": 0, "message": "opening rasters"})
        emit({"event": "error", "message": msg, "exit_code": 2})
        sys.stderr.write("ufm-coreg: error: " + msg + "\n")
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
