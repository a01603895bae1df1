"""Each command reads what it needs once: the System of a new `physmbrl train`, the checkpoint of
`train --resume` and of `physmbrl export`, torch's thread count, and `physmbrl report`'s runs
(discovered, their metrics read and their checkpoints loaded once for Table 1 and robustness.md).

Counted by wrapping the readers: ``torch.load`` of a checkpoint.pt, ``open`` of a metrics.csv,
``System.__init__`` and ``torch.set_num_threads``.  Each used to be done twice.
"""

import builtins
from pathlib import Path

import pytest
import torch

from physmbrl.agents.mbrl import MBRLConfig
from physmbrl.agents.mbrl.loop import train
from physmbrl.cli import main
from tiny import tiny, tiny_cli

TINY = tiny(episode_length=20, dtype="float64")
TINY_CLI = tiny_cli(TINY, skip=("dtype",), model="lnn", episodes=1)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A sweep directory with one finished tiny acrobot LNN run at its place."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("once") / "sw"
    d = root / "acrobot" / "mbrl-lnn" / "seed0"
    train(MBRLConfig(urdf="acrobot", model="lnn", episodes=1, **TINY), d, progress=False)
    return root, d


class Count:
    """How often each wrapped reader ran (per file name for the file readers)."""

    def __init__(self, monkeypatch):
        self.n: dict[str, int] = {}
        real_load, real_open, real_threads = torch.load, builtins.open, torch.set_num_threads
        from physmbrl.physics import system as sysmod
        real_init = sysmod.System.__init__

        def load(f, *a, **k):
            self._add(f"load {Path(f).name}" if isinstance(f, (str, Path)) else "load <file>")
            return real_load(f, *a, **k)

        def open_(f, *a, **k):
            if isinstance(f, (str, Path)) and Path(f).name == "metrics.csv" and not (a and "a" in a[0]):
                mode = a[0] if a else k.get("mode", "r")
                if "r" in mode and "+" not in mode:
                    self._add("read metrics.csv")
            return real_open(f, *a, **k)

        def threads(n):
            self._add("set_num_threads")
            return real_threads(n)

        def init(obj, *a, **k):
            self._add("System")
            return real_init(obj, *a, **k)

        monkeypatch.setattr(torch, "load", load)
        monkeypatch.setattr(builtins, "open", open_)
        monkeypatch.setattr(torch, "set_num_threads", threads)
        monkeypatch.setattr(sysmod.System, "__init__", init)

    def _add(self, what):
        self.n[what] = self.n.get(what, 0) + 1


def test_a_new_train_loads_its_system_once_and_sets_threads_once(tmp_path, monkeypatch):
    count = Count(monkeypatch)
    assert main(["train", "acrobot", "--out", str(tmp_path / "run"), *TINY_CLI]) == 0
    assert count.n["System"] == 1
    assert count.n["set_num_threads"] == 1


def test_resume_reads_its_checkpoint_once_and_sets_threads_once(sweep, tmp_path, monkeypatch):
    import shutil
    run = tmp_path / "run"
    shutil.copytree(sweep[1], run)
    count = Count(monkeypatch)
    assert main(["train", "--resume", str(run), "--episodes", "2", "--no-progress"]) == 0
    assert count.n["load checkpoint.pt"] == 1
    assert count.n["set_num_threads"] == 1
    assert count.n["System"] == 1


def test_resume_options_are_still_checked_against_the_checkpoint(sweep, tmp_path, capsys):
    """The check moved under the lock (into train's one read); it refuses as before and leaves nothing."""
    import shutil
    run = tmp_path / "run"
    shutil.copytree(sweep[1], run)
    before = sorted(p.name for p in run.iterdir())
    assert main(["train", "--resume", str(run), "--model-batches", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--model-batches 3 (the run's: 2)" in err[0]
    assert sorted(p.name for p in run.iterdir()) == before  # no LOCK left, nothing written


def test_export_reads_the_checkpoint_once(sweep, tmp_path, monkeypatch):
    count = Count(monkeypatch)
    assert main(["export", str(sweep[1]), "--out", str(tmp_path / "a.pt"), "--episodes", "1"]) == 0
    assert count.n["load checkpoint.pt"] == 1


def test_report_reads_each_run_once_for_both_tables(sweep, tmp_path, monkeypatch):
    root, _ = sweep
    count = Count(monkeypatch)
    assert main(["report", str(root), "--out", str(tmp_path / "a"), "--episodes", "1", "--starts", "10"]) == 0
    assert count.n["read metrics.csv"] == 1
    assert count.n["load checkpoint.pt"] == 1  # MLE, imagination and the physics columns: one load
    first = (tmp_path / "a" / "robustness.csv").read_text()
    # again: everything from the cache, the physics columns too
    count.n.clear()
    assert main(["report", str(root), "--out", str(tmp_path / "b"), "--episodes", "1", "--starts", "10"]) == 0
    assert count.n.get("load checkpoint.pt", 0) == 0 and count.n["read metrics.csv"] == 1
    assert (tmp_path / "b" / "robustness.csv").read_text() == first
    import csv
    import io
    (row,) = csv.DictReader(io.StringIO(first))
    assert float(row["mass_matrix_median"]) > 0 and float(row["potential_grad_p90"]) > 0  # measured, not NaN
