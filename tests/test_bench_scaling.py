"""``benchmarks/bench_scaling.py`` runs its whole grid and writes what docs/scale.md shows (no timing is asserted)."""

import json
from pathlib import Path

import pytest
from benchmark_loader import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_scaling")


def test_a_tiny_grid_writes_json_markdown_and_plot(tmp_path, bench, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "scaling"
    assert bench.main(["--envs", "1", "2", "--samples", "1", "--pairs", "2", "--sizes", "small",
                       "--repeats", "1", "--out", str(out)]) == 0
    result = json.loads(out.with_suffix(".json").read_text())
    assert [row["N"] for row in result["by_envs"]] == [1, 2]
    for row in result["by_envs"]:
        assert row["update_per_pair_ms"] == pytest.approx(row["update_ms"] / (4 * row["N"]))
        # the cost model: base pays no update, TTT (6.7 updates) more than T3VF (0.9)
        assert row["episode_base_ms"] < row["episode_t3vf_ms"] < row["episode_ttt_ms"]
    assert result["by_size"][0]["size"] == "small" and result["by_size"][0]["params_M"] < 1.84
    assert "| N envs |" in out.with_suffix(".md").read_text()
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"


def test_the_episode_cost_model(bench):
    assert bench.episode_cost(2.0, 16.0, 40.0, 8, steps=10, updates=1) == 45.0


def test_out_of_range_sizes_are_refused(bench, capsys):
    with pytest.raises(SystemExit) as err:
        bench.main(["--envs", "0"])
    assert err.value.code == 2 and "--envs: got [0]; expected integers in [1, 256]" in capsys.readouterr().err
