#!/usr/bin/env python3
"""Build the installable QGIS plugin zip (Plugins > Manage and Install Plugins > Install from ZIP).

    python qgis_plugin/build_zip.py                 # -> dist/ufm_coreg_qgis-<version>.zip
    python qgis_plugin/build_zip.py -o some/where.zip

The zip holds one top folder, ``ufm_coreg_qgis/``, with ``__init__.py`` (``classFactory``),
``metadata.txt``, the icon, the help page and the repository's LICENSE, which is the layout QGIS's
plugin manager and plugins.qgis.org expect. The build checks the metadata first (mandatory keys,
``hasProcessingProvider=yes``, the icon exists, the version equals pyproject.toml's) and writes the
archive reproducibly (sorted entries, fixed timestamps). ``email`` and ``repository`` are needed
only to upload to plugins.qgis.org: without them the build warns, and ``--release`` refuses.
Standard library only: runs with any Python 3.8+.
"""
from __future__ import annotations

import argparse
import configparser
import re
import sys
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
PACKAGE = "ufm_coreg_qgis"
SOURCE = HERE / PACKAGE
#: keys QGIS's plugin manager needs to list and load the plugin
REQUIRED = ("name", "qgisMinimumVersion", "description", "about", "version", "author")
#: further keys plugins.qgis.org rejects an upload without (repository: a URL)
RELEASE_REQUIRED = ("email", "repository")
EXCLUDED_DIRS = {"__pycache__", ".pytest_cache"}
EXCLUDED_SUFFIXES = {".pyc", ".pyo", ".orig", ".rej", ".swp"}
FIXED_TIME = (2024, 1, 1, 0, 0, 0)


def read_metadata(path: Path = SOURCE / "metadata.txt") -> dict:
    parser = configparser.ConfigParser(interpolation=None)
    parser.optionxform = str  # keep qgisMinimumVersion's case
    parser.read(path, encoding="utf-8")
    if "general" not in parser:
        raise SystemExit(f"{path}: no [general] section; restore metadata.txt from git")
    return dict(parser["general"])


def project_version(pyproject: Path = REPO / "pyproject.toml") -> str | None:
    if not pyproject.exists():
        return None
    match = re.search(r'(?m)^version\s*=\s*"([^"]+)"', pyproject.read_text(encoding="utf-8"))
    return match.group(1) if match else None


def check_metadata(meta: dict, release: bool = False) -> None:
    missing = [k for k in REQUIRED if not meta.get(k, "").strip()]
    if missing:
        raise SystemExit(f"metadata.txt lacks {', '.join(missing)}; add them to {SOURCE / 'metadata.txt'}")
    unreleasable = [k for k in RELEASE_REQUIRED if not meta.get(k, "").strip()]
    if unreleasable and release:
        raise SystemExit(f"metadata.txt lacks {', '.join(unreleasable)}, which plugins.qgis.org requires; "
                         f"add them to {SOURCE / 'metadata.txt'} (see its TODO)")
    if unreleasable:
        print(f"note: metadata.txt has no {', '.join(unreleasable)}: the zip installs (Install from ZIP), "
              "but plugins.qgis.org would reject it", file=sys.stderr)
    if meta.get("hasProcessingProvider", "").lower() != "yes":
        raise SystemExit("metadata.txt must say hasProcessingProvider=yes")
    icon = meta.get("icon", "")
    if not icon or not (SOURCE / icon).is_file():
        raise SystemExit(f"metadata.txt names icon={icon!r}, which is not in {SOURCE}")
    version = project_version()
    if version and meta["version"] != version:
        raise SystemExit(f"metadata.txt version {meta['version']} differs from pyproject.toml's "
                         f"{version}; set version={version} in {SOURCE / 'metadata.txt'}")


def plugin_files() -> list[tuple[Path, str]]:
    """(file on disk, name in the zip) for every file of the plugin, sorted."""
    files = []
    for path in sorted(SOURCE.rglob("*")):
        rel = path.relative_to(SOURCE)
        if path.is_dir() or EXCLUDED_DIRS.intersection(rel.parts) or path.suffix in EXCLUDED_SUFFIXES:
            continue
        files.append((path, f"{PACKAGE}/{rel.as_posix()}"))
    license_file = REPO / "LICENSE"
    if license_file.exists() and not (SOURCE / "LICENSE").exists():
        files.append((license_file, f"{PACKAGE}/LICENSE"))
    return sorted(files, key=lambda item: item[1])


def build(out: Path | None = None, release: bool = False) -> Path:
    meta = read_metadata()
    check_metadata(meta, release)
    out = Path(out) if out else REPO / "dist" / f"{PACKAGE}-{meta['version']}.zip"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for directory in sorted({name.rsplit("/", 1)[0] + "/" for _, name in plugin_files()}):
            info = zipfile.ZipInfo(directory, FIXED_TIME)
            info.external_attr = 0o40755 << 16
            zf.writestr(info, "")
        for path, name in plugin_files():
            info = zipfile.ZipInfo(name, FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())
    tmp.replace(out)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", type=Path, help="zip to write (default dist/ufm_coreg_qgis-<version>.zip)")
    parser.add_argument("--release", action="store_true",
                        help="also require the keys plugins.qgis.org needs (email, repository)")
    args = parser.parse_args(argv)
    out = build(args.output, args.release)
    with zipfile.ZipFile(out) as zf:
        count = len([n for n in zf.namelist() if not n.endswith("/")])
    print(f"{out}: {count} files under {PACKAGE}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
