"""The MLPs' periodic feature embedding (nets/embeddings.py, the default recipe's vector
candidates): it reads each feature on its own, and the default MLP is the paper's layer for
layer, and an embedded net exports (TorchScript and ONNX give its outputs)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from fillsense.nets import build_mlp
from fillsense.nets.embeddings import PeriodicEmbedding


def test_the_default_mlp_is_the_papers_layer_for_layer():
    # a stored net's state_dict keys and shapes are those of before the embedding's keywords
    net = build_mlp(in_dim=6, num_classes=3, hidden=[8, 5])
    assert [type(m) for m in net] == [nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear]
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert shapes == {
        "0.weight": (8, 6), "0.bias": (8,), "2.weight": (5, 8), "2.bias": (5,),
        "4.weight": (3, 5), "4.bias": (3,),
    }  # fmt: skip


def test_the_periodic_embedding_reads_each_feature_alone():
    torch.manual_seed(0)
    net = build_mlp(in_dim=5, num_classes=3, hidden=[], frequencies=4, sigma=0.5, embedding_width=6)
    embedding = net[0]
    assert isinstance(embedding, PeriodicEmbedding) and embedding.out_dim == 30
    assert net[1].in_features == 30  # the embedding into the output layer directly
    x = torch.randn(7, 5)
    moved = x.clone()
    moved[:, 2] += 1.0
    a, b = embedding(x).view(7, 5, 6), embedding(moved).view(7, 5, 6)
    changed = (a - b).abs().amax(dim=(0, 2)) > 0
    assert changed.tolist() == [False, False, True, False, False]
    assert net(x).shape == (7, 3)
    for bad in (dict(frequencies=0), dict(width=0), dict(sigma=0.0)):
        with pytest.raises(ValueError, match="periodic embedding needs"):
            PeriodicEmbedding(**{"in_dim": 5, "frequencies": 4, "sigma": 1.0, "width": 6, **bad})


def test_an_embedded_mlp_exports_to_torchscript_and_onnx(tmp_path):
    # the embedding is plain torch ops (no data-dependent control flow): both export paths of
    # deploy/export.py trace it; outputs to float32 rounding of the same arithmetic
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    net = build_mlp(in_dim=5, num_classes=3, hidden=[8], frequencies=4, embedding_width=6).eval()
    x = torch.randn(11, 5)
    with torch.no_grad():
        want = net(x)
        traced = torch.jit.trace(net, x)
        assert torch.allclose(traced(x), want, atol=1e-5)
        torch.onnx.export(net, (x,), tmp_path / "m.onnx", input_names=["x"],
                          dynamic_axes={"x": {0: "n"}}, dynamo=False)  # fmt: skip
    got = ort.InferenceSession(str(tmp_path / "m.onnx")).run(None, {"x": x[:4].numpy()})[0]
    assert torch.allclose(torch.from_numpy(got), want[:4], atol=1e-5)
