"""Command line: ``photoforce run FOLDER``, ``photoforce simulate CONFIG``, …

Every error the user can fix is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from photoforce import __version__
from photoforce.config import ConfigError, load_scene


def _run(args: argparse.Namespace) -> int:
    from photoforce.executor import make_executor
    from photoforce.io import list_frames
    from photoforce.pipeline import run_folder
    from photoforce.progress import RunProgress

    folder = Path(args.folder)
    scene_path = Path(args.scene) if args.scene else folder / "scene.toml"
    scene = load_scene(scene_path)
    out = Path(args.out) if args.out else folder.parent / f"{folder.name}_out"
    total = len(list_frames(folder, scene))
    with make_executor(args.executor) as executor, RunProgress(
            total, bars=False if args.quiet else None) as progress:
        summary = run_folder(folder, out, scene, executor=executor, resume=not args.no_resume,
                             progress=progress)
    failed = summary[summary["status"] == "error"]
    print(
        f"{len(summary)} frame(s): {len(summary) - len(failed)} done, {len(failed)} failed; "
        f"outputs in {out}"
    )
    for row in failed.itertuples():
        print(f"  {row.frame}: {row.message}", file=sys.stderr)
    return 1 if len(failed) == len(summary) else 0


def _simulate(args: argparse.Namespace) -> int:
    from photoforce.packing import run_simulation_config

    paths = run_simulation_config(args.config, args.out)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _correlate(args: argparse.Namespace) -> int:
    from photoforce import pegs_format
    from photoforce.io import write_csv, write_json
    from photoforce.pipeline import correlate_state, read_run

    source = Path(args.input)
    if (source / "frames").is_dir():
        frames = read_run(source)
        friction = args.friction
        if friction is None:
            friction = load_scene(source / "scene.toml").friction
    else:
        if args.meters_per_pixel is None or args.friction is None:
            raise ValueError(f"{source}: a PeGS folder needs --meters-per-pixel and --friction")
        grains, contacts = pegs_format.read_pegs(
            *pegs_format.find_pegs_files(source), meters_per_pixel=args.meters_per_pixel
        )
        frames = [
            (g, contacts[contacts["frame"] == f]) for f, g in grains.groupby("frame", sort=True)
        ]
        friction = args.friction
    tables, numbers = correlate_state(frames, friction=friction, c=args.c)
    out = Path(args.out)
    write_csv(out / "radial.csv", tables["radial"])
    write_csv(out / "cuts.csv", tables["cuts"])
    write_json(out / "correlation.json", {"input": str(source), **numbers})
    print(
        f"{numbers['frames']} frame(s), {numbers['grains_per_frame']:.0f} grains each: "
        f"z = {numbers['z']:.2f}, tau/gamma = {numbers['tau_over_gamma']:.3f}; "
        f"wrote {out}/radial.csv, cuts.csv, correlation.json"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="photoforce",
        description="Photoelastic images of granular packings to contact forces, grain stress "
        "tensors and stress correlations.",
    )
    parser.add_argument("--version", action="version", version=f"photoforce {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log each stage of each frame with its time")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser("run", help="reduce a biax image folder: detect, contacts, forces, stress")
    run.add_argument("folder", help="folder of frames (and its scene.toml)")
    run.add_argument("--scene", help="scene config (default: FOLDER/scene.toml)")
    run.add_argument("--out", help="output folder (default: FOLDER_out beside FOLDER)")
    run.add_argument(
        "--executor",
        default="processes",
        help="how grains are spread over cores: serial, processes[:N] (default: all cores) "
        "or dask[://scheduler-address]",
    )
    run.add_argument(
        "--no-resume", action="store_true", help="redo frames whose outputs already exist"
    )
    run.add_argument(
        "-q", "--quiet", action="store_true",
        help="no progress bars: one plain line per frame (also what a non-terminal gets)",
    )
    run.set_defaults(handler=_run)

    sim = sub.add_parser("simulate", help="make a jammed packing from a simulation config")
    sim.add_argument("config", help="simulation TOML (see pipelines/simulate.toml)")
    sim.add_argument("--out", required=True, help="output folder")
    sim.set_defaults(handler=_simulate)

    cor = sub.add_parser(
        "correlate", help="S(q)K(γ), cuts and theory fit of the frames of one state"
    )
    cor.add_argument("input", help="a `photoforce run` output folder, or a PeGS output folder")
    cor.add_argument("--out", required=True, help="output folder")
    cor.add_argument("--friction", type=float, help="μ (default: the run's scene)")
    cor.add_argument("--c", type=float, default=2.0, help="c in K(γ) (default 2.0)")
    cor.add_argument("--meters-per-pixel", type=float, help="PeGS input: image scale (m/px)")
    cor.set_defaults(handler=_correlate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return args.handler(args)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"photoforce {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
