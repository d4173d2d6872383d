"""The LIBERO model factory lives with the models and matches the LIBERO suite's sizes."""

import torch

from t3vf_rl.modules.libero import LIBERO_ACTION_DIM, LIBERO_STATE_DIM, reference_backbone


def test_factory_sizes_equal_the_suite_sizes():
    # modules may not import the evaluator (where the LIBERO suite and env live), so the sizes are
    # repeated in t3vf_rl.modules.libero: they must agree with the suite's
    from t3vf_rl.eval.suites import libero as suite

    assert (LIBERO_STATE_DIM, LIBERO_ACTION_DIM) == (suite.STATE_DIM, suite.ACTION_DIM)
    m = reference_backbone(image_size=32)
    assert (m.config.state_dim, m.action_dim, m.image_size) == (suite.STATE_DIM, suite.ACTION_DIM, 32)


def test_documented_checkpoint_string_loads_the_factory():
    from t3vf_rl.eval.backbone import load_backbone

    m = load_backbone("t3vf_rl.modules.libero:reference_backbone")
    ref = reference_backbone()
    assert m.image_size == 128 and m.action_dim == 7
    # seeded inside the factory: the same call twice gives the same weights (same kernels, so bitwise)
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), ref.state_dict().values(), strict=True))
