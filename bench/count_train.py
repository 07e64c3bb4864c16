"""Benchmark training the count-gbm demand model (``caldec inventory train --recipe count-gbm``).

Times loading the panel, what is known ahead, and training (both LightGBM models, the size
factors, the guarded recalibrators, the copula and, with ``--distribution auto``, the
planner's held-out choice of the distribution and, with ``--scenarios auto``, of the days
ahead) on Favorita-shaped files, and prints JSON.
Target (issue 27): 100 items x 4 years of daily data in at most 5 minutes on a 2-core machine.

Usage: ``python bench/count_train.py --data data/favorita [--items 100] [--by store]
[--train-start 2013-02-01 --train-end 2017-01-31 --test-start 2017-02-01 --test-end 2017-04-30]
[--distribution auto] [--scenarios auto]``
(``caldec inventory synth --out data/favorita`` writes 100 items x 5 stores, 2013-01..2017-08).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from caldec.models.datasets.favorita import Calendar, load_panel  # noqa: E402
from caldec.models.datasets.known_ahead import load_known_ahead  # noqa: E402
from caldec.models.inventory.count_choice import DISTRIBUTIONS, SCENARIOS  # noqa: E402
from caldec.models.inventory.count_forecaster import (  # noqa: E402
    CountModelConfig,
    train_count_forecaster,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "favorita")
    parser.add_argument("--items", type=int, default=100)
    parser.add_argument("--by", choices=("store", "item"), default="store")
    parser.add_argument("--train-start", default="2013-02-01")
    parser.add_argument("--train-end", default="2017-01-31")
    parser.add_argument("--test-start", default="2017-02-01")
    parser.add_argument("--test-end", default="2017-04-30")
    parser.add_argument(
        "--distribution",
        choices=("auto", *DISTRIBUTIONS),
        default="auto",
        help="auto (the default) includes the planner's held-out choice of the distribution",
    )
    parser.add_argument(
        "--scenarios",
        choices=("auto", *SCENARIOS),
        default="auto",
        help="auto (the default) includes the planner's held-out choice of the days ahead",
    )
    args = parser.parse_args()
    calendar = Calendar(args.train_start, args.train_end, args.test_start, args.test_end)
    started = time.perf_counter()
    panel = load_panel(
        args.data, n_items=args.items, calendar=calendar, by_store=args.by == "store"
    )
    known = load_known_ahead(args.data, panel)
    loaded = time.perf_counter()
    config = CountModelConfig(distribution=args.distribution, scenarios=args.scenarios)
    model = train_count_forecaster(panel, known, config, calendar)
    done = time.perf_counter()
    print(
        json.dumps(
            {
                "series": len(panel.items),
                "training_days": int(
                    (
                        (panel.dates >= calendar.train_start) & (panel.dates <= calendar.train_end)
                    ).sum()
                ),
                "training_rows": model.metrics["n_train_rows"],
                "load_seconds": round(loaded - started, 1),
                "train_seconds": round(done - loaded, 1),
                "total_seconds": round(done - started, 1),
                "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                "test_eq2_recalibrated": model.metrics.get("test", {}).get("eq2_recalibrated"),
                "distribution": model.config.distribution,
                "scenarios": model.config.scenarios,
                "distribution_check": model.metrics.get("distribution_check"),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
