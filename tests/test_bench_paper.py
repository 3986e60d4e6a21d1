"""benchmarks/bench_paper.py's pieces, on the tiny data and the CPU (its figures are not
checked: speed is for the benchmark itself)."""

from __future__ import annotations

import importlib.util

import pytest

from conftest import REPO, train_config
from fillsense.data import build_datamodule


def _bench():
    spec = importlib.util.spec_from_file_location(
        "bench_paper", REPO / "benchmarks" / "bench_paper.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_nvidia_smi_samples_give_utilisation_and_peak_memory():
    bench = _bench()
    summary = bench.parse_smi(["97, 10240\n", "3, 12000\n", "[N/A], 11000\n", "80, 9000\n"])
    assert summary == {
        "utilisation_mean_pct": 60.0,
        "busy_share": pytest.approx(2 / 3),
        "memory_peak_mib": 12000.0,
        "samples": 3,
    }
    assert bench.parse_smi([]) is None
    if not bench.has_gpu():
        with bench.GpuMonitor() as monitor:
            pass
        assert monitor.summary is None  # not measured, and said so


def test_the_command_line_says_what_it_does(capsys):
    # its own main, in this process: a child would spend seconds importing Lightning first
    with pytest.raises(SystemExit) as done:
        _bench().main(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert "--episodes-per-class" in out and "--seeds" in out


@pytest.mark.slow
def test_cnn_throughput_against_the_bare_loop_on_the_tiny_data(tiny_cache_cfg, tmp_path):
    bench = _bench()
    cfg = train_config(tiny_cache_cfg, tmp_path / "store", "vision", ["data.device_cache=on"])
    dm = build_datamodule(cfg.data, load=["vision"])
    dm.prepare_data()
    dm.setup()
    x, y = bench.resident_inputs(dm, dm.device_cache().device)
    assert len(x) == len(y) == len(dm.train_rows) and x.shape[1:] == (3, 64, 64)
    out = bench.cnn_throughput(dm, cfg.unimodal.vision, "cpu", "32-true", False, epochs=1)
    assert out["images_per_epoch"] == len(dm.train_rows) and out["epochs"] == 1
    assert out["lightning_images_s"] > 0 and out["bare_images_s"] > 0
    assert out["ratio"] == pytest.approx(out["lightning_images_s"] / out["bare_images_s"])
    assert "peak_allocated_mib" not in out  # a GPU figure: none on the CPU
