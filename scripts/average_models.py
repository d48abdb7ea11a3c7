"""Average the weights of fine-tunes of one model (a model soup): writes a model file that `occupancy eval`,
`occupancy export` and `occupancy train --init` read.

    .venv/bin/python scripts/average_models.py --models runs/crop7/model.pt runs/crop9/model.pt runs/crop10/model.pt \
        [--weights 1 1 1] --out runs/soup3/model.pt

The models must share one model config (as fine-tunes of one `--init` model do); their floating-point weights are
averaged with `--weights` (normalised to sum 1; default equal), in float32. The file is the first model's
checkpoint with the averaged weights, without its optimiser state, and records the sources and weights under
`averaged_from`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", required=True, help="two or more model or checkpoint files")
    ap.add_argument("--weights", nargs="+", type=float, help="one positive weight per model (default: equal)")
    ap.add_argument("--out", required=True, help="the model file to write")
    args = ap.parse_args()
    weights = args.weights or [1.0] * len(args.models)
    if len(args.models) < 2:
        ap.error("--models: give two or more")
    if len(weights) != len(args.models) or not all(w > 0 for w in weights):
        ap.error(f"--weights: one positive weight per model ({len(args.models)}), got {weights}")
    out = Path(args.out)
    if out.resolve() in {Path(m).resolve() for m in args.models}:
        ap.error("--out: would overwrite one of --models")
    checkpoints = [torch.load(m, map_location="cpu", weights_only=True) for m in args.models]
    for path, ckpt in zip(args.models[1:], checkpoints[1:], strict=True):
        if ckpt["model_config"] != checkpoints[0]["model_config"]:
            ap.error(f"--models: {path} has another model config than {args.models[0]}")
        if ckpt["model"].keys() != checkpoints[0]["model"].keys():
            ap.error(f"--models: {path} holds other weights than {args.models[0]}")
    shares = [w / sum(weights) for w in weights]
    averaged = {}
    for key, first in checkpoints[0]["model"].items():
        if first.is_floating_point():
            total = sum(w * ckpt["model"][key].float() for w, ckpt in zip(weights, checkpoints, strict=True))
            averaged[key] = (total / sum(weights)).to(first.dtype)
        else:
            averaged[key] = first
    soup = {k: v for k, v in checkpoints[0].items() if k not in ("model", "optimizer", "val")}
    soup["model"] = averaged
    soup["optimizer"] = None
    soup["averaged_from"] = [{"path": m, "weight": s} for m, s in zip(args.models, shares, strict=True)]
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(soup, out)
    print(f"{out}: the weights of {len(args.models)} models averaged ({', '.join(f'{s:.3g}' for s in shares)})")


if __name__ == "__main__":
    main()
