"""A folder of instance files as a benchmark suite (``uavgbs benchmark --suite DIR``).

Every ``.json``, ``.csv`` and ``.xlsx`` file directly in the folder is one instance, in file
name order, named by its file name (the leaderboard's rows). JSON files carry their
parameters; CSV and XLSX files take ``--preset`` / ``--set`` as everywhere else. An optional
``suite.yaml`` in the folder::

    name: my-network        # default: the folder's name
    version: 2              # default: 1
    preset: ds2             # default preset of the CSV / XLSX files (else --preset)
    set: {p: 0.9}           # overrides for every file (before --set)
    files:                  # optional: only these files, each with its own preset / set
      north.csv: {preset: ds1}
      south.json: {}

(``files`` may also be a plain list of names.) References are certified and cached in the
store by content hash (:func:`uavgbs.suites.content_hash`), as for the built-in suites; a
folder's file list is not cached, the hashes are taken from the files each run. A file that
cannot be read stops the run with one line naming it, unless ``skip_bad`` (``--skip-bad``):
then it is left out, reported on stderr and in the suite's ``skipped`` list.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uavgbs_env.errors import UAVGBSError, UsageError
from uavgbs_env.instance import Instance
from uavgbs_env.loaders import load_instance
from uavgbs_env.params import PRESETS, get_preset, parse_overrides

from .suites import Suite, get_suite

SUFFIXES = (".json", ".csv", ".xlsx")
SPEC_FILE = "suite.yaml"
SPEC_KEYS = ("name", "version", "preset", "set", "files", "description")


@dataclass(frozen=True)
class FileSpec:
    """One instance file of a folder suite and how to read it."""

    file: str  # name inside the folder
    preset: str | None = None
    overrides: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class FolderSuite(Suite):
    """:class:`Suite` over the files of a folder (see the module docstring). Picklable: a
    worker process reads its instances from the folder again."""

    folder: str = ""
    files: tuple[FileSpec, ...] = ()
    skipped: tuple[str, ...] = field(default=(), compare=False)  # "file: why", left out with skip_bad
    index_cache = False  # hashes from the files each run, never from the store's suite index

    def info(self) -> dict:
        return {"name": self.name, "version": self.version, "size": self.size, "family": "folder",
                "stations": "-", "preset": "per file", "seed": "-", "folder": self.folder,
                "files": [f.file for f in self.files], "skipped": list(self.skipped),
                "params": {}, "description": self.description}

    def instance_name(self, k: int) -> str:
        return self.files[k].file  # (as _load names it)

    def _build(self, k: int) -> Instance:
        return _load(Path(self.folder), self.files[k])


def _load(folder: Path, spec: FileSpec) -> Instance:
    path = folder / spec.file
    is_json = path.suffix.lower() == ".json"
    preset = spec.preset if (spec.preset or not is_json) else None
    inst = load_instance(path, preset=preset, overrides=dict(spec.overrides) or None, name=spec.file)
    return inst.renamed(spec.file)


def _yaml(folder: Path) -> dict[str, Any]:
    path = folder / SPEC_FILE
    if not path.exists():
        return {}
    import yaml

    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError, OSError) as exc:
        why = str(exc).replace("\n", " ")
        raise UsageError(f"{path}: not a readable suite.yaml ({why})") from None
    doc = {} if doc is None else doc
    if not isinstance(doc, dict):
        raise UsageError(f"{path}: expected a mapping with keys {', '.join(SPEC_KEYS)}")
    unknown = sorted(set(map(str, doc)) - set(SPEC_KEYS))
    if unknown:
        raise UsageError(f"{path}: unknown key(s) {', '.join(unknown)}; known: {', '.join(SPEC_KEYS)}")
    return doc


def _overrides(where: str, raw: Any) -> dict[str, float]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise UsageError(f"{where}: 'set' must be a mapping NAME: VALUE, e.g. set: {{p: 0.9}}")
    try:
        return parse_overrides(f"{k}={v}" for k, v in raw.items())
    except UAVGBSError as exc:
        raise UsageError(f"{where}: {exc}") from None


def _preset(where: str, raw: Any) -> str | None:
    if raw is None:
        return None
    if str(raw) not in PRESETS:
        raise UsageError(f"{where}: unknown preset {raw!r}; known presets: {', '.join(PRESETS)}")
    return str(raw)


def load_folder_suite(folder: str | Path, preset: str | None = None, overrides: Sequence[str] | Mapping | None = None,
                      skip_bad: bool = False, warn=None) -> FolderSuite:
    """The suite of ``folder`` (see the module docstring). ``preset``: for the CSV / XLSX files
    that ``suite.yaml`` gives none; ``overrides`` (``["p=0.9"]`` or a mapping): applied to every
    file last. Every file is read once here, so a bad one is reported before any work."""
    root = Path(folder)
    if not root.is_dir():
        raise UsageError(f"--suite {folder}: not a folder")
    doc = _yaml(root)
    where = str(root / SPEC_FILE)
    cli_set = dict(overrides) if isinstance(overrides, Mapping) else parse_overrides(overrides or ())
    base_preset = _preset(where, doc.get("preset")) or preset
    if preset is not None:
        get_preset(preset)  # an unknown --preset is a usage error even when unused
    base_set = _overrides(where, doc.get("set"))
    listed = doc.get("files")
    if listed is None:
        names = sorted(p.name for p in root.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)
        per: dict[str, Any] = {}
    elif isinstance(listed, list):
        names, per = [str(x) for x in listed], {}
    elif isinstance(listed, dict):
        names, per = [str(x) for x in listed], {str(k): v for k, v in listed.items()}
    else:
        raise UsageError(f"{where}: 'files' must be a list of file names or a mapping name: {{preset, set}}")
    specs: list[FileSpec] = []
    for name in names:
        opts = per.get(name) or {}
        w = f"{where}: files: {name}"
        if not isinstance(opts, dict) or set(map(str, opts)) - {"preset", "set"}:
            raise UsageError(f"{w}: expected a mapping with keys preset and/or set")
        if Path(name).suffix.lower() not in SUFFIXES or Path(name).name != name:
            raise UsageError(f"{w}: expected a file name in the folder ending in {', '.join(SUFFIXES)}")
        merged = {**base_set, **_overrides(w, opts.get("set")), **cli_set}
        specs.append(FileSpec(name, _preset(w, opts.get("preset")) or base_preset, tuple(sorted(merged.items()))))
    good, skipped = [], []
    for spec in specs:
        try:
            _load(root, spec)
        except UAVGBSError as exc:
            msg = str(exc) if str(root / spec.file) in str(exc) else f"{root / spec.file}: {exc}"
            if not skip_bad:
                raise UsageError(msg + " (--skip-bad: leave bad files out and run the others)") from None
            skipped.append(msg)
            (warn or (lambda m: print(f"uavgbs: skipped {m}", file=sys.stderr)))(msg)
            continue
        good.append(spec)
    if not good:
        raise UsageError(f"--suite {folder}: no instance file (.json, .csv, .xlsx) to score"
                         + (f"; {len(skipped)} skipped as bad" if skipped else ""))
    try:
        version = int(doc.get("version", 1))
    except (TypeError, ValueError):
        raise UsageError(f"{where}: version {doc.get('version')!r} must be an integer") from None
    return FolderSuite(str(doc.get("name") or root.resolve().name), version, "folder", len(good),
                       description=str(doc.get("description") or f"the instance files of {root}"),
                       folder=str(root), files=tuple(good), skipped=tuple(skipped))


def resolve_suite(spec: str | Suite, preset: str | None = None, overrides: Sequence[str] | Mapping | None = None,
                  skip_bad: bool = False) -> Suite:
    """A built-in suite by name, or a folder of instance files (:func:`load_folder_suite`)."""
    if isinstance(spec, Suite):
        return spec
    if Path(spec).is_dir():
        return load_folder_suite(spec, preset, overrides, skip_bad)
    if preset is not None or overrides or skip_bad:
        raise UsageError(f"--suite {spec}: --preset, --set and --skip-bad are for a folder of instance files; "
                         f"a built-in suite fixes its own parameters")
    if any(spec.lower().endswith(s) for s in SUFFIXES):
        raise UsageError(f"--suite {spec}: not a folder; put the instance file(s) in a folder and pass the folder")
    return get_suite(spec)
