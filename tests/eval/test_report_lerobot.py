"""eval_info.json carries lerobot-eval's own keys beside ours."""

import json

from t3vf_rl.eval.report import eval_info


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
    assert info["overall"] == {"avg_sum_reward": 0.75, "avg_max_reward": 0.75, "pc_success": 75.0,
                               "n_episodes": 4, "eval_s": 6.0, "eval_ep_s": 1.5, "video_paths": []}
    assert info["per_group"]["camera"]["pc_success"] == 100.0 and info["per_group"]["robot"]["pc_success"] == 50.0
    tasks = {(t["task_group"], t["task"]): t["metrics"]["successes"] for t in info["per_task"]}
    assert tasks == {("camera", "a"): [True], ("camera", "b"): [True], ("robot", "a"): [False], ("robot", "b"): [True]}
    ep = [e for e in info["per_episode"] if e["method"] == "base"]
    assert [(e["episode_ix"], e["success"], e["seed"], e["sum_reward"], e["max_reward"]) for e in ep] == [
        (0, True, 10, 1.0, 1.0), (1, False, 11, 0.0, 0.0), (2, False, 12, 0.0, 0.0), (3, False, 13, 0.0, 0.0)]
    base = info["lerobot_per_method"]["base"]
    assert base["aggregated"]["pc_success"] == 25.0 and len(base["per_episode"]) == 4
