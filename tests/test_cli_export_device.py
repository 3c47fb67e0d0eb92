"""`export` renders on the run's device when the machine has it, not on the CPU always."""

import torch

from endomd_batch.cli.export_cmd import export_device


def test_export_uses_the_gpu_the_config_names_when_there_is_one(monkeypatch):
    # this machine has no GPU: torch is told it has one (the device is only named, not used)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert export_device("cuda:1") == "cuda:1"
    assert export_device("auto") == "cuda"
    assert export_device("cpu") == "cpu"


def test_export_falls_back_to_the_cpu_without_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert export_device("cuda:0") == "cpu"  # no error: the run's outputs read back alike
    assert export_device("auto") == "cpu"
