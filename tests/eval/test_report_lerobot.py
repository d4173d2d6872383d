"""eval_info.json carries lerobot-eval's own keys beside ours (LeRobot 0.6's layout and 0.7's success summary)."""

import json
import math

from t3vf_rl.eval.report import LEROBOT_07_KEYS, eval_info, lerobot_view


def _records():
    out = []
    for m, wins in (("base", (1, 0, 0, 0)), ("t3vf", (1, 1, 0, 1))):
        for i, w in enumerate(wins):
            out.append({"method": m, "key": f"k{i}", "task": "ab"[i % 2], "dimension": ("camera", "robot")[i // 2],
                        "level": 1, "seed": 10 + i, "index": i, "success": bool(w), "wall_time": 1.5, "steps": 9})
    return out


def test_lerobot_keys_beside_ours():
    info = json.loads(json.dumps(eval_info(_records())))  # JSON-serialisable as written
    assert info["lerobot_method"] == "t3vf"
    agg = info["aggregated"]
    assert agg["pc_success"] == 75.0 and agg["avg_sum_reward"] == 0.75 and agg["avg_max_reward"] == 0.75
    assert agg["eval_s"] == 6.0 and agg["eval_ep_s"] == 1.5
    assert {"overall", "per_dimension"} <= set(agg["base"]) and agg["base"]["overall"]["n"] == 4  # ours
    ci95 = info["overall"].pop("pc_success_ci95")
    assert info["overall"] == {"avg_sum_reward": 0.75, "avg_max_reward": 0.75, "pc_success": 75.0,
                               "n_episodes": 4, "n_success": 3, "eval_s": 6.0, "eval_ep_s": 1.5, "video_paths": []}
    assert [round(b, 2) for b in ci95] == [30.06, 95.44]  # Wilson 3/4, in percent
    assert info["per_group"]["camera"]["pc_success"] == 100.0 and info["per_group"]["robot"]["pc_success"] == 50.0
    tasks = {(t["task_group"], t["task"]): t["metrics"]["successes"] for t in info["per_task"]}
    assert tasks == {("camera", "a"): [True], ("camera", "b"): [True], ("robot", "a"): [False], ("robot", "b"): [True]}
    ep = [e for e in info["per_episode"] if e["method"] == "base"]
    assert [(e["episode_ix"], e["success"], e["seed"], e["sum_reward"], e["max_reward"]) for e in ep] == [
        (0, True, 10, 1.0, 1.0), (1, False, 11, 0.0, 0.0), (2, False, 12, 0.0, 0.0), (3, False, 13, 0.0, 0.0)]
    base = info["lerobot_per_method"]["base"]
    assert base["aggregated"]["pc_success"] == 25.0 and len(base["per_episode"]) == 4


def test_lerobot_07_success_summary_per_group_and_overall():
    """LeRobot 0.7 adds n_episodes, n_success and pc_success_ci95 (Wilson 95%, percent) per group and overall."""
    info = json.loads(json.dumps(eval_info(_records())))
    for block in (info["overall"], *info["per_group"].values(), *info["lerobot_per_method"]["base"]["per_group"].values()):
        assert set(LEROBOT_07_KEYS) <= set(block)
        low, high = block["pc_success_ci95"]
        assert 0.0 <= low <= block["pc_success"] <= high <= 100.0
        assert block["n_success"] == round(block["pc_success"] * block["n_episodes"] / 100)
    assert info["per_group"]["robot"]["n_success"] == 1 and info["per_group"]["robot"]["n_episodes"] == 2
    assert info["lerobot_per_method"]["base"]["overall"]["n_success"] == 1
    # LeRobot's own documented example: wilson_interval(9, 10) = (0.596, 0.982)
    nine = [{"method": "t3vf", "key": str(i), "task": "t", "dimension": "light", "seed": i, "index": i,
             "success": i < 9, "wall_time": 1.0} for i in range(10)]
    assert [round(b / 100, 3) for b in lerobot_view(nine, "t3vf")["overall"]["pc_success_ci95"]] == [0.596, 0.982]
    empty = lerobot_view([], "t3vf")["overall"]  # no episodes: NaN bounds, as LeRobot's success_summary
    assert empty["n_episodes"] == 0 and empty["n_success"] == 0 and all(map(math.isnan, empty["pc_success_ci95"]))
