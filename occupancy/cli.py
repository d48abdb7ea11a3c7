"""The `occupancy` command line: simulate, train, eval, export, serve, bench, openapi."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _simulate(args: argparse.Namespace) -> None:
    from occupancy.sim.generate import generate_dataset

    generate_dataset(
        Path(args.out),
        args.scenes,
        args.seed,
        workers=args.workers,
        preview=args.preview,
        shadows=args.shadows,
        rig_path=args.rig,
    )


def _train(args: argparse.Namespace) -> None:
    from occupancy.train import train

    path = train(
        args.config,
        args.data,
        args.out,
        steps=args.steps,
        train_scenes=args.train_scenes,
        precision=args.precision,
        progress=not args.no_progress,
    )
    print(path)


def _eval(args: argparse.Namespace) -> None:
    from occupancy.evaluate import results_markdown, run_eval, write_results

    results = run_eval(args.model, args.data, args.split, limit=args.limit, baselines=not args.no_baselines,
                       progress=not args.no_progress)
    if args.out:
        write_results(results, Path(args.out))
    print(results_markdown(results))


def _export(args: argparse.Namespace) -> None:
    from export.onnx_export import export_model

    print(export_model(args.model, args.out, eval_results=args.eval))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="occupancy", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="render a simulated dataset of the NICOL-like rig")
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, help="processes (0: one per CPU core)")
    p.add_argument("--preview", action="store_true", help="also write preview/<scene>.png contact sheets")
    p.add_argument("--shadows", action="store_true", help="render cast shadows (off by default)")
    p.add_argument("--rig", default=None, help="rig JSON (default: the shipped occupancy/sim/rig.json)")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("train", help="train (or resume) a model; torchrun-compatible")
    p.add_argument("--config", default="cpu", help="config file or shipped name (cpu, paper, tiny)")
    p.add_argument("--data", required=True, help="dataset folder (with split.json)")
    p.add_argument(
        "--out", required=True, help="run folder: checkpoint.pt (resumed if present), log.jsonl, model.pt"
    )
    p.add_argument("--steps", type=int, default=None, help="override the config's step count")
    p.add_argument("--train-scenes", type=int, default=None, help="use only the first N train scenes")
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"], default=None)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: config, 0 = all)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train)

    p = sub.add_parser("eval", help="paper protocol + 3-D metrics for a model and the baselines")
    p.add_argument("--model", default=None, help="checkpoint (model.pt); omit to evaluate the baselines only")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="eval")
    p.add_argument("--limit", type=int, default=None, help="only the first N scenes of the split")
    p.add_argument("--out", default=None, help="folder for results.json and results.md")
    p.add_argument("--no-baselines", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_eval)

    p = sub.add_parser("export", help="export a checkpoint to encoder.onnx + volume.onnx + renderer.pt + manifest")
    p.add_argument("--model", required=True, help="checkpoint (model.pt)")
    p.add_argument("--out", required=True, help="output model folder")
    p.add_argument("--eval", default=None, help="results.json of `occupancy eval` to embed in the manifest")
    p.set_defaults(func=_export)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
