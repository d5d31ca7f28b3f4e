"""What the two training scripts share: common options, and a resumable run (cosine learning rate,
a wall-time budget, JSON-lines log, ``last.pt`` written atomically, ``best.pt`` on validation)."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch


def parse_size(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def add_common_args(ap: argparse.ArgumentParser, size: str, batch: int, lr: float, steps: int, save_every: int) -> None:
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--size", default=size, help="network input W x H (sides divisible by 32)")
    ap.add_argument("--backbone", default="light", help="light, light2x, resnet18, resnet34, resnext50_32x4d")
    ap.add_argument("--imagenet", type=Path, default=None, help="local torchvision-format ImageNet weights")
    ap.add_argument("--init", type=Path, default=None,
                    help="start from the weights of this checkpoint (best.pt, last.pt or models/torch/*.pt) "
                         "with a fresh optimiser and schedule: fine-tuning")
    ap.add_argument("--batch", type=int, default=batch)
    ap.add_argument("--lr", type=float, default=lr)
    ap.add_argument("--steps", type=int, default=steps)
    ap.add_argument("--minutes", type=float, default=0, help="stop after this much wall time (0 = no limit)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--save-every", type=int, default=save_every)
    ap.add_argument("--seed", type=int, default=0)


def load_init(net: torch.nn.Module, path: Path, meta: dict) -> None:
    """Load a checkpoint's weights into ``net`` for fine-tuning, and note in ``meta`` (the new run's)
    where they came from: ``init`` (path, step, its training data) and the union of both runs'
    ``trained_on``. Refuses (SystemExit, one line) a checkpoint of another architecture or class count."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    weights = state.get("model", state)
    try:
        net.load_state_dict(weights)
    except RuntimeError as e:
        lines = str(e).strip().splitlines()
        first = lines[1 if len(lines) > 1 else 0].strip()  # torch's first mismatch, below its header
        raise SystemExit(f"--init {path}: its weights do not fit this network ({first}); "
                         "use the same --backbone and classes it was trained with") from None
    before = state.get("meta", {}).get("trained_on", [])
    meta["init"] = {"checkpoint": str(path), "step": int(state.get("step", 0)), "trained_on": before}
    if "widened_from" in state.get("meta", {}):  # export.widen's checkpoint: the trained net it holds
        meta["init"]["widened_from"] = state["meta"]["widened_from"]
    meta["trained_on"] = list(dict.fromkeys([*before, *meta.get("trained_on", [])]))


class Run:
    """Resumable training state in ``out``. ``better(metric, value)`` decides what best.pt keeps."""

    def __init__(self, args, net, opt, meta: dict, lr_floor: float, higher_is_better: bool):
        self.args, self.net, self.opt, self.meta = args, net, opt, meta
        self.lr_floor = lr_floor
        self.higher = higher_is_better
        self.out: Path = args.out
        self.out.mkdir(parents=True, exist_ok=True)
        self.step = 0
        self.best = -math.inf if higher_is_better else math.inf
        ckpt = self.out / "last.pt"
        if ckpt.exists():
            state = torch.load(ckpt, map_location="cpu", weights_only=True)
            net.load_state_dict(state["model"])
            opt.load_state_dict(state["optim"])
            self.step, self.best = state["step"], state["best"]
            print(f"resumed at step {self.step}", flush=True)
        (self.out / "meta.json").write_text(json.dumps(meta, indent=2))
        self.log = open(self.out / "log.jsonl", "a")
        self.t0 = time.time()

    def set_lr(self) -> None:
        """Cosine decay from lr to lr * lr_floor over the planned steps."""
        a = self.args
        frac = min(self.step, a.steps) / a.steps
        for g in self.opt.param_groups:
            g["lr"] = a.lr * (self.lr_floor + (1 - self.lr_floor) * 0.5 * (1 + math.cos(math.pi * frac)))

    def record(self, entry: dict) -> None:
        self.log.write(json.dumps(entry) + "\n")
        self.log.flush()
        print(entry, flush=True)

    @property
    def minutes(self) -> float:
        return (time.time() - self.t0) / 60

    def after_step(self, loss: float, terms: dict | None = None) -> bool:
        """Log, checkpoint and say whether to stop. Call once per optimiser step."""
        self.step += 1
        if self.step % 20 == 0:
            self.record({"step": self.step, "loss": loss, **(terms or {}), "min": round(self.minutes, 2)})
        out_of_time = bool(self.args.minutes) and self.minutes > self.args.minutes
        done = self.step >= self.args.steps or out_of_time
        if self.step % self.args.save_every == 0 or done:
            self.checkpoint()
        return done

    def checkpoint(self) -> None:
        metrics = self.validate() if self.validate else {}
        if metrics:
            self.record({"step": self.step, "val": {k: v for k, v in metrics.items() if isinstance(v, float)}})
            value = metrics[self.metric]
            if (value > self.best) if self.higher else (value < self.best):
                self.best = value
                torch.save({"model": self.net.state_dict(), "step": self.step, "val": metrics, "meta": self.meta},
                           self.out / "best.pt")
        state = {"model": self.net.state_dict(), "optim": self.opt.state_dict(), "step": self.step, "best": self.best,
                 "meta": self.meta}
        torch.save(state, self.out / "last.pt.tmp")
        (self.out / "last.pt.tmp").replace(self.out / "last.pt")

    validate = None  # callable returning a metrics dict, set by the script
    metric = ""

    def finish(self) -> None:
        if not (self.out / "best.pt").exists():
            torch.save({"model": self.net.state_dict(), "step": self.step, "val": {}, "meta": self.meta},
                       self.out / "best.pt")
