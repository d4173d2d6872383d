"""Refuse non-finite observations and actions on the env, with the env index and the key."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl._finite import NonFiniteError, bad_rows, episode_id_at, first_bad, magnitudes

__all__ = ["FiniteCheck", "NonFiniteError"]


class FiniteCheck(Transform):
    """Raise :class:`NonFiniteError` for a NaN/inf observation or action, before anyone uses it.

    A NaN or inf in an observation (a state, a float image), or a finite but
    absurd one (a state of 1e30) that drives the policy to a NaN action, would
    otherwise reach the policy or the simulator, which fail (or worse, carry on)
    far from the cause. This transform checks the float observations of every
    reset and step, before the transforms after it (the gate, the pairing)
    store them, and, in the inverse pass, the action right before the base env
    steps it. The error names the env (batch row), its episode id and the key;
    for an action from finite observations it adds the observations'
    magnitudes. Place it first in the ``Compose`` (nearest the base env);
    :func:`~t3vf_rl.ttt.recipe.make_t3vf_env` does (``check_finite=False`` opts
    out, as does leaving it out of a hand-built ``Compose``).

    Not in the paper: T3VF assumes finite inputs. We chose an error over
    holding the last action: a silently held action changes the episode's
    outcome, and a success rate built on such episodes would not be the policy's.

    Costs one ``isfinite`` reduction per float key and one host sync per
    check (one after the step, one before it). Integer and bool entries are
    finite by construction and not checked. Values are never modified.

    Args:
        observation_keys: float keys to check after each reset/step; ``None`` (default): every
            float leaf of the env's observation spec (of the step's output when used without an env).
        action_keys: keys checked before each step; ``None`` (default): the env's action keys
            (``"action"`` without an env).
        episode_id_key: the per-env episode id reported in the error.

    Examples:
        >>> import torch
        >>> from torchrl.envs import SerialEnv, TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(SerialEnv(2, ToyVLAEnv), FiniteCheck())
        >>> td = env.rand_action(env.reset())
        >>> td["action"][1, 0] = float("nan")
        >>> env.step(td)
        Traceback (most recent call last):
        ...
        t3vf_rl._finite.NonFiniteError: env 1 (episode id -1): the policy's action 'action' is non-finite ...
    """

    def __init__(self, observation_keys: Sequence[NestedKey] | None = None,
                 action_keys: Sequence[NestedKey] | None = None,
                 episode_id_key: NestedKey = K.EPISODE_ID_KEY):
        super().__init__(in_keys=[], out_keys=[])
        self._observation_keys = None if observation_keys is None else list(observation_keys)
        self._action_keys = None if action_keys is None else list(action_keys)
        self.episode_id_key = episode_id_key

    # -- which keys ------------------------------------------------------------------------
    def _obs_keys(self, td: TensorDictBase) -> list[NestedKey]:
        if self._observation_keys is not None:
            return self._observation_keys
        parent = self.parent
        if parent is None:  # standalone: every float leaf of the data (not cached: the data may change)
            return [k for k, v in td.items(True, True) if isinstance(v, torch.Tensor) and v.is_floating_point()]
        # resolved once: building the parent env again on every step would cost more than the check
        spec = parent.full_observation_spec
        self._observation_keys = [k for k, s in spec.items(True, True)
                                  if isinstance(s.dtype, torch.dtype) and s.dtype.is_floating_point]
        return self._observation_keys

    def _act_keys(self) -> list[NestedKey]:
        if self._action_keys is not None:
            return self._action_keys
        parent = self.parent
        if parent is None:
            return [K.ACTION_KEY]
        self._action_keys = list(parent.action_keys)
        return self._action_keys

    # -- the checks --------------------------------------------------------------------------
    def _check_observations(self, td: TensorDictBase, when: str) -> TensorDictBase:
        n = max(1, td.batch_size.numel())
        checks = [(k, b) for k in self._obs_keys(td) if (b := bad_rows(td.get(k, None), n)) is not None]
        found = first_bad(checks)
        if found is not None:
            env, key = int(found[0][0]), found[1]
            self._raise(td, env, n, key, f"non-finite observation {key!r} (NaN or inf) from the env at {when}; "
                                         "stopped before the policy read it")
        return td

    def _check_actions(self, td: TensorDictBase) -> TensorDictBase:
        n = max(1, td.batch_size.numel())
        checks = [(k, b) for k in self._act_keys() if (b := bad_rows(td.get(k, None), n)) is not None]
        found = first_bad(checks)
        if found is not None:
            env, key = int(found[0][0]), found[1]
            obs = {k: td.get(k, None) for k in self._obs_keys(td) if k not in self._act_keys()}
            self._raise(td, env, n, key, f"the policy's action {key!r} is non-finite (observations: "
                                         f"{magnitudes(obs, env, n)}); stopped before the action reached the env")
        return td

    def _raise(self, td: TensorDictBase, env: int, n: int, key: NestedKey, what: str) -> None:
        episode_id = episode_id_at(td, env, n, self.episode_id_key)
        raise NonFiniteError(f"env {env} (episode id {episode_id}): {what}", env=env, episode_id=episode_id,
                             key=key)

    # -- the transform's hooks ----------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._check_observations(next_tensordict, "a step")

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._check_observations(tensordict_reset, "a reset")

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._check_actions(tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Check a tensordict outside an env (observations, then the action if present)."""
        return self._check_actions(self._check_observations(tensordict, "a forward"))
