"""The EMA callback's batched (``_foreach``) update against the average written out by hand."""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import nn

from vloc_train.lit.callbacks import EMA


class ConvBN(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.Conv2d(4, 2, 1))


def test_foreach_update_is_the_decayed_average_and_follows_in_place_weight_changes():
    torch.manual_seed(0)
    module = ConvBN()
    ema = EMA(decay=0.9, warmup_steps=3)
    ema.on_fit_start(None, module)
    expected = {name: tensor.double().clone() for name, tensor in module.state_dict().items()}
    for step in range(1, 6):
        with torch.no_grad():
            for parameter in module.parameters():
                parameter.add_(torch.randn_like(parameter))
            module.body[1].running_mean.add_(1.0)
            module.body[1].num_batches_tracked.add_(1)
        if step == 3:
            # Weights replaced in place (what resuming and the validation swap do): the cached views still see them.
            module.load_state_dict({name: tensor + 0.5 for name, tensor in module.state_dict().items()})
        ema.on_train_batch_end(None, module, None, None, step)
        decay = 0.9 * (1 - math.exp(-step / 3))
        for name, tensor in module.state_dict().items():
            if tensor.dtype.is_floating_point:
                expected[name] = decay * expected[name] + (1 - decay) * tensor.double()
            else:
                expected[name] = tensor.double().clone()
    assert ema.updates == 5
    for name, tensor in ema.average.items():
        torch.testing.assert_close(tensor.double(), expected[name], rtol=0, atol=1e-5, msg=name)
    assert int(ema.average["body.1.num_batches_tracked"]) == 5
    # the average is its own storage, not the module's
    assert not torch.equal(ema.average["body.0.weight"], module.body[0].weight.detach())


class WithThreshold(ConvBN):
    ema_carried_buffers = ("threshold",)

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("threshold", torch.tensor(float("nan"), dtype=torch.float64))


def test_carried_buffers_are_not_averaged_and_keep_what_validation_chose():
    """A NaN threshold lerped into the average would stay NaN forever; validation's choice must survive the swap."""
    torch.manual_seed(0)
    module = WithThreshold()
    ema = EMA(decay=0.9, warmup_steps=1)
    ema.on_fit_start(None, module)
    for step in range(3):
        with torch.no_grad():
            for parameter in module.parameters():
                parameter.add_(1.0)
        ema.on_train_batch_end(None, module, None, None, step)
    raw_weight = module.body[0].weight.detach().clone()
    ema._swap_in_average(module)
    assert not torch.equal(module.body[0].weight, raw_weight)  # validation sees the average
    module.threshold.fill_(0.75)  # what the validation epoch chooses
    ema._swap_out_average(module)
    assert torch.equal(module.body[0].weight, raw_weight)
    assert float(module.threshold) == 0.75 and float(ema.average["threshold"]) == 0.75
    checkpoint = {"state_dict": {}}
    ema.on_save_checkpoint(None, module, checkpoint)
    assert float(checkpoint["state_dict"]["threshold"]) == 0.75
    # Later updates leave the carried value alone while the weights keep moving.
    ema.on_train_epoch_start(None, module)
    ema.on_train_batch_end(None, module, None, None, 3)
    assert float(ema.average["threshold"]) == 0.75


def test_without_carrying_a_nan_threshold_poisons_the_average():
    """The failure the carried buffers prevent (the same steps on a module that does not declare them)."""
    torch.manual_seed(0)
    module = WithThreshold()
    module.ema_carried_buffers = ()
    ema = EMA(decay=0.9, warmup_steps=1)
    ema.on_fit_start(None, module)
    ema.on_train_batch_end(None, module, None, None, 0)
    ema._swap_in_average(module)
    module.threshold.fill_(0.75)
    ema._swap_out_average(module)
    assert math.isnan(float(ema.average["threshold"]))
