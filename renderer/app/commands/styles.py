"""List the dance styles a generator knows (usable as --style NAME or in mixes)."""

from __future__ import annotations


def add_arguments(p):
    p.add_argument(
        "--generator",
        metavar="W.safetensors",
        default=None,
        help="dance generator weights (default: the shipped model)",
    )


def run(args):
    from generator.sampling import DanceGenerator

    for name in DanceGenerator.from_pretrained(args.generator).styles:
        print(name)
