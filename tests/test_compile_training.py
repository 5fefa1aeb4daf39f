"""``model.compile_training``: only the training forward goes through torch.compile; names, eval and export stay eager.

A real inductor compile of YOLOv8n takes minutes on 2 cores (docs/training_speed.md), so torch.compile is
replaced by a recorder that wraps the network and counts the calls that reach the compiled callable.
"""

from __future__ import annotations

import torch

from vloc_train.lit.detect import DetectionModule


def test_only_the_training_forward_is_compiled_and_the_module_tree_is_untouched(monkeypatch):
    compiled_calls, compile_requests = [], []

    def fake_compile(model, **options):
        compile_requests.append((model, options))

        def run(images):
            compiled_calls.append(images.shape)
            return model(images)

        return run

    monkeypatch.setattr(torch, "compile", fake_compile)
    torch.manual_seed(0)
    plain = DetectionModule(num_classes=3, imgsz=64)
    torch.manual_seed(0)
    module = DetectionModule(num_classes=3, imgsz=64, compile_training=True)
    assert list(module.state_dict()) == list(plain.state_dict())  # no _orig_mod. prefix, no extra entries
    images = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        eager = [t.clone() for t in module.model(module.network_input(images))]
        trained = module.training_forward(module.network_input(images))
        module.training_forward(module.network_input(images))
        module(images)  # forward / eval path: eager
    assert len(compile_requests) == 1 and compile_requests[0][0] is module.model
    assert compile_requests[0][1] == {"dynamic": False}
    assert compiled_calls == [torch.Size([2, 3, 64, 64])] * 2
    assert all(torch.equal(a, b) for a, b in zip(eager, trained))
    assert plain.hparams.compile_training is False
    with torch.no_grad():
        plain.training_forward(plain.network_input(images))
    assert len(compile_requests) == 1  # the default never compiles
