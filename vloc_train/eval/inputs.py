"""What ``vloc-eval`` can score without train/val/test files: one pairs CSV, or query/reference folders.

- A pairs CSV (``image_a,image_b,label``, paths relative to the CSV): pair metrics, and
  retrieval with every distinct ``image_a`` as a query against every distinct ``image_b``
  (its label-1 partners are its true matches; a reference the CSV never pairs with it
  counts as wrong).
- A query folder, a reference folder and a ground-truth file: retrieval. The ground truth
  is a CSV ``query,reference`` (file names inside the two folders, one row per true match,
  several rows per query allowed), or VPR-Bench's ``ground_truth_new.npy``: one row
  ``[query_index, [reference indices]]`` per query, indices into the folders' sorted file
  lists. That file is a pickled object array, so it is loaded with ``allow_pickle``: only
  load files you trust. A plain integer ``.npy`` of (query_index, reference_index) rows
  needs no pickle.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from vloc_runtime.formats import FormatError
from vloc_runtime.images import list_images


class FolderError(FormatError):
    """``list_images``' one-line message ("DIR: reason") as a FormatError naming the folder."""

    def __init__(self, message: str):
        path, _, reason = message.partition(": ")
        super().__init__(path, reason or message)


@dataclass(frozen=True)
class RetrievalSet:
    """Queries against references, ``positives[q]`` = indices of query q's true references."""

    queries: list[Path]
    references: list[Path]
    positives: list[list[int]]
    source: str


@dataclass(frozen=True)
class PairSet:
    pairs: list[tuple[Path, Path]]
    labels: np.ndarray
    source: Path
    retrieval: RetrievalSet | None = None
    extras: list[dict[str, str]] = field(default_factory=list)


def read_pair_set(path: str | Path) -> PairSet:
    """A pairs CSV as pairs and, when it has same-place pairs, as a retrieval set."""
    from vloc_train.data.formats.pairs import read_pairs_csv

    path = Path(path)
    records = read_pairs_csv(path)
    if not records:
        raise FormatError(path, "no pairs in the file")
    missing = next((p for r in records for p in (r.image_a, r.image_b) if not p.is_file()), None)
    if missing is not None:
        line = next(r.line for r in records if missing in (r.image_a, r.image_b))
        raise FormatError(path, f"image not found: {missing}", line)
    pairs = [(r.image_a, r.image_b) for r in records]
    labels = np.array([r.label for r in records], dtype=np.int64)
    queries = list(dict.fromkeys(r.image_a for r in records))
    references = list(dict.fromkeys(r.image_b for r in records))
    query_index = {p: i for i, p in enumerate(queries)}
    reference_index = {p: i for i, p in enumerate(references)}
    positives: list[set[int]] = [set() for _ in queries]
    for record in records:
        if record.label == 1:
            positives[query_index[record.image_a]].add(reference_index[record.image_b])
    retrieval = None
    if any(positives):
        retrieval = RetrievalSet(queries, references, [sorted(p) for p in positives], f"{path} (image_a against image_b)")
    return PairSet(pairs, labels, path, retrieval, [dict(r.extras) for r in records])


def _ground_truth_csv(path: Path, queries: list[Path], references: list[Path]) -> list[list[int]]:
    by_query = {p.name: i for i, p in enumerate(queries)} | {str(p): i for i, p in enumerate(queries)}
    by_reference = {p.name: i for i, p in enumerate(references)} | {str(p): i for i, p in enumerate(references)}
    positives: list[set[int]] = [set() for _ in queries]
    with path.open(newline="", encoding="utf-8-sig") as handle:
        reader = csv.DictReader(handle)
        header = [name.strip() for name in reader.fieldnames or []]
        if "query" not in header or "reference" not in header:
            raise FormatError(path, f"expected header query,reference, found {','.join(header) or 'nothing'}", 1)
        for row in reader:
            query, reference = (row.get("query") or "").strip(), (row.get("reference") or "").strip()
            if query not in by_query:
                raise FormatError(path, f"query {query!r} is not an image of the query folder", reader.line_num)
            if reference not in by_reference:
                raise FormatError(path, f"reference {reference!r} is not an image of the reference folder", reader.line_num)
            positives[by_query[query]].add(by_reference[reference])
    return [sorted(p) for p in positives]


def _ground_truth_npy(path: Path, queries: int, references: int) -> list[list[int]]:
    try:
        table = np.load(path, allow_pickle=False)
        pickled = False
    except ValueError:  # an object array: VPR-Bench's [query_index, [reference indices]] rows
        table = np.load(path, allow_pickle=True)
        pickled = True
    except OSError as error:
        raise FormatError(path, f"not a readable .npy file ({error})") from None
    positives: list[set[int]] = [set() for _ in range(queries)]

    def add(row: int, query: object, matches: object) -> None:
        try:
            query_index = int(query)
            indices = [int(v) for v in np.atleast_1d(np.asarray(matches, dtype=object)).ravel()]
        except (TypeError, ValueError):
            raise FormatError(path, f"row {row}: expected [query_index, [reference indices]], got {query!r}, {matches!r}") from None
        if not 0 <= query_index < queries:
            raise FormatError(path, f"row {row}: query index {query_index} outside the {queries} query images")
        bad = [v for v in indices if not 0 <= v < references]
        if bad:
            raise FormatError(path, f"row {row}: reference index {bad[0]} outside the {references} reference images")
        positives[query_index].update(indices)

    if not pickled and table.ndim == 2 and table.shape[1] == 2 and np.issubdtype(table.dtype, np.integer):
        for row, (query, reference) in enumerate(table):
            add(row, query, [reference])
    elif table.ndim == 2 and table.shape[1] == 2:
        for row, (query, matches) in enumerate(table):
            add(row, query, matches)
    else:
        raise FormatError(path, f"expected rows [query_index, [reference indices]] (shape (N, 2)), got shape {table.shape}")
    return [sorted(p) for p in positives]


def read_retrieval_set(queries_dir: str | Path, references_dir: str | Path, ground_truth: str | Path) -> RetrievalSet:
    """Sorted images of both folders and the ground truth that matches them."""
    queries = list_images(Path(queries_dir), error=FolderError)
    references = list_images(Path(references_dir), error=FolderError)
    path = Path(ground_truth)
    if not path.is_file():
        raise FormatError(path, "ground-truth file not found")
    if path.suffix.lower() == ".npy":
        positives = _ground_truth_npy(path, len(queries), len(references))
    else:
        positives = _ground_truth_csv(path, queries, references)
    if not any(positives):
        raise FormatError(path, "no query has a true match in this ground truth")
    return RetrievalSet(queries, references, positives, f"{queries_dir} against {references_dir} ({path.name})")
