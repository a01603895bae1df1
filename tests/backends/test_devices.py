"""--device: cpu by default, auto follows torch, cuda without a GPU refused in one line."""

from __future__ import annotations

import pytest
import torch

from physmbrl.cli import main
from physmbrl.devices import resolve_device
from physmbrl.errors import PhysmbrlError


def test_resolve(monkeypatch):
    assert resolve_device("cpu") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu"
    with pytest.raises(PhysmbrlError, match="no CUDA GPU"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda" and resolve_device("cuda") == "cuda"
    with pytest.raises(PhysmbrlError, match="--device must be one of"):
        resolve_device("tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_sac_cuda_without_gpu_is_one_line_and_makes_no_run(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["sac", "pendulum", "--device", "cuda", "--out", str(out), "--steps", "1000", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda" in err[0]
    assert not out.exists()


def test_sac_config_records_the_resolved_device(monkeypatch):
    import argparse
    from physmbrl.commands import sac as cmd

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    cmd.register(sub)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for given, want in ((None, "cpu"), ("auto", "cpu"), ("cpu", "cpu")):
        argv = ["sac", "pendulum"] + (["--device", given] if given else [])
        args = parser.parse_args(argv)
        assert cmd.sac_config_from_args(args, 1000, 0).device == want
