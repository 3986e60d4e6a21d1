"""The GPU path, exercised on the CPU: the device cache serves the loader's batches (and the
same metrics), bf16 autocast and channels_last are applied where the config asks."""

from __future__ import annotations

import json

import pytest
import torch
from lightning.fabric.utilities.data import _set_sampler_epoch
from torch import nn

from conftest import compose_config, train_config
from fillsense.apps.train import run
from fillsense.data import build_datamodule
from fillsense.data.device_cache import DeviceBatches, choose_device
from fillsense.data.normalise import denormalise, normalise
from fillsense.ingest import DataConfigError
from fillsense.ingest.data_config import device_cache_mode as cache_mode
from fillsense.nets import build_cnn, use_channels_last


def _dm(cfg: dict, **changes):
    dm = build_datamodule(cfg, **changes)
    dm.prepare_data()
    dm.setup("fit")
    return dm


def test_device_batches_are_the_loaders_batches(tiny_cache_cfg: dict):
    host, device = _dm(tiny_cache_cfg), _dm(tiny_cache_cfg, device_cache="on")
    assert host.device_cache() is None and device.device_cache() is not None
    for shuffle in (True, False):
        a = host.loader(host.train_rows, shuffle, 7)
        b = device.loader(device.train_rows, shuffle, 7)
        assert isinstance(b, DeviceBatches) and len(a) == len(b)
        for epoch in (0, 3):  # as Lightning sets it
            _set_sampler_epoch(a, epoch)
            _set_sampler_epoch(b, epoch)
            pairs = list(zip(a, b, strict=True))
            for x, y in pairs:
                assert x.keys() == y.keys()
                for k in x:
                    # the same values: integer rows and images exactly, normalised floats up
                    # to rounding (another path may compute (x - mean) / std otherwise)
                    assert x[k].dtype == y[k].dtype, k
                    torch.testing.assert_close(x[k], y[k], rtol=0, atol=1e-6, msg=k)
                assert y["vision"].is_contiguous()
        if shuffle:  # and the epoch does change the order
            orders = []
            for epoch in (0, 1):
                _set_sampler_epoch(b, epoch)
                orders.append(next(iter(b))["index"])
            assert orders[0].tolist() != orders[1].tolist()  # row indices: another order
    only = device.loader(device.val_rows, False, 5, modalities=["tactile"])
    assert set(next(iter(only))) == {"tactile", "label", "index"}


def test_denormalise_undoes_normalise():
    gen = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (4, 8, 8, 3), dtype=torch.uint8, generator=gen)
    mean, std = torch.tensor([0.2, 0.5, 0.9]), torch.tensor([0.01, 0.3, 2.0])
    x = normalise(pixels, mean, std, image=True)
    assert x.shape == (4, 3, 8, 8) and x.dtype == torch.float32 and x.is_contiguous()
    back = denormalise(x, mean, std, image=True)
    # six float32 operations there and back, each off by at most 2**-24 of values of at most
    # 1 (pixel / 255, mean, their difference: / std and * std err relative to it), the last
    # scaled by 255: 6 * 255 * 2**-24 = 9.1e-5 at most, far below the half grey level that
    # rounding back to uint8 forgives
    torch.testing.assert_close(back, pixels.to(torch.float32), rtol=0, atol=1e-4)
    # so each pixel rounds back to its own grey level (integers, compared as such)
    assert back.round().to(torch.uint8).tolist() == pixels.tolist()
    vectors = 100 * torch.rand(16, 5, generator=gen) - 50
    mean, std = torch.rand(5, generator=gen), torch.tensor([1e-3, 0.1, 1.0, 3.0, 50.0])
    z = normalise(vectors, mean, std, image=False)
    # four operations, each off by at most 2**-24 of values under 51 (x, x - mean): 1.2e-5
    torch.testing.assert_close(denormalise(z, mean, std, image=False), vectors, rtol=0, atol=1.2e-5)


def test_device_cache_modes_and_where_they_go():
    assert cache_mode(False) == "off" and cache_mode(True) == "on" and cache_mode("AUTO") == "auto"
    with pytest.raises(DataConfigError, match="data.device_cache must be one of"):
        cache_mode("gpu")
    assert choose_device("off", "gpu", 10, 0.5) is None
    assert choose_device("on", "cpu", 10, 0.5) == torch.device("cpu")
    assert choose_device("auto", "cpu", 10, 0.5) is None  # off where it does not help
    if not torch.cuda.is_available():
        assert choose_device("auto", "gpu", 10, 0.5) is None
        with pytest.raises(DataConfigError, match="accelerator 'gpu' is not available"):
            choose_device("on", "gpu", 10, 0.5)


def test_device_cache_keys_in_the_data_config(tiny_cache_cfg: dict):
    assert tiny_cache_cfg["device_cache"] == "off"  # the default: the host loader
    with pytest.raises(DataConfigError, match="device_cache_fraction must be in"):
        _dm(tiny_cache_cfg, device_cache_fraction=0)
    with pytest.raises(DataConfigError, match="device_cache_accelerator must name"):
        _dm(tiny_cache_cfg, device_cache_accelerator=None)
    # the trainer's accelerator is where the cache goes
    gpu = compose_config("train", ["trainer=gpu"])
    assert gpu["data"]["device_cache_accelerator"] == "gpu"
    assert gpu["trainer"]["precision"] == "bf16-mixed"
    assert compose_config("train")["data"]["device_cache_accelerator"] == "cpu"
    assert compose_config("ingest")["data"]["device_cache_accelerator"] == "cpu"


@pytest.mark.slow
def test_same_seed_same_metrics_with_and_without_the_device_cache(tiny_cache_cfg, tmp_path):
    """mid fusion, in-sample stacking: unimodal nets trained from device batches, their
    predictions on the training rows, the fusion net, validation through the nets."""
    results = {}
    for mode in ("off", "on"):
        cfg = train_config(
            tiny_cache_cfg,
            tmp_path / mode / "store",  # each trains its own nets
            "mid_fusion",
            [f"data.device_cache={mode}", "stacking=in_sample"],
        )
        run(cfg, tmp_path / mode / "run")
        metrics = json.loads((tmp_path / mode / "run" / "metrics.json").read_text())
        predictions = (tmp_path / mode / "run" / "predictions.csv").read_text()
        results[mode] = (metrics, predictions)
    (off, p_off), (on, p_on) = results["off"], results["on"]
    for key in ("accuracy", "confusion_matrix", "nll", "ece", "modality_calibration"):
        assert off[key] == on[key], key
    assert p_off == p_on
    # the store's nets are the same nets, kept on the host
    a = sorted((tmp_path / "off" / "store").glob("*.pt"))
    b = sorted((tmp_path / "on" / "store").glob("*.pt"))
    assert [p.name for p in a] == [p.name for p in b]
    for pa, pb in zip(a, b, strict=True):
        sa, sb = torch.load(pa, weights_only=True), torch.load(pb, weights_only=True)
        # the same batches, so the same nets up to float rounding; kept on the host
        assert all(sb[k].device.type == "cpu" for k in sb)
        for k in sa:
            torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=1e-6, msg=k)


def test_channels_last_converts_the_convolutions_and_their_inputs():
    sizes = {"image_size": 32, "num_classes": 3, "blocks": 2, "channels": 16, "dense": 64}
    net = use_channels_last(build_cnn(**sizes))
    seen = []
    for m in net.modules():
        if isinstance(m, nn.Conv2d):
            assert m.weight.is_contiguous(memory_format=torch.channels_last)
            m.register_forward_hook(lambda mod, args, out: seen.append(args[0]))
    reference = build_cnn(**sizes)
    reference.load_state_dict(net.state_dict())  # the same weights in either layout
    x = torch.randn(4, 3, 32, 32)
    assert torch.allclose(net(x), reference(x), atol=1e-5)
    assert len(seen) == 2 and all(t.is_contiguous(memory_format=torch.channels_last) for t in seen)


@pytest.mark.slow
def test_precision_and_channels_last_keys_reach_the_cnn_in_training(tiny_cache_cfg, tmp_path):
    """trainer.precision=bf16-mixed (Lightning's autocast) and channels_last=true on the
    vision net as the store trains it, on the CPU; the bf16 net is stored as another net."""
    seen: list[tuple[bool, torch.dtype]] = []

    def probe(module, args, out):
        if isinstance(module, nn.Conv2d) and torch.is_grad_enabled():  # training steps
            seen.append((args[0].is_contiguous(memory_format=torch.channels_last), out.dtype))

    store = tmp_path / "store"
    extra = ["trainer.precision=bf16-mixed", "channels_last=true", "unimodal.vision.epochs=1"]
    handle = torch.nn.modules.module.register_module_forward_hook(probe)
    try:
        run(train_config(tiny_cache_cfg, store, "vision", extra), tmp_path / "bf16")
    finally:
        handle.remove()
    assert seen and all(cl and dtype == torch.bfloat16 for cl, dtype in seen)
    (material,) = [json.loads(p.read_text()) for p in store.glob("*.json")]
    assert material["precision"] == "bf16-mixed"
    run(train_config(tiny_cache_cfg, store, "vision", extra[2:]), tmp_path / "fp32")
    assert len(list(store.glob("*.pt"))) == 2  # fp32 is not served the bf16 net
    fp32 = [json.loads(p.read_text()) for p in store.glob("*.json")]
    assert sum("precision" not in m for m in fp32) == 1
    metrics = json.loads((tmp_path / "bf16" / "metrics.json").read_text())
    assert metrics["config"]["trainer.precision"] == "bf16-mixed"
    assert metrics["config"]["channels_last"] is True
