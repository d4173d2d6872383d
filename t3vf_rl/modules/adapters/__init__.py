"""Adapters that put third-party VF-VLAs behind the backbone contract (:mod:`t3vf_rl.modules.contract`).

* :class:`MantisAdapter` — Mantis-class models (queries as embedding-table rows,
  a diffusion/flow action head with internal noise, a flow-matching foresight loss).
"""

from t3vf_rl.modules.adapters.mantis import MantisAdapter, MantisLike

__all__ = ["MantisAdapter", "MantisLike"]
