"""``vloc-data generate PRESET --out DIR [--seed N] [--size small|paper] [--structures] [--tilt DEG]``."""

from __future__ import annotations

import argparse
import time

from vloc_runtime.progress import Progress

from vloc_train.data.synth.generate import PRESETS, SIZES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = (
        "Render a dataset from the synthetic aerial world (80 m x 80 m town, exact geometry).\n\n"
        + "\n".join(f"  {name:<13} {text}" for name, text in PRESETS.items())
        + "\n\nThe same preset, seed and size always give byte-identical files. The folder is written\n"
        "atomically (a hidden temp folder renamed at the end); re-running an identical request\n"
        "returns at once. Layouts and conventions: docs/synthetic_world.md.\n\n"
        "--structures (segmentation, flight) stands buildings, trees, cars, benches and poles up as\n"
        "3-D solids with exact depth, masks and occlusion; without it the world is flat, as before."
    )
    parser.epilog = ("examples:\n  vloc-data generate pairs --out datasets/pairs_small\n"
                     "  vloc-data generate markers --size paper --seed 100 --out datasets/uavld_synth\n"
                     "  vloc-data generate flight --structures --out datasets/flight_3d\n"
                     "  vloc-data generate flight --structures --tilt 60 --out datasets/flight_3d_oblique")
    parser.add_argument("preset", choices=list(PRESETS), help="which dataset to make")
    parser.add_argument("--out", required=True, help="output folder (created; must be empty or absent)")
    parser.add_argument("--seed", type=int, default=0, help="world and sampling seed (default 0)")
    parser.add_argument("--size", choices=SIZES, default="small",
                        help="small: quick sets for tests and the quickstart; paper: the papers' dataset sizes")
    parser.add_argument("--overwrite", action="store_true", help="replace whatever is in --out")
    parser.add_argument("--structures", action="store_true",
                        help="segmentation and flight only: render 3-D buildings, trees, cars, benches and poles "
                             "(default: the flat world, byte-identical to earlier versions)")
    parser.add_argument("--tilt", type=float, default=None, metavar="DEG",
                        help="flight only: camera tilt below the horizon, 10..90 (default 90 = nadir)")


def run(args: argparse.Namespace) -> int:
    from vloc_train.data.synth.generate import generate

    started = time.perf_counter()
    with Progress(transient=False) as bar:
        out = generate(args.preset, args.out, seed=args.seed, size=args.size, overwrite=args.overwrite,
                       progress=bar, structures=args.structures, tilt_deg=args.tilt)
    print(f"{args.preset} ({args.size}, seed {args.seed}) -> {out}  [{time.perf_counter() - started:.1f} s]")
    return 0
