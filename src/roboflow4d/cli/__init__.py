"""The ``roboflow4d`` command. Thin: it parses arguments, builds configs, and calls library functions. Its
subcommands live by what they do: :mod:`.data`, :mod:`.train`, :mod:`.evaluate`, :mod:`.run`."""

from __future__ import annotations

import argparse
import sys

from roboflow4d.errors import RoboFlow4DError


def build_parser() -> argparse.ArgumentParser:
    from roboflow4d.cli import data, evaluate, run, train

    parser = argparse.ArgumentParser(prog="roboflow4d", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (data, train, evaluate, run):
        module.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    from roboflow4d.processes import signal_raiser

    args = build_parser().parse_args(argv)
    args.argv = ["roboflow4d", *(sys.argv[1:] if argv is None else argv)]  # for the records a command writes
    stopped_by = []

    def stop(signum: int) -> KeyboardInterrupt:  # SIGTERM stops as Ctrl-C does: work is saved as it goes
        if signum == signal.SIGTERM:
            stopped_by.append(signum)
        return KeyboardInterrupt()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, signal_raiser(stop))
    try:
        args.func(args)
    except RoboFlow4DError as err:
        print(f"roboflow4d {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"roboflow4d {args.command}: {'terminated' if stopped_by else 'interrupted'}; finished work is "
              "kept, re-run the same command to continue", file=sys.stderr)
        return 143 if stopped_by else 130
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return 0
