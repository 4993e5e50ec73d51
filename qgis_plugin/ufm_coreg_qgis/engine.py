"""Engine bridge: run the ``ufm-coreg`` command line in a subprocess and relay its JSON progress.

QGIS's Python must never import the engine (torch, and rasterio's own GDAL, would clash with the
GDAL QGIS is linked against), so the plugin talks to the engine through its command-line contract
(DESIGN.md, "CLI contract"):

* ``--progress json`` writes one JSON object per line on stderr:
  ``{"event": "progress", "progress": <0-100>, "message": ...}``, ``{"event": "info"|"warning",
  "message": ...}`` and, on failure, ``{"event": "error", "message": ..., "exit_code": ...}``;
* ``--json`` prints one summary object on stdout (``protocol``, ``outputs``, ``status``, ``output``,
  ``report``, ``transform``, ``n_gcps``, ``rmse_px``, ``shift_px``, ``verdict``), also when the run
  fails (``status`` is then ``failed``; a refused run keeps its ``verdict``, whose ``status`` is
  ``refused``). ``protocol`` is the version of this layout (:data:`SUMMARY_PROTOCOL` is the one
  this plugin reads, see :func:`protocol_problem`); ``outputs`` maps the kind of every file the run
  wrote (``raster``, ``report``, ``tile_map``, ``points``, ``gcps``, ``gcp_csv``, ``vrt``) to its
  path, and is the only place the plugin learns which files exist (:func:`declared_outputs`);
* the verdict is ``{"status": "aligned"|"aligned-with-warnings"|"refused", "reasons": [...],
  "warnings": [...], "reason_codes": [...], "warning_codes": [...], "already_aligned": bool,
  "applied": "fitted"|"identity"|"none", "suggestions": [...], "evidence": {...}}``; the codes
  list, in the order of the messages, one ``{"code": ..., **data}`` per message (texts.py renders
  them in the plugin's words);
* exit status 0 aligned (with or without warnings), 1 co-registration failed or refused, 2 bad
  usage or input, 130 interrupted; an error is one stderr line ``ufm-coreg: error: <message>``.
  A refused run writes no raster and no GCP export, but an explicitly requested report (``--report
  PATH``) is written, with a per-tile map ``<stem>.tiles.geojson`` next to it.

This module imports nothing from QGIS so that it can be tested with a plain Python; the algorithm
adapts ``QgsProcessingFeedback`` to the small :class:`Feedback` protocol below.
"""
from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Protocol, Sequence

__all__ = [
    "ENV_VAR",
    "ERROR_PREFIX",
    "INSTALL_HINT",
    "SUMMARY_PROTOCOL",
    "EngineError",
    "EngineCancelled",
    "EngineProtocolError",
    "EngineRun",
    "Feedback",
    "resolve_engine",
    "engine_status",
    "run_engine",
    "strip_error_prefix",
    "refused_verdict",
    "tile_map_path",
    "declared_outputs",
    "same_file",
    "protocol_problem",
    "engine_version",
    "split_matcher_options",
    "OutputGuard",
]

#: environment variable naming the engine (an executable or a Python interpreter)
ENV_VAR = "UFM_COREG_EXECUTABLE"
#: prefix of the engine's one-line error message on stderr
ERROR_PREFIX = "ufm-coreg: error: "
#: how to get an engine, shown when none is found
INSTALL_HINT = (
    "The ufm-coreg engine was not found. Install it outside QGIS from its source folder (the folder "
    "with pyproject.toml), for example 'python3 -m venv ~/ufm-venv && ~/ufm-venv/bin/python -m pip "
    "install /path/to/ufm-coreg' (or run 'bash .ci/setup' in that folder, which makes its .venv), then "
    "set Settings > Options > Processing > Providers > UFM co-registration > 'ufm-coreg executable' to "
    "that environment's ufm-coreg program (~/ufm-venv/bin/ufm-coreg, or /path/to/ufm-coreg/.venv/bin/"
    f"ufm-coreg), or set the environment variable {ENV_VAR} to it before starting QGIS."
)

#: the version of the engine's ``--json`` summary layout this plugin reads (the engine's
#: ``ufm_coreg.api.SUMMARY_PROTOCOL``)
SUMMARY_PROTOCOL = 1

#: environment variables that QGIS sets for its own Python/GDAL/PROJ and that would break the
#: engine's Python environment (a different Python home, an older GDAL_DATA or proj.db)
_SCRUBBED_ENV = (
    "PYTHONPATH",
    "PYTHONHOME",
    "PYTHONSTARTUP",
    "PYTHONEXECUTABLE",
    "GDAL_DATA",
    "GDAL_DRIVER_PATH",
    "PROJ_LIB",
    "PROJ_DATA",
)

_PYTHON_NAME = re.compile(r"^python(\d+(\.\d+)*)?w?(\.exe)?$", re.IGNORECASE)


class Feedback(Protocol):
    """What the bridge reports to (``QgsProcessingFeedback`` is adapted to this)."""

    def progress(self, percent: float, message: str | None) -> None: ...

    def info(self, message: str) -> None: ...

    def warning(self, message: str) -> None: ...

    def error(self, message: str) -> None: ...

    def debug(self, message: str) -> None: ...

    def is_cancelled(self) -> bool: ...


class EngineError(RuntimeError):
    """The engine ran and failed; ``str(error)`` is its one-line message (prefix stripped).

    ``summary`` is the ``--json`` object the engine printed on failure ({} if none): for a refused
    run it holds the verdict (see :func:`refused_verdict`).
    """

    def __init__(self, message: str, exit_code: int | None = None, summary: Mapping | None = None):
        super().__init__(message)
        self.exit_code = exit_code
        self.summary = dict(summary or {})


class EngineCancelled(EngineError):
    """The user cancelled; the engine process was stopped and no output is left behind."""


class EngineProtocolError(EngineError):
    """The engine's ``--json`` summary is not the protocol this plugin reads (see
    :func:`protocol_problem`); nothing it printed about its outputs is trusted."""


# --------------------------------------------------------------------------------------------------
# Finding the engine
# --------------------------------------------------------------------------------------------------


def _is_python(path: str) -> bool:
    return bool(_PYTHON_NAME.match(os.path.basename(path)))


def _executable(path: str) -> bool:
    return os.path.isfile(path) and os.access(path, os.X_OK)


def _from_folder(folder: str) -> list[str] | None:
    """A virtual environment (or its ``bin``/``Scripts`` folder) -> its engine command."""
    for sub in ("bin", "Scripts", ""):
        for name in ("ufm-coreg", "ufm-coreg.exe"):
            candidate = os.path.join(folder, sub, name)
            if _executable(candidate):
                return [candidate]
    for sub in ("bin", "Scripts", ""):
        for name in ("python", "python3", "python.exe"):
            candidate = os.path.join(folder, sub, name)
            if _executable(candidate):
                return [candidate, "-m", "ufm_coreg"]
    return None


def _command_for(value: str) -> list[str] | None:
    """A configured value (executable, python, venv folder or a bare name on PATH) -> command."""
    value = os.path.expanduser(value.strip().strip('"'))
    if not value:
        return None
    if os.path.isdir(value):
        return _from_folder(value)
    path = value if os.path.dirname(value) else shutil.which(value)
    if not path or not _executable(path):
        return None
    path = os.path.abspath(path)
    if _is_python(path):
        return [path, "-m", "ufm_coreg"]
    return [path]


def resolve_engine(configured: str | None = None, environ: Mapping[str, str] | None = None) -> list[str] | None:
    """The command that starts the engine, or None if no engine can be found.

    Order: the provider setting (``configured``), then the ``UFM_COREG_EXECUTABLE`` environment
    variable, then ``ufm-coreg`` on ``PATH``. Each may name the ``ufm-coreg`` program, a Python
    interpreter of an environment where ufm-coreg is installed (run as ``python -m ufm_coreg``) or
    that environment's folder. A value that is set but does not resolve does *not* fall through to
    the next one: a wrong setting must be reported, not silently replaced.
    """
    environ = os.environ if environ is None else environ
    for value in (configured, environ.get(ENV_VAR)):
        if value and str(value).strip():
            return _command_for(str(value))
    found = shutil.which("ufm-coreg")
    return [os.path.abspath(found)] if found else None


_STATUS_CACHE: dict[tuple, tuple[bool, str]] = {}


def engine_status(configured: str | None = None, environ: Mapping[str, str] | None = None,
                  check_import: bool = True) -> tuple[bool, str]:
    """``(True, "")`` when an engine is usable, else ``(False, sentence telling how to fix it)``.

    For a Python interpreter, ``check_import`` also runs ``python -c "import ufm_coreg"`` once per
    interpreter (cached by path and modification time) so that a Python without ufm-coreg is
    reported before a run starts.
    """
    environ = os.environ if environ is None else environ
    cmd = resolve_engine(configured, environ)
    source = None
    if configured and str(configured).strip():
        source = f"the provider setting 'ufm-coreg executable' ({configured})"
    elif environ.get(ENV_VAR, "").strip():
        source = f"the environment variable {ENV_VAR} ({environ[ENV_VAR]})"
    if cmd is None:
        if source:
            return False, (f"The ufm-coreg engine named by {source} is not an executable program, "
                           "Python interpreter or environment folder; point it at the 'ufm-coreg' "
                           "program (or at the python of the environment where ufm-coreg is installed).")
        return False, INSTALL_HINT
    if check_import and len(cmd) == 3 and cmd[1:] == ["-m", "ufm_coreg"]:
        try:
            key = (cmd[0], os.stat(cmd[0]).st_mtime)
        except OSError:
            key = (cmd[0], None)
        if key not in _STATUS_CACHE:
            try:
                # from a neutral folder, so that a ufm_coreg source tree in the current folder
                # cannot stand in for an installed engine
                proc = subprocess.run([cmd[0], "-c", "import ufm_coreg"], capture_output=True,
                                      timeout=60, env=engine_environment(), cwd=tempfile.gettempdir(),
                                      **_popen_platform_kwargs())
                ok = proc.returncode == 0
            except (OSError, subprocess.TimeoutExpired):
                ok = False
            _STATUS_CACHE[key] = (ok, "" if ok else (
                f"The Python interpreter {cmd[0]} cannot import ufm_coreg; install the engine into "
                f"it from the engine's source folder ('{cmd[0]} -m pip install /path/to/ufm-coreg', the "
                "folder with pyproject.toml) or point the provider setting at another environment."))
        return _STATUS_CACHE[key]
    return True, ""


# --------------------------------------------------------------------------------------------------
# Running it
# --------------------------------------------------------------------------------------------------


def engine_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for the engine: QGIS's Python/GDAL/PROJ variables removed, unbuffered UTF-8."""
    env = dict(os.environ if base is None else base)
    for name in _SCRUBBED_ENV:
        env.pop(name, None)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"
    return env


def _popen_platform_kwargs() -> dict:
    if sys.platform == "win32":  # pragma: no cover - exercised on Windows only
        flags = subprocess.CREATE_NEW_PROCESS_GROUP | getattr(subprocess, "CREATE_NO_WINDOW", 0)
        return {"creationflags": flags}
    return {"start_new_session": True}


def strip_error_prefix(line: str) -> str:
    """``"ufm-coreg: error: no overlap ..."`` -> ``"no overlap ..."`` (other lines unchanged)."""
    line = line.strip()
    if line.startswith(ERROR_PREFIX):
        return line[len(ERROR_PREFIX):].strip()
    if line.lower().startswith("error: "):
        return line[len("error: "):].strip()
    return line


@dataclass
class EngineRun:
    """What one engine run produced."""

    command: list[str]
    returncode: int
    summary: dict = field(default_factory=dict)   # the --json object ({} if none was printed)
    progress: list[float] = field(default_factory=list)  # every progress percentage received
    stderr_tail: list[str] = field(default_factory=list)  # last non-JSON stderr lines
    cancelled: bool = False
    wall_s: float = 0.0


def _reader(stream, tag: str, out: "queue.Queue[tuple[str, str | None]]") -> None:
    try:
        for raw in iter(stream.readline, ""):
            out.put((tag, raw.rstrip("\r\n")))
    except (OSError, ValueError):  # pragma: no cover - pipe closed under us
        pass
    finally:
        out.put((tag, None))


def _stop(proc: subprocess.Popen, grace_s: float, feedback: Feedback | None = None) -> None:
    """Interrupt the engine (so that it removes its temporary files), then terminate, then kill."""
    if proc.poll() is not None:
        return
    steps: list[tuple[Callable[[], None], float]] = []
    if sys.platform != "win32":
        steps.append((lambda: os.killpg(proc.pid, signal.SIGINT), grace_s))
        steps.append((lambda: os.killpg(proc.pid, signal.SIGTERM), grace_s))
        steps.append((lambda: os.killpg(proc.pid, signal.SIGKILL), grace_s))
    else:  # pragma: no cover - Windows
        steps.append((lambda: proc.send_signal(signal.CTRL_BREAK_EVENT), grace_s))
        steps.append((proc.terminate, grace_s))
        steps.append((proc.kill, grace_s))
    for send, wait_s in steps:
        try:
            send()
        except (ProcessLookupError, PermissionError, OSError):
            pass
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            if feedback is not None:
                feedback.debug("the engine did not stop yet; sending a stronger signal")
    proc.kill()  # last resort on the direct child
    proc.wait(timeout=grace_s)


def run_engine(command: Sequence[str], feedback: Feedback, *, poll_s: float = 0.1,
               grace_s: float = 5.0, env: Mapping[str, str] | None = None,
               cwd: str | None = None) -> EngineRun:
    """Run ``command`` (which must include ``--progress json`` and ``--json``) to completion.

    Progress lines go to ``feedback`` as they arrive; ``feedback.is_cancelled()`` is polled every
    ``poll_s`` seconds while the pipes are read, and a cancel stops the process (SIGINT, then
    SIGTERM, then SIGKILL, ``grace_s`` apart). Raises :class:`EngineCancelled` after a cancel and
    :class:`EngineError` (with the engine's message, ``ufm-coreg: error:`` stripped) on a non-zero
    exit; returns an :class:`EngineRun` on success.

    The summary of a successful run must be protocol :data:`SUMMARY_PROTOCOL`, else
    :class:`EngineProtocolError` (whose message says which engine, which protocol and the fix); so
    must a failed run's summary that names a protocol. A failed run's summary without one is read for
    its verdict, and the error is the engine's own message; a run that printed no summary at all and
    failed (a crash) is "the ufm-coreg engine failed (exit status N): <last stderr line>".
    """
    command = [str(c) for c in command]
    started = time.monotonic()
    feedback.debug("running: " + subprocess.list2cmdline(command))
    try:
        proc = subprocess.Popen(
            command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, encoding="utf-8", errors="replace", bufsize=1, cwd=cwd,
            env=engine_environment(env), **_popen_platform_kwargs())
    except OSError as exc:
        raise EngineError(f"cannot start the ufm-coreg engine ({command[0]}): {exc}. {INSTALL_HINT}") from exc

    lines: "queue.Queue[tuple[str, str | None]]" = queue.Queue()
    threads = [threading.Thread(target=_reader, args=(proc.stdout, "out", lines), daemon=True),
               threading.Thread(target=_reader, args=(proc.stderr, "err", lines), daemon=True)]
    for t in threads:
        t.start()

    run = EngineRun(command=command, returncode=-1)
    stdout_lines: list[str] = []
    error_event: dict | None = None
    error_line: str | None = None
    open_streams = 2
    last_pct = 0.0
    try:
        while open_streams:
            if not run.cancelled and feedback.is_cancelled():
                run.cancelled = True
                feedback.info("cancelling: stopping the ufm-coreg engine")
                _stop(proc, grace_s, feedback)
            try:
                tag, line = lines.get(timeout=poll_s)
            except queue.Empty:
                continue
            if line is None:
                open_streams -= 1
                continue
            if tag == "out":
                stdout_lines.append(line)
                continue
            event = _parse_event(line)
            if run.cancelled and event is not None:
                continue  # the user has cancelled: the bar and the log stay where they were
            if event is None:
                if line.strip():
                    run.stderr_tail = (run.stderr_tail + [line])[-20:]
                    if line.strip().startswith(ERROR_PREFIX):
                        error_line = strip_error_prefix(line)
                    else:
                        feedback.debug(line)
                continue
            kind = event.get("event")
            message = event.get("message")
            if kind == "progress":
                try:
                    pct = float(event.get("progress", last_pct))
                except (TypeError, ValueError):
                    continue
                pct = max(last_pct, min(100.0, pct))  # never let the bar go backwards
                last_pct = pct
                run.progress.append(pct)
                feedback.progress(pct, message)
            elif kind == "info" and message:
                feedback.info(str(message))
            elif kind == "warning" and message:
                feedback.warning(str(message))
            elif kind == "error":
                error_event = event
            elif message:
                feedback.debug(str(message))
        run.returncode = proc.wait()
    except BaseException:
        _stop(proc, grace_s)
        raise
    finally:
        for t in threads:
            t.join(timeout=1.0)
        for stream in (proc.stdout, proc.stderr):
            try:
                stream.close()
            except OSError:  # pragma: no cover
                pass
    run.wall_s = time.monotonic() - started
    run.summary = _parse_summary(stdout_lines)

    if run.cancelled or run.returncode == 130:
        raise EngineCancelled("cancelled by the user; no output was written", run.returncode, run.summary)
    if run.returncode == 0:
        problem = protocol_problem(run.summary, command)
        if problem:
            raise EngineProtocolError(problem, 0, run.summary)
        return run
    message = _failure_message(run, error_event, error_line)
    if "protocol" in run.summary:  # a failure summary of another protocol: not read either
        problem = protocol_problem(run.summary, command)
        if problem:
            feedback.error(f"ufm-coreg: {message}")
            raise EngineProtocolError(problem, run.returncode, run.summary)
    raise EngineError(message, run.returncode, run.summary)


def _failure_message(run: EngineRun, error_event: dict | None, error_line: str | None) -> str:
    """The one-line message of a failed run: the engine's error event, else its ``ufm-coreg: error:``
    line, else (a crash, outside the protocol) the exit status and the last stderr line."""
    if error_event and error_event.get("message"):
        return strip_error_prefix(str(error_event["message"]))
    if error_line:
        return error_line
    if run.stderr_tail:
        return (f"the ufm-coreg engine failed (exit status {run.returncode}): "
                f"{strip_error_prefix(run.stderr_tail[-1])}")
    return f"the ufm-coreg engine stopped with exit status {run.returncode} and no message"


def refused_verdict(error: EngineError) -> dict | None:
    """The verdict of a run the engine *refused* (exit status 1, ``verdict.status == "refused"``),
    else None (any other failure, a cancel, or an engine without verdicts)."""
    if isinstance(error, EngineCancelled) or error.exit_code != 1:
        return None
    verdict = error.summary.get("verdict")
    if isinstance(verdict, dict) and verdict.get("status") == "refused":
        return verdict
    return None


def tile_map_path(report_path: str | None) -> str | None:
    """Where the engine writes its per-tile map next to a report: ``a.report.json`` ->
    ``a.tiles.geojson``, ``a.json`` -> ``a.tiles.geojson`` (None without a report)."""
    if not report_path:
        return None
    folder, name = os.path.split(report_path)
    if name.endswith(".report.json"):
        stem = name[: -len(".report.json")]
    else:
        stem = os.path.splitext(name)[0]
    return os.path.join(folder, stem + ".tiles.geojson")


def same_file(a: str | None, b: str | None) -> bool:
    """Whether two paths name the same file (the engine reports paths with links resolved)."""
    if not a or not b:
        return False
    return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))


def declared_outputs(summary: Mapping) -> dict[str, str]:
    """kind -> path of every file the run wrote, as the engine's summary lists them (``outputs``).

    A failed run's summary that lists no outputs names the report it wrote (``report``), and the
    report lists the files of the run (its own ``outputs``); they are read from there. Nothing else
    counts as written: a file at an output path that neither lists is not this run's."""
    outputs = summary.get("outputs") if isinstance(summary, Mapping) else None
    if outputs is None and isinstance(summary, Mapping) and isinstance(summary.get("report"), str):
        try:
            with open(summary["report"], encoding="utf-8") as f:
                outputs = (json.load(f) or {}).get("outputs")
        except (OSError, ValueError, AttributeError):
            outputs = None
        if isinstance(outputs, dict):
            outputs = {**outputs, "report": summary["report"]}
    if not isinstance(outputs, Mapping):
        return {}
    return {str(k): v for k, v in outputs.items() if isinstance(v, str) and v}


def _program(command: Sequence[str]) -> list[str]:
    """The engine part of a command line (``[ufm-coreg]`` or ``[python, -m, ufm_coreg]``)."""
    command = [str(c) for c in command]
    return command[:3] if command[1:3] == ["-m", "ufm_coreg"] else command[:1]


def engine_version(command: Sequence[str], timeout_s: float = 60.0) -> str | None:
    """``ufm-coreg --version``'s version number (``"0.1.0"``), None when it cannot be read."""
    try:
        proc = subprocess.run(_program(command) + ["--version"], capture_output=True, text=True,
                              timeout=timeout_s, env=engine_environment(), cwd=tempfile.gettempdir(),
                              stdin=subprocess.DEVNULL, **_popen_platform_kwargs())
    except (OSError, subprocess.TimeoutExpired):
        return None
    found = re.search(r"version\s+(\S+)", proc.stdout or "")
    return found.group(1) if proc.returncode == 0 and found else None


def protocol_problem(summary: Mapping, command: Sequence[str] = ()) -> str | None:
    """None when ``summary`` is protocol :data:`SUMMARY_PROTOCOL`, else the one-line message: which
    engine (its path and ``--version``), what it printed, the protocol expected and the fix (a newer
    ufm-coreg package, or a newer plugin when the engine's protocol is the newer one)."""
    found = summary.get("protocol") if isinstance(summary, Mapping) else None
    if summary and found == SUMMARY_PROTOCOL and not isinstance(found, bool):
        return None
    program = _program(command) if command else []
    who = "The ufm-coreg engine"
    if program:
        version = engine_version(program)
        who += f" {subprocess.list2cmdline(program)}" + (f" (version {version})" if version else "")
    if not summary:
        what = "printed no --json summary"
    elif found is None:
        what = "printed a --json summary without a protocol version"
    else:
        what = f"printed a --json summary of protocol {found}"
    newer = isinstance(found, (int, float)) and not isinstance(found, bool) and found > SUMMARY_PROTOCOL
    if newer:
        fix = (f"update the UFM co-registration plugin to a version that reads protocol {found} "
               "(Plugins > Manage and Install Plugins), or point the provider setting at an older engine")
    else:
        fix = ("update the ufm-coreg package in that environment ('python -m pip install --upgrade "
               "/path/to/ufm-coreg' with that environment's python, from the engine's source folder), "
               "or install the plugin version made for that engine")
    return (f"{who} {what}; this plugin reads summary protocol {SUMMARY_PROTOCOL}, so the run's result "
            f"is not used: {fix}.")


#: the start of an entry of the matcher options: ``name=`` (a separator before it ends the entry)
_OPTION_START = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*\s*=")
_OPTION_ENTRY = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*=")
_CLOSING = {"(": ")", "[": "]", "{": "}"}


def split_matcher_options(text: str | None) -> list[str]:
    """The matcher options typed in the dialog -> one ``name=value`` entry per engine option.

    Entries are separated by spaces, semicolons, or a comma followed by the next ``name=``; a comma
    inside a value stays in it (``a=1, b=[2,3]`` -> ``a=1`` and
    ``b=[2,3]``), and so does anything inside brackets or quotes (``b=[2, 3]``). Spaces around ``=``
    are dropped. Raises ``ValueError(entry)`` for an entry that is not ``name=value``."""
    text = (text or "").strip()
    entries: list[str] = []
    cur: list[str] = []
    stack: list[str] = []
    quote = None

    def flush():
        if cur:
            entries.append("".join(cur))
            cur.clear()

    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if quote:
            quote = None if c == quote else quote
        elif c in "\"'":
            quote = c
        elif c in _CLOSING:
            stack.append(_CLOSING[c])
        elif stack and c == stack[-1]:
            stack.pop()
        elif not stack and (c.isspace() or c == ";" or c == ","):
            j = i + 1
            while j < n and text[j].isspace():
                j += 1
            word = "".join(cur)
            if c.isspace() and ((j < n and text[j] == "=" and word and "=" not in word)
                                or word.endswith("=")):
                i = j  # spaces around "=": "max_side = 256"
                continue
            if c == "," and word and not (j >= n or text[j] in ",;" or _OPTION_START.match(text, j)):
                cur.append(text[i:j])  # a comma inside a value, with the spaces after it
                i = j
                continue
            flush()
            i = j
            continue
        cur.append(c)
        i += 1
    flush()
    for entry in entries:
        if not _OPTION_ENTRY.match(entry):
            raise ValueError(entry)
    return entries


def _parse_event(line: str) -> dict | None:
    text = line.strip()
    if not (text.startswith("{") and text.endswith("}")):
        return None
    try:
        obj = json.loads(text)
    except ValueError:
        return None
    return obj if isinstance(obj, dict) and "event" in obj else None


def _parse_summary(lines: Iterable[str]) -> dict:
    """The last stdout line that is a JSON object (the ``--json`` summary), or {}."""
    for line in reversed(list(lines)):
        text = line.strip()
        if text.startswith("{"):
            try:
                obj = json.loads(text)
            except ValueError:
                continue
            if isinstance(obj, dict):
                return obj
    text = "\n".join(lines).strip()  # a pretty-printed object over several lines
    if text.startswith("{"):
        try:
            obj = json.loads(text)
            if isinstance(obj, dict):
                return obj
        except ValueError:
            pass
    return {}


class OutputGuard:
    """Removes the outputs a failed or cancelled run leaves behind, and only those.

    Built before the run with the files the bridge asks the engine to write; remembers which of
    them already existed. ``cleanup()`` deletes every requested file that did not exist before, and
    any new file in the same folders named like the engine's temporary files for one of them: the
    engine writes ``.<stem>.ufm-tmp-<id><suffix>`` (and ``.ufm-scratch-``) next to the target and
    renames at the end, and removes them itself unless it is killed.
    """

    TEMP_MARKERS = (".ufm-tmp-", ".ufm-scratch-")

    def __init__(self, paths: Iterable[str]):
        self.paths = [os.path.abspath(p) for p in paths if p]
        self.existed = {p for p in self.paths if os.path.exists(p)}
        self.folders: dict[str, set[str]] = {}
        for p in self.paths:
            folder = os.path.dirname(p)
            if folder not in self.folders:
                try:
                    self.folders[folder] = set(os.listdir(folder))
                except OSError:
                    self.folders[folder] = set()

    def _is_temp_of_ours(self, folder: str, name: str) -> bool:
        for p in self.paths:
            if os.path.dirname(p) != folder:
                continue
            stem = os.path.splitext(os.path.basename(p))[0]
            if name.startswith("." + stem + ".") and any(m in name for m in self.TEMP_MARKERS):
                return True
        return False

    def cleanup(self, keep: Iterable[str] = ()) -> list[str]:
        """Delete what the run created, except the files in ``keep`` (e.g. the report and tile map
        of a refused run, which are the evidence of why); returns the paths removed. Temporary
        files are always removed."""
        keep_set = {os.path.normcase(os.path.realpath(k)) for k in keep if k}
        removed = []
        for p in self.paths:
            if os.path.normcase(os.path.realpath(p)) in keep_set:
                continue
            if p not in self.existed and os.path.isfile(p):
                try:
                    os.remove(p)
                    removed.append(p)
                except OSError:
                    pass
        for folder, before in self.folders.items():
            try:
                now = set(os.listdir(folder))
            except OSError:
                continue
            for name in sorted(now - before):
                full = os.path.join(folder, name)
                if self._is_temp_of_ours(folder, name) and os.path.isfile(full):
                    try:
                        os.remove(full)
                        removed.append(full)
                    except OSError:
                        pass
        return removed
