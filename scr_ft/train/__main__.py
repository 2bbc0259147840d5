"""`python -m scr_ft.train <train flags>`: what torchrun/srun start on every rank (see jobs/)."""

import argparse
import sys

from .cli import add_train_arguments, cmd_train


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scr_ft.train")
    add_train_arguments(parser)
    return cmd_train(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
