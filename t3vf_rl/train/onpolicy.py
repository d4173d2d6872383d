"""On-policy (DAgger-style) rollouts of a checkpoint, labelled by the shift-aware expert.

Demonstrations under a shift are expert-compensated: the expert reads the true
simulator state (the shift included), so its pairs ``(o_t, o_{t+n})`` look like
clean ones and reveal nothing about the episode. The mismatch only appears when
the *policy's own* uncompensated actions meet the shift. So the data that
meta-trains T3VF's inner step (``t3vf-rl train --objective ttt-meta``,
:mod:`t3vf_rl.train.meta`) should be the policy's rollouts:

* the **executed** action is the checkpoint's base policy (the mean of K sampled
  chunks, first step, as every evaluation method executes), or, with probability
  ``beta`` per step and env, the expert's (beta-DAgger, Ross et al. 2011: keeps
  failing policies on the way to the later states of a task);
* the **label** (the dataset's ``action``, what BC and the outer loss learn) is
  the scripted expert's action on the state the policy reached
  (:func:`~t3vf_rl.envs.expert_actions`, which reads the true sim state);
* every row also keeps ``executed_action`` (what the env stepped) and
  ``expert_executed`` (whether the expert's action was executed).

So an episode gives the policy's own early pairs (the inner step) and the
expert's labels on its later states (the outer loss), in the dataset format of
:mod:`t3vf_rl.train.collect` (same ``steps/`` fields plus the two above, read by
:class:`~t3vf_rl.train.dataset.DemoDataset` unchanged). Failed episodes are kept:
they are where the labels matter most.

:func:`record_episodes` is the batched recorder: one ``[N, T+1]`` buffer per
key, written for every env at once each step; only envs that finish an episode
are visited in Python (to cut their episode out).

Departures: by default the policy is rolled without test-time training (q
unadapted), so the later states are those of the unadapted policy, not of the
partly adapted one T3VF runs at test time. ``--adapt`` (ours,
:mod:`t3vf_rl.train.adapting`) rolls it adapting, with the checkpoint's
test-time settings, as ``t3vf-rl eval --methods t3vf`` does.

Examples:
    >>> import sys; sys.path.insert(0, "tests")
    >>> from mocks import CountingVLAEnv
    >>> from torchrl.envs import SerialEnv
    >>> env = SerialEnv(2, lambda: CountingVLAEnv(lengths=(3,)))
    >>> eps = list(record_episodes(env, None, [2, 2], horizon=3))
    >>> [ep.batch_size[0] for _, ep in eps]  # 3 actions + the final frame
    [4, 4, 4, 4]
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from t3vf_rl import keys as K
from t3vf_rl.train.collect import EXPERT_ACTION_KEY, _flat, _text_of

__all__ = ["POLICY_ACTION_KEY", "EXPERT_EXECUTED_KEY", "DAggerPolicy", "record_episodes", "collect_onpolicy"]

logger = logging.getLogger(__name__)

#: The checkpoint's own action at a step (before the beta mix), written by :class:`DAggerPolicy`.
POLICY_ACTION_KEY = (K.T3VF_KEY, "policy_action")
#: True where the expert's action was executed (probability beta), written by :class:`DAggerPolicy`.
EXPERT_EXECUTED_KEY = (K.T3VF_KEY, "expert_executed")

#: Observation rows recorded per step (those present in the env's output).
OBS_KEYS: tuple = (K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY)


class DAggerPolicy(TensorDictModuleBase):
    """Run ``policy``, label with the expert, execute the expert with probability ``beta`` (per step and env).

    Writes ``"action"`` (executed), :data:`EXPERT_ACTION_KEY` (the label),
    :data:`POLICY_ACTION_KEY` and :data:`EXPERT_EXECUTED_KEY`.

    Args:
        env: the batched tabletop env the expert reads (a ``SerialEnv``, or a ``TransformedEnv`` of one).
        policy: writes ``"action"`` (``[N, A]``), e.g. :func:`~t3vf_rl.ttt.recipe.make_policy`.
        beta: probability of executing the expert's action at a step (0: pure on-policy).
        seed: seed of the beta draws.
        expert: ``env -> [N, A]`` expert actions (default :func:`~t3vf_rl.envs.expert_actions`).

    Examples:
        >>> from torchrl.envs import SerialEnv
        >>> from t3vf_rl.envs import TabletopEnv
        >>> env = SerialEnv(2, lambda: TabletopEnv("lift_red", seed=0))
        >>> zero = lambda td: td.set("action", torch.zeros(2, 4))
        >>> td = DAggerPolicy(env, zero, beta=1.0)(env.reset())
        >>> bool(td["t3vf", "expert_executed"].all()), torch.equal(td["action"], td["t3vf", "expert_action"])
        (True, True)
    """

    def __init__(self, env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], *, beta: float = 0.0,
                 seed: int = 0, expert: Callable[[EnvBase], torch.Tensor] | None = None):
        super().__init__()
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta={beta}; expected a probability in [0, 1]")
        self.env = [env]  # not a submodule
        self.policy = policy
        self.beta = float(beta)
        self.generator = torch.Generator().manual_seed(seed)
        if expert is None:
            from t3vf_rl.envs import expert_actions as expert
        self.expert = expert
        self.in_keys = []
        self.out_keys = [K.ACTION_KEY, EXPERT_ACTION_KEY, POLICY_ACTION_KEY, EXPERT_EXECUTED_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        label = self.expert(self.env[0])  # the true state *before* this step: the shift-aware label
        tensordict = self.policy(tensordict)
        own = tensordict.get(K.ACTION_KEY)
        label = label.to(own.dtype).reshape(own.shape)
        n = own.shape[0] if own.ndim > 1 else 1
        mix = (torch.rand(n, generator=self.generator) < self.beta).reshape(*own.shape[:-1])
        tensordict.set(POLICY_ACTION_KEY, own.clone())
        tensordict.set(K.ACTION_KEY, torch.where(mix[..., None], label, own))
        tensordict.set(EXPERT_ACTION_KEY, label)
        tensordict.set(EXPERT_EXECUTED_KEY, mix)
        return tensordict


def record_episodes(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    num_episodes: Sequence[int],
    *,
    horizon: int,
    fields: Mapping[str, Any] | None = None,
    max_steps: int = 1_000_000,
    on_step: Callable[[TensorDictBase], None] | None = None,
) -> Iterator[tuple[tuple[int, int, str], TensorDict]]:
    """Step ``env`` until sub-env ``i`` has finished ``num_episodes[i]`` episodes; yield each as it ends.

    The batched counterpart of :func:`~t3vf_rl.train.collect.rollout_episodes`
    with the same output (rows ``0..T-1``: ``o_t`` and the recorded actions,
    row ``T``: the final observation with ``has_action`` False), for any set of
    per-step action keys.

    Args:
        env: a batched env ``[N]`` (or an unbatched one) that resets its finished sub-envs itself.
        policy: writes the action (and the ``fields``' keys); ``None`` draws random actions from the spec.
        num_episodes: episodes to take from each sub-env (later ones are ignored).
        horizon: the longest episode, in actions (the buffers hold ``horizon + 1`` rows).
        fields: ``{stored name: key of the policy's output}`` recorded per action row
            (default ``{"action": "action"}``); ``"action"`` must be among them (the label).
        max_steps: safety bound on batched steps.
        on_step: called once per batched step with the stepped tensordict (its ``"next"`` holds the
            step's outputs), before the episodes that step ended are yielded (e.g.
            :class:`~t3vf_rl.train.adapting.AdaptingStep`).

    Yields:
        ``((env_index, episode_index_in_env, instruction), episode)``: ``episode`` a TensorDict
        ``[T + 1]`` with the observation keys present among image, state and instruction tokens,
        the fields, ``success``, ``step`` and ``has_action``.
    """
    fields = dict(fields or {"action": K.ACTION_KEY})
    if "action" not in fields:
        raise ValueError(f"fields={list(fields)} must store an 'action' (the label)")
    n = max(1, env.batch_size.numel())
    if len(num_episodes) != n:
        raise ValueError(f"num_episodes has {len(num_episodes)} entries for a batch of {n} envs")
    wanted = torch.as_tensor(list(num_episodes), dtype=torch.long)
    count = torch.zeros(n, dtype=torch.long)
    t = torch.zeros(n, dtype=torch.long)
    rows = torch.arange(n)
    td = env.reset()
    ft = _flat(td, n)
    texts = [_text_of(ft, i) for i in range(n)]
    obs_keys = [k for k in OBS_KEYS if k in ft.keys(include_nested=True)]
    buf: TensorDict | None = None
    for _ in range(max_steps):
        active = count < wanted
        if not bool(active.any()):
            return
        td = td.update(env.full_action_spec.rand()) if policy is None else policy(td)
        ft = _flat(td, n)
        if buf is None:  # laid out like the first step's tensors, [N, horizon + 1, ...]
            buf = _buffers(ft, obs_keys, fields, n, horizon + 1)
        if bool((t[active] >= horizon).any()):
            raise RuntimeError(f"record_episodes: an episode ran past horizon={horizon} actions")
        for k in obs_keys:
            buf[k][rows, t] = _obs(ft, k)
        for name, key in fields.items():
            buf[name][rows, t] = ft.get(key).reshape(n, *buf[name].shape[2:]).to(buf[name].dtype)
        td, root = env.step_and_maybe_reset(td)
        if on_step is not None:
            on_step(td)
        nxt = _flat(td.get("next"), n)
        done = nxt["done"].reshape(n)
        success = nxt.get(K.SUCCESS_KEY, torch.zeros(n, 1, dtype=torch.bool)).reshape(n)
        buf["success"][rows, t] = success
        ended = done & active
        for i in ended.nonzero().flatten().tolist():  # per finished episode, not per step
            yield (i, int(count[i]), texts[i]), _cut(buf, nxt, obs_keys, fields, i, int(t[i]), bool(success[i]))
        count += ended.long()
        t = torch.where(done, torch.zeros_like(t), t + active.long())
        td = root
        if bool(ended.any()):  # the sub-env was reset: read its new instruction
            fr = _flat(td, n)
            for i in ended.nonzero().flatten().tolist():
                texts[i] = _text_of(fr, i)
    raise RuntimeError(f"record_episodes: max_steps={max_steps} reached with episodes {count.tolist()} "
                       f"of {wanted.tolist()}")


def _obs(td: TensorDictBase, key: Any) -> torch.Tensor:
    value = td.get(key)
    return value.float() if key == K.STATE_KEY else value


def _buffers(ft: TensorDictBase, obs_keys: list, fields: dict[str, Any], n: int, rows: int) -> TensorDict:
    out: dict[Any, torch.Tensor] = {}
    for k in obs_keys:
        v = _obs(ft, k)
        out[k] = torch.zeros(n, rows, *v.shape[1:], dtype=v.dtype)
    for name, key in fields.items():
        v = ft.get(key)
        dtype = torch.bool if v.dtype == torch.bool else torch.float32
        shape = v.shape[1:] if v.ndim > 1 else ()
        out[name] = torch.zeros(n, rows, *shape, dtype=dtype)
    out["success"] = torch.zeros(n, rows, dtype=torch.bool)
    return TensorDict(out, batch_size=[n, rows])


def _cut(buf: TensorDict, nxt: TensorDictBase, obs_keys: list, fields: dict[str, Any], i: int, last: int,
         success: bool) -> TensorDict:
    """Episode ``[last + 2]`` of env ``i``: its action rows and the final observation from ``nxt``."""
    length = last + 1
    ep = buf[i, : length + 1].clone()
    for k in obs_keys:
        ep[k][length] = _obs(nxt, k)[i]
    for name in fields:
        ep[name][length] = 0
    ep["success"][length] = success
    ep["step"] = torch.arange(length + 1)
    ep["has_action"] = ep["step"] < length
    return ep


# ---------------------------------------------------------------------- the tabletop recipe
def collect_onpolicy(cfg: Any) -> dict[str, Any]:
    """Roll ``cfg.policy`` (a checkpoint) on ``cfg``'s episodes, label with the expert, write the dataset.

    ``cfg`` is a :class:`~t3vf_rl.train.collect.CollectConfig` with ``policy``
    set (``t3vf-rl collect --policy <checkpoint> --beta B``); the episodes are
    :func:`~t3vf_rl.train.collect.episode_specs` (train seeds and pools, the
    chosen ``dimensions``). Every episode is kept, failed ones included; the
    noise options (for expert demonstrations) are not used. Returns the meta.
    """
    from tensordict.nn import InteractionType, set_interaction_type
    from tqdm.auto import tqdm

    from t3vf_rl.envs import TASKS
    from t3vf_rl.modules.checkpoint import resolve_checkpoint
    from t3vf_rl.train.collect import (
        _jsonable,
        dimension_vocabulary,
        episode_info,
        episode_specs,
        split_over_envs,
        write_dataset,
    )
    from t3vf_rl.train.evaluate import policy_envs, tabletop_envs
    from t3vf_rl.ttt.recipe import make_policy

    torch.set_num_threads(1)
    model = _load_policy(cfg)
    specs = episode_specs(cfg)
    per_env = split_over_envs(specs, cfg.num_envs, cfg.episodes_per_task)
    adapting, ttt_settings = None, None
    if cfg.adapt:  # the loop of `eval --methods t3vf` (train.adapting)
        from t3vf_rl.train.adapting import adapting_rollout

        env, adapting, ttt_settings = adapting_rollout(
            model, tabletop_envs(per_env, image_size=cfg.image_size, pool="train"), cfg.policy,
            image_size=cfg.image_size)
    else:
        env = policy_envs(per_env, image_size=cfg.image_size, pool="train",
                          max_instruction_length=int(getattr(model.config, "max_instruction_length", 64)))
    policy = DAggerPolicy(env, make_policy(model), beta=cfg.beta, seed=cfg.seed)
    fields = {"action": EXPERT_ACTION_KEY, "executed_action": K.ACTION_KEY,
              "expert_executed": EXPERT_EXECUTED_KEY}
    horizon = max(TASKS[s.task].horizon for s in specs)
    bar = tqdm(total=len(specs), desc="collect[policy]", disable=not cfg.progress, dynamic_ncols=True)
    stats = {"success": 0, "episodes": 0}
    source = str(resolve_checkpoint(cfg.policy))

    def episodes() -> Iterator[tuple[Any, str, TensorDict]]:
        for (e, k, text), ep in record_episodes(env, policy, [len(p) for p in per_env], horizon=horizon,
                                                fields=fields, on_step=adapting):
            spec = per_env[e][k]
            ok = bool(ep["success"].any())
            stats["success"] += ok
            stats["episodes"] += 1
            bar.update(1)
            bar.set_postfix(success=f"{stats['success'] / stats['episodes']:.2f}")
            executed = ep["expert_executed"][ep["has_action"]]
            extra = {"pool": spec.pool or "train", "onpolicy": True,
                     "expert_fraction": round(float(executed.float().mean()), 4)}
            if adapting is not None:
                extra["ttt_updates"] = adapting.finished[e].updates
            yield episode_info(spec, extra), text, ep

    config = {**_jsonable(cfg), "kind": "onpolicy", "policy_dir": source}
    if ttt_settings is not None:
        config["ttt_settings"] = ttt_settings
    capacity = sum(TASKS[s.task].horizon + 1 for s in specs)
    try:
        with set_interaction_type(InteractionType.RANDOM), torch.no_grad():
            meta = write_dataset(cfg.output, episodes(), capacity=capacity, tasks=list(TASKS),
                                 dimensions=dimension_vocabulary(specs), config=config, keep_failures=True,
                                 overwrite=cfg.overwrite)
    finally:
        bar.close()
        if not env.is_closed:
            env.close()
    logger.info("on-policy success of %s: %d / %d", cfg.policy, stats["success"], stats["episodes"])
    return meta


def _load_policy(cfg: Any) -> Any:
    """``cfg.policy``'s model, ready to roll: one slot, eval mode, its K action samples seeded by ``cfg.seed``."""
    from t3vf_rl.modules.checkpoint import load_checkpoint

    model = load_checkpoint(cfg.policy)
    size = int(getattr(model.config, "image_size", cfg.image_size))
    if size != cfg.image_size:
        raise ValueError(f"image_size={cfg.image_size}, but the policy {cfg.policy!r} reads {size}x{size} images")
    model.set_num_slots(1)
    model.eval()
    model.generator = torch.Generator().manual_seed(cfg.seed)
    return model
