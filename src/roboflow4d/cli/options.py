"""Options that several commands share."""

from __future__ import annotations

import argparse


def readout_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--readout", action="append", default=[], metavar="KEY=VALUE",
                   help="how the goal reader is read, e.g. glimpse_spread=1.5 or fallback_peak=0.25 (no retraining)")


def set_threads(args: argparse.Namespace) -> None:
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
