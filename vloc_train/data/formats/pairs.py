"""Place-recognition pairs CSV: ``image_a,image_b,label`` (1 = same place) plus optional columns.

Image paths are relative to the CSV's folder (absolute paths are kept as they are).
Extra columns such as ``distance_m``, ``yaw_deg``, ``condition_a``, ``condition_b`` are
kept as strings in :attr:`PairRecord.extras`.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from vloc_runtime.formats import FormatError, atomic_write_text

from vloc_train.data.formats._common import format_error, raise_first

PAIR_COLUMNS = ("image_a", "image_b", "label")


@dataclass(frozen=True)
class PairRecord:
    """One pair. ``image_a``/``image_b`` are resolved absolute paths; ``line`` is the CSV line."""

    image_a: Path
    image_b: Path
    label: int
    extras: dict[str, str] = field(default_factory=dict)
    line: int = 0


def _resolve(base: Path, text: str) -> Path:
    candidate = Path(text)
    return (candidate if candidate.is_absolute() else base / candidate).resolve()


def parse_pairs_csv(path: str | os.PathLike) -> tuple[list[PairRecord], list[FormatError]]:
    """Read every well-formed row and collect a FormatError (with line) for each bad one.

    Checks the header, empty paths and labels (must be 0 or 1). File existence and
    duplicate pairs are the validator's business (they need the whole set).
    """
    path = Path(path)
    if not path.is_file():
        return [], [format_error(path, "pairs CSV not found")]
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        return [], [format_error(path, f"cannot read as UTF-8 text ({error})")]
    reader = csv.DictReader(io.StringIO(text, newline=""))
    header = [name.strip() for name in (reader.fieldnames or [])]
    missing = [name for name in PAIR_COLUMNS if name not in header]
    if missing:
        found = ",".join(header) if header else "nothing"
        return [], [
            format_error(
                path,
                f"missing column(s) {', '.join(missing)}; expected header image_a,image_b,label[,...], found {found}",
                1,
            )
        ]
    base = path.parent.resolve()
    records: list[PairRecord] = []
    problems: list[FormatError] = []
    for row in reader:
        line = reader.line_num
        if None in row:
            problems.append(
                format_error(
                    path, f"{len(header) + len(row[None])} fields but the header has {len(header)}", line
                )
            )
            continue
        row = {key.strip(): (value or "").strip() for key, value in row.items()}
        if not any(row.values()):
            continue
        bad = False
        for column in ("image_a", "image_b"):
            if not row[column]:
                problems.append(format_error(path, f"field {column}: empty image path", line))
                bad = True
        label_text = row["label"]
        try:
            label_value = float(label_text)
        except ValueError:
            label_value = float("nan")
        if label_value not in (0.0, 1.0):
            problems.append(
                format_error(path, f"field label: {label_text!r} is not 0 or 1 (1 = same place)", line)
            )
            bad = True
        if bad:
            continue
        extras = {key: value for key, value in row.items() if key not in PAIR_COLUMNS}
        records.append(
            PairRecord(
                _resolve(base, row["image_a"]), _resolve(base, row["image_b"]), int(label_value), extras, line
            )
        )
    if not records and not problems:
        problems.append(format_error(path, "no pairs found"))
    return records, problems


def read_pairs_csv(path: str | os.PathLike) -> list[PairRecord]:
    """Read a pairs CSV, raising the first :class:`FormatError` (file and line) on bad input."""
    records, problems = parse_pairs_csv(path)
    raise_first(problems)
    return records


def format_pairs_csv(rows: Iterable[dict[str, object]], extra_columns: Sequence[str] = ()) -> str:
    """CSV text for ``rows`` (dicts with image_a, image_b, label and ``extra_columns``)."""
    buffer = io.StringIO(newline="")
    writer = csv.DictWriter(
        buffer, fieldnames=[*PAIR_COLUMNS, *extra_columns], extrasaction="ignore", lineterminator="\n"
    )
    writer.writeheader()
    for row in rows:
        writer.writerow({key: ("" if value is None else value) for key, value in row.items()})
    return buffer.getvalue()


def write_pairs_csv(
    path: str | os.PathLike, rows: Iterable[dict[str, object]], extra_columns: Sequence[str] = ()
) -> None:
    """Write a pairs CSV atomically. Image paths should already be relative to ``path``'s folder."""
    atomic_write_text(path, format_pairs_csv(rows, extra_columns))


def records_to_rows(records: Iterable[PairRecord], csv_dir: str | os.PathLike) -> list[dict[str, object]]:
    """Rows with paths relative to ``csv_dir`` (for writing records read elsewhere)."""
    base = Path(csv_dir).resolve()
    return [
        {
            "image_a": os.path.relpath(r.image_a, base),
            "image_b": os.path.relpath(r.image_b, base),
            "label": r.label,
            **r.extras,
        }
        for r in records
    ]
