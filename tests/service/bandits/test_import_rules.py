"""``caldec import`` holds every round to the API's rules, whatever the file (issue 26, item 4):
each repro is refused whole with one line naming the line or row, exit code 2, and unchanged
row counts, on SQLite and PostgreSQL. (Valid imports, locking and quotas:
``test_import_flow.py``.)"""

from __future__ import annotations

import gzip
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from caldec.cli.main import app
from caldec.models.ope.logs import open_log
from tests.models.ope.test_log_readers import records_of
from tests.service.bandits.test_api import create, row_counts

THETA = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 1.0, 0.0, -0.2], [0.3, 0.3, 0.3, 0.0]])
N = 12  # rounds of each file; the bad one is round 3 (dsjson: line 4)


def _logged(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A seeded epsilon-greedy log over ``THETA``: contexts, actions, rewards, every arm's
    probability."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 4)).round(4)
    greedy = np.argmax(x @ THETA.T, axis=1)
    dist = np.full((n, 3), 0.1)
    dist[np.arange(n), greedy] = 0.8
    action = np.array([rng.choice(3, p=p) for p in dist])
    reward = np.einsum("ij,ij->i", x, THETA[action]) + rng.normal(scale=0.1, size=n)
    return {"context": x, "action": action, "reward": reward, "action_dist": dist}


def dsjson_lines(n: int = N, seed: int = 0) -> list[dict[str, Any]]:
    """Lines as ``caldec export`` writes them (the chosen action first in ``a``)."""
    log = _logged(n, seed)
    out = []
    for i in range(n):
        chosen = int(log["action"][i])
        ids = [chosen + 1, *(j + 1 for j in range(3) if j != chosen)]
        out.append(
            {
                "_label_cost": -float(log["reward"][i]),
                "_label_probability": float(log["action_dist"][i, chosen]),
                "_label_Action": chosen + 1,
                "EventId": f"ev-{i}",
                "a": ids,
                "c": {
                    "x": {f"f{j}": float(log["context"][i, j]) for j in range(4)},
                    "_multi": [{"arm": {"abc"[j - 1]: 1}} for j in ids],
                },
                "p": [float(log["action_dist"][i, j - 1]) for j in ids],
            }
        )
    return out


def write_dsjson(path: Path, lines: list[dict[str, Any]]) -> Path:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def obp_arrays(n: int = N, seed: int = 0) -> dict[str, np.ndarray]:
    log = _logged(n, seed)
    return {
        **log,
        "pscore": log["action_dist"][np.arange(n), log["action"]],
        "event_id": np.array([f"ev-{i}" for i in range(n)]),
        "n_actions": np.int64(3),
    }


def obp_records(n: int = N) -> list[dict[str, Any]]:
    return [{**record, "eligible": None} for record in records_of(obp_arrays(n))]


def _cli(*args: str) -> Any:
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def _import(path: Path, fmt: str, *extra: str) -> Any:
    return _cli("import", "--log", str(path), "--format", fmt, "--policy", "p", *extra)


def assert_refused(result: Any, *expected: str) -> None:
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and lines[0].startswith("caldec: error: "), result.output
    assert "Traceback" not in result.output
    for text in expected:
        assert text in lines[0], lines[0]


# -- the repros: (what, writer, expected in the one line) ----------------------------------


def _npz(change: Callable[[dict[str, Any]], None]) -> Callable[[Path], Path]:
    def write(folder: Path) -> Path:
        arrays: dict[str, Any] = obp_arrays()
        change(arrays)
        path = folder / "log.npz"
        np.savez(path, **arrays)
        return path

    return write


def _set(key: str, row: int, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(arrays: dict[str, Any]) -> None:
        if key == "event_id":
            arrays[key] = np.array([*arrays[key][:row], value, *arrays[key][row + 1 :]])
        else:
            arrays[key] = np.array(arrays[key], dtype=np.asarray(arrays[key]).dtype)
            arrays[key][row] = value

    return change


def _eligible(row: list[int]) -> Callable[[dict[str, Any]], None]:
    def change(arrays: dict[str, Any]) -> None:
        eligible = np.array([[a, (a + 1) % 3] for a in arrays["action"]])
        dist = np.zeros((N, 3))
        dist[np.arange(N)[:, None], eligible] = 0.5
        eligible[3] = row
        arrays["eligible"] = eligible
        arrays["action_dist"] = dist
        arrays["pscore"] = np.full(N, 0.5)

    return change


def _positions(arrays: dict[str, Any]) -> None:
    arrays["action_dist"] = np.repeat(arrays["action_dist"][:, :, None], 2, axis=2)
    arrays["position"] = np.zeros(N, dtype=np.int64)
    arrays["position"][3] = 2


def _dsjson(change: Callable[[dict[str, Any]], None]) -> Callable[[Path], Path]:
    def write(folder: Path) -> Path:
        lines = dsjson_lines()
        change(lines[3])
        return write_dsjson(folder / "log.jsonl", lines)

    return write


def _line(**values: Any) -> Callable[[dict[str, Any]], None]:
    return lambda line: line.update(values)


def _repeat_a(line: dict[str, Any]) -> None:
    line["a"] = [line["a"][0], line["a"][0], line["a"][1]]
    line["p"] = [0.5, 0.25, 0.25]


def _truncated_dsjson(folder: Path) -> Path:
    path = write_dsjson(folder / "log.jsonl", dsjson_lines())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 40])  # the last line cut in the middle
    return path


def _truncated_gz(folder: Path) -> Path:
    text = "".join(json.dumps(line) + "\n" for line in dsjson_lines(400))
    path = folder / "log.jsonl.gz"
    data = gzip.compress(text.encode())
    path.write_bytes(data[: len(data) // 2])
    return path


def _truncated_npz(folder: Path) -> Path:
    path = _npz(lambda arrays: None)(folder)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _corrupt_npz(folder: Path) -> Path:
    path = folder / "log.npz"
    np.savez_compressed(path, **obp_arrays(2000))
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 64):  # inside the first member's data
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


def _pickled_npz(folder: Path) -> Path:
    path = folder / "log.npz"
    arrays: dict[str, Any] = obp_arrays()
    arrays["event_id"] = np.array([f"ev-{i}" for i in range(N)], dtype=object)
    np.savez(path, **arrays)
    return path


def _jsonl(change: Callable[[dict[str, Any]], None]) -> Callable[[Path], Path]:
    def write(folder: Path) -> Path:
        records = obp_records()
        change(records[3])
        path = folder / "log.jsonl"
        path.write_text("".join(json.dumps(r) + "\n" for r in records))
        return path

    return write


def _truncated_parquet(folder: Path) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = folder / "log.parquet"
    pq.write_table(pa.Table.from_pylist(obp_records()), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 30])
    return path


REPROS: list[tuple[str, str, Callable[[Path], Path], tuple[str, ...]]] = [
    # NaN / out-of-range probabilities
    ("nan-action-dist", "obp", _npz(_set("action_dist", 3, [0.1, np.nan, 0.9])),
     ("log.npz row 3", "action_dist holds a non-finite value")),
    ("action-dist-negative", "obp", _npz(_set("action_dist", 3, [-0.5, 1.0, 0.5])),
     ("log.npz row 3", "action_dist holds -0.5, outside [0, 1]")),
    ("action-dist-2", "obp", _npz(_set("action_dist", 3, [2.0, -0.5, -0.5])),
     ("log.npz row 3", "action_dist holds 2, outside [0, 1]")),
    ("action-dist-sum", "obp", _npz(_set("action_dist", 3, [0.3, 0.3, 0.3])),
     ("log.npz row 3", "action_dist sums to 0.9, not 1")),
    ("pscore-negative", "obp", _npz(_set("pscore", 3, -0.5)),
     ("log.npz row 3", "propensity -0.5 must lie in (0, 1]")),
    ("pscore-2", "obp", _npz(_set("pscore", 3, 2.0)),
     ("log.npz row 3", "propensity 2 must lie in (0, 1]")),
    ("pscore-inf", "obp", _npz(_set("pscore", 3, np.inf)), ("log.npz row 3", "propensity inf")),
    ("dsjson-p-negative", "dsjson", _dsjson(_line(p=[-0.5, 1.0, 0.5])),
     ("log.jsonl line 4", "action_dist holds -0.5")),
    ("dsjson-p-2", "dsjson", _dsjson(_line(p=[2.0, -0.5, -0.5])),
     ("log.jsonl line 4", "outside [0, 1]")),
    ("dsjson-probability-2", "dsjson", _dsjson(_line(_label_probability=2.0)),
     ("log.jsonl line 4", "propensity 2 must lie in (0, 1]")),
    ("dsjson-p-short", "dsjson", _dsjson(_line(p=[1.0])),
     ("log.jsonl line 4", "'p' must list one probability per action")),
    # event ids by the API's name rule
    ("id-nul", "obp", _npz(_set("event_id", 3, "a\x00b")), ("log.npz row 3", "event id 'a\\x00b'")),
    ("id-space", "obp", _npz(_set("event_id", 3, "a b")), ("log.npz row 3", "event id 'a b'")),
    ("id-slash", "obp", _npz(_set("event_id", 3, "a/b")), ("log.npz row 3", "event id 'a/b'")),
    ("id-accent", "obp", _npz(_set("event_id", 3, "café")), ("log.npz row 3", "event id 'café'")),
    ("id-long", "obp", _npz(_set("event_id", 3, "x" * 129)), ("log.npz row 3", "1 to 128")),
    ("id-dots", "obp", _npz(_set("event_id", 3, "..")), ("log.npz row 3", "event id '..'")),
    ("id-repeated", "obp", _npz(_set("event_id", 3, "ev-1")),
     ("log.npz row 3", "event id 'ev-1' repeats row 1")),
    ("dsjson-id-null", "dsjson", _dsjson(_line(EventId=None)),
     ("log.jsonl line 4", "EventId must be a string, got None")),
    ("dsjson-id-number", "dsjson", _dsjson(_line(EventId=17)),
     ("log.jsonl line 4", "EventId must be a string")),
    ("dsjson-id-nul", "dsjson", _dsjson(_line(EventId="a\x00b")),
     ("log.jsonl line 4", "event id 'a\\x00b' must be 1 to 128 characters")),
    ("dsjson-id-newline", "dsjson", _dsjson(_line(EventId="ab\n")),
     ("log.jsonl line 4", "event id 'ab\\n'")),
    ("dsjson-id-accent", "dsjson", _dsjson(_line(EventId="é")), ("log.jsonl line 4", "'é'")),
    ("jsonl-id-null", "obp", _jsonl(_line(event_id=None)),
     ("log.jsonl line 4", "the event id None is not text")),
    # eligible sets and indices
    ("eligible-negative", "obp", _npz(_eligible([-1, 0])),
     ("log.npz row 3", "the eligible set holds action -1, outside [0, 3)")),
    ("eligible-repeated", "obp", _npz(_eligible([1, 1])),
     ("log.npz row 3", "the eligible set lists action 1 twice")),
    ("eligible-out-of-range", "obp", _npz(_eligible([0, 5])),
     ("log.npz row 3", "the eligible set holds action 5, outside [0, 3)")),
    ("jsonl-eligible-negative", "obp", _jsonl(_line(eligible=[-1, 0, 1, 2])),
     ("log.jsonl line 4", "holds action -1")),
    ("dsjson-a-repeated", "dsjson", _dsjson(_repeat_a), ("log.jsonl line 4", "lists action")),
    ("dsjson-a-zero", "dsjson", _dsjson(_line(_label_Action=0, a=[0, 1, 2])),
     ("log.jsonl line 4", "'a' must list 1-based action ids")),
    ("action-out-of-range", "obp", _npz(_set("action", 3, 7)),
     ("log.npz row 3", "action 7 is outside [0, 3)")),
    ("action-negative", "obp", _npz(_set("action", 3, -1)),
     ("log.npz row 3", "action -1 is outside [0, 3)")),
    ("position-out-of-range", "obp", _npz(_positions),
     ("log.npz row 3", "position 2 is outside [0, 2)")),
    # the policy's own bounds
    ("context-bound", "obp", _npz(_set("context", 3, [1e10, 0, 0, 0])),
     ("log.npz row 3", "feature_bound")),
    ("context-nan", "obp", _npz(_set("context", 3, [np.nan, 0, 0, 0])),
     ("log.npz row 3", "non-finite")),
    ("reward-nan", "obp", _npz(_set("reward", 3, np.nan)), ("log.npz row 3", "not finite")),
    ("reward-range", "obp", _npz(_set("reward", 3, 1e13)), ("log.npz row 3", "reward_range")),
    # truncated or corrupt files
    ("truncated-dsjson", "dsjson", _truncated_dsjson, ("log.jsonl line 12", "not JSON")),
    ("truncated-gz", "dsjson", _truncated_gz, ("log.jsonl.gz is not a readable dsjson log",)),
    ("truncated-npz", "obp", _truncated_npz, ("log.npz is not a readable obp log",)),
    ("corrupt-npz", "obp", _corrupt_npz, ("log.npz is not a readable obp log",)),
    ("pickled-npz", "obp", _pickled_npz, ("'event_id' holds Python objects",)),
    ("truncated-parquet", "obp", _truncated_parquet, ("log.parquet is not a readable obp log",)),
]  # fmt: skip


@pytest.mark.parametrize(("fmt", "write", "expected"), [r[1:] for r in REPROS],
                         ids=[r[0] for r in REPROS])  # fmt: skip
def test_a_bad_file_is_refused_whole_in_one_line_and_writes_nothing(
    client: TestClient,
    cli_env: str,
    tmp_path: Path,
    fmt: str,
    write: Callable[[Path], Path],
    expected: tuple[str, ...],
) -> None:
    create(client, algorithm="linucb")
    before = row_counts(cli_env)
    assert_refused(_import(write(tmp_path), fmt), *expected)
    assert row_counts(cli_env) == before


def test_a_bad_file_with_create_leaves_no_policy(cli_env: str, tmp_path: Path) -> None:
    before = row_counts(cli_env)
    path = _npz(_set("action_dist", 3, [0.1, np.nan, 0.9]))(tmp_path)
    assert_refused(_import(path, "obp", "--create"), "log.npz row 3")
    assert row_counts(cli_env) == before


def test_an_obd_file_is_held_to_the_same_rules(cli_env: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 30
    frame = {
        "": list(range(n)),
        "item_id": rng.integers(0, 3, size=n).tolist(),
        "position": rng.integers(1, 4, size=n).tolist(),
        "click": rng.integers(0, 2, size=n).tolist(),
        "propensity_score": [0.25] * n,
        "user_feature_0": rng.choice(["u1", "u2"], size=n).tolist(),
        "user-item_affinity_0": rng.normal(size=n).round(3).tolist(),
    }
    frame["item_id"][:3] = [0, 1, 2]

    def write(rows: dict[str, list[Any]]) -> Path:
        path = tmp_path / "random.csv"
        header = ",".join(rows)
        body = "".join(",".join(str(rows[c][i]) for c in rows) + "\n" for i in range(n))
        path.write_text(f"{header}\n{body}")
        return path

    bad = {**frame, "propensity_score": [*frame["propensity_score"][:3], 2.0, *[0.25] * (n - 4)]}
    before = row_counts(cli_env)
    assert_refused(
        _import(write(bad), "obd", "--create"), "random.csv line 5", "propensity 2 must lie"
    )
    assert row_counts(cli_env) == before
    result = _import(write(frame), "obd", "--create", "--algorithm", "linucb")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["rounds"] == n
    shape = open_log(tmp_path / "random.csv", "obd").shape
    # one-hot user feature (2), the affinity, one-hot position (3)
    assert shape.n_features == 6 and shape.n_actions == 3
