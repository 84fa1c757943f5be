"""Same seed, same bytes: the CLI run twice gives byte-identical outputs; every output arrives by an atomic rename.

- a small synthetic pipeline (fit -> predict -> evaluate -> train-lstm), twice in-process, and fit -> predict once
  more in a fresh interpreter with another PYTHONHASHSEED;
- ``bayes-cliff demo`` twice (the smallest scene, no LSTM): tracks, maps (CSV and NetCDF), KL NetCDF, predictions,
  metrics and figures;
- ATC: one hour's train file fitted and its test file predicted (``--preset atc-paper``), twice (real data: skipped
  when absent).

While the commands run, ``os.replace`` is watched: every file that appears in the output folder must have been
renamed there from a ``.part`` temporary (bayes_cliff.atomic.atomic_path), never written in place.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from bayes_cliff.cli import main as cli
from bayes_cliff.prediction import lstm
from bayes_cliff.prediction.predictions import Predictions
from tests.conftest import need

REPO = Path(__file__).resolve().parents[1]

#: the LSTM settings of tests/prediction/lstm/ (its compiled train step is reused), with a 3-step budget
LSTM_TOML = "\n".join(f"{k} = {json.dumps(v)}" for k, v in dataclasses.asdict(lstm.LSTMSettings(
    observe=3, dt=1.0, horizon=8.0, hidden_size=16, learning_rate=0.01, batch_size=32, max_steps=3, eval_every=50,
    patience=100)).items())


def assert_all_written_atomically(folder: Path, seen: dict[Path, str]):
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    assert files
    for p in files:
        assert p.resolve() in seen, f"{p} was written in place, not through atomic_path"
        tmp = seen[p.resolve()]
        assert tmp.startswith(f".{p.name}.") and tmp.endswith(".part"), tmp
    assert not list(folder.rglob("*.part"))


def same_bytes(a: Path, b: Path, skip=()):
    names = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    differ = [str(n) for n in names if str(n) not in skip and (a / n).read_bytes() != (b / n).read_bytes()]
    assert not differ, f"differ between the two runs: {differ}"
    return names


# ------------------------------------------------------------------------------------------------ synthetic pipeline
def _pipeline(tracks: Path, out: Path, seed: int = 5) -> list[list[str]]:
    """The commands of one run (argv lists), writing into ``out`` (kl and the NetCDF map: see the demo test)."""
    data = ["--data", str(tracks), "--format", "csv"]
    s = ["--seed", str(seed)]
    model = out.parent / "lstm.toml"  # one path for every run: the weights file records it
    model.write_text("[lstm]\n" + LSTM_TOML + "\n")
    return [
        ["fit", *data, "--out", str(out / "map.csv"), *s, "--quiet"],
        ["predict", "--map", str(out / "map.csv"), *data, "--out", str(out / "pred.parquet"), "--observe", "8",
         "--dt", "0.4", "--horizon", "8", "--samples", "5", "--min-duration", "20", *s],
        ["evaluate", "--pred", str(out / "pred.parquet"), *data, "--out", str(out / "metrics.csv")],
        ["train-lstm", *data, "--out", str(out / "lstm.npz"), "--model", str(model), "--tracks", "12", *s],
    ]


def _run_all(commands):
    for argv in commands:
        rc = cli.main(argv)
        assert rc == 0, argv


class _Renames(dict):
    """os.replace watched: destination -> temporary's name."""

    def __enter__(self):
        self._mp = pytest.MonkeyPatch()
        real = os.replace

        def spy(src, dst, *args, **kwargs):
            real(src, dst, *args, **kwargs)
            self[Path(dst).resolve()] = Path(src).name

        self._mp.setattr(os, "replace", spy)
        return self

    def __exit__(self, *exc):
        self._mp.undo()


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """The synthetic pipeline twice in-process (runs a and b), os.replace watched."""
    from bayes_cliff.data import synthetic

    root = tmp_path_factory.mktemp("determinism")
    scene = synthetic.simulate(40, jax.random.key(11))
    tracks = root / "tracks.csv"
    scene.trajectories.frame.to_csv(tracks, index=False)
    with _Renames() as seen:
        for run in ("a", "b"):
            (root / run).mkdir()
            _run_all(_pipeline(tracks, root / run))
    return tracks, root, seen


def test_synthetic_pipeline_is_byte_identical_and_atomic(pipeline, tmp_path):
    tracks, root, seen = pipeline
    a, b = root / "a", root / "b"
    names = same_bytes(a, b)
    assert {str(n) for n in names} == {"map.csv", "pred.parquet", "metrics.csv", "lstm.npz", "lstm.curves.csv",
                                       "lstm.curves.png"}
    assert_all_written_atomically(a, seen)
    pa, pb = Predictions.read_parquet(a / "pred.parquet"), Predictions.read_parquet(b / "pred.parquet")
    for v in ("x", "y", "alive", "t"):  # the data, not only the bytes
        np.testing.assert_array_equal(pa.ds[v].values, pb.ds[v].values)
    # another seed gives other predictions (the seed is used)
    other = _pipeline(tracks, tmp_path, seed=6)[1]
    other[other.index("--map") + 1] = str(a / "map.csv")
    _run_all([other])
    assert (tmp_path / "pred.parquet").read_bytes() != (a / "pred.parquet").read_bytes()


@pytest.mark.slow  # a fresh interpreter: ~4 s of imports, ~10 s under load
def test_a_fresh_interpreter_with_another_hash_seed_gives_the_same_bytes(pipeline, tmp_path):
    """Set and dict orders of strings change with PYTHONHASHSEED; JAX's caches are per process."""
    tracks, root, _ = pipeline
    commands = _pipeline(tracks, tmp_path)[:2]
    script = "from bayes_cliff.cli.main import main\n" + "".join(f"assert main({argv!r}) == 0\n" for argv in commands)
    env = {**os.environ, "PYTHONHASHSEED": "12345", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("map.csv", "pred.parquet"):
        assert (tmp_path / name).read_bytes() == (root / "a" / name).read_bytes(), name


# ------------------------------------------------------------------------------------------------ demo
@pytest.fixture(scope="module")
def demo_runs(tmp_path_factory):
    """``bayes-cliff demo`` twice with the same seed (20 people, no LSTM), with os.replace watched."""
    root = tmp_path_factory.mktemp("demo")
    with _Renames() as seen:
        for name in ("a", "b"):
            assert cli.main(["demo", "--people", "20", "--no-lstm", "--seed", "3", "--out", str(root / name)]) == 0
    return root / "a", root / "b", seen


@pytest.mark.slow  # ~15 s with a warm JAX compilation cache, ~40 s cold under load (its KL compiles dominate)
def test_demo_twice_gives_the_same_files(demo_runs):
    a, b, seen = demo_runs
    names = same_bytes(a, b)
    assert len(names) >= 10 and Path("summary.json") in names
    assert "seconds" not in json.loads((a / "summary.json").read_text())  # timings are printed, not written
    assert_all_written_atomically(a, seen)


# ------------------------------------------------------------------------------------------------ ATC
@pytest.mark.realdata
def test_atc_fit_and_predict_twice_are_byte_identical(data_dir, tmp_path):
    train = need(data_dir / "atc" / "atc-1024-9_train.csv")
    test = need(data_dir / "atc" / "atc-1024-9_test.csv")
    with _Renames() as seen:
        for run in ("a", "b"):
            out = tmp_path / run
            _run_all([
                ["fit", "--data", str(train), "--format", "atc-1hz", "--out", str(out / "map.csv"), "--seed", "7",
                 "--quiet"],
                ["predict", "--map", str(out / "map.csv"), "--data", str(test), "--format", "atc-1hz", "--out",
                 str(out / "pred.parquet"), "--preset", "atc-paper", "--seed", "7"],
            ])
    same_bytes(tmp_path / "a", tmp_path / "b")
    assert_all_written_atomically(tmp_path / "a", seen)
    pred = Predictions.read_parquet(tmp_path / "a" / "pred.parquet")
    assert pred.n_people > 0 and np.isfinite(pred.ds["x"].values).all()
