"""Smoke test of ``python -m patchwrap.evals.bench --quick``: it runs, writes its JSON atomically with positive finite
timings, and reports MONAI's absence instead of crashing. No timing assertions: speed goals live in the benchmark."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest

from patchwrap.evals import bench

HAVE_MONAI = importlib.util.find_spec("monai") is not None


@pytest.fixture(autouse=True, scope="module")
def _keep_threads():
    """bench.main sets torch's thread count (--threads 1): give the rest of the suite its own back."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _check_stats(stats: dict, variants) -> None:
    for v in variants:
        s = stats[v]
        for key in ("median_ms", "q1_ms", "q3_ms", "min_ms", "max_ms", "ms_per_input_mpx", "ms_per_image_mpx",
                    "first_call_ms"):
            assert _finite_positive(s[key]), (v, key, s[key])
        assert s["windows"] >= 1


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    assert bench.main(["--quick", "--sections", "pipeline,align,planning,sizes", "--out", str(out)]) == 0
    return out, json.loads(out.read_text())


def test_quick_run_writes_json(quick_run, capsys):
    out, data = quick_run
    assert not list(out.parent.glob("*.tmp")), "the temporary file was replaced, not left behind"
    assert set(data["sections"]) == {"pipeline", "align", "planning", "sizes"}
    machine = data["machine"]
    for key in ("platform", "cpu", "cores", "torch", "torch_threads", "load_start", "load_end"):
        assert key in machine
    assert data["monai_missing"] is (not HAVE_MONAI)
    variants = ("crop", "warp", "monai") if HAVE_MONAI else ("crop", "warp")

    pipeline = data["sections"]["pipeline"]
    assert [r["case"] for r in pipeline["results"]] == ["kitti", "96x240"]
    for res in pipeline["results"]:
        _check_stats(res["stats"], variants)
        if HAVE_MONAI:
            assert _finite_positive(res["ratios"]["crop_over_monai"])
            assert _finite_positive(res["ratios"]["warp_over_monai_per_input_px"])
            m = res["info"]["monai"]
            # MONAI's grid matches the crop's window count (offsets may differ by a pixel)
            assert m["same_count"] and m["windows"] == res["stats"]["crop"]["windows"]
        else:
            assert "monai" not in res["stats"]
            assert res["ratios"]["crop_over_monai"] is None
            assert "not installed" in res["info"]["monai"]["skipped"]

    sizes = data["sections"]["sizes"]
    assert len(sizes["results"]) == 2
    for res in sizes["results"]:
        _check_stats(res["stats"], variants)
        assert res["rows"] >= 1
    assert sizes["results"][0]["memory"] == {}  # --quick skips the peak-RSS children (test_child_measures_memory)
    assert _finite_positive(sizes["flatness"]["warp"])

    align = data["sections"]["align"]
    for model in ("network", "zero"):
        stats = align[model]["stats"]
        for variant in ("predict none", "predict overlap", "predict anchor", "align step", "align step (anchor)"):
            assert _finite_positive(stats[variant]["median_ms"]), (model, variant)
        assert set(align[model]["overhead"]) == {"overlap", "anchor", "step", "step_anchor"}
        assert align[model]["pairs"] >= 1

    planning = data["sections"]["planning"]["cases"]
    assert len(planning) >= 2
    for case in planning:
        assert _finite_positive(case["median_ms"]) and case["n"] == 1


def test_monai_absence_is_reported(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "load_monai", lambda: (None, None))
    out = tmp_path / "bench.json"
    assert bench.main(["--quick", "--sections", "pipeline", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["monai_missing"] is True and data["machine"]["monai"] is None
    for res in data["sections"]["pipeline"]["results"]:
        assert set(res["stats"]) == {"crop", "warp"}
        assert "not installed" in res["info"]["monai"]["skipped"]
    assert "MONAI is not installed" in capsys.readouterr().out


def test_child_measures_memory(capsys):
    # what a --child process does, in this process (a spawn would pay the imports again)
    spec = {"size": list(bench.QUICK_SIZES[0]), "variant": "warp", "quick": True, "threads": 1}
    assert bench.main(["--child", json.dumps(spec)]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith(bench.CHILD_TAG)][-1]
    memory = json.loads(line[len(bench.CHILD_TAG):])
    assert "error" not in memory, memory
    assert memory["cold_mb"] is not None and memory["cold_mb"] >= 0
    assert _finite_positive(memory["cold_s"]) and _finite_positive(memory["warm_s"])


def test_bad_section_is_refused():
    with pytest.raises(SystemExit):
        bench.parse_args(["--sections", "pipeline,nope"])


def test_matched_overlap_gives_the_window_count():
    # MONAI's interval is int(roi * (1 - overlap)): 4 windows of 448 over 1242 need an interval of 265
    o = bench.matched_overlap(1242, 448, [0, 265, 529, 794])
    assert int(448 * (1 - o)) == 265
    assert int(448 * (1 - 0.4085)) == 264  # the overlap: 5 windows (0, 264, 528, 792, 794)
    assert bench.matched_overlap(375, 375, [0]) == 0.0
    assert bench.rows_for(375, 288) == 2 and bench.rows_for(288, 288) == 1
