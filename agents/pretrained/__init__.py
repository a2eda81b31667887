"""The generalist model shipped with the package (see ``docs/pretrained.md``).

``generalist.zip`` was trained once by ``train.py --distribution`` (command, seed, budget
and hardware in ``manifest.json`` and the model card) and is loaded without unpickling
anything (:mod:`agents.modelio`), after its SHA-256 is checked against ``manifest.json``:
a file changed after packaging is refused with a :class:`~uavgbs_env.errors.ModelError`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from uavgbs_env.errors import ModelError

HERE = Path(__file__).resolve().parent
MANIFEST = HERE / "manifest.json"


def manifest() -> dict[str, Any]:
    """What ``manifest.json`` says of the shipped model (file, sha256, training run)."""
    if not MANIFEST.exists():
        raise ModelError(f"{MANIFEST}: no pretrained model in this install")
    try:
        man = json.loads(MANIFEST.read_text())
    except (OSError, ValueError) as exc:
        raise ModelError(f"{MANIFEST}: unreadable ({exc})") from None
    if not isinstance(man, dict):
        raise ModelError(f"{MANIFEST}: expected a JSON object, found a {type(man).__name__}")
    for key in ("file", "sha256"):
        if not isinstance(man.get(key), str) or not man[key]:
            raise ModelError(f"{MANIFEST}: no {key!r} (a string) in the manifest")
    if Path(man["file"]).name != man["file"] or man["file"] in (".", ".."):
        raise ModelError(f"{MANIFEST}: 'file' must name a file beside the manifest, not {man['file']!r}")
    return man


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def model_path() -> Path:
    """The shipped model's file, its SHA-256 checked against the manifest."""
    m = manifest()
    path = HERE / m["file"]
    if not path.exists():
        raise ModelError(f"{path}: the pretrained model named in {MANIFEST.name} is missing")
    got = sha256(path)
    if got != m["sha256"]:
        raise ModelError(f"{path}: SHA-256 {got} differs from {m['sha256']} in {MANIFEST.name}; "
                         f"the file was changed after packaging")
    return path
