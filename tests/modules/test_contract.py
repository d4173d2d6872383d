"""The backbone contract: its members on every backbone, and a backbone written only against it through the CLI."""

import ast
import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.eval.method_run import _image_size, _set_num_samples
from t3vf_rl.eval.seeding import noise_dim
from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig, VFBackbone
from t3vf_rl.modules.contract import pairing_keys

ROOT = Path(__file__).resolve().parents[2]


def _backbones():
    from contract_backbone import ContractBackbone
    from mocks import TinyBackbone

    return [ReferenceVF(ReferenceVFConfig(image_size=32, dim=32, depth=1, num_heads=2)),
            TinyBackbone(), ContractBackbone(image_size=16)]


@pytest.mark.parametrize("index", range(3), ids=["reference", "tiny", "contract"])
def test_members_describe_the_forward(index):
    model = _backbones()[index]
    model.set_num_slots(2)
    model.set_num_samples(3)
    size = model.image_size or 16
    td = TensorDict({
        K.IMAGE_KEY: torch.randint(0, 255, (2, 3, size, size), dtype=torch.uint8),
        K.STATE_KEY: torch.zeros(2, model.proprio.in_features if hasattr(model, "proprio") else
                                 getattr(getattr(model, "config", None), "state_dim", 2)),
        K.INSTRUCTION_TOKENS_KEY: torch.ones(2, 64, dtype=torch.long),
        K.SLOT_KEY: torch.tensor([0, 1]),
    }, batch_size=[2])
    samples = model(td)[K.ACTION_SAMPLES_KEY]
    assert samples.shape == (2, 3, model.chunk_size, model.action_dim)
    assert model.num_samples == 3
    assert model.action_noise_shape == (3, model.chunk_size * model.action_dim) == noise_dim(model)
    assert K.SLOT_KEY in pairing_keys(model)


def test_runner_uses_contract_members():
    from contract_backbone import ContractBackbone

    model = ContractBackbone(image_size=24)
    _set_num_samples(model, 7)
    assert model.num_samples == 7 and _image_size(model) == 24
    with pytest.raises(Exception, match="--num-samples: ContractBackbone cannot draw K=1"):
        _set_num_samples(model, 1)


class _Contract01(VFBackbone):
    """A backbone as written against contract 0.1: shapes in a config, K a plain attribute, no 0.2 members."""

    num_samples = 5
    adaptable_groups = ("image_queries",)

    def __init__(self):
        super().__init__()
        from types import SimpleNamespace

        self.config = SimpleNamespace(chunk_size=3, action_dim=2)
        self.q = torch.nn.Parameter(torch.zeros(1, 2))

    @property
    def num_slots(self):
        return self.q.shape[0]

    def adapted_parameters(self, group="image_queries"):
        self.check_group(group)
        return {"q": self.q}

    def set_num_slots(self, n):
        self.q = torch.nn.Parameter(self.q[:1].detach().expand(n, -1).clone())

    def image_loss(self, inputs, target_image, group="image_queries"):
        return torch.zeros(target_image.shape[0])

    def forward(self, td):
        return td


def test_contract_01_backbone_instantiates_with_the_new_members():
    """Contract 0.2's chunk_size / action_dim / set_num_samples default to what 0.1's evaluator read."""
    model = _Contract01()  # 0.2.0 before the defaults: TypeError, abstract chunk_size, action_dim, set_num_samples
    assert (model.chunk_size, model.action_dim) == (3, 2)
    assert model.action_noise_shape == (5, 6) == noise_dim(model)
    _set_num_samples(model, 4)  # the runner's call: the default assigns the plain attribute, as 0.1's runner did
    assert model.num_samples == 4 and model.action_noise_shape == (4, 6)

    class AttributeShapes(_Contract01):  # 0.1's other form: plain attributes set in __init__
        def __init__(self):
            super().__init__()
            del self.config
            self.chunk, self.action_dim = 4, 7

    assert (AttributeShapes().chunk_size, AttributeShapes().action_dim) == (4, 7)


def test_underivable_members_are_named():
    class Partial(_Contract01):  # nothing to derive the shapes from, K read-only
        @property
        def num_samples(self):
            return 5

        def __init__(self):
            super().__init__()
            del self.config

    model = Partial()
    with pytest.raises(NotImplementedError, match=r"Partial\.chunk_size: not defined.*Upgrading a backbone"):
        _ = model.chunk_size
    with pytest.raises(NotImplementedError, match=r"Partial\.action_dim"):
        _ = model.action_dim
    with pytest.raises(NotImplementedError, match=r"Partial\.chunk_size"):
        _ = model.action_noise_shape  # the evaluator's noise size: the same line, not an AttributeError
    model.set_num_samples(5)  # unchanged K: nothing to do
    with pytest.raises(Exception, match="--num-samples: Partial cannot draw K=3 .*settable num_samples"):
        _set_num_samples(model, 3)


def test_members_without_default_fail_at_construction():
    class NoLoss(VFBackbone):  # forgets image_loss (no default: nothing to derive it from)
        num_slots = num_samples = 1
        adaptable_groups = ("image_queries",)

        def adapted_parameters(self, group="image_queries"):
            return {}

        def set_num_slots(self, n):
            pass

        def forward(self, td):
            return td

    with pytest.raises(TypeError, match="image_loss"):
        NoLoss()


def test_eval_modules_read_no_private_backbone_attribute():
    """No ``backbone._x``, ``backbone.config`` nor ``getattr(backbone, <private or computed name>)`` in the eval package."""
    offenders = []
    for path in sorted((ROOT / "t3vf_rl" / "eval").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and "backbone" in node.value.id and (node.attr.startswith("_") or node.attr == "config"):
                offenders.append(f"{path.name}:{node.lineno} {node.value.id}.{node.attr}")
            if isinstance(node, ast.Call) and getattr(node.func, "id", "") in ("getattr", "hasattr") \
                    and len(node.args) > 1 and isinstance(node.args[0], ast.Name) and "backbone" in node.args[0].id \
                    and not (isinstance(node.args[1], ast.Constant) and not node.args[1].value.startswith("_")
                             and node.args[1].value != "config"):
                offenders.append(f"{path.name}:{node.lineno} {ast.unparse(node)}")
    assert offenders == []


def test_contract_backbone_runs_through_the_eval_cli(tmp_path):
    """``--checkpoint contract_backbone:make_backbone`` on the tabletop suite: base and unfiltered TTT."""
    out = tmp_path / "run"
    rc = cli_eval.main(["--checkpoint", "contract_backbone:make_backbone", "--suite", "tabletop",
                        "--episodes", "1", "--dimensions", "camera", "--num-envs", "1",
                        "--methods", "base", "ttt", "--batch-size", "1", "--num-samples", "3",
                        "--videos", "0", "--no-plots", "--output-dir", str(out)])
    assert rc == 0
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["method"] for r in records) == ["base", "ttt"]
    ttt = next(r for r in records if r["method"] == "ttt")
    # pairs reached image_loss (the slot came from pairing_keys) and the queries were updated
    assert ttt["steps"] > 4 and ttt["updates"] > 0 and ttt["ttt_loss"] is not None
    info = json.loads((out / "eval_info.json").read_text())
    assert info["aggregated"]["ttt"]["overall"]["n"] == 1
