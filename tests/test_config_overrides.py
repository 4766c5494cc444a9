"""``NAME=VALUE`` overrides of nested configs, and ``unpose bench --set``."""

from __future__ import annotations

import dataclasses
import typing
from typing import TYPE_CHECKING

import pytest

from unpose_core.config_overrides import OverrideError, apply_overrides
from unpose_core.eval.bench import main
from unpose_core.eval.methods import check_options, method_registry
from unpose_core.eval.unpose_method import UnposeMethodConfig
from unpose_core.gaussians.backend import RenderSettings
from unpose_core.session import SessionConfig

if TYPE_CHECKING:
    from pathlib import Path


def test_nested_fields_are_set_by_their_own_types() -> None:
    cfg = apply_overrides(SessionConfig(), [
        "prior=wonder3d", "wonder3d.checkpoint=/weights/wonder3d", "wonder3d.steps=20",
        "use_backend=false", "tracker.registration.scoring.unmeasured_credit=0.5"])
    assert cfg.prior == "wonder3d"
    assert cfg.wonder3d.checkpoint == "/weights/wonder3d"
    assert cfg.wonder3d.steps == 20
    assert cfg.use_backend is False
    assert cfg.tracker.registration.scoring.unmeasured_credit == 0.5
    assert SessionConfig().tracker.registration.scoring.unmeasured_credit == 1.0  # the default is untouched
    settings = apply_overrides(RenderSettings(), ["background=0.5,0.5,1"])
    assert settings.background == (0.5, 0.5, 1.0)


@pytest.mark.parametrize(("assignment", "says"), [
    ("prior", "NAME=VALUE"),
    ("priors=none", "unknown setting 'priors'"),
    ("wonder3d=none", "group of settings"),
    ("wonder3d.steps=many", "cannot read 'many' as int"),
    ("use_backend=maybe", "cannot read 'maybe' as bool"),
    ("prior.kind=x", "has no fields"),
])
def test_bad_overrides_say_what_is_wrong(assignment: str, says: str) -> None:
    with pytest.raises(OverrideError, match=says):
        apply_overrides(SessionConfig(), [assignment])


def test_unpose_methods_take_overrides_and_the_baseline_rejects_them() -> None:
    registry = method_registry()
    method = registry["unpose-no-ba"](0, ["session.tracker.registration.scoring.unmeasured_credit=0.25"])
    assert method.cfg.session.tracker.registration.scoring.unmeasured_credit == 0.25  # type: ignore[attr-defined]
    assert method.cfg.session.use_backend is False  # type: ignore[attr-defined]
    assert isinstance(method.cfg, UnposeMethodConfig)  # type: ignore[attr-defined]
    with pytest.raises(OverrideError, match="no settings"):
        registry["baseline"](0, ["session.prior=none"])


def test_bench_cli_rejects_a_bad_override_before_loading_data(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "no_dataset"
    assert main(["--dataset", str(missing), "--method", "unpose", "--set", "session.nope=1", "--out",
                 str(tmp_path / "out")]) == 2
    assert "unknown setting 'session.nope'" in capsys.readouterr().out


def test_tracking_bench_applies_overrides_and_rejects_bad_ones(tmp_path: Path) -> None:
    import json  # noqa: PLC0415

    from conftest import SHARED_DATA  # noqa: PLC0415

    from unpose_core.tracking.bench import main as bench_tracking  # noqa: PLC0415

    models = SHARED_DATA / "ycbv_models"
    assert bench_tracking(["--models", str(models), "--set", "tracker.nope=1", "--out", str(tmp_path)]) == 2
    if not (models / "025_mug").is_dir():
        pytest.skip("shared YCB-V models not found")
    assert bench_tracking(["--models", str(models), "--objects", "025_mug", "--frames", "2", "--threads", "1",
                           "--set", "tracker.min_inlier_ratio=0.5", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["config"]["options"] == ["tracker.min_inlier_ratio=0.5"]
    assert doc["objects"][0]["object"] == "025_mug"


def test_overrides_are_checked_against_the_named_method_before_anything_runs() -> None:
    check_options("unpose-no-prior", ["session.prior=embedded"])
    check_options("baseline", [])
    with pytest.raises(OverrideError, match=r"unknown setting 'session\.priors'"):
        check_options("unpose-no-ba", ["session.priors=none"])
    with pytest.raises(OverrideError, match="'baseline' has no settings"):
        check_options("baseline", ["session.prior=none"])


def test_fields_defaulting_to_none_are_parsed_by_their_annotated_type() -> None:
    cfg = apply_overrides(SessionConfig(), ["keyframe_window=8"])
    assert cfg.keyframe_window == 8
    assert type(cfg.keyframe_window) is int  # not the string '8'
    assert apply_overrides(cfg, ["keyframe_window=none"]).keyframe_window is None
    with pytest.raises(OverrideError, match=r"'keyframe_window': cannot read 'eight' as int or none"):
        apply_overrides(SessionConfig(), ["keyframe_window=eight"])


def test_literal_choices_are_checked_at_once_and_listed() -> None:
    with pytest.raises(OverrideError, match=r"'session.prior': 'wonderd3d' is not a choice; "
                                            r"choose one of embedded, wonder3d, none"):
        apply_overrides(UnposeMethodConfig(), ["session.prior=wonderd3d"])
    assert apply_overrides(UnposeMethodConfig(), ["session.prior=none"]).session.prior == "none"
    with pytest.raises(OverrideError, match="is not a choice"):
        check_options("unpose", ["session.prior=wonderd3d"])  # what ``unpose bench --set`` runs first


def test_fixed_length_tuples_need_every_value() -> None:
    with pytest.raises(OverrideError, match="needs 3 comma-separated values"):
        apply_overrides(RenderSettings(), ["background=0.5,0.5"])


def test_every_annotation_of_the_session_config_tree_resolves_at_run_time() -> None:
    """--set parses a value by its field's annotation: a config class whose field types hide behind
    TYPE_CHECKING would leave those fields unparsable (TrackerConfig.render_refine once did)."""
    seen: set[type] = set()
    todo: list[type] = [UnposeMethodConfig]
    while todo:
        cls = todo.pop()
        if cls in seen:
            continue
        seen.add(cls)
        hints = typing.get_type_hints(cls)  # NameError where an annotation's name is not importable there
        for f in dataclasses.fields(cls):
            todo.extend(arg for arg in (hints[f.name], *typing.get_args(hints[f.name]))
                        if dataclasses.is_dataclass(arg) and isinstance(arg, type))
    assert len(seen) > 10  # the walk reached the nested configs
