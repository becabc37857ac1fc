"""Data-parallel training under `accelerate launch` (two CPU processes, gloo) ends where one process ends; devices,
precisions and the sharding of batches."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import predictors.train as T
from ddp_entry import profile as ddp_profile
from predictors.models import load_checkpoint
from simeval.app import zoo
from simeval.app.cli import main
from simeval.errors import UserError

VERSION = "v1.0-trainval"
ENTRY = Path(__file__).with_name("ddp_entry.py")
# 37 samples in global batches of 8: the last batch (5) splits 3 / 2, so unequal shares are weighted; 9 selection
# samples split 5 / 4
OPTIONS = {"max_train": 37, "max_val": 9, "batch_size": 8}
# float32 losses and gradients summed in another order (two weighted share means and an all-reduce instead of one
# batch mean) differ by ~1e-7 relative per step, and the few Adam steps here keep them there (measured: 2e-7 on
# weights, 1e-7 on losses); 1e-5 leaves a margin of 100 while an unweighted last batch (the mean of the shares'
# means) moved the first epoch's selection loss by 1.4e-2
RTOL = 1e-5


def test_two_processes_train_what_one_trains_and_resume(small_dataroot, tmp_path, monkeypatch):
    monkeypatch.setitem(T.PROFILES, "default", ddp_profile())
    one = zoo.train_model("text", dataroot=small_dataroot, version=VERSION, out=tmp_path / "one", progress=False,
                          **OPTIONS)
    options = [f"--{k.replace('_', '-')}={v}" for k, v in OPTIONS.items()]
    # --multi_gpu is accelerate's torchrun launcher; --device cpu runs its processes on CPU (gloo); --cpu alone
    # would start a single process unless MPI is installed (--mpirun_hostfile)
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2", "--num_machines",
           "1", "--mixed_precision", "no", "--dynamo_backend", "no", str(ENTRY), "train", "--model", "text", "--dataroot", str(small_dataroot), "--version", VERSION,
           "--device", "cpu", "--out", str(tmp_path / "ddp"), *options]
    # other test sessions on this machine launch too, so neither torchrun's fixed 29500 nor a port picked by binding
    # and releasing it (accelerate's --main_process_port 0 does that: another process can take it in between).
    # PET_STANDALONE=1 is torchrun's --standalone (its options read PET_<NAME> when not given; accelerate launch
    # passes them through): a c10d rendezvous on localhost:0, whose TCP store the launcher binds on a port the OS
    # picks and keeps open while the workers connect to it (TORCHELASTIC_USE_AGENT_STORE)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SIMEVAL_TEST_INTERRUPT_AT_EPOCH": "2", "PET_STANDALONE": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "interrupted" in proc.stderr  # epoch 2 was cut in both processes, then resumed
    assert proc.stdout.count("processes / precision") == 1  # the main process alone reports its table

    a, b = (json.loads((f / "config.json").read_text()) for f in (one, tmp_path / "ddp"))
    assert (a["world_size"], b["world_size"]) == (1, 2)
    assert b["data"]["train_samples"] == a["data"]["train_samples"] == 37
    hist_a, hist_b = a["training"]["history"], b["training"]["history"]
    assert len(hist_a) == len(hist_b) == 3 and hist_a[-1]["train_loss"] < hist_a[0]["train_loss"]
    for key in ("train_loss", "val_loss"):
        np.testing.assert_allclose([h[key] for h in hist_b], [h[key] for h in hist_a], rtol=RTOL)
    assert b["training"]["best_epoch"] == a["training"]["best_epoch"]
    np.testing.assert_allclose(b["training"]["best_val_loss"], a["training"]["best_val_loss"], rtol=RTOL)
    for name in ("model.safetensors", "last.safetensors"):
        wa, wb = load_file(str(one / name)), load_file(str(tmp_path / "ddp" / name))
        assert wa.keys() == wb.keys()
        for k in wa:
            torch.testing.assert_close(wb[k], wa[k], rtol=RTOL, atol=RTOL)
    rng = load_file(str(tmp_path / "ddp" / "last_optimizer.safetensors"))
    assert "rng" in rng and "rng.1" in rng  # each process's stream, for an exact resume with dropout
    load_checkpoint(tmp_path / "ddp")  # the kept checkpoint is a complete one


@pytest.mark.parametrize("batch, world", [(8, 2), (5, 2), (1, 2), (7, 3), (16, 1)])
def test_the_shares_of_a_batch_are_the_batch_and_their_weights_give_its_mean(batch, world):
    idx = torch.randperm(100)[:batch]
    shares = [T.shard(idx, rank, world) for rank in range(world)]
    real = torch.cat([mine[:n] for mine, n, _ in shares])
    assert sorted(real.tolist()) == sorted(idx.tolist())  # the union of the shares, each sample once
    # DDP averages the processes' gradients: mean over ranks of weight * share mean == the batch mean
    losses = torch.rand(100, dtype=torch.float64)
    ddp_mean = sum(w * float(losses[mine].mean()) for mine, _, w in shares) / world
    assert ddp_mean == pytest.approx(float(losses[idx].mean()), rel=1e-12)


def test_devices_and_precisions_that_cannot_run_are_user_errors(monkeypatch):
    with pytest.raises(UserError, match="fp16 needs --device cuda"):
        T.resolve_device("cpu", "fp16")
    with pytest.raises(UserError, match="--precision fp8"):
        T.resolve_device("cpu", "fp8")
    assert T.resolve_device(None) == "cpu"  # a plain run: cpu unless asked
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("ACCELERATE_USE_CPU", "True")
    assert T.resolve_device(None) == "cpu"  # launched with --cpu: the launcher's device
    with pytest.raises(UserError, match="accelerate launch runs on CPU here"):
        T.resolve_device("cuda")
    with pytest.raises(UserError, match="each process takes its own device"):
        T.resolve_device("cuda:1")


def test_fp16_on_cpu_is_one_line_and_exit_2(capsys, tmp_path):
    assert main(["train", "--model", "text", "--precision", "fp16", "--device", "cpu", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--precision fp16 needs --device cuda" in err
    assert not (tmp_path / "x").exists()  # refused before any work


@pytest.fixture()
def fresh_accelerate_state():
    """accelerate keeps one state per process, fixed by its first Accelerator: reset it so later tests start bare."""
    from accelerate.state import AcceleratorState, GradientState

    yield
    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()


def test_bf16_on_cpu_trains_through_autocast(small_dataroot, tmp_path, monkeypatch, fresh_accelerate_state):
    monkeypatch.setitem(T.PROFILES, "default", ddp_profile())
    runs = {p: zoo.train_model("text", dataroot=small_dataroot, version=VERSION, out=tmp_path / p, progress=False,
                               precision=p, **OPTIONS) for p in ("fp32", "bf16")}
    a, b = (json.loads((runs[p] / "config.json").read_text()) for p in ("fp32", "bf16"))
    assert b["precision"] == "bf16" and b["world_size"] == 1
    la, lb = a["training"]["best_val_loss"], b["training"]["best_val_loss"]
    # bf16 keeps 8 bits of mantissa: the head's matrix products round differently, the loss stays close
    assert la != lb and lb == pytest.approx(la, rel=5e-2)
    assert T.folder_overrides(T.PROFILES["default"], precision="bf16") == {"precision": "bf16"}
