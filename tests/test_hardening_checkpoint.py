"""Hardening of the checkpoint loader, the tabletop env's image size and the gate's precision."""

import json

import pytest
import torch

from t3vf_rl.modules.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(ReferenceVF(ReferenceVFConfig.tiny()), path)
    return path


def _edit(saved, tmp_path, edit):
    import shutil

    d = tmp_path / "edited"
    shutil.copytree(saved, d)
    payload = json.loads((d / "config.json").read_text())
    edit(payload)
    (d / "config.json").write_text(json.dumps(payload))
    return d


@pytest.mark.parametrize("edit, message", [
    (lambda p: p.update(format_version="1"), "format_version is '1'; expected an integer"),
    (lambda p: p.update(num_slots="two"), "num_slots is 'two'; expected an integer >= 1"),
    (lambda p: p.update(num_slots=0), "num_slots is 0; expected an integer >= 1"),
    (lambda p: p.update(num_slots=True), "num_slots is True"),
    (lambda p: p.update(model_class=3), "model_class is 3; expected a string"),
    (lambda p: p.update(metadata=[1]), "metadata is [1]; expected a JSON object"),
    (lambda p: p.update(config=[1]), "'config' is list; expected a JSON object"),
    (lambda p: p["config"].update(dim=-128), "config field 'dim' is -128; expected an integer >= 1"),
    (lambda p: p["config"].update(dim=32.0), "config field 'dim' is 32.0; expected an integer"),
    (lambda p: p["config"].update(depth="4"), "config field 'depth' is '4'; expected an integer"),
    (lambda p: p["config"].update(foresight_bottleneck="false"),
     "config field 'foresight_bottleneck' is 'false'; expected a JSON boolean"),
    (lambda p: p["config"].update(cache_prefix=1), "config field 'cache_prefix' is 1; expected a JSON boolean"),
    (lambda p: p["config"].update(query_init_std=float("nan")), "'query_init_std' is nan; expected a finite"),
    (lambda p: p["config"].update(encoder_channels=[8, 16]), "'encoder_channels' is [8, 16]; expected a list of 3"),
    (lambda p: p["config"].update(decoder_channels=["a"]), "'decoder_channels[0]' is 'a'"),
    (lambda p: p["config"].update(banana=1), "unknown config fields ['banana']"),
])
def test_malformed_config_fields_raise_checkpoint_error(saved, tmp_path, edit, message):
    with pytest.raises(CheckpointError, match=None) as info:
        load_checkpoint(_edit(saved, tmp_path, edit))
    assert message in str(info.value)


def test_well_formed_config_still_loads(saved):
    assert isinstance(load_checkpoint(saved), ReferenceVF)


def test_empty_checkpoint_name_never_means_the_working_directory(saved, monkeypatch):
    monkeypatch.chdir(saved)  # a valid checkpoint right here: "" must still not load it
    with pytest.raises(CheckpointError, match="expected a checkpoint directory or a packaged name"):
        load_checkpoint("")
    with pytest.raises(CheckpointError):
        load_checkpoint("   ")


def test_tabletop_image_size_is_bounded():
    from t3vf_rl.envs import TabletopEnv

    with pytest.raises(ValueError, match=r"image_size must be an int in 8\.\.1024, got 100000"):
        TabletopEnv(image_size=100000)


def test_gate_follows_float64_input():
    """Variances that differ only below float32 precision are ranked apart, as torch.quantile in float64."""
    from t3vf_rl.transforms import RollingQuantileGate

    gate = RollingQuantileGate(num_envs=1, window=4, rho=0.5)
    base = 1.0
    history = [base + k * 1e-12 for k in (4, 1, 3, 2)]
    for v in history:
        gate.update(torch.tensor([v], dtype=torch.float64))
    assert gate.values.dtype == torch.float64
    new = base + 1.5e-12  # window after the push: offsets 1, 3, 2, 1.5 (e-12): median 1.75 -> accept
    window = torch.tensor(history[1:] + [new], dtype=torch.float64)
    assert bool(new <= torch.quantile(window, 0.5))
    assert bool(gate.update(torch.tensor([new], dtype=torch.float64)))  # a float32 window says 1.0 < new: reject


def test_gate_state_dict_round_trips_after_promotion():
    from t3vf_rl.transforms import RollingQuantileGate

    gate = RollingQuantileGate(num_envs=2, window=3)
    gate.update(torch.tensor([1.0, 2.0], dtype=torch.float64))
    fresh = RollingQuantileGate(num_envs=2, window=3)
    fresh.load_state_dict(gate.state_dict())
    assert torch.equal(fresh.values.double(), gate.values)

