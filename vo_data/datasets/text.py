"""Line-numbered parsing of the datasets' text files (CSV and space-separated) and YAML.

Every problem becomes a :class:`UserError` naming the file and the line (``FILE:LINE: ...``).
Stamps are parsed as Python integers (exact) into int64 nanoseconds, never through float64:
19-digit ASL stamps as they are, UZH-FPV's decimal seconds digit by digit.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vo_data.errors import UserError

_DECIMAL = re.compile(r"[+]?(\d+)(?:\.(\d*))?")
INT64_MAX = 2**63 - 1


@dataclass(frozen=True)
class Rows:
    """The data rows of a text file: ``fields[i]`` are the stripped fields of data row i, found at
    line ``lines[i]`` (1-based) of ``path``; ``header`` is the first comment line (or "")."""

    path: Path
    header: str
    fields: list[list[str]]
    lines: list[int]

    def where(self, i: int) -> str:
        """``PATH:LINE`` of data row i."""
        return f"{self.path}:{self.lines[i]}"


def read_rows(path: Path, sep: str | None, what: str) -> Rows:
    """Data rows of a text file. ``sep``: ``","`` (fields stripped, so ``", "`` works too) or None
    (any whitespace). ``#`` lines are comments; blank lines are skipped; ``\\r`` is stripped."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise UserError(f"{path}: file not found; expected the {what}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read the {what} ({e})") from None
    header, fields, lines = "", [], []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if not header and not fields:
                header = line
            continue
        parts = [f.strip() for f in line.split(sep)] if sep else line.split()
        if sep and parts and parts[-1] == "":  # a trailing comma
            parts = parts[:-1]
        fields.append(parts)
        lines.append(n)
    if not fields:
        raise UserError(f"{path}: no data rows; expected the {what}")
    return Rows(path, header, fields, lines)


def check_columns(rows: Rows, allowed: tuple[int, ...], layout: str) -> int:
    """The column count shared by every row (one of ``allowed``); UserError at the first misfit."""
    n0 = len(rows.fields[0])
    if n0 not in allowed:
        raise UserError(f"{rows.where(0)}: {n0} column(s); expected {' or '.join(map(str, allowed))} "
                        f"({layout})")
    for i, f in enumerate(rows.fields):
        if len(f) != n0:
            raise UserError(f"{rows.where(i)}: {len(f)} column(s); expected {n0} like the first row ({layout})")
    return n0


def parse_int_ns(text: str, where: str) -> int:
    """An integer nanosecond stamp (exact)."""
    if not text.isdigit():
        raise UserError(f"{where}: timestamp {text!r}; expected an integer number of nanoseconds")
    v = int(text)
    if v > INT64_MAX:
        raise UserError(f"{where}: timestamp {text} does not fit int64 nanoseconds")
    return v


def parse_seconds_ns(text: str, where: str) -> int:
    """Decimal seconds (``4908.790000000000``) -> integer nanoseconds, exactly: digits beyond the
    ninth decimal are rounded half up, no float arithmetic."""
    m = _DECIMAL.fullmatch(text)
    if m is None:
        raise UserError(f"{where}: timestamp {text!r}; expected non-negative decimal seconds")
    whole, frac = m.group(1), (m.group(2) or "")
    ns = int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    if len(frac) > 9 and frac[9] >= "5":
        ns += 1
    if ns > INT64_MAX:
        raise UserError(f"{where}: timestamp {text} does not fit int64 nanoseconds")
    return ns


def parse_floats(fields: list[str], where: str, what: str) -> list[float]:
    """Finite floats from fields; UserError naming the first bad one."""
    out = []
    for f in fields:
        try:
            v = float(f)
        except ValueError:
            v = float("nan")
        if not np.isfinite(v):
            raise UserError(f"{where}: {what} value {f!r}; expected a finite number")
        out.append(v)
    return out


def check_increasing(stamps_ns: np.ndarray, rows: Rows, what: str) -> None:
    """Strictly increasing stamps; UserError naming the first row that is not."""
    bad = np.nonzero(np.diff(stamps_ns) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise UserError(f"{rows.where(i)}: {what} timestamp {int(stamps_ns[i])} ns is not after the "
                        f"previous row's {int(stamps_ns[i - 1])} ns; expected strictly increasing stamps")


def read_yaml(path: Path, what: str) -> dict[str, Any]:
    """A YAML mapping; a leading OpenCV ``%YAML:1.0`` line (which PyYAML rejects) is dropped."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"{path}: file not found; expected the {what}") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read the {what} ({e.strerror})") from None
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise UserError(f"{path}: not valid YAML ({' '.join(str(e).split())[:160]}); expected the {what}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a YAML mapping ({what})")
    return data


def need(data: dict[str, Any], key: str, path: Path, what: str) -> Any:
    """``data[key]``; UserError naming the file and the key when it is missing."""
    if key not in data:
        raise UserError(f"{path}: no {key!r} key; expected the {what} to have one")
    return data[key]
