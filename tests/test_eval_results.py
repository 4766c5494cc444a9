"""Result records, seeds with spread, comparison marks and the BOP CSV round trip."""

from __future__ import annotations

import json
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_eval_protocol import SMALL, coloured_box

from unpose_core.eval.bench import main
from unpose_core.eval.bop_csv import (
    BopCsvError,
    BopEstimate,
    estimates_by_variant,
    read_bop_csv,
    variant_path,
    write_bop_csv,
)
from unpose_core.eval.compare import comparison_table, load_results
from unpose_core.eval.compare import main as compare_main
from unpose_core.eval.metrics import ReconstructionScore
from unpose_core.eval.report import Spread, cell, summary_table
from unpose_core.eval.results import (
    BenchResults,
    FrameResult,
    PoseErrors,
    RunResult,
    RunSummary,
    SymmetryReport,
)
from unpose_core.sim.sequence import SequenceConfig, write_sequence

if TYPE_CHECKING:
    from pathlib import Path


def _pose(rng: np.random.Generator) -> tuple[tuple[float, ...], ...]:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.7]
    return tuple(tuple(float(x) for x in row) for row in T)


def _run(object_id: int, seed: int, add_auc: float, *, views: int = 8, frames: int = 3) -> RunResult:
    rng = np.random.default_rng(object_id * 100 + seed)
    errs = PoseErrors(0.004, 0.002, 0.004, 3.0, 1.5)
    fr = tuple(FrameResult(10 + k, 0.25 + 0.01 * k, 0.8, errs if k else PoseErrors.failure(),
                           None if k == 0 else _pose(rng), 0.5 + k) for k in range(frames))
    return RunResult("000002", object_id, views, "estimated", "per-frame", seed, (1, 5), (),
                     ReconstructionScore(2.0, 3.0, 2.5, 90.0, 80.0, 84.7, 5.0), 1000, 12.0, 0, fr,
                     RunSummary(add_auc, 80.0, 70.0, frames, 1, 250.0, 270.0))


def _results(method: str, aucs: dict[int, list[float]], seeds: tuple[int, ...] = (0, 1, 2)) -> BenchResults:
    runs = tuple(_run(oid, s, vals[k]) for oid, vals in aucs.items() for k, s in enumerate(seeds))
    return BenchResults(method, "data/lmo", "per-frame", seeds, (), {}, 10.0, 5.0, 99.0, runs)


def test_results_round_trip_through_json() -> None:
    res = _results("unpose", {1: [50.0, 52.0, 54.0]})
    res = replace(res, runs=(replace(res.runs[0], symmetry=SymmetryReport("discrete", 1, "discrete", 1, 2.5)),
                             *res.runs[1:]))
    back = BenchResults.from_json(json.loads(json.dumps(res.to_json(), allow_nan=True)))
    assert back == res
    frame = res.to_json()["runs"][0]["frames"][1]  # type: ignore[index]
    assert {"im_id", "seconds", "add", "adds", "add_s", "T_est", "score"} <= set(frame)  # flat, readable


def test_cells_show_mean_and_min_max_over_seeds() -> None:
    # seed means over objects: (40+60)/2=50, (44+60)/2=52, (48+66)/2=57
    res = _results("unpose", {1: [40.0, 44.0, 48.0], 11: [60.0, 60.0, 66.0]})
    c = cell(res.runs, "add_auc")
    assert (c.mean, c.low, c.high, c.seeds) == (pytest.approx(53.0), 50.0, 57.0, 3)
    assert str(c) == "53.0 [50.0, 57.0]"
    assert str(Spread.of([61.25])) == "61.2"
    table = summary_table(res)
    assert "| unpose | per-frame | estimated | 8 | 53.0 [50.0, 57.0] |" in table


def test_comparison_marks_differences_smaller_than_the_spread() -> None:
    base = _results("baseline", {1: [40.0, 42.0, 44.0]})  # 42 [40, 44]
    close = _results("unpose", {1: [43.0, 44.0, 48.0]})  # 45 [43, 48]: +3 < range 5
    far = _results("unpose-no-prior", {1: [60.0, 61.0, 62.0]})  # 61: +19 > range 4
    table = comparison_table([base, close, far])
    row = next(line for line in table.splitlines() if "| ADD AUC |" in line)
    assert "| 42.0 [40.0, 44.0] | 45.0 [43.0, 48.0] | 61.0 [60.0, 62.0] | +3.0 ~ | +19.0 |" in row
    single = comparison_table([_results("a", {1: [40.0]}, (0,)), _results("b", {1: [41.0]}, (0,))])
    assert "+1.0 |" in single and "~ |" not in single and "no spread measured" in single


def test_bop_csv_round_trips_through_our_reader(tmp_path: Path) -> None:
    res = _results("unpose", {1: [50.0], 11: [60.0]}, seeds=(0,))
    variants = estimates_by_variant(res)
    assert list(variants) == ["estimated-n8-seed0"]
    estimates = variants["estimated-n8-seed0"]
    assert len(estimates) == 2 * 2  # 2 objects x 2 frames with an estimate; the failed frame has no line
    path = tmp_path / "unpose_lmo-test.csv"
    assert write_bop_csv(path, estimates) == 4
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert len(fields) == 7 and len(fields[4].split()) == 9 and len(fields[5].split()) == 3
    back = read_bop_csv(path)
    assert [(e.scene_id, e.im_id, e.obj_id) for e in back] == [(2, 11, 1), (2, 11, 11), (2, 12, 1), (2, 12, 11)]
    by_key = {(r.object_id, f.im_id): f for r in res.runs for f in r.frames}
    for e in back:
        fr = by_key[(e.obj_id, e.im_id)]
        T = fr.T_camera_object
        assert T is not None
        np.testing.assert_allclose(e.R, T[:3, :3], atol=1e-8)
        np.testing.assert_allclose(e.t_mm, T[:3, 3] * 1e3, atol=1e-5)  # millimetres
        np.testing.assert_allclose(e.T_camera_object, T, atol=1e-8)
        assert e.score == pytest.approx(fr.score)
        assert e.time_s == pytest.approx(2 * fr.seconds, abs=1e-6)  # both objects' time, same on each line
    assert variant_path(path, "known-n8-seed1", only=False).name == "unpose-known-n8-seed1_lmo-test.csv"
    assert variant_path(path, "known-n8-seed1", only=True) == path


def test_bop_reader_accepts_minus_one_time_and_rejects_malformed_files(tmp_path: Path) -> None:
    path = tmp_path / "x_lmo-test.csv"
    write_bop_csv(path, [BopEstimate(2, 3, 1, 0.9, np.eye(3), np.array([1.0, 2.0, 700.0]), -1.0)])
    assert read_bop_csv(path)[0].time_s == -1.0
    bad = tmp_path / "bad.csv"
    bad.write_text("scene,im,obj\n")
    with pytest.raises(BopCsvError, match="first line must be scene_id,im_id,obj_id,score,R,t,time"):
        read_bop_csv(bad)
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n2,3,1,0.9,1 0 0 0 1 0 0 0,0 0 700,0.1\n")
    with pytest.raises(BopCsvError, match=r"bad\.csv:2: R needs 9 values and t 3, got 8 and 3"):
        read_bop_csv(bad)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("syn_results")
    write_sequence(SequenceConfig(coloured_box(root / "box.ply"), n_frames=8, intrinsics=SMALL, seed=3),
                   root / "data", progress=False)
    return root / "data"


def test_bench_cli_runs_seeds_and_writes_bop_files_and_a_comparison(synthetic: Path, tmp_path: Path) -> None:
    out = tmp_path / "b"
    assert main(["--dataset", str(synthetic), "--views", "1", "--settings", "known", "--seeds", "0", "1",
                 "--max-test-frames", "3", "--out", str(out), "--bop-csv", str(tmp_path / "baseline_syn-test.csv")]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["estimation"] == "per-frame" and doc["seeds"] == [0, 1]
    assert sorted(r["seed"] for r in doc["runs"]) == [0, 1]
    md = (out / "results.md").read_text()
    assert "Seeds 0 1: each cell is the mean [min, max] over seeds." in md
    assert "## Symmetry (detected on the reconstruction)" in md and "## Reference poses" in md
    assert all(r["symmetry"]["ground_truth"] == "none" for r in doc["runs"])  # the synthetic box has none listed
    files = sorted(p.name for p in tmp_path.glob("*.csv"))
    assert files == ["baseline-known-n1-seed0_syn-test.csv", "baseline-known-n1-seed1_syn-test.csv"]
    assert len(read_bop_csv(tmp_path / files[0])) == 3
    one = tmp_path / "one"
    assert main(["--dataset", str(synthetic), "--views", "1", "--settings", "known", "--seed", "4",
                 "--estimation", "tracking", "--max-test-frames", "2", "--out", str(one)]) == 0
    alias = load_results(one)
    assert alias.seeds == (4,) and alias.estimation == "tracking" and alias.runs[0].seed == 4
    assert compare_main([str(out), str(one), "--out", str(tmp_path / "cmp.md")]) == 0
    assert "| per-frame | known | 1 | ADD AUC |" in (tmp_path / "cmp.md").read_text()
    assert compare_main([str(tmp_path / "nothing")]) == 2


def test_parts_run_per_object_merge_into_the_document_of_one_run(tmp_path: Path) -> None:
    from unpose_core.eval.errors import EvalError  # noqa: PLC0415
    from unpose_core.eval.merge import merge_results  # noqa: PLC0415

    whole = _results("unpose", {1: [40.0, 44.0, 48.0], 11: [60.0, 60.0, 66.0]})
    ape = _results("unpose", {1: [40.0, 44.0, 48.0]})
    glue = _results("unpose", {11: [60.0, 60.0, 66.0]})
    merged = merge_results([ape, glue])
    assert merged.runs == whole.runs
    assert merged.wall_seconds == pytest.approx(2 * 99.0)
    assert summary_table(merged).split("\n")[2:] == summary_table(whole).split("\n")[2:]
    by_seed = merge_results([_results("unpose", {1: [40.0]}, (0,)), _results("unpose", {1: [44.0]}, (1,))])
    assert by_seed.seeds == (0, 1)
    with pytest.raises(EvalError, match="appears in more than one part"):
        merge_results([ape, ape])
    with pytest.raises(EvalError, match="differ in method"):
        merge_results([ape, _results("baseline", {11: [1.0, 2.0, 3.0]})])
    with pytest.raises(EvalError, match="nothing to merge"):
        merge_results([])


def test_merge_cli_writes_the_joined_results_and_refuses_clashing_parts(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    from unpose_core.eval.merge import main as merge_main  # noqa: PLC0415

    for name, res in (("ape", _results("unpose", {1: [40.0, 44.0, 48.0]})),
                      ("glue", _results("unpose", {11: [60.0, 60.0, 66.0]}))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(res.to_json(), allow_nan=True))
    assert merge_main([str(tmp_path / "ape"), str(tmp_path / "glue"), "--out", str(tmp_path / "all"),
                       "--overlays", "0"]) == 0
    joined = load_results(tmp_path / "all")
    assert sorted({r.object_id for r in joined.runs}) == [1, 11]
    assert (tmp_path / "all" / "results.md").is_file()
    assert merge_main([str(tmp_path / "ape"), str(tmp_path / "ape"), "--out", str(tmp_path / "bad")]) == 2
    assert "appears in more than one part" in capsys.readouterr().out
    assert not (tmp_path / "bad").exists()
