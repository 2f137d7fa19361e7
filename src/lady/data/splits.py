"""NAVSIM's official splits (navtrain, navtest, navmini, ...) as train / val / test tokens of a cache.

The splits are the devkit's scene-filter YAML files
(``navsim/planning/script/config/common/train_test_split/scene_filter/<name>.yaml``: ``log_names`` and
``tokens``, a token naming the current frame of a scene) and NAVSIM's train / val / test log lists
(``navsim/planning/script/config/training/default_train_val_test_log_split.yaml``). They are read as
plain YAML (nothing is executed), from the devkit on the path or from folders the user names.

``data.split`` takes:

* three fractions ``[0.8, 0.1, 0.1]``: the seeded random log split (the synthetic world's default);
* a split name, ``navtrain``: every stage from that scene filter, divided by NAVSIM's log lists exactly
  as its ``run_training.py`` divides navtrain into training and validation (test gets the filter's
  tokens in ``test_logs``, none for navtrain);
* a mapping, ``{train: navtrain, val: navtrain, test: navtest}``: each stage from its filter; a filter
  named by several stages is divided by the log lists, one named once gives all its tokens.

Filter tokens the cache does not hold are counted per stage and reported, never silently dropped.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from lady.data.index import CacheIndex

STAGES = ("train", "val", "test")
SCENE_FILTER_SUBDIR = Path("planning/script/config/common/train_test_split/scene_filter")
LOG_SPLIT_FILE = Path("planning/script/config/training/default_train_val_test_log_split.yaml")
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _devkit_dir() -> Path:
    spec = importlib.util.find_spec("navsim")  # locates the package without importing it
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "data.split names an official NAVSIM split, but no navsim devkit is on the path to read it from; "
            "put a navsim checkout on PYTHONPATH (docs/navsim.md) or set data.split_dir / data.log_split "
            "to folders holding the scene-filter YAML files"
        )
    return Path(next(iter(spec.submodule_search_locations)))


def _load_yaml(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    with open(path) as f:
        data = yaml.load(f, Loader=_LOADER)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a YAML mapping, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class SceneFilter:
    """The part of a NAVSIM scene filter a cache needs: None means 'no restriction'."""

    name: str
    log_names: frozenset[str] | None
    tokens: frozenset[str] | None


def read_scene_filter(name: str, split_dir: str | os.PathLike | None = None) -> SceneFilter:
    """The scene filter ``<split_dir>/<name>.yaml`` (default folder: the devkit's)."""
    folder = Path(split_dir) if split_dir is not None else _devkit_dir() / SCENE_FILTER_SUBDIR
    path = folder / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []
        raise ValueError(f"unknown split {name!r}: {path} does not exist; splits in {folder}: {known}")
    data = _load_yaml(path)
    logs, tokens = data.get("log_names"), data.get("tokens")
    return SceneFilter(
        name,
        None if logs is None else frozenset(map(str, logs)),
        None if tokens is None else frozenset(map(str, tokens)),
    )


def read_log_split(path: str | os.PathLike | None = None) -> dict[str, frozenset[str]]:
    """NAVSIM's ``train_logs`` / ``val_logs`` / ``test_logs`` lists, keyed train / val / test."""
    path = Path(path) if path is not None else _devkit_dir() / LOG_SPLIT_FILE
    data = _load_yaml(path)
    out = {}
    for stage in STAGES:
        key = f"{stage}_logs"
        if key not in data:
            raise ValueError(f"{path}: expected a {key!r} list (NAVSIM's train/val/test log split)")
        out[stage] = frozenset(map(str, data[key] or []))
    return out


@dataclass
class OfficialSplit:
    """Per stage: the cache's logs and the tokens (current frames) kept. Per scene filter that lists
    tokens: how many it lists (``filter_sizes``) and how many of them the cache lacks (``missing``)."""

    logs: dict[str, list[str]] = field(default_factory=dict)
    tokens: dict[str, frozenset[str]] = field(default_factory=dict)
    missing: dict[str, int] = field(default_factory=dict)
    missing_examples: dict[str, list[str]] = field(default_factory=dict)
    filter_sizes: dict[str, int] = field(default_factory=dict)

    def report(self) -> list[str]:
        """One line per filter with tokens missing from the cache."""
        return [
            f"split {name!r}: {n} of {self.filter_sizes[name]} tokens are not in the cache "
            f"(e.g. {self.missing_examples[name][:3]})"
            for name, n in self.missing.items()
            if n
        ]


def split_names(split: str | Mapping[str, str]) -> dict[str, str | None]:
    """stage -> scene filter name (None: the stage is empty)."""
    if isinstance(split, str):
        return {s: split for s in STAGES}
    unknown = set(split) - set(STAGES)
    if unknown:
        raise ValueError(f"data.split keys must be among {STAGES}, got {sorted(unknown)}")
    return {s: (None if split.get(s) is None else str(split[s])) for s in STAGES}


def official_split(
    split: str | Mapping[str, str],
    index: CacheIndex,
    split_dir: str | os.PathLike | None = None,
    log_split: str | os.PathLike | None = None,
) -> OfficialSplit:
    """Resolve ``split`` (a name or a stage -> name mapping) against the cache's ``index``."""
    names = split_names(split)
    filters = {n: read_scene_filter(n, split_dir) for n in set(names.values()) if n is not None}
    shared = {n for n in filters if list(names.values()).count(n) > 1}
    log_lists = read_log_split(log_split) if shared else {}
    cached = {lg: set(e.tokens) for lg, e in index.logs.items()}
    out = OfficialSplit()
    for stage in STAGES:
        name = names[stage]
        if name is None:
            out.logs[stage], out.tokens[stage] = [], frozenset()
            continue
        flt = filters[name]
        stage_logs = log_lists[stage] if name in shared else None
        logs = [
            lg
            for lg in sorted(cached)
            if (flt.log_names is None or lg in flt.log_names) and (stage_logs is None or lg in stage_logs)
        ]
        kept = set()
        for lg in logs:
            kept |= cached[lg] if flt.tokens is None else cached[lg] & flt.tokens
        out.logs[stage] = [lg for lg in logs if flt.tokens is None or cached[lg] & flt.tokens]
        out.tokens[stage] = frozenset(kept)
    all_cached = set().union(*cached.values()) if cached else set()
    for name, flt in sorted(filters.items()):
        if flt.tokens is not None:
            lacking = sorted(flt.tokens - all_cached)
            out.missing[name], out.missing_examples[name] = len(lacking), lacking[:5]
            out.filter_sizes[name] = len(flt.tokens)
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        both = out.tokens[a] & out.tokens[b]
        if both:
            raise ValueError(
                f"data.split {dict(names)} puts {len(both)} tokens in both {a} and {b} "
                f"(e.g. {sorted(both)[:3]}); a token belongs to one stage"
            )
    return out
