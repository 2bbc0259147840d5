"""`python -m scr_ft.train <train flags>`: what torchrun/srun start on every rank (see jobs/)."""

import argparse
import sys

from ..config.parse import parse_args
from ..errors import run_command
from .cli import add_train_arguments, cmd_train


def main(argv: list[str] | None = None) -> int:
    """Same flags, overrides and exit codes as `scr-ft train`."""
    parser = argparse.ArgumentParser(prog="python -m scr_ft.train")
    add_train_arguments(parser)
    return run_command(cmd_train, parse_args(parser, argv))


if __name__ == "__main__":
    sys.exit(main())
