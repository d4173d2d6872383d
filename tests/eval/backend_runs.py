"""What the env-backend tests share: a short tabletop eval and the per-episode fields compared across backends."""

from mocks import TinyBackbone

from t3vf_rl.eval.config import EvalConfig
from t3vf_rl.eval.runner import RecordStore, TabletopSuite, evaluate

#: The per-episode results two backends must agree on.
FIELDS = ("success", "steps", "updates", "accept_rate", "env")


def run_eval(tmp_path, name, eps, **kw) -> dict:
    """``eps`` evaluated with ``kw`` (EvalConfig fields); the records by episode key."""
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, batch_size=2, **kw).validate()
    store = RecordStore(tmp_path / f"{name}.jsonl")
    # a tabletop-shaped tiny backbone (4-D state and action, any image size): the full T3VF transforms
    backbone = TinyBackbone(num_slots=1, num_samples=5, action_dim=4, state_dim=4, seed=0)
    evaluate(cfg, eps, suite=TabletopSuite(), backbone=backbone, store=store)
    return store.records


def lift_red_episodes() -> list:
    """Four short episodes (lift_red: horizon 40) over several perturbations, a layout one among them."""
    eps = [e for e in TabletopSuite().episodes("eval") if e.task == "lift_red"]
    return [next(e for e in eps if e.dimension == d) for d in ("camera", "noise", "layout", "light")]
