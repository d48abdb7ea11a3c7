"""The `occupancy` command line: simulate, train, eval, export, serve, bench, openapi."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import types
import typing
from pathlib import Path

from occupancy.config import DEVICES
from occupancy.precision import ONNX_PRECISIONS, PRECISIONS


def _results_file(path: str) -> dict:
    """An `occupancy eval` results.json (--include); DataError naming the file otherwise."""
    from occupancy.data import DataError

    try:
        results = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        raise DataError(path, f"--include: not a readable results.json ({e})") from None
    if not (isinstance(results, dict) and isinstance(results.get("rows"), list)):
        raise DataError(path, "--include: not an occupancy eval results.json (no rows)")
    return results


def _simulate(args: argparse.Namespace) -> None:
    from occupancy.data import DataError
    from occupancy.sim.generate import generate_dataset

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise DataError(args.out, "--out: a file, not a dataset folder")
    summary = generate_dataset(
        Path(args.out),
        args.scenes,
        args.seed,
        workers=args.workers,
        preview=args.preview,
        shadows=args.shadows,
        rig_path=args.rig,
        family_path=args.rig_family,
    )
    short = summary["scenes_short_of_objects"]
    if short:
        listed = ", ".join(f"{s['scene']} {s['objects']} of {s['asked']}" for s in short[:10])
        more = f" and {len(short) - 10} more" if len(short) > 10 else ""
        print(
            f"occupancy simulate: warning: {len(short)} scene(s) hold fewer objects than asked, because objects kept "
            f"leaving the workspace box until physics.max_attempts ran out: {listed}{more} "
            f"({Path(args.out) / 'dataset.json'}: scenes_short_of_objects)",
            file=sys.stderr,
        )


def _train(args: argparse.Namespace) -> None:
    if args.threads:
        # before torch loads: an OpenMP pool wider than set_num_threads() spin-waits on the training core
        os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    from occupancy.train import train

    path = train(
        args.config,
        args.data,
        args.out,
        steps=args.steps,
        train_scenes=args.train_scenes,
        precision=args.precision,
        threads=args.threads,
        progress=not args.no_progress,
        val=args.val,
        init=args.init,
        device=args.device,
        anchor=args.anchor,
        anchor_model=args.anchor_model,
    )
    print(path)


def _eval_pose_prior(args: argparse.Namespace):
    """The eval's PosePrior: None without --pose-refinement; with --table-z, the table top z = Z of the world."""
    from occupancy.pose_refinement import PosePrior

    if not args.pose_refinement:
        if args.table_z is not None:
            raise SystemExit("occupancy eval: --table-z needs --pose-refinement")
        return None
    return PosePrior(table_plane_world=None if args.table_z is None else (0.0, 0.0, 1.0, args.table_z))


def _eval(args: argparse.Namespace) -> None:
    from occupancy.openmp import prefer_passive_workers

    prefer_passive_workers()  # before torch loads

    from occupancy.evaluate import merge_results, results_markdown, run_eval, write_results

    included = [_results_file(f) for f in args.include]  # before the evaluation: a bad file costs nothing
    results = run_eval(
        args.model,
        args.data,
        args.split,
        limit=args.limit,
        baselines=not args.no_baselines,
        settings=args.settings,
        progress=not args.no_progress,
        served=args.served,
        onnx_precision=args.onnx_precision,
        pose_prior=_eval_pose_prior(args),
        psnr=not args.no_psnr,
    )
    results = merge_results(results, included)
    if args.out:
        write_results(results, Path(args.out))
        if args.figures and args.model:
            from occupancy.figures import write_figures

            for data in args.data:  # several datasets: one figures folder each
                folder = Path(args.out) / "figures" / (Path(data).name if len(args.data) > 1 else "")
                write_figures(args.model, data, args.split, args.figures, folder)
    print(results_markdown(results))


def _export(args: argparse.Namespace) -> None:
    from occupancy_export.onnx_export import export_model

    try:
        path = export_model(
            args.model,
            args.out,
            eval_results=args.eval,
            version=args.version,
            int8_calibration=args.int8_calibration,
            calibration_scenes=args.calibration_scenes,
            int8_eval_results=args.int8_eval,
            scene_views=args.scene_views,
        )
    except ValueError as e:
        sys.exit(f"occupancy export: {e}")
    version = json.loads(path.read_text())["version"]
    origin = "" if args.version else ", the training config's: --version sets the release's"
    print(f"{path} (version {version}{origin})")


def _distill(args: argparse.Namespace) -> None:
    from occupancy.model_files import ModelFileError
    from occupancy_export.distill import DistillOptions, distill_model

    given = {name: getattr(args, name) for name in DISTILL_OPTIONS if getattr(args, name) is not None}
    for name in ("encoder_channels", "encoder_strides"):
        if getattr(args, name) is not None:
            if not args.encoder:
                sys.exit(f"occupancy distill: --{name.replace('_', '-')} applies with --encoder")
            given[name] = tuple(getattr(args, name))
    opts = DistillOptions(encoder=args.encoder, **given)
    try:
        path = distill_model(
            args.model, args.data, args.out, opts, args.threads, args.version, int8_eval_results=args.int8_eval
        )
    except (ValueError, OSError, ModelFileError) as e:
        sys.exit(f"occupancy distill: {e}")
    print(path)


def _record_eval(args: argparse.Namespace) -> None:
    from occupancy.model_files import ModelFileError
    from occupancy_export.distill import record_eval

    try:
        path = record_eval(args.model, args.eval, args.int8_eval, args.any_rig_eval)
    except (ValueError, OSError, ModelFileError) as e:
        sys.exit(f"occupancy record-eval: {e}")
    print(path)


def _serve(args: argparse.Namespace) -> None:
    from occupancy.openmp import prefer_passive_workers

    prefer_passive_workers()  # before torch loads
    import os

    from occupancy.model_files import DEFAULT_MODEL_DIR, ModelFileError

    try:
        if args.service_missing:
            raise ImportError(args.service_missing)
        from occupancy_service.engine_adapter import EngineAdapter
        from occupancy_service.settings import Settings, SettingsError
    except ImportError as e:  # the service extra is not installed
        sys.exit(
            f"occupancy serve: the service dependencies are missing ({e}); pip install 'workspace-occupancy[service]'"
        )
    from occupancy.engine import EngineError, OccupancyEngine

    flags = {name: getattr(args, name) for name in Settings.model_fields if getattr(args, name, None) is not None}
    try:
        settings = Settings.from_env(**flags)
        settings.resolved_api_key()
    except SettingsError as e:
        sys.exit(f"occupancy serve: {e}")
    model_dir = Path(settings.model_dir or DEFAULT_MODEL_DIR).resolve()
    settings = settings.model_copy(update={"model_dir": str(model_dir)})  # absolute, in the workers' environment
    try:  # refuse to start on a corrupted model, naming the file, before any worker starts
        manifest = EngineAdapter.verify(model_dir, settings.onnx_precision)
    except ModelFileError as e:
        sys.exit(
            f"occupancy serve: cannot serve the model: {e}\n"
            "point --model DIR or OCCUPANCY_MODEL_DIR at an exported model folder (occupancy export writes one)"
        )
    try:
        OccupancyEngine.check_max_views(manifest, settings.max_views)
    except EngineError as e:
        sys.exit(f"occupancy serve: {e}; pass a smaller --max-views or OCCUPANCY_MAX_VIEWS")
    import uvicorn

    from occupancy_service.http_protocol import HeaderTimeoutH11Protocol
    from occupancy_service.logs import logging_config

    os.environ.update(settings.to_env())  # workers build their app from the environment
    # uvicorn raises the signal it drained on again once it has stopped: a drained SIGTERM then ends the process
    # with status 0, not as killed by the signal (a server that stopped itself, or abandoned a computation, exits 1
    # before that: occupancy_service.app.lifespan); before uvicorn takes the signal over, it stops the process
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(0))
    uvicorn.run(
        "occupancy_service.app:app_from_env",
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_config=logging_config(settings.log_level),
        access_log=False,
        timeout_graceful_shutdown=settings.graceful_timeout_s,
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=settings.keep_alive_s,
        http=HeaderTimeoutH11Protocol,
        server_header=False,
    )


def _openapi(args: argparse.Namespace) -> None:
    from occupancy_service.app import create_app
    from occupancy_service.openapi import openapi_json
    from occupancy_service.settings import Settings

    text = openapi_json(create_app(Settings()))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)


def _bench(args: argparse.Namespace) -> None:
    from occupancy.openmp import prefer_passive_workers

    prefer_passive_workers()  # before torch loads
    from occupancy.bench import run_bench
    from occupancy.model_files import ModelFileError

    try:
        run_bench(
            args.model,
            args.data,
            runs=args.runs,
            threads=args.threads,
            precision=args.precision,
            onnx_precision=args.onnx_precision,
            against=args.against,
        )
    except ModelFileError as e:
        sys.exit(f"occupancy bench: {e}")


# occupancy_export.distill.DistillOptions' integer fields (that module loads torch; --help does not)
DISTILL_OPTIONS = {
    "width": "channels of the head's layers (default 48)",
    "layers": "trunk layers of the head (default 4)",
    "steps": "optimiser steps (default 20000)",
    "batch": "points per optimiser step (default 8192)",
    "train_scenes": "training scenes it learns on (default 12)",
    "parity_scenes": "eval scenes the served answers are compared on (default 4)",
    "seed": "(default 0)",
    "encoder_feature_steps": "with --encoder: steps matching the teacher's features (default 3000)",
    "encoder_volume_steps": "with --encoder: steps matching the teacher's neural volume (default 3000)",
    "encoder_batch": "with --encoder: images per feature step (default 8)",
    "encoder_scenes": "with --encoder: training scenes per dataset of the feature phase (default 40)",
    "encoder_volume_scenes": "with --encoder: training scenes per dataset of the volume phase (default 20)",
}
SERVE_FLAG_ALIASES = {"model_dir": "--model", "request_timeout_s": "--request-timeout"}  # short names kept
SECRET_SETTINGS = ("api_key",)  # never a flag: every user of the machine can read a command line


def _add_setting_flags(p: argparse.ArgumentParser) -> None:
    """One flag per service setting (occupancy_service.settings.Settings): --name-with-dashes, its help the field's
    description, its type, choices or --x / --no-x from the field's annotation. Unset, a flag leaves the setting to
    its OCCUPANCY_* variable. Without the service extra, serve takes any flags and says what is missing."""
    try:
        from occupancy_service.settings import ENV_PREFIX, Settings
    except ImportError as e:
        p.set_defaults(service_missing=str(e))
        return
    p.set_defaults(service_missing=None)
    for name, field in Settings.model_fields.items():
        if name in SECRET_SETTINGS:
            continue
        kind = field.annotation
        if isinstance(kind, types.UnionType):  # X | None
            kind = next(k for k in typing.get_args(kind) if k is not type(None))
        if kind is bool:
            options = {"action": argparse.BooleanOptionalAction}
        elif typing.get_origin(kind) is typing.Literal:
            options = {"choices": typing.get_args(kind)}
        else:
            options = {"type": kind}
        default = field.get_default(call_default_factory=False)
        shown = "" if default is None or "(default" in field.description else f" (default {default})"
        flags = [f"--{name.replace('_', '-')}", *([SERVE_FLAG_ALIASES[name]] if name in SERVE_FLAG_ALIASES else [])]
        help_text = f"{field.description}{shown}; {ENV_PREFIX}{name.upper()}".replace("%", "%%")
        p.add_argument(*flags, dest=name, default=None, help=help_text, **options)


def _count(minimum: int):
    """An argparse type: an integer of at least `minimum`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="occupancy", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="render a simulated dataset of the NICOL-like rig")
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--scenes", type=_count(1), default=60)
    p.add_argument("--seed", type=_count(0), default=0)
    p.add_argument("--workers", type=_count(0), default=0, help="processes (0: one per CPU core)")
    p.add_argument("--preview", action="store_true", help="also write preview/<scene>.png contact sheets")
    p.add_argument("--shadows", action="store_true", help="render cast shadows (off by default)")
    rig = p.add_mutually_exclusive_group()
    rig.add_argument("--rig", default=None, help="rig JSON (default: the shipped occupancy/sim/rig.json)")
    rig.add_argument(
        "--rig-family",
        default=None,
        help="rig-family JSON: a new rig drawn per scene, written to the scene's rig.json "
        "(shipped: occupancy/sim/rig_family.json, occupancy/sim/rig_family_heldout.json)",
    )
    p.set_defaults(func=_simulate)

    p = sub.add_parser("train", help="train (or resume) a model; torchrun-compatible")
    p.add_argument("--config", default="cpu", help="config file or shipped name (cpu, paper, rigs, tiny)")
    p.add_argument(
        "--data",
        required=True,
        nargs="+",
        help="dataset folder(s) with split.json; several: their train splits joined in this order",
    )
    p.add_argument("--out", required=True, help="run folder: checkpoint.pt (resumed if present), log.jsonl, model.pt")
    p.add_argument("--steps", type=int, default=None, help="override the config's step count")
    p.add_argument(
        "--train-scenes", type=int, default=None, help="use only the first N train scenes (of the joined list)"
    )
    p.add_argument(
        "--val", default=None, help="separate validation dataset: model.pt is the step with its lowest depth MAE"
    )
    p.add_argument("--init", default=None, help="model.pt / checkpoint whose weights start a fresh run (fine-tuning)")
    p.add_argument(
        "--anchor",
        nargs="+",
        default=None,
        help="datasets of --data on whose evaluation-setting steps the run also fits the --init model's alpha "
        "(train.anchor_weight)",
    )
    p.add_argument(
        "--anchor-model",
        default=None,
        help="model.pt whose alpha the anchor term fits instead of --init's (the same model config but for the "
        "encoder: the model a lighter encoder replaces)",
    )
    p.add_argument("--precision", choices=PRECISIONS, default=None)
    p.add_argument("--device", choices=DEVICES, default=None, help="default: config (auto: CUDA if torch sees it)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: config, 0 = all)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train)

    p = sub.add_parser("eval", help="paper protocol + 3-D metrics for a model and the baselines")
    p.add_argument("--model", default=None, help="checkpoint (model.pt); omit to evaluate the baselines only")
    p.add_argument("--served", default=None, help="exported model folder, evaluated through the serving engine")
    p.add_argument("--onnx-precision", choices=ONNX_PRECISIONS, default="auto", help="with --served")
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        help="dataset folder(s), each its own block (the first: the in-distribution reference, e.g. the default "
        "rig's; then held-out rigs')",
    )
    p.add_argument("--split", default="eval")
    p.add_argument("--limit", type=int, default=None, help="only the first N scenes of the split (of each dataset)")
    p.add_argument("--out", default=None, help="folder for results.json and results.md")
    p.add_argument("--no-baselines", action="store_true")
    p.add_argument(
        "--no-psnr", action="store_true", help="skip the colour renders behind PSNR (most of a served eval's time)"
    )
    # occupancy.data's EVAL_SETTINGS and EVAL_SETTING_PRESETS, spelled out so that building the parser imports
    # nothing heavy (tests/test_evaluate.py checks that they agree)
    views = ["left_n1", "left_n2", "left_n3", "left_n5", "left_n8", "static_only", "left_lmr_pose_error"]
    p.add_argument(
        "--settings",
        nargs="+",
        default=None,
        choices=["left_mid", "stereo_mid", "left_lmr", *views, "views"],
        help="source settings to evaluate (default: left_mid stereo_mid left_lmr); the preset views = "
        + " ".join(views),
    )
    p.add_argument(
        "--pose-refinement",
        action="store_true",
        help="the model refines its source poses from the images in every setting (prior 2 mm / 0.3 deg), as a "
        "request with pose_refinement does",
    )
    p.add_argument(
        "--table-z",
        type=float,
        default=None,
        metavar="Z",
        help="with --pose-refinement: the refinement also knows the table top, the plane z = Z (m) of the scenes' "
        "world (the simulator's table: 0)",
    )
    p.add_argument("--include", nargs="*", default=[], help="results.json files whose rows are appended")
    p.add_argument("--figures", type=int, default=0, help="write figures for the first N scenes into OUT/figures")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_eval)

    p = sub.add_parser("export", help="export a checkpoint to encoder.onnx + volume.onnx + renderer.pt + manifest")
    p.add_argument("--model", required=True, help="checkpoint (model.pt)")
    p.add_argument("--out", required=True, help="output model folder")
    p.add_argument("--eval", default=None, help="results.json of `occupancy eval` to embed in the manifest")
    p.add_argument("--version", default=None, help="model version for the manifest (default: the training config's)")
    p.add_argument(
        "--int8-calibration",
        default=None,
        metavar="DATA",
        help="dataset folder: also write volume.int8.onnx (the U-Net in int8), calibrated on its training scenes",
    )
    p.add_argument("--calibration-scenes", type=int, default=8, help="training scenes that calibrate int8")
    p.add_argument("--int8-eval", default=None, help="results.json of the folder served in int8, for the manifest")
    p.add_argument(
        "--scene-views",
        type=int,
        default=None,
        help="the most views the engine builds a scene from (default: the most a training step gave the network)",
    )
    p.set_defaults(func=_export)

    p = sub.add_parser(
        "distill",
        help="a model folder with a narrower density head distilled from its own (with --encoder: its network with a "
        "lighter encoder, distilled and exported)",
    )
    p.add_argument("--model", required=True, help="model folder (its encoder and renderer MLP are the teachers)")
    p.add_argument(
        "--data",
        required=True,
        nargs="+",
        help="dataset folder(s): the encoder learns on the training scenes of all, the head on the first's; the "
        "first's eval scenes check",
    )
    p.add_argument("--out", required=True, help="output model folder (not --model)")
    p.add_argument(
        "--encoder",
        action="store_true",
        help="also distil a lighter encoder: the folder serves the network with it in place of the trained one (on "
        "the shipped model twice as fast, 70 -> 35 ms for 3 views, and 0.3-1.1 mm more depth error; docs/engine.md)",
    )
    for name, help_text in DISTILL_OPTIONS.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=None, help=help_text)
    p.add_argument(
        "--encoder-channels",
        type=int,
        nargs="+",
        default=None,
        help="with --encoder: the light encoder's convolutions' channels (default 24 32 64 64 64 64)",
    )
    p.add_argument(
        "--encoder-strides",
        type=int,
        nargs="+",
        default=None,
        help="with --encoder: each convolution's stride, 1 or 2, multiplying to 4 (default 2 2 1 1 1 1)",
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (the weights' bytes depend on it)")
    p.add_argument("--version", default=None, help="model version for the manifest (default: the folder's)")
    p.add_argument("--int8-eval", default=None, help="results.json of the distilled folder served in int8")
    p.set_defaults(func=_distill)

    p = sub.add_parser(
        "record-eval", help="record a model folder's evaluations in its manifest (a release's last step)"
    )
    p.add_argument("--model", required=True, help="model folder")
    p.add_argument(
        "--eval", default=None, help="results.json of `occupancy eval --model MODEL/model.pt` (baselines too)"
    )
    p.add_argument(
        "--int8-eval", default=None, help="results.json of `occupancy eval --served MODEL --onnx-precision int8`"
    )
    p.add_argument(
        "--any-rig-eval",
        default=None,
        help="results.json of the same on the default rig's and held-out rigs' scenes (`--settings views`)",
    )
    p.set_defaults(func=_record_eval)

    p = sub.add_parser("bench", help="engine latency, speed-up over the reference path, onnxruntime vs torch")
    p.add_argument("--model", default=None, help="model folder (default: the shipped model)")
    p.add_argument(
        "--data",
        default=None,
        help="dataset folder: its first eval scene, and up to 11 more for varied requests "
        "(default: one scene simulated with the shipped rig)",
    )
    p.add_argument("--runs", type=_count(1), default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--precision", choices=PRECISIONS, default="auto", help="of the renderer MLP")
    p.add_argument(
        "--onnx-precision",
        choices=ONNX_PRECISIONS,
        default="auto",
        help="of the ONNX graphs (int8: the U-Net's int8 copy)",
    )
    p.add_argument(
        "--against",
        default=None,
        help="another model folder (a distilled network's teacher, the last release): the standard request served "
        "by both in turn, stage by stage",
    )
    p.set_defaults(func=_bench)

    p = sub.add_parser("serve", help="serve the HTTP API (uvicorn); settings also from OCCUPANCY_* variables")
    _add_setting_flags(p)
    p.set_defaults(func=_serve)

    p = sub.add_parser("openapi", help="print the OpenAPI document (as committed to openapi/openapi.json)")
    p.add_argument("--out", default=None, help="write to this file instead of stdout")
    p.set_defaults(func=_openapi)
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "service_missing", None):  # serve without its extra says what is missing
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    from occupancy.config import ConfigError  # after parsing: --help and usage errors need no torch
    from occupancy.data import DataError
    from occupancy.model_files import ModelFileError
    from occupancy.sim.schema import RigError

    try:
        args.func(args)
    except (DataError, ConfigError, RigError, ModelFileError) as e:  # a broken dataset, config, rig or model file
        sys.exit(f"occupancy: error: {e}")
