"""Generic supervised training for the project's models (PyTorch; the `train` extra).

`fit` trains any `nn.Module` on in-memory samples: deterministic for a seed (seeded
generators, deterministic algorithms, fixed thread count), a progress bar per epoch,
validation after every epoch, early stopping after `patience` epochs without a better
validation loss, and the best epoch's weights restored. The learning rate follows one
cycle (`one_cycle`) over the epochs or, with a time limit, over whichever ends first,
the epochs or the time: on a busy machine a run cut by its limit still ends annealed
(then not deterministic: where it is in the cycle depends on the clock). `export_onnx` writes the
module for onnxruntime. Pipelines bring their own samples, augmentation and loss.
"""

from __future__ import annotations

import math
import random
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.files import written_whole

#: a batch maker: (sample indices, generator) -> (inputs, targets)
Batcher = Callable[[Sequence[int], np.random.Generator], tuple[torch.Tensor, torch.Tensor]]
Loss = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class FitSettings:
    epochs: int = 30
    batch_size: int = 8
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    patience: int = 6
    seed: int = 0
    threads: int = 1
    progress: bool = True
    #: stop starting new epochs after this many seconds (None: no limit); the learning
    #: rate's cycle ends by then
    time_limit_s: float | None = None
    clock: Callable[[], float] = time.monotonic


@dataclass
class FitResult:
    best_epoch: int
    best_val_loss: float
    epochs_run: int
    history: list[dict[str, float]] = field(default_factory=list)
    stopped: str = "epochs"


def seed_everything(seed: int, threads: int) -> None:
    """Seeds Python, numpy and torch, fixes the thread count, insists on deterministic
    kernels: the same seed then gives the same weights on the same machine."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def fit(model: nn.Module, train_batch: Batcher, train_size: int, val_batch: Batcher,
        val_size: int, loss_fn: Loss, settings: FitSettings) -> FitResult:
    """Train `model` in place; the best validation epoch's weights are kept."""
    from tqdm import tqdm

    seed_everything(settings.seed, settings.threads)
    rng = np.random.default_rng(settings.seed)
    optimiser = torch.optim.AdamW(model.parameters(), lr=settings.learning_rate,
                                  weight_decay=settings.weight_decay)
    steps_per_epoch = max(1, int(np.ceil(train_size / settings.batch_size)))
    total_steps = settings.epochs * steps_per_epoch
    best_loss, best_epoch, best_state = float("inf"), -1, None
    result = FitResult(-1, float("inf"), 0)
    clock = settings.clock
    started = clock()
    done = 0
    for epoch in range(settings.epochs):
        model.train()
        order = rng.permutation(train_size)
        total, seen = 0.0, 0
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{settings.epochs}",
                   unit="batch", disable=not settings.progress, file=sys.stderr,
                   mininterval=5.0)
        for step in bar:
            chosen = order[step * settings.batch_size:(step + 1) * settings.batch_size]
            inputs, target = train_batch(chosen, rng)
            progress = done / max(total_steps - 1, 1)
            if settings.time_limit_s is not None:
                progress = max(progress, (clock() - started) / settings.time_limit_s)
            rate, beta = one_cycle(min(progress, 1.0))
            for group in optimiser.param_groups:
                group["lr"] = settings.learning_rate * rate
                group["betas"] = (beta, group["betas"][1])
            optimiser.zero_grad(set_to_none=True)
            loss = loss_fn(model(inputs), target)
            loss.backward()
            optimiser.step()
            done += 1
            total += loss.item() * len(chosen)
            seen += len(chosen)
            bar.set_postfix(loss=f"{total / seen:.4f}")
        val_loss = evaluate_loss(model, val_batch, val_size, loss_fn, settings.batch_size)
        result.history.append({"epoch": epoch + 1, "train_loss": total / max(seen, 1),
                               "val_loss": val_loss, "learning_rate": float(
                                   optimiser.param_groups[0]["lr"]),
                               "elapsed_s": round(clock() - started, 1)})
        if settings.progress:
            print(f"epoch {epoch + 1}: train {total / max(seen, 1):.4f} val {val_loss:.4f}",
                  file=sys.stderr, flush=True)
        result.epochs_run = epoch + 1
        if val_loss < best_loss:
            best_loss, best_epoch = val_loss, epoch + 1
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        elif epoch + 1 - best_epoch >= settings.patience:
            result.stopped = "early"
            break
        if (settings.time_limit_s is not None
                and clock() - started > settings.time_limit_s):
            result.stopped = "time"
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    result.best_epoch, result.best_val_loss = best_epoch, best_loss
    return result


def one_cycle(progress: float, warm_up: float = 0.15, start_div: float = 25.0,
              final_div: float = 1e4, momenta: tuple[float, float] = (0.85, 0.95)
              ) -> tuple[float, float]:
    """(learning rate / its maximum, Adam's beta1) at `progress` 0..1 of one cycle
    (Smith's, as torch's OneCycleLR: cosine): the rate from 1/`start_div` up to 1 over
    the first `warm_up` share, then down to 1/(`start_div` x `final_div`); beta1 the
    other way, from the high momentum to the low and back."""
    def cosine(start: float, end: float, share: float) -> float:
        return end + (start - end) / 2.0 * (math.cos(math.pi * share) + 1.0)

    low, high = momenta
    if progress < warm_up:
        share = progress / warm_up
        return cosine(1.0 / start_div, 1.0, share), cosine(high, low, share)
    share = (progress - warm_up) / (1.0 - warm_up)
    return cosine(1.0, 1.0 / (start_div * final_div), share), cosine(low, high, share)


@torch.no_grad()
def evaluate_loss(model: nn.Module, batch: Batcher, size: int, loss_fn: Loss,
                  batch_size: int) -> float:
    """Mean loss over `size` samples, in eval mode, in a fixed order."""
    model.eval()
    rng = np.random.default_rng(0)
    total = 0.0
    for start in range(0, size, batch_size):
        chosen = list(range(start, min(start + batch_size, size)))
        inputs, target = batch(chosen, rng)
        total += float(loss_fn(model(inputs), target)) * len(chosen)
    return total / max(size, 1)


def export_onnx(model: nn.Module, example: torch.Tensor, path: Path, *,
                input_name: str = "image", output_names: Sequence[str] = ("output",),
                dynamic_size: bool = True) -> None:
    """The model in eval mode as ONNX (opset 17); batch, height and width dynamic when
    `dynamic_size`. The TorchScript exporter: the torch.export one needs onnxscript and
    gives the same graph for these plain convolutional networks."""
    model.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    axes = {0: "batch", 2: "height", 3: "width"} if dynamic_size else {0: "batch"}
    dynamic = {input_name: axes, **{name: dict(axes) for name in output_names}}
    # whole or not at all: the service must never load a torn model
    with warnings.catch_warnings(), written_whole(path) as temp:
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter's
        torch.onnx.export(model, (example,), str(temp), input_names=[input_name],
                          output_names=list(output_names), dynamic_axes=dynamic,
                          opset_version=17, dynamo=False)
