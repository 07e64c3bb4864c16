"""Download the public UCI sources that no package ships (``caldec data fetch NAME``).

The only network I/O of the project; ``models.datasets`` reads local files only.
"""

from __future__ import annotations

import gzip
import io
import urllib.error
import urllib.request
from pathlib import Path

import pandas as pd

from caldec.models.datasets.bandit_tables import PUBLIC_SOURCES, DatasetUnavailable
from caldec.models.errors import ModelInputError


def fetch_public(name: str, data_dir: Path, timeout: float = 30.0) -> Path:
    """Download a public dataset into ``data_dir`` as ``NAME.csv.gz`` with a ``label`` column.

    Raises ``DatasetUnavailable`` with the URL when the machine is offline.
    """
    if name not in PUBLIC_SOURCES:
        raise ModelInputError(f"no public source known for {name!r}: {sorted(PUBLIC_SOURCES)}")
    url = PUBLIC_SOURCES[name]
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:  # noqa: S310
            raw = response.read()
    except (urllib.error.URLError, TimeoutError, OSError) as exc:
        raise DatasetUnavailable(
            f"could not download {name} from {url} ({exc}); this machine may be offline. "
            f"Download it by hand and save it as {data_dir / (name + '.csv.gz')} "
            "with a 'label' column."
        ) from exc
    if url.endswith(".gz"):
        raw = gzip.decompress(raw)
    if url.endswith(".Z"):
        raise DatasetUnavailable(f"{url} is compress(1) data: unpack it by hand into {data_dir}")
    header = 0 if name == "census" else None
    frame = pd.read_csv(io.BytesIO(raw), header=header)
    if header is None:
        frame.columns = [f"x{i}" for i in range(frame.shape[1] - 1)] + ["label"]
    data_dir.mkdir(parents=True, exist_ok=True)
    out = data_dir / f"{name}.csv.gz"
    frame.to_csv(out, index=False, compression="gzip")
    return out
