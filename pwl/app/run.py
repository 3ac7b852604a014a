"""`python -m pwl.run FILE.yaml [--set dotted.key=value ...]`: validate, then run the stages.

A bad file is one line on stderr and exit code 2, before anything is computed or written.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import pwl
from pwl.app.config import ConfigError, Experiment, load_experiments
from pwl.app.stages import RunContext
from pwl.core import registry
from pwl.core.results import write_yaml
from pwl.core.track import TrackError

log = logging.getLogger("pwl")


def resolved_config(exp: Experiment, ctx: RunContext) -> dict:
    """The fully resolved config (defaults filled, controller/stage params included) + version."""
    data = exp.model_dump(mode="json")
    data["controller"] = {"name": exp.controller.name,
                          **registry.validate_params("controller", exp.controller.name, exp.controller.params)}
    data["agent"] = {k: v for k, v in data["agent"].items() if v is not None}
    data["train"] = {stage: exp.stage_params(stage) for stage in exp.stages if stage != "eval"}
    if ctx.raceline is not None:
        data["track"]["raceline_file"] = str(ctx.raceline)
    data["pwl_version"] = pwl.__version__
    return data


def prepare(exp: Experiment) -> RunContext:
    """Everything that can fail on bad input, done before any stage runs (nothing written)."""
    ctx = RunContext(out_dir=exp.output_dir)
    try:
        if exp.track.raceline == "optimize":
            from pwl.raceline import load_or_optimize

            ctx.raceline = load_or_optimize(exp.track.centerline, cache_dir=Path("results") / ".cache" / "raceline",
                                            map_path=exp.track.map)
        ctx.make_env(exp).close()  # builds the track, obstacles and controller once
    except (TrackError, ValueError) as e:
        raise ConfigError(str(e).splitlines()[0]) from None
    return ctx


def setup_logging(level: int = logging.INFO) -> None:
    """Log lines of the `pwl` logger go to stdout as plain messages (tqdm bars go to stderr)."""
    logger = logging.getLogger("pwl")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
    logger.setLevel(level)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pwl.run", description=__doc__.splitlines()[0])
    parser.add_argument("experiment", type=Path, help="experiment YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set eval.episodes=3 (repeatable)")
    args = parser.parse_args(argv)
    setup_logging()
    try:
        runs = [(exp, prepare(exp)) for exp in load_experiments(args.experiment, args.overrides)]
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    for exp, ctx in runs:
        code = run_experiment(exp, ctx)
        if code:
            return code
    return 0


def run_experiment(exp: Experiment, ctx: RunContext) -> int:
    """Run the stages of one validated experiment; 130 if interrupted."""
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    write_yaml(ctx.out_dir / "config.yaml", resolved_config(exp, ctx))
    start = time.perf_counter()
    try:
        for stage in exp.stages:
            t0 = time.perf_counter()
            log.info(f"[{exp.name}] stage {stage}")
            registry.get("stage", stage)(exp, ctx)
            log.info(f"[{exp.name}] stage {stage} done in {time.perf_counter() - t0:.1f} s")
    except KeyboardInterrupt:
        print(f"\n[{exp.name}] interrupted; results so far are in {ctx.out_dir}", file=sys.stderr)
        return 130
    log.info(f"[{exp.name}] finished in {time.perf_counter() - start:.1f} s -> {ctx.out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
