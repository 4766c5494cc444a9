"""Object models on disk, so that restarted mapping and tracking nodes recover them.

Layout: ``<model_dir>/object_<id>/field.npz`` (``GaussianField.save``, atomic rename) and
``meta.json`` (version, keyframe ids, stamp; written after the field, also atomically). A model
whose files are unreadable is skipped with a message, never fatal.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from unpose_core.gaussians.errors import FieldFileError
from unpose_core.gaussians.field import GaussianField

log = logging.getLogger(__name__)
_OBJECT_DIR = re.compile(r"^object_(\d+)$")


@dataclass(frozen=True)
class ModelMeta:
    """What goes beside a saved field."""

    object_id: int
    version: int
    """GaussianField.version of the last published update."""
    keyframe_ids: list[int] = field(default_factory=list)
    """Keyframes the model was built from (message ids)."""
    stamp_ns: int = 0
    """Stamp of the newest keyframe."""


@dataclass(frozen=True)
class StoredModel:
    """One model read back from disk."""

    meta: ModelMeta
    field: GaussianField


class ModelStore:
    """Save and load the models of a folder (``root`` is created on first save)."""

    def __init__(self, root: Path | str) -> None:
        """Use ``root`` (``~`` expanded)."""
        self.root = Path(root).expanduser()

    def object_dir(self, object_id: int) -> Path:
        """``<root>/object_<id>``."""
        return self.root / f"object_{object_id}"

    def save(self, meta: ModelMeta, gaussian_field: GaussianField) -> None:
        """Write the field, then its meta (each by atomic rename: a kill leaves the old or the new one)."""
        folder = self.object_dir(meta.object_id)
        folder.mkdir(parents=True, exist_ok=True)
        gaussian_field.save(folder / "field.npz")
        tmp = folder / "meta.json.tmp"
        tmp.write_text(json.dumps(asdict(meta), indent=1))
        tmp.replace(folder / "meta.json")

    def load_all(self) -> tuple[dict[int, StoredModel], list[str]]:
        """Every readable model by object id, and a message per unreadable one."""
        models: dict[int, StoredModel] = {}
        problems: list[str] = []
        if not self.root.is_dir():
            return models, problems
        for folder in sorted(self.root.iterdir()):
            match = _OBJECT_DIR.match(folder.name)
            if not match or not folder.is_dir():
                continue
            object_id = int(match.group(1))
            try:
                raw = json.loads((folder / "meta.json").read_text())
                meta = ModelMeta(object_id=object_id, version=int(raw["version"]),
                                 keyframe_ids=[int(i) for i in raw.get("keyframe_ids", [])],
                                 stamp_ns=int(raw.get("stamp_ns", 0)))
                models[object_id] = StoredModel(meta, GaussianField.load(folder / "field.npz"))
            except (OSError, ValueError, KeyError, TypeError, FieldFileError) as err:
                problems.append(f"{folder}: {err}")
        return models, problems
