"""Load labelled tables (CSV, gzip CSV, parquet) by path or by name, and encode them.

Names resolve, in order, to scikit-learn's bundled sets (``digits``, ``wine``, ``iris``,
``breast_cancer``), then to ``NAME.csv.gz``, ``NAME.csv`` or ``NAME.parquet`` in each search
directory and its ``uci/`` folder (the caller passes ``CALDEC_DATA_DIR`` and, in this repository,
``../shared/data``). The public UCI sources that no package ships (covertype, census, ...) are
listed in ``PUBLIC_SOURCES``; ``caldec data fetch NAME`` (``experiments/datasets.py``) downloads
one into a data directory when the machine is online.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from caldec.models.errors import ModelError, ModelInputError

SKLEARN_SETS = ("digits", "wine", "iris", "breast_cancer")
SUFFIXES = (".csv.gz", ".csv", ".parquet")

# Columns that hold the label when a file has no ``label`` column.
KNOWN_LABELS = {"adult": "income", "census": "dOccup", "covertype": "label"}

# Public sources, for users who are online (``caldec data fetch``). Attribution: Dua and Graff, UCI
# Machine Learning Repository (CC BY 4.0).
PUBLIC_SOURCES = {
    "covertype": "https://archive.ics.uci.edu/ml/machine-learning-databases/covtype/covtype.data.gz",
    "census": "https://archive.ics.uci.edu/ml/machine-learning-databases/census1990-mld/USCensus1990.data.txt",
    "adult": "https://archive.ics.uci.edu/ml/machine-learning-databases/adult/adult.data",
    "shuttle": "https://archive.ics.uci.edu/ml/machine-learning-databases/statlog/shuttle/shuttle.trn.Z",
    "letter": "https://archive.ics.uci.edu/ml/machine-learning-databases/letter-recognition/letter-recognition.data",
}


class DatasetUnavailable(ModelError):
    """A dataset is neither on disk nor bundled, and could not be fetched."""


@dataclass(frozen=True)
class LabelledTable:
    """Encoded features ``x`` (standardised, one-hot for categoricals) and string labels."""

    name: str
    x: NDArray[np.float64]
    labels: NDArray[np.str_]
    feature_names: list[str]


def _sklearn(name: str) -> pd.DataFrame:
    from sklearn import datasets

    bunch = getattr(datasets, f"load_{name}")()
    frame = pd.DataFrame(bunch.data, columns=[str(c) for c in bunch.feature_names])
    frame["label"] = [
        str(bunch.target_names[t]) if hasattr(bunch, "target_names") else str(t)
        for t in bunch.target
    ]
    return frame


def find_file(name: str, search_dirs: Sequence[Path]) -> Path | None:
    for directory in search_dirs:
        for folder in (directory, directory / "uci"):
            for suffix in SUFFIXES:
                candidate = folder / f"{name}{suffix}"
                if candidate.is_file():
                    return candidate
    return None


def read_frame(path: Path) -> pd.DataFrame:
    """Read a CSV (optionally gzip) or parquet file."""
    if path.name.endswith(".parquet"):
        return pd.read_parquet(path)
    if path.name.endswith((".csv", ".csv.gz", ".gz", ".txt")):
        return pd.read_csv(path, skipinitialspace=True)
    raise ModelInputError(f"unsupported file type: {path.name} (use .csv, .csv.gz or .parquet)")


def load_frame(name_or_path: str, search_dirs: Sequence[Path] = ()) -> tuple[str, pd.DataFrame]:
    """Return ``(name, frame)`` for a file path, a bundled scikit-learn set or a named file."""
    path = Path(name_or_path)
    if path.suffix and path.is_file():
        return path.name.split(".")[0], read_frame(path)
    if name_or_path in SKLEARN_SETS:
        return name_or_path, _sklearn(name_or_path)
    found = find_file(name_or_path, search_dirs)
    if found is not None:
        return name_or_path, read_frame(found)
    where = ", ".join(str(d) for d in search_dirs) or "no directory"
    hint = (
        f"; `caldec data fetch {name_or_path}` downloads it when online"
        if name_or_path in PUBLIC_SOURCES
        else f" (put {name_or_path}.csv or .csv.gz with a 'label' column there)"
    )
    hint += "; --data-dir DIR or CALDEC_DATA_DIR say where to look"
    raise DatasetUnavailable(f"dataset {name_or_path!r} not found in {where}{hint}")


def label_column(name: str, frame: pd.DataFrame, requested: str | None = None) -> str:
    if requested is not None:
        if requested not in frame.columns:
            raise ModelInputError(f"no column {requested!r} in {name}")
        return requested
    if "label" in frame.columns:
        return "label"
    known = KNOWN_LABELS.get(name)
    if known is not None and known in frame.columns:
        return known
    raise ModelInputError(f"{name} has no 'label' column; name one with label_column=")


def encode(frame: pd.DataFrame, label: str, name: str = "table") -> LabelledTable:
    """One-hot encode categorical columns, standardise every column, keep labels as strings.

    [ours] Missing numbers take the column median and missing categories their own level;
    constant columns are dropped.
    """
    if frame.empty:
        raise ModelInputError(f"{name} has no rows")
    labels = frame[label].astype(str).str.strip().str.rstrip(".").to_numpy(dtype=np.str_)
    features = frame.drop(columns=[label])
    categorical = [c for c in features.columns if not pd.api.types.is_numeric_dtype(features[c])]
    numeric = [c for c in features.columns if c not in categorical]
    parts = []
    if numeric:
        num = features[numeric].astype(np.float64)
        parts.append(num.fillna(num.median()))
    if categorical:
        cats = features[categorical].astype(str).fillna("missing")
        parts.append(pd.get_dummies(cats, prefix=categorical, dtype=np.float64))
    if not parts:
        raise ModelInputError(f"{name} has no feature columns")
    encoded = pd.concat(parts, axis=1)
    std = encoded.std(ddof=0)
    encoded = encoded.loc[:, std > 0]
    x = ((encoded - encoded.mean()) / encoded.std(ddof=0)).to_numpy(dtype=np.float64)
    return LabelledTable(name, x, labels, [str(c) for c in encoded.columns])


def load_table(
    name_or_path: str, search_dirs: Sequence[Path] = (), label: str | None = None
) -> LabelledTable:
    """Load and encode a labelled table by name or path."""
    name, frame = load_frame(name_or_path, search_dirs)
    return encode(frame, label_column(name, frame, label), name)
