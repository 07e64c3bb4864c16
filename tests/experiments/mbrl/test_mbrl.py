"""caldec mbrl on real MuJoCo: PETS runs, resume after SIGKILL, Ray, collect and replay."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from caldec.cli.main import app as cli
from caldec.experiments.mbrl.config import DEFAULT_RECALIBRATOR
from caldec.experiments.mbrl.episodes import make_env, uniform_policy
from caldec.experiments.mbrl.report import arm, markdown
from caldec.models.mbrl.tasks import TASKS

pytestmark = pytest.mark.mujoco

# tiny settings: the loop, the checkpoints and the files, not the learning
TINY = [
    "--env", "InvertedPendulum-v5", "--trials", "3", "--steps-per-trial", "40",
    "--horizon", "5", "--population", "20", "--elites", "4", "--iterations", "2",
    "--particles", "5", "--hidden", "16", "--layers", "2", "--epochs", "2", "--threads", "1",
]  # fmt: skip
VOLATILE = {"seconds", "train_seconds", "plan_seconds_per_step"}
CALIBRATED = f"calibrated-{DEFAULT_RECALIBRATOR}"  # the calibrated agent's name and folder


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _invoke(*args: str) -> None:
    result = CliRunner().invoke(cli, ["mbrl", *args])
    assert result.exit_code == 0, result.output


def _stable(results: list[dict]) -> list[dict]:
    """Results without wall times, sorted by run."""
    out = []
    for r in sorted(results, key=lambda r: (r["task"], r["policy"], r["seed"])):
        trials = [{k: v for k, v in t.items() if k not in VOLATILE} for t in r["trials"]]
        params = {k: v for k, v in r["params"].items() if k != "threads"}
        out.append({**r, "trials": trials, "wall_seconds": None, "params": params})
    return out


def _load(path: Path) -> list[dict]:
    return json.loads((path / "results.json").read_text())


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mbrl-ref")
    _invoke("run", *TINY, "--out", str(out), "--no-progress")
    return out


def test_run_writes_both_variants_with_returns_and_calibration(reference: Path) -> None:
    results = _load(reference)
    assert sorted(r["policy"] for r in results) == [CALIBRATED, "uncalibrated"]
    for r in results:
        assert r["task"] == "InvertedPendulum-v5" and r["seed"] == 0
        assert len(r["trials"]) == 3 and r["trials"][0]["policy"] == "random"
        assert r["trials"][0]["steps"] >= 40  # random episodes until steps_per_trial
        assert all(t["return"] >= 0 for t in r["trials"])
        for t in r["trials"][1:]:
            assert t["cal_size"] == round(0.2 * (t["train_size"] + t["cal_size"]))
            assert t["newest_cal_error_raw"] >= 0 and t["newest_cal_error_recal"] >= 0
            assert len(t["newest_reliability_raw"]) == 20
        assert r["params"]["horizon"] == 5 and r["version"]
        assert r["params"]["recalibrator"] == DEFAULT_RECALIBRATOR  # each run says which
    # same seed, same random trial; the model trials differ by how the agents act
    cal, uncal = sorted(results, key=lambda r: r["policy"])
    assert cal["trials"][0]["return"] == uncal["trials"][0]["return"]
    md = (reference / "results.md").read_text()
    assert f"| InvertedPendulum-v5 | {CALIBRATED} | 1 | 3 |" in md
    for png in ("returns.png", "calibration.png"):
        assert (reference / png).stat().st_size > 10_000


def test_a_killed_run_resumes_from_its_checkpoint_and_matches(
    reference: Path, tmp_path: Path
) -> None:
    # the kill must land between trial 2 and 3; on a fast machine trial 3 can end first, so
    # that attempt is thrown away and the run started again in a fresh folder (at most 3 times)
    for attempt in range(3):
        out = tmp_path / f"killed-{attempt}"
        args = [*TINY, "--calibrate", "--out", str(out), "--no-progress"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "caldec.cli.main", "mbrl", "run", *args],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        trials = out / "runs" / f"InvertedPendulum-v5-{CALIBRATED}-s0" / "trials.json"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if trials.exists() and len(json.loads(trials.read_text() or "[]")) >= 2:
                break
            time.sleep(0.005)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        if trials.exists() and len(json.loads(trials.read_text())) == 2:
            break
    assert len(json.loads(trials.read_text())) == 2  # killed between trial 2 and 3
    _invoke("run", *args)
    resumed = _stable(_load(out))
    ref = [r for r in _stable(_load(reference)) if r["policy"] == CALIBRATED]
    assert resumed == ref


def test_more_trials_continue_a_finished_run(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "short"
    two = [a if a != "3" else "2" for a in TINY]
    _invoke("run", *two, "--out", str(out), "--no-progress", "--no-plots")
    assert all(len(r["trials"]) == 2 for r in _load(out))
    _invoke("run", *TINY, "--out", str(out), "--no-progress", "--no-plots")
    assert _stable(_load(out)) == _stable(_load(reference))


def test_one_calibrated_agent_per_recalibrator_beside_one_uncalibrated(
    reference: Path, tmp_path: Path
) -> None:
    out = tmp_path / "arms"
    kinds = "sigmoid-logit,sigmoid,isotonic"
    _invoke("run", *TINY, "--recalibrator", kinds, "--out", str(out), "--no-progress",
            "--no-plots")  # fmt: skip
    results = _load(out)
    assert sorted(r["policy"] for r in results) == [
        "calibrated-isotonic", "calibrated-sigmoid", "calibrated-sigmoid-logit", "uncalibrated"
    ]  # fmt: skip
    for r in results:
        if r["policy"] != "uncalibrated":
            assert r["params"]["recalibrator"] == r["policy"].removeprefix("calibrated-")
    # the agent of the default recalibrator is the reference's, run for run
    same = [r for r in _stable(results) if r["policy"] == CALIBRATED]
    assert same == [r for r in _stable(_load(reference)) if r["policy"] == CALIBRATED]
    md = (out / "results.md").read_text()
    assert "calibrated-sigmoid-logit minus uncalibrated, mean return" in md
    assert "calibrated-sigmoid-logit minus calibrated-isotonic, held-out cal. error" in md


def test_runs_made_before_agents_were_named_by_recalibrator_still_report_and_resume(
    reference: Path, tmp_path: Path
) -> None:
    old = [dict(r, policy="calibrated") if r["policy"] == CALIBRATED else r
           for r in _load(reference)]  # fmt: skip
    if DEFAULT_RECALIBRATOR == "isotonic":
        assert {arm(r) for r in old} == {"calibrated-isotonic", "uncalibrated"}
    assert "| InvertedPendulum-v5 | calibrated-" in markdown(old)
    # an isotonic run in the old folder name is resumed there, not started afresh
    out = tmp_path / "legacy"
    two = [a if a != "3" else "2" for a in TINY]
    _invoke("run", *two, "--calibrate", "--recalibrator", "isotonic", "--out", str(out),
            "--no-progress", "--no-plots")  # fmt: skip
    (out / "runs" / "InvertedPendulum-v5-calibrated-isotonic-s0").rename(
        out / "runs" / "InvertedPendulum-v5-calibrated-s0"
    )
    _invoke("run", *TINY, "--calibrate", "--recalibrator", "isotonic", "--out", str(out),
            "--no-progress", "--no-plots")  # fmt: skip
    assert not (out / "runs" / "InvertedPendulum-v5-calibrated-isotonic-s0").exists()
    [result] = _load(out)
    assert len(result["trials"]) == 3 and result["policy"] == "calibrated-isotonic"


def test_a_checkpoint_of_other_settings_is_refused(reference: Path) -> None:
    other = [a if a != "16" else "32" for a in TINY]  # --hidden 32
    result = CliRunner().invoke(cli, ["mbrl", "run", *other, "--out", str(reference)])
    assert result.exit_code == 1 and "other parameters" in result.output


@pytest.mark.ray
def test_ray_runs_match_the_serial_runs(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ray"
    _invoke("run", *TINY, "--out", str(out), "--ray", "--no-progress", "--no-plots")
    assert _stable(_load(out)) == _stable(_load(reference))


def test_collect_and_replay(reference: Path, tmp_path: Path) -> None:
    data = tmp_path / "cheetah.npz"
    _invoke(
        "collect", "--env", "HalfCheetah-v5", "--episodes", "6", "--steps", "60",
        "--seed", "1", "--out", str(data),
    )  # fmt: skip
    with np.load(data) as npz:
        assert npz["obs"].shape == (360, 17) and npz["act"].shape == (360, 6)
        assert sorted(set(npz["episode"].tolist())) == list(range(6))
    out = tmp_path / "replay"
    _invoke(
        "replay", "--transitions", str(data), "--out", str(out), "--epochs", "8",
        "--hidden", "32", "--layers", "2", "--ks", "1,5",
    )  # fmt: skip
    [result] = _load(out)
    m = result["metrics"]
    assert result["sizes"] == {"train": 240, "cal": 60, "test": 60, "test_episodes": 1}
    assert m["cal_error_isotonic"] < m["cal_error_raw"]
    assert np.isfinite(m["nll"]) and all(v > 0 for v in m["k_step_rmse"].values())
    assert (out / "reliability.png").exists() and "isotonic" in (out / "results.md").read_text()
    # the trained agent of a PETS run can collect too
    run_dir = reference / "runs" / f"InvertedPendulum-v5-{CALIBRATED}-s0"
    _invoke(
        "collect", "--env", "InvertedPendulum-v5", "--policy", "checkpoint",
        "--checkpoint", str(run_dir), "--episodes", "2", "--steps", "20",
        "--out", str(tmp_path / "agent.npz"),
    )  # fmt: skip


def test_bad_input_is_refused_with_a_message(tmp_path: Path) -> None:
    runner = CliRunner()
    bad = runner.invoke(cli, ["mbrl", "run", "--env", "Nope-v0", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "unknown task" in bad.output
    (tmp_path / "x.npz").write_bytes(b"junk")
    bad = runner.invoke(cli, ["mbrl", "replay", "--transitions", str(tmp_path / "x.npz")])
    assert bad.exit_code == 2 and "cannot read" in bad.output
    bad = runner.invoke(cli, ["mbrl", "run", *TINY, "--propagation", "mm", "--out", str(tmp_path)])
    assert bad.exit_code == 2 and "propagation" in bad.output


@pytest.mark.parametrize("env_id", sorted(TASKS))
def test_reward_functions_match_the_environment(env_id: str) -> None:
    task = TASKS[env_id]
    env = make_env(env_id, 200)
    rng = np.random.default_rng(0)
    policy = uniform_policy(env.action_space.low, env.action_space.high, rng)
    obs, _ = env.reset(seed=0)
    rows = []
    for _ in range(120):
        act = policy(obs)
        nxt, rew, terminated, truncated, _ = env.step(act.astype(np.float32))
        rows.append((obs, act, nxt, rew, terminated))
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset(seed=len(rows))
    env.close()
    o, a, n = (torch.tensor(np.array([r[i] for r in rows]), dtype=torch.float64) for i in range(3))
    ours = task.reward(o, a, n).numpy()
    theirs = np.array([r[3] for r in rows])
    done = np.array([r[4] for r in rows])
    assert np.array_equal(task.termination(n).numpy(), done)
    if env_id == "HalfCheetah-v5":  # next-state velocity vs mean velocity over the frame skip
        assert np.corrcoef(ours, theirs)[0, 1] > 0.9
    else:
        assert np.allclose(ours, theirs, atol=1e-5)


def test_the_gpu_check_says_there_is_no_gpu_and_exits_0_on_a_cpu_machine() -> None:
    root = Path(__file__).resolve().parents[3]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PY": sys.executable}
    result = subprocess.run(["bash", "bench/gpu_check.sh", "/nonexistent/out"], cwd=root,
                            env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "no CUDA device here" in result.stdout  # whichever check saw it first
    assert not Path("/nonexistent/out").exists()
