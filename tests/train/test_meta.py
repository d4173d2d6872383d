"""The test-time-training-aware objective (``t3vf_rl.train.meta``): its gradient and its point."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import (
    CHUNK_MASK_KEY,
    FUTURE_IMAGE_KEY,
    ReferenceVF,
    ReferenceVFConfig,
)
from t3vf_rl.tokenizer import ByteTokenizer
from t3vf_rl.train.meta import MetaConfig, MetaObjective, _swap

S = 32  # image side of the tiny config
GAP = 2


def tiny(seed: int = 0, **overrides) -> ReferenceVF:
    torch.manual_seed(seed)
    cfg = dict(action_dim=1, state_dim=1, chunk_size=1, foresight_gap=GAP, flow_repeats=1, num_samples=2)
    return ReferenceVF(ReferenceVFConfig.tiny(**{**cfg, **overrides})).train()


def shift_episodes(n: int, steps: int, g: torch.Generator) -> tuple[TensorDict, torch.Tensor]:
    """Episodes ``[n, steps]`` whose colour drifts by a hidden ``h = ±1`` (6 levels a step); label ``h``.

    One frame cannot tell ``h`` (its colour is random); a pair (o_t, o_{t+n}) can: only the
    image loss reveals it, which is the situation test-time training is for.
    """
    h = torch.randint(0, 2, (n,), generator=g) * 2 - 1
    level = torch.randint(40, 216, (n, 1, 3), generator=g).float()  # a random colour per episode
    t = torch.arange(steps + GAP).float()
    value = level + 6.0 * (h[:, None] * t[None])[..., None]  # [n, steps + gap, 3]
    frames = value[..., None, None].expand(-1, -1, -1, S, S).clamp(0, 255).to(torch.uint8)
    tokens = ByteTokenizer(16)(["follow the drift"] * (n * steps)).reshape(n, steps, -1)
    td = TensorDict(
        {
            K.IMAGE_KEY: frames[:, :steps],
            K.STATE_KEY: torch.zeros(n, steps, 1),
            K.INSTRUCTION_TOKENS_KEY: tokens,
            K.ACTION_CHUNK_KEY: h[:, None, None, None].float().expand(n, steps, 1, 1).clone(),
            CHUNK_MASK_KEY: torch.ones(n, steps, 1, dtype=torch.bool),
            FUTURE_IMAGE_KEY: frames[:, GAP : steps + GAP],
        },
        batch_size=[n, steps],
    )
    return td, h


def split(td: TensorDict, b: int) -> tuple[TensorDict, TensorDict]:
    """(first ``b`` steps of each episode: inner pairs, the rest: outer steps)."""
    return td[:, :b].clone(), td[:, b:].clone()


def adapted_action_error(model: ReferenceVF, obj: MetaObjective, td: TensorDict, h: torch.Tensor, b: int) -> float:
    """Mean squared error of the deterministic action on the later steps after one inner step."""
    inner, outer = split(td, b)
    e = inner.shape[0]
    flat = inner.reshape(-1)
    flat.set(K.SLOT_KEY, torch.arange(e).repeat_interleave(b))
    tensors, _ = obj.inner_update(
        flat.select(K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY), flat.get(FUTURE_IMAGE_KEY), e
    )
    out = outer.reshape(-1)
    out.set(K.SLOT_KEY, torch.arange(e).repeat_interleave(outer.shape[1]))
    with torch.no_grad(), _swap(model, {k: v.detach() for k, v in tensors.items()}):
        with set_interaction_type(InteractionType.DETERMINISTIC):
            act = model(out.select(*model.in_keys))[K.ACTION_SAMPLES_KEY][:, 0, 0, 0]
    target = h.repeat_interleave(outer.shape[1]).float()
    return float((act - target).pow(2).mean())


class TestInnerStepGradient:
    @pytest.mark.parametrize(
        "rule,lr,oracle,align", [("sgd", 30.0, 0.0, 0.0), ("nsgd", 0.2, 0.0, 0.0), ("nsgd", 0.2, 1.0, 1.0)]
    )
    @pytest.mark.parametrize("first_order", [False, True])
    def test_matches_finite_differences(self, first_order, rule, lr, oracle, align):
        if first_order and align:
            pytest.skip("the alignment term needs the second-order graph")
        model = tiny()
        with torch.no_grad():  # a non-trivial image head so the inner gradient is O(1)
            model.image_head.out.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(3))
        cfg = MetaConfig(inner_rule=rule, inner_lr=lr, first_order=first_order, oracle_weight=oracle, align_weight=align)
        obj = MetaObjective(model, cfg)
        td, _ = shift_episodes(3, 6, torch.Generator().manual_seed(1))
        inner, outer = split(td, 3)
        weight = model.image_head.fuse.weight  # reaches the outer loss directly and through q'
        direction = torch.randn(weight.shape, generator=torch.Generator().manual_seed(5))

        def loss_at(eps: float) -> torch.Tensor:
            saved = weight.detach().clone()
            if eps:
                with torch.no_grad():
                    weight.add_(eps * direction)
            torch.manual_seed(11)  # the same flow-matching draws every call
            loss, _ = obj(inner.clone(), outer.clone(), None)
            if eps:
                loss = loss.detach()
                with torch.no_grad():
                    weight.copy_(saved)
            return loss

        loss = loss_at(0.0)
        (grad,) = torch.autograd.grad(loss, [weight])
        analytic = float((grad * direction).sum())
        eps = 1e-3
        numeric = float((loss_at(eps) - loss_at(-eps)) / (2 * eps))
        if first_order:  # first order drops the Hessian term: it must NOT match here
            assert abs(analytic - numeric) > 0.02 * abs(numeric)
        else:
            assert analytic == pytest.approx(numeric, rel=0.03)

    def test_only_the_group_moves_in_the_inner_step(self):
        model = tiny()
        obj = MetaObjective(model, MetaConfig(inner_lr=10.0))
        td, _ = shift_episodes(2, 4, torch.Generator().manual_seed(0))
        inner = td[:, :2].reshape(-1)
        inner.set(K.SLOT_KEY, torch.arange(2).repeat_interleave(2))
        tensors, first = obj.inner_update(inner, inner.get(FUTURE_IMAGE_KEY), 2)
        assert first.shape == (2,)
        for name, t in tensors.items():
            base = dict(model.named_parameters())[name]
            moved = not torch.equal(t.detach(), base.detach().expand_as(t))
            assert moved == name.startswith("image_queries"), name


#: The recipe of the meta-mechanism test (docs/adaptation.md, "What the meta-mechanism test takes"):
#: BC_STEPS of behaviour cloning, shared, then MORE_STEPS plainly or with ttt-meta under a
#: cosine-decayed outer lr, E episodes per batch, a fixed normalised inner step of INNER_LR, and the
#: oracle branch and gradient alignment (ORACLE, ALIGN) that train q to be the actions' lever.
BC_STEPS, MORE_STEPS, EPISODES, OUTER_LR, INNER_LR = 100, 100, 16, 3e-3, 0.3
ORACLE, ALIGN = 1.0, 0.5
#: Outer gradient-norm clip, as the library's trainer does (``TrainConfig.grad_clip``). Why: without it two seeds
#: of ten learned the lever and lost it (the inner gradients' cosine fell from 0.96 to -0.06 within 10 steps).
CLIP = 1.0
STEPS, EARLY = 6, 3  # steps per episode; the first EARLY are the inner pairs
PLAIN_GRID = (0.01, 0.05, 0.2, INNER_LR, 1.0, 3.0)  # the meta step size included


def meta_vs_plain(seed: int) -> dict[str, float]:
    """Adapted action error (chance 1.0) after one inner step: ``{"bc": best of PLAIN_GRID, "ttt-meta": ...}``.

    ``seed`` draws the model's initialisation, the training episodes and the flow-matching
    noise; the test episodes are the same for every seed. The behaviour-cloning phase is
    run once and both continuations start from it (same weights, optimiser state and draws).
    """
    torch.set_num_threads(1)
    model = tiny(seed=seed)
    # why a fixed step: with a learned one (Meta-SGD) one seed of three fell back to chance after reaching 0.02
    # why the oracle branch and alignment: without them the image step found the lever in some seeds only
    meta = MetaConfig(inner_lr=INNER_LR, learn_inner_lr=False, oracle_weight=ORACLE, align_weight=ALIGN)
    obj = MetaObjective(model, meta)
    opt = torch.optim.Adam(model.parameters(), lr=OUTER_LR)
    g = torch.Generator().manual_seed(seed)
    for _ in range(BC_STEPS):
        td, _ = shift_episodes(EPISODES, STEPS, g)
        loss, _ = model.training_loss(td.reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    start = (g.get_state(), torch.get_rng_state())
    test_td, h = shift_episodes(64, STEPS, torch.Generator().manual_seed(1000))
    results = {}
    for objective in ("bc", "ttt-meta"):
        m, o, branch_opt = copy.deepcopy((model, obj, opt))  # one deepcopy: o and the optimiser keep pointing at m
        g.set_state(start[0])
        torch.set_rng_state(start[1])
        # why cosine: with a constant lr the adapted error jumps between checkpoints; decayed, it settles
        sched = torch.optim.lr_scheduler.LambdaLR(branch_opt, lambda k: 0.5 * (1 + math.cos(math.pi * k / MORE_STEPS)))
        for _ in range(MORE_STEPS):
            td, _ = shift_episodes(EPISODES, STEPS, g)
            if objective == "bc":
                loss, _ = m.training_loss(td.reshape(-1))
            else:
                inner, outer = split(td, EARLY)
                loss, _ = o(inner, outer, td[:, :2].reshape(-1))
            branch_opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(m.parameters(), CLIP)
            branch_opt.step()
            sched.step()
        if objective == "bc":  # fair to plain training: its best step size of a grid
            errs = []
            for lr in PLAIN_GRID:
                with torch.no_grad():
                    o.log_inner_lr.fill_(math.log(lr))
                errs.append(adapted_action_error(m, o, test_td, h, EARLY))
            results[objective] = min(errs)
        else:
            results[objective] = adapted_action_error(m, o, test_td, h, EARLY)
    return results


def _check_meta_beats_plain(seed: int) -> None:
    results = meta_vs_plain(seed)
    print(f"seed {seed}: {results}")  # the figures of docs/adaptation.md (pytest -s)
    # chance level is 1.0 (predicting 0 for h = +-1); a sign error costs 4
    assert results["ttt-meta"] < 0.5 * results["bc"], (seed, results)
    assert results["ttt-meta"] < 0.5, (seed, results)


def test_meta_training_beats_plain_training_after_one_step():
    """A hidden per-episode drift only the image loss reveals. Both models are first
    behaviour-cloned for BC_STEPS steps, then trained MORE_STEPS more, plainly or with
    ``ttt-meta``. After one inner step (normalised SGD) the meta-trained model's actions
    follow the drift; the plainly trained model's cannot, at any step size of a grid."""
    _check_meta_beats_plain(0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
def test_meta_training_beats_plain_training_for_every_seed(seed):
    """Not a lucky seed: the same claim for 10 initialisations, training streams and noise draws."""
    _check_meta_beats_plain(seed)


def test_scheduled_updates_chain_and_route_each_outer_row_to_its_stage():
    """``inner_updates`` U = 2: update 2 starts from update 1's q, and an outer row uses the q of the updates
    completed before it (the loss equals the one rebuilt by hand from two single updates)."""
    model = tiny()
    with torch.no_grad():
        model.image_head.out.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(3))
    b = 2
    cfg = MetaConfig(inner_lr=0.2, inner_pairs=b, inner_updates=2, outer_steps=3, episodes=3, base_weight=0.0)
    obj = MetaObjective(model, cfg)
    td, _ = shift_episodes(3, 8, torch.Generator().manual_seed(1))
    inner, outer = td[:, : 2 * b].clone(), td[:, [4, 5, 7]].clone()
    stage = torch.tensor([[1, 1, 2]] * 3)  # steps 4, 5 (after update 1) and 7 (after update 2), n = 2, B = 2
    torch.manual_seed(11)
    loss, info = obj(inner.clone(), outer.clone().set("meta_stage", stage), None)
    # by hand: two single updates, the second from the first's result
    slot = torch.arange(3).repeat_interleave(b)
    keys = (K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY)
    rows1 = inner[:, :b].reshape(-1).set(K.SLOT_KEY, slot)
    q1, first = obj.inner_update(rows1.select(*keys), rows1.get(FUTURE_IMAGE_KEY), 3)
    rows2 = inner[:, b:].reshape(-1).set(K.SLOT_KEY, slot)
    q2, _ = obj.inner_update(rows2.select(*keys), rows2.get(FUTURE_IMAGE_KEY), 3, start=q1)
    torch.testing.assert_close(info["loss_inner_image"], first.mean())
    name = obj.adapted_names()[0]
    assert not torch.allclose(q1[name], q2[name])  # the second update moved q further
    stacked = {n: torch.stack([q1[n], q2[n]], 1).reshape(6, *q1[n].shape[1:]) for n in q1}
    out = outer.reshape(-1).set(K.SLOT_KEY, torch.tensor([0, 0, 1, 2, 2, 3, 4, 4, 5]))
    torch.manual_seed(11)
    with _swap(model, stacked):
        by_hand, _ = model.training_loss(out)
    torch.testing.assert_close(loss, by_hand, rtol=1e-5, atol=1e-6)
    loss.backward()  # second order through both updates
    assert obj.log_inner_lr.grad is not None and torch.isfinite(obj.log_inner_lr.grad)


def test_schedule_sampler_follows_the_test_time_windows():
    from t3vf_rl.train.meta import MetaSampler

    class Data:  # two episodes of 20 and 9 steps
        path = "memory"
        all_episodes = {0: {"start": 0, "length": 20}, 1: {"start": 20, "length": 9}}
        episode_indices = [0, 1]

    cfg = MetaConfig(inner_pairs=4, inner_updates=3, outer_steps=16, episodes=8)
    sampler = MetaSampler(Data(), cfg, gap=4, seed=0)
    inner, outer = sampler.rows(7)
    stage = sampler.stages(7)
    assert inner.shape == (8, 12) and outer.shape == stage.shape == (8, 16)
    for e in range(8):
        start = 0 if inner[e, 0] == 0 else 20
        length = 20 if start == 0 else 9
        t_in, t_out = inner[e] - start, outer[e] - start
        assert t_in.tolist() == [min(t, length - 1 - 4) for t in range(12)]  # consecutive from the start
        assert (t_out >= 8).all() and (t_out < length).all()  # from n + B on
        assert torch.equal(stage[e], ((t_out - 4) // 4).clamp(max=3))
    assert torch.equal(sampler.rows(7)[0], inner)  # a pure function of the step
