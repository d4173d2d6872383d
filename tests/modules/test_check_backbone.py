"""check_backbone: the project's backbones pass, each fault of a broken one is named, the CLI says the same."""

from __future__ import annotations

import pytest
import torch
from broken_backbone import FAULTS, BrokenBackbone, Contract01Backbone
from contract_backbone import ContractBackbone
from mantis_standin import tiny_mantis_backbone
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.cli import main as cli
from t3vf_rl.modules import (
    BackboneContractError,
    ReferenceVF,
    ReferenceVFConfig,
    VFBackbone,
    check_backbone,
)
from t3vf_rl.modules.check import CONTRACT_MEMBERS, example_inputs


def _hf():
    pytest.importorskip("transformers")
    from t3vf_rl.modules.hf_backbone import HFVFBackbone, HFVFConfig

    torch.manual_seed(0)
    return HFVFBackbone(HFVFConfig.tiny())


PROJECT = {  # name -> (factory, check_backbone options)
    "contract": (lambda: ContractBackbone(image_size=16), {}),
    "mantis-standin": (tiny_mantis_backbone, {}),
    "reference-tiny": (lambda: ReferenceVF(ReferenceVFConfig.tiny()), {"instruction_length": 16}),
    "hf-tiny": (_hf, {"instruction_length": 16}),
    "contract-0.1": (Contract01Backbone, {}),
}


@pytest.mark.parametrize("name", PROJECT)
def test_project_backbones_pass(name):
    make, options = PROJECT[name]
    report = check_backbone(make(), **options)
    assert report.checks[:5] == ["members", "slots", "forward", "sampling", "noise"]
    groups = [c for c in report.checks if c.startswith("group ")]
    assert groups == [f"group {g!r}" for g in make().adaptable_groups]  # every group was checked


def test_healthy_broken_backbone_passes():
    check_backbone(BrokenBackbone())  # the faults below are the only difference


@pytest.mark.parametrize("fault", FAULTS)
def test_each_fault_is_named(fault):
    member, fragment = FAULTS[fault]
    with pytest.raises(BackboneContractError) as info:
        check_backbone(BrokenBackbone(faults={fault}))
    lines = info.value.failures
    assert any(line.startswith(f"{member}: ") and fragment in line for line in lines), lines
    assert all("\n" not in line for line in lines)
    assert str(info.value).startswith(f"BrokenBackbone fails {len(lines)} check")


def test_every_failure_is_collected_in_one_error():
    with pytest.raises(BackboneContractError) as info:
        check_backbone(BrokenBackbone(faults={"set_k_ignored", "no_spec", "loss_nan"}))
    members = [line.split(": ")[0] for line in info.value.failures]
    assert {"set_num_samples(6)", "pair_input_specs", "image_loss(group='image_queries')"} <= set(members)


def test_checks_a_copy_and_restores_the_rng():
    model = ContractBackbone(image_size=16)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    rng = torch.get_rng_state()
    check_backbone(model)
    assert model.num_slots == 1 and model.num_samples == 5
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    assert torch.equal(torch.get_rng_state(), rng)


def test_user_inputs():
    model = ContractBackbone(image_size=16, state_dim=3)
    with pytest.raises(BackboneContractError, match=r"forward: raised RuntimeError: mat1 and mat2"):
        check_backbone(model)  # the default example state is 4-D
    rows = TensorDict({K.IMAGE_KEY: torch.zeros(2, 3, 16, 16, dtype=torch.uint8), K.STATE_KEY: torch.randn(2, 3),
                       K.INSTRUCTION_TOKENS_KEY: torch.ones(2, 8, dtype=torch.long)}, batch_size=[2])
    assert check_backbone(model, rows).checks[0] == "members"
    assert check_backbone(model, state_dim=3).checks[0] == "members"
    assert example_inputs(model, 4)[K.SLOT_KEY].tolist() == [0, 1, 2, 1]


def test_contract_members_cover_the_base_class():
    from tensordict.nn import TensorDictModuleBase

    own = {n for n in vars(VFBackbone) if not n.startswith("_")} - set(vars(TensorDictModuleBase))
    assert own <= set(CONTRACT_MEMBERS), own - set(CONTRACT_MEMBERS)
    assert {"forward", "in_keys", "out_keys"} <= set(CONTRACT_MEMBERS)


def test_cli_passes_and_names_each_fault(capsys):
    assert cli.main(["check-backbone", "broken_backbone:healthy"]) == 0
    assert "BrokenBackbone passes the backbone contract" in capsys.readouterr().out
    assert cli.main(["check-backbone", "broken_backbone:loss_scalar"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == ("t3vf-rl check-backbone: error: broken_backbone:loss_scalar: BrokenBackbone fails 1 check(s) "
                      "of the backbone contract:")
    assert err[1].startswith("  image_loss(group='image_queries'): returned () for 6 pairs")


@pytest.mark.parametrize("argv, message", [
    (["nomodule:make"], "backbone: cannot import module 'nomodule'"),
    (["broken_backbone:make"], "backbone: module 'broken_backbone' has no attribute 'make'"),
    (["broken_backbone:healthy", "--state-dim", "0"], "--state-dim: got 0; expected an integer >= 1"),
    (["broken_backbone:healthy", "--device", "gpu"], "--device: invalid value 'gpu'"),
    (["broken_backbone:healthy", "--stat-dim", "3"], "unrecognized arguments: --stat-dim"),
])
def test_cli_bad_arguments(argv, message, capsys):
    assert cli.main(["check-backbone", *argv]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err


@pytest.mark.slow
def test_cli_passes_the_shipped_checkpoints(capsys):
    for name in ("tabletop-perturbed", "tabletop-meta", "tabletop-onpolicy", "tabletop-dynamics"):
        assert cli.main(["check-backbone", name]) == 0, capsys.readouterr().err
