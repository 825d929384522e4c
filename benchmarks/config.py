"""Configs of the benchmark side (TOML files), read into frozen dataclasses with one-line errors, and the
result tables (CSV) that ``check`` compares."""

from __future__ import annotations

from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import pandas as pd

from fusion import InputError
from fusion.sequence import PipelineConfig
from fusion.sequence.config import option_fields
from fusion.sequence.inputs import load_toml

__all__ = ["count", "dataclass_from_dict", "finite_number", "list_of", "load_toml", "options_from_toml", "rows_of"]

T = TypeVar("T")
Parser = Callable[[Any, str], Any]


def finite_number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}")
    return value


def count(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InputError(f"{where}: expected a count (integer >= 0), got {value!r}")
    return value


def list_of(kind: type) -> Parser:
    """A list of any length whose items are all of ``kind`` (str, int or float), read as a tuple."""
    def item(v: Any) -> bool:
        if kind is str:
            return isinstance(v, str)
        return _is_number(v) and (kind is float or isinstance(v, int))

    def parse(value: Any, where: str) -> tuple:
        if not isinstance(value, (list, tuple)) or not all(item(v) for v in value):
            raise InputError(f"{where}: expected a list of {kind.__name__}, got {value!r}")
        return tuple(value)
    return parse


def options_from_toml(value: Any, where: str) -> PipelineConfig:
    """A TOML table of run options (``PipelineConfig``'s option fields, e.g. ``final = "global"``)."""
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected a table of options")
    known = [f.name for f, _ in option_fields()]
    unknown = sorted(set(value) - set(known))
    if unknown:
        raise InputError(f"{where}: unknown option(s) {unknown}; known: {known}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
    try:
        return PipelineConfig(**values)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def rows_of(n: int) -> Parser:
    """A list of rows of ``n`` finite numbers whose second is a duration (>= 0): fault tables."""
    def parse(value: Any, where: str) -> tuple:
        if not isinstance(value, list) or not all(
                isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v) for v in value):
            raise InputError(f"{where}: expected a list of [{n} numbers]")
        if any(v[1] < 0 for v in value):
            raise InputError(f"{where}: negative duration")
        return tuple(tuple(float(x) for x in v) for v in value)
    return parse


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and bool(np.isfinite(x))


def dataclass_from_dict(cls: type[T], data: Any, where: str, parsers: dict[str, Parser] | None = None) -> T:
    """``cls``'s defaults overridden by ``data`` (a parsed TOML table); unknown keys and values of the
    wrong kind are InputErrors naming ``where``. Nested dataclasses are read recursively, tuples of
    numbers with their default's length; ``parsers[name](value, where)`` reads a field itself."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a table, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise InputError(f"{where}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    default = cls()
    kwargs = {}
    for name, value in data.items():
        here = f"{where}.{name}"
        current = getattr(default, name)
        if parsers and name in parsers:
            kwargs[name] = parsers[name](value, here)
        elif is_dataclass(current):
            kwargs[name] = dataclass_from_dict(type(current), value, here)
        elif isinstance(current, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(current):
                raise InputError(f"{here}: expected {len(current)} numbers, got {value!r}")
            kwargs[name] = tuple(finite_number(v, here) for v in value)
        elif isinstance(current, bool):
            if not isinstance(value, bool):
                raise InputError(f"{here}: expected true or false, got {value!r}")
            kwargs[name] = value
        elif isinstance(current, (int, float)):
            kwargs[name] = type(current)(finite_number(value, here))
        else:
            kwargs[name] = value
    return cls(**kwargs)


def read_results(path: Path, kind: str, index: list[str], needed: tuple[str, ...] = ()) -> pd.DataFrame:
    """A results CSV (``kind``: "runs.csv", "study summary.csv") indexed by ``index``; one-line
    InputError if it is missing, unreadable or lacks those or the ``needed`` columns."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a {kind} ({str(exc).splitlines()[0]})") from None
    missing = [c for c in [*index, *needed] if c not in frame.columns]
    if missing:
        raise InputError(f"{path}: no {', '.join(missing)} column(s): not a {kind}")
    return frame.set_index(index if len(index) > 1 else index[0])
