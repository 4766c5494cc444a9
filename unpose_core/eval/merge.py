"""Join ``unpose bench`` results run in parts (per object, per seed, on several machines) into one.

``python -m unpose_core.eval.merge out/parts/unpose_2 out/parts/unpose_3 ... --out out/bench_syn_unpose``

The parts must agree on method, data set, estimation mode and overrides, and no (scene, object, N,
setting, seed) run may appear twice. The joined ``results.json`` and its report are what one
``unpose bench`` over all of them would have written; ``wall_seconds`` is the sum of the parts'
(machine time, not the elapsed time when they ran side by side).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from unpose_core.eval.compare import load_results
from unpose_core.eval.errors import EvalError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from unpose_core.eval.results import BenchResults


def merge_results(parts: Sequence[BenchResults]) -> BenchResults:
    """One document holding every run of ``parts`` (see the module docstring).

    Raises:
        EvalError: When there is nothing to merge, the parts disagree, or a run appears twice.

    """
    if not parts:
        msg = "nothing to merge"
        raise EvalError(msg)
    first = parts[0]
    for p in parts[1:]:
        for name in ("method", "dataset", "estimation", "options"):
            if getattr(p, name) != getattr(first, name):
                msg = f"parts differ in {name}: {getattr(first, name)!r} and {getattr(p, name)!r}"
                raise EvalError(msg)
    seen: set[tuple[str, int, int, str, int]] = set()
    for run in (r for p in parts for r in p.runs):
        key = (run.scene, run.object_id, run.views, run.setting, run.seed)
        if key in seen:
            msg = f"run {key} (scene, object, N, setting, seed) appears in more than one part"
            raise EvalError(msg)
        seen.add(key)
    runs = tuple(r for p in parts for r in p.runs)
    seeds = tuple(sorted({s for p in parts for s in p.seeds}))
    return replace(first, seeds=seeds, wall_seconds=sum(p.wall_seconds for p in parts), runs=runs)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    p = argparse.ArgumentParser(prog="python -m unpose_core.eval.merge", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("parts", type=Path, nargs="+", help="bench --out folders (or results.json files)")
    p.add_argument("--out", type=Path, required=True, help="folder for the joined results.json and report")
    p.add_argument("--overlays", type=int, default=3, help="overlay images to draw (0 = none)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        merged = merge_results([load_results(f) for f in args.parts])
    except EvalError as err:
        print(f"merge: {err}")  # noqa: T201
        return 2
    from unpose_core.eval.report import write_report  # noqa: PLC0415  (matplotlib only when writing)

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(merged.to_json(), indent=1, allow_nan=True))
    print(write_report(merged, args.out, overlays=args.overlays))  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
