"""Non-finite observations and actions: a named error before the action reaches the env.

A NaN or inf in an observation (the state, a float image), or a finite but
absurd one (a state of 1e30) that drives the policy to a NaN action, would
otherwise reach the simulator, which refuses it deep inside its step with no
hint of where it came from. :class:`FiniteGuard` wraps the evaluation policy:
after every policy call it checks, in one reduction over the batch, that the
float observations and the action are finite; if not, it raises
:class:`NonFiniteError` naming the env, its episode id and the first
non-finite key. The evaluation runner adds the episode key; ``t3vf-rl eval``
reports it as a user error (exit code 2), and the episodes finished before it
stay in ``episodes.jsonl``.

We chose the error over "hold the last action and count it": a silently held
action changes the episode's outcome, and a success rate built on such
episodes would not be the policy's.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from t3vf_rl import keys as K

__all__ = ["FiniteGuard", "NonFiniteError"]


class NonFiniteError(RuntimeError):
    """An observation or the policy's action is NaN/inf (raised before the action is executed).

    Attributes:
        env: index of the env in the batch.
        episode_id: the env's episode id (``EPISODE_ID_KEY``), ``-1`` if it reports none.
        key: the first non-finite key.
    """

    def __init__(self, message: str, *, env: int, episode_id: int, key: NestedKey):
        super().__init__(message)
        self.env = env
        self.episode_id = episode_id
        self.key = key

    def __reduce__(self):  # picklable (keyword-only fields): it crosses from a Ray worker to the driver
        return _rebuild_non_finite, (str(self), self.env, self.episode_id, self.key)


def _rebuild_non_finite(message: str, env: int, episode_id: int, key: NestedKey) -> NonFiniteError:
    return NonFiniteError(message, env=env, episode_id=episode_id, key=key)


class FiniteGuard(TensorDictModuleBase):
    """Run ``policy``, then refuse non-finite float observations or actions with :class:`NonFiniteError`.

    Costs one ``isfinite`` reduction and one host sync per step.

    Args:
        policy: the policy (a ``TensorDictModuleBase``).
        observation_keys: float observations to check (other dtypes are finite by construction).
        action_key: the action the env will execute.
        episode_id_key: the per-env episode id (reported in the error).

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda s: s * 2, in_keys=[K.STATE_KEY], out_keys=[K.ACTION_KEY])
        >>> guard = FiniteGuard(policy)
        >>> td = TensorDict({K.STATE_KEY: torch.tensor([[0.0, 1.0], [float("nan"), 0.0]])}, [2])
        >>> guard(td)
        Traceback (most recent call last):
        ...
        t3vf_rl.eval.guard.NonFiniteError: env 1 (episode id -1): non-finite observation ('observation', 'state') ...
    """

    def __init__(self, policy: TensorDictModuleBase,
                 observation_keys: tuple[NestedKey, ...] = (K.STATE_KEY, K.IMAGE_KEY),
                 action_key: NestedKey = K.ACTION_KEY, episode_id_key: NestedKey = K.EPISODE_ID_KEY):
        super().__init__()
        self.policy = policy
        self.observation_keys = tuple(observation_keys)
        self.action_key = action_key
        self.episode_id_key = episode_id_key
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def _bad(self, td: TensorDictBase, key: NestedKey, n: int) -> torch.Tensor | None:
        value = td.get(key, None)
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            return None
        return ~torch.isfinite(value.reshape(n, -1)).all(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # observations first: a policy may overwrite nothing, but we report the cause, not the symptom
        n = max(1, tensordict.batch_size.numel())
        obs_bad = [(k, self._bad(tensordict, k, n)) for k in self.observation_keys]
        out = self.policy(tensordict)
        checks = [(k, b) for k, b in obs_bad if b is not None]
        act_bad = self._bad(out, self.action_key, n)
        if act_bad is not None:
            checks.append((self.action_key, act_bad))
        if not checks:
            return out
        any_bad = torch.stack([b for _, b in checks]).any(0)  # [N]
        if bool(any_bad.any()):  # the one host sync per step
            self._raise(out, checks, any_bad, n)
        return out

    def _raise(self, td: TensorDictBase, checks, any_bad: torch.Tensor, n: int) -> None:
        env = int(any_bad.nonzero()[0, 0])
        ids = td.get(self.episode_id_key, None)
        episode_id = int(ids.reshape(n)[env]) if isinstance(ids, torch.Tensor) else -1
        key = next(k for k, bad in checks if bool(bad[env]))
        if key == self.action_key:
            sizes = []
            for k in self.observation_keys:
                v = td.get(k, None)
                if isinstance(v, torch.Tensor) and v.is_floating_point():
                    sizes.append(f"{k} max |x| = {float(v.reshape(n, -1)[env].abs().max()):.3g}")
            what = (f"the policy's action {key} is non-finite from finite observations "
                    f"({'; '.join(sizes) or 'no float observation'}): out of range for the model?")
        else:
            what = f"non-finite observation {key} (NaN or inf) from the env"
        raise NonFiniteError(f"env {env} (episode id {episode_id}): {what}; stopped before the action "
                             "reached the env", env=env, episode_id=episode_id, key=key)
