"""``benchmarks/adaptation_map.py``: cells from a results folder pair the right episodes, and the shipped table holds."""

import json
from pathlib import Path

import pytest
from benchmark_loader import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def amap():
    return load_benchmark("adaptation_map")


def _run(folder: Path, method: str, successes: dict[str, bool], base: dict[str, bool] | None = None) -> None:
    folder.mkdir(parents=True)
    rows = [{"method": method, "key": k, "dimension": "camera", "success": v} for k, v in successes.items()]
    rows += [{"method": "base", "key": k, "dimension": "camera", "success": v} for k, v in (base or {}).items()]
    (folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_results_folder_pairs_each_regime_with_the_base_of_the_never_run(tmp_path, amap, capsys):
    base = {"a": True, "b": True, "c": False, "d": False}
    _run(tmp_path / "camera-never", "t3vf", {"a": False, "b": False, "c": False, "d": False}, base)
    _run(tmp_path / "camera-d025", "t3vf", {"a": True, "b": True, "c": True, "d": False})
    _run(tmp_path / "camera-oracle", "oracle", {"a": True, "b": False, "c": True, "d": True}, base)
    assert amap.main(["--results", str(tmp_path), "--regimes", "never", "d025"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| camera")]
    assert len(rows) == 2
    assert "| continual: never (paper's rule) | 4 | 50.0 | 0.0 | -50.0" in rows[0] and "+0 / −2" in rows[0]
    assert "| continual: deferred 0.25 | 4 | 50.0 | 75.0 | +25.0" in rows[1] and "+1 / −0" in rows[1]
    assert rows[1].endswith("+2 / −1 (p=1) |")  # the oracle's star: base vs oracle of camera-oracle


def test_no_cell_or_no_folder_is_an_error(tmp_path, amap, capsys):
    with pytest.raises(SystemExit) as err:
        amap.main(["--results", str(tmp_path)])
    assert err.value.code == 2 and "no cell: give --cell or --results" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        amap.main(["--results", str(tmp_path / "missing")])
    assert err.value.code == 2 and "--results: got" in capsys.readouterr().err
    _run(tmp_path / "camera-d025", "t3vf", {"a": True})
    with pytest.raises(SystemExit, match="has camera-\\* runs but no camera-never run"):
        amap.main(["--results", str(tmp_path)])


def test_shipped_continual_results_hold_the_documented_numbers(amap, capsys):
    """docs/adaptation.md section 7 quotes these cells; they are recomputed from the shipped episodes."""
    assert amap.main(["--results", str(ROOT / "docs" / "results" / "continual"), "--regimes", "never", "d025"]) == 0
    out = capsys.readouterr().out
    assert "| light | continual: never (paper's rule) | 48 | 39.6 | 2.1 | -37.5" in out
    assert "| camera | continual: deferred 0.25 | 48 | 18.8 | 18.8 | +0.0" in out


def test_section10_map_script_recomputes_the_documented_cells(tmp_path):
    """docs/adaptation.md section 10 quotes these cells; scripts/adaptation_map_onestep.sh rebuilds them."""
    import os
    import subprocess
    import sys

    pytest.importorskip("matplotlib")
    env = {**os.environ, "PYTHON": sys.executable, "OUT": str(tmp_path / "map.png")}
    out = subprocess.run(["bash", str(ROOT / "scripts" / "adaptation_map_onestep.sh")], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout
    assert "| rotation | held-out | 160 | 28.7 | 40.6 | +11.9" in out
    assert "| latency | continual: deferred | 48 | 47.9 | 72.9 | +25.0" in out
    assert "| camera | held-out | 64 | 67.2 | 32.8 | -34.4" in out
    assert (tmp_path / "map.png").stat().st_size > 0
