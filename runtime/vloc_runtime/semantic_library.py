"""Semantic libraries (seed 001): which detected classes may describe a place, and how confident they must be.

A library lists ``static`` classes (furniture, buildings, trees: they stay put, so they can
recognise a place), ``dynamic`` classes (people, animals, things carried around: never part of
a place's description) and the detector confidence an object needs to count (one threshold, or per
static class in ``class_thresholds``: a detector is surer of some classes than of others). ``aliases``
map a detector's own class names onto the library's (``tvmonitor`` -> ``tv``).

Libraries live in the Hydra config group ``configs/library/`` on the training side and travel in
an ONNX file's metadata as the JSON of :meth:`SemanticLibrary.to_json` (key ``semantic_library``),
so the runtime knows the library a detector was exported with.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vloc_runtime.errors import InputError
from vloc_runtime.formats import FormatError

METADATA_KEY = "semantic_library"


@dataclass(frozen=True)
class SemanticLibrary:
    name: str
    static: tuple[str, ...]
    dynamic: tuple[str, ...]
    confidence_threshold: float
    aliases: Mapping[str, str] = field(default_factory=dict)
    class_thresholds: Mapping[str, float] = field(default_factory=dict)  # static class -> its own confidence

    def __post_init__(self) -> None:
        # Hydra instantiates this class from configs/library/ with lists and DictConfig values.
        object.__setattr__(self, "static", tuple(str(name) for name in self.static))
        object.__setattr__(self, "dynamic", tuple(str(name) for name in self.dynamic))
        object.__setattr__(self, "aliases", {str(key): str(value) for key, value in dict(self.aliases or {}).items()})
        if not self.static:
            raise InputError(f"semantic library {self.name!r}: 'static' lists no class")
        overlap = sorted(set(self.static) & set(self.dynamic))
        if overlap:
            raise InputError(f"semantic library {self.name!r}: classes both static and dynamic: {', '.join(overlap)}")
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise InputError(
                f"semantic library {self.name!r}: confidence_threshold {self.confidence_threshold} is not in [0, 1]"
            )
        thresholds = {str(key): float(value) for key, value in dict(self.class_thresholds or {}).items()}
        object.__setattr__(self, "class_thresholds", thresholds)
        unknown = sorted(set(thresholds) - set(self.static))
        if unknown:
            raise InputError(f"semantic library {self.name!r}: class_thresholds for non-static classes: {', '.join(unknown)}")
        outside = sorted(name for name, value in thresholds.items() if not 0.0 <= value <= 1.0)
        if outside:
            raise InputError(f"semantic library {self.name!r}: class_thresholds not in [0, 1]: {', '.join(outside)}")

    def canonical(self, class_name: str) -> str:
        return self.aliases.get(class_name, class_name)

    def threshold_of(self, class_name: str) -> float:
        """The confidence a detection of ``class_name`` needs (its own threshold, else the library's)."""
        return self.class_thresholds.get(self.canonical(class_name), self.confidence_threshold)

    @property
    def lowest_threshold(self) -> float:
        """The lowest confidence any class needs (what a detector must at least keep)."""
        return min([self.confidence_threshold, *self.class_thresholds.values()])

    def is_static(self, class_name: str) -> bool:
        """Only static classes describe a place; dynamic and unknown classes never do."""
        return self.canonical(class_name) in self.static

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "semantic library") -> SemanticLibrary:
        missing = [key for key in ("name", "static", "dynamic", "confidence_threshold") if key not in values]
        if missing:
            raise InputError(f"{source}: missing field(s) {', '.join(missing)}")
        return cls(str(values["name"]), values["static"], values["dynamic"], float(values["confidence_threshold"]),
                   values.get("aliases") or {}, values.get("class_thresholds") or {})

    def to_mapping(self) -> dict[str, Any]:
        mapping = {"name": self.name, "static": list(self.static), "dynamic": list(self.dynamic),
                   "confidence_threshold": self.confidence_threshold, "aliases": dict(self.aliases)}
        if self.class_thresholds:  # libraries without them keep their JSON (ONNX metadata) as before
            mapping["class_thresholds"] = dict(self.class_thresholds)
        return mapping

    def to_json(self) -> str:
        return json.dumps(self.to_mapping(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str = "semantic library") -> SemanticLibrary:
        try:
            values = json.loads(text)
        except json.JSONDecodeError as error:
            raise InputError(f"{source}: not JSON ({error.msg})") from None
        if not isinstance(values, dict):
            raise InputError(f"{source}: expected a JSON object")
        return cls.from_mapping(values, source)

    def check_classes(self, class_names: Sequence[str], source: str) -> None:
        """Refuse a detector whose classes cover none of the library's static classes (a library for another model)."""
        known = {self.canonical(name) for name in class_names}
        if not known & set(self.static):
            raise InputError(
                f"{source}: none of the detector's classes ({', '.join(class_names)}) is a static class of "
                f"library {self.name!r} ({', '.join(self.static)})"
            )


def library_mapping(value: SemanticLibrary | Mapping[str, Any] | None) -> dict[str, Any] | None:
    """A library as a plain mapping (what a checkpoint's hparams can hold), checked; None stays None.

    Accepts a :class:`SemanticLibrary` (what Hydra instantiates from ``configs/library/``) or a
    mapping with its fields (a ``_target_`` key, as in the config files, is dropped).
    """
    if value is None:
        return None
    if isinstance(value, SemanticLibrary):
        return value.to_mapping()
    if not isinstance(value, Mapping):
        raise InputError(f"semantic library: expected a SemanticLibrary or a mapping, got {type(value).__name__}")
    fields = {str(key): item for key, item in dict(value).items() if not str(key).startswith("_")}
    return SemanticLibrary.from_mapping(fields).to_mapping()


def read_library(path: str | Path) -> SemanticLibrary:
    """A library from a YAML (the Hydra config group's file) or JSON file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "semantic library file not found")
    text = path.read_text()
    if path.suffix == ".json":
        return SemanticLibrary.from_json(text, str(path))
    import yaml

    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise FormatError(path, f"not YAML ({error})") from None
    if not isinstance(values, dict):
        raise FormatError(path, "expected a mapping with name, static, dynamic, confidence_threshold")
    values = {key: value for key, value in values.items() if not str(key).startswith("_")}
    return SemanticLibrary.from_mapping(values, str(path))
