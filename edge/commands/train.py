"""Train a model from scratch on simulated scenes (needs the `train` extra: PyTorch).

`edge train bev|image --out FILE.onnx [--scenes N] [--epochs E] [--seed S]` writes the
ONNX model and FILE.card.json beside it (input spec, classes, training data and seed,
metrics on held-back scenes, SHA-256). `bev`: the BEV instance model (Kern et al. 2024);
`image`: the image pipeline's rock detector (Niu et al. 2019) on simulated stereo
pictures. Deterministic for a seed on one machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from edge.arguments import COUNT, LONGEST_WAIT_S, SEED, Number
from edge.config import load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", choices=["bev", "image"],
                        help="which model: bev (BEV instances), image (2D rock detector)")
    parser.add_argument("--out", required=True, type=Path, help="ONNX file to write")
    parser.add_argument("--scenes", type=COUNT, default=None,
                        help="training scenes (default: bev 600, image 400)")
    parser.add_argument("--val-scenes", type=COUNT, default=None,
                        help="validation scenes, early stopping (default: bev 60, image 40)")
    parser.add_argument("--test-scenes", type=COUNT, default=None,
                        help="held-back scenes for the card's metrics (default: bev 30, "
                             "image 40)")
    parser.add_argument("--epochs", type=COUNT, default=None,
                        help="most epochs (default: bev 40, image 30)")
    parser.add_argument("--patience", type=COUNT, default=None,
                        help="stop after this many epochs without a better validation "
                             "loss (default: bev 10, image 12)")
    parser.add_argument("--seed", type=SEED, default=0)
    # a pixel over half a metre is as big as the rocks the model must tell apart
    parser.add_argument("--resolution", type=Number(above=0.0, at_most=0.5), default=0.02,
                        help="bev: metres per pixel")
    parser.add_argument("--offset-weights", choices=["area", "instance", "sqrt", "focus"],
                        default="area",
                        help="bev: the offsets' loss per pixel alike (area), per "
                             "instance alike (instance), a pixel by 1/sqrt(its "
                             "instance's size) (sqrt) or per pixel alike (focus); the "
                             "last three more where instances touch")
    parser.add_argument("--distance", action="store_true",
                        help="bev: also learn each pixel's distance inside its instance "
                             "(the distance plane, for pipeline.bev.grouping = "
                             "'distance')")
    # under a pixel the Gaussian is one pixel; over 0.2 m it covers a small rock whole
    parser.add_argument("--centre-sigma", type=Number(above=0.0, at_most=0.2), default=None,
                        help="bev: metres, the heatmap's Gaussian around each rock's "
                             "centre (default 0.045; narrower keeps the peaks of touching "
                             "rocks apart)")
    parser.add_argument("--widths", type=_widths, default=None,
                        help="the network's channels per level, e.g. 8,16,32,64,128 (each "
                             "level halves the image; default: bev 8,16,32,64, image "
                             "16,24,32,64)")
    parser.add_argument("--threads", type=COUNT, default=1, help="PyTorch threads")
    parser.add_argument("--workers", type=COUNT, default=1,
                        help="processes simulating the scenes (the same scenes either way)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="directory keeping the simulated samples for later runs")
    parser.add_argument("--time-limit", type=Number(above=0.0, at_most=LONGEST_WAIT_S / 60),
                        default=None,
                        help="start no epoch after this many minutes (the learning "
                             "rate's cycle ends by then)")
    parser.add_argument("--config", help="site config merged over service.toml")


def run(args: argparse.Namespace) -> int:
    if args.out.suffix != ".onnx":
        print(f"edge train: --out must name an .onnx file, got {args.out}", file=sys.stderr)
        return 2
    try:
        import torch  # noqa: F401
    except ImportError:
        print("edge train: needs PyTorch, the 'train' extra: pip install '.[train]'",
              file=sys.stderr)
        return 2
    config = load_config(args.config)
    time_limit_s = None if args.time_limit is None else args.time_limit * 60
    shared = {"out": args.out, "seed": args.seed, "threads": args.threads,
              "workers": args.workers, "cache": args.cache, "config_file": args.config,
              "time_limit_s": time_limit_s, **_given(args)}
    from edge.learning.training_run import TrainingTask, headline_json, train

    task: TrainingTask
    if args.task == "image":
        from edge.learning.image_train import ImageTraining, TrainImageSettings

        task = ImageTraining(config, TrainImageSettings(**shared))
    else:
        from edge.learning.bev_train import BevTraining, TrainBevSettings

        sigma = {} if args.centre_sigma is None else {"centre_sigma_m": args.centre_sigma}
        task = BevTraining(config, TrainBevSettings(resolution_m=args.resolution,
                                                    offset_weights=args.offset_weights,
                                                    distance=args.distance,
                                                    **sigma, **shared))
    try:
        card = train(task)
    except OSError as exc:
        print(f"edge train: cannot write {exc.filename or args.out}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    print(headline_json(card, task.headline))
    return 0


def _widths(text: str) -> tuple[int, ...]:
    """An argparse `type`: 2 to 6 channel counts (1 to 512) separated by commas."""
    try:
        widths = tuple(int(part) for part in text.split(","))
    except ValueError:
        widths = ()
    if not 2 <= len(widths) <= 6 or not all(1 <= width <= 512 for width in widths):
        raise argparse.ArgumentTypeError(f"want 2 to 6 channel counts of 1-512 separated "
                                         f"by commas, got {text!r}")
    return widths


def _given(args: argparse.Namespace) -> dict[str, int | tuple[int, ...]]:
    """The sizes given on the command line (the others keep the task's defaults)."""
    keys = ("scenes", "val_scenes", "test_scenes", "epochs", "patience", "widths")
    return {key: getattr(args, key) for key in keys if getattr(args, key) is not None}
