"""Command line: ``photoforce run FOLDER``, ``photoforce simulate CONFIG``, …

Every error the user can fix (:class:`~photoforce.errors.InputError`, or an OS
error on a file they named) is one line on stderr and exit status 2; anything
else is a bug and shows its traceback. ``run`` exits 1 when no frame succeeded
(with ``--strict``: when any frame failed).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from photoforce import __version__
from photoforce.config import load_scene
from photoforce.errors import InputError
from photoforce.io import display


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
                             progress=progress, strict=args.strict)
    failed = summary[summary["status"] == "error"]
    print(
        f"{len(summary)} frame(s): {len(summary) - len(failed)} done, {len(failed)} failed; "
        f"outputs in {out}"
    )
    for row in failed.itertuples():
        print(f"  {row.frame}: {row.message}", file=sys.stderr)
    if not args.no_report:
        _report_after_run(out)
    return 1 if len(failed) == len(summary) or (args.strict and len(failed)) else 0


def _report_after_run(out: Path) -> None:
    """Write the run's QC report; a failure is one line on stderr and leaves the run as it is."""
    from photoforce.report import REPORT_NAME, write_report

    try:
        print(f"report: {write_report(out)}")
    except Exception as exc:  # whatever failed, the run's outputs and exit status stand
        logging.getLogger(__name__).info("report failed", exc_info=True)
        print(f"photoforce run: report {out / REPORT_NAME} not written: "
              f"{type(exc).__name__}: {exc}", file=sys.stderr)


def _report(args: argparse.Namespace) -> int:
    from photoforce.report import write_report

    print(f"wrote {write_report(args.out, presets=not args.no_presets)}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from photoforce.calibrate import calibrate_series, read_loads
    from photoforce.io import write_csv, write_json

    folder = Path(args.folder)
    scene = load_scene(Path(args.scene) if args.scene else folder / "scene.toml")
    loads = read_loads(Path(args.loads) if args.loads else folder / "loads.csv")
    paths = [folder / name for name in loads["file"]]
    table, numbers = calibrate_series(paths, loads["load_N"].to_numpy(), scene,
                                      axis=np.radians(args.axis_deg))
    out = Path(args.out)
    write_csv(out / "calibration.csv", table)
    write_json(out / "calibration.json", {"folder": display(folder), **numbers})
    print(f"{numbers['used']} of {numbers['images']} image(s): fitted/applied = "
          f"{numbers['slope']:.4g} (R² {numbers['r2']:.4f}, scatter {numbers['scatter']:.1%}); "
          f"fringe value {numbers['fringe_value']:.4g} N/m (scene: "
          f"{numbers['nominal_fringe_value']:.4g}); wrote {out}/calibration.csv, .json")
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from photoforce.errors import InputError
    from photoforce.packing import PackingError, run_simulation_config

    try:
        paths = run_simulation_config(args.config, args.out)
    except PackingError as exc:  # a relaxation or shear that failed: one line, the file named
        raise InputError(f"{args.config}: {exc}") from None
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _correlate(args: argparse.Namespace) -> int:
    from photoforce import states
    from photoforce.errors import InputError
    from photoforce.windows import parse_region

    frames, labels, friction, scale = states.load_solved(
        args.input, fmt=args.format, meters_per_pixel=args.meters_per_pixel,
        friction=args.friction, tangential_sign=args.tangential_sign)
    region, kind = parse_region(args.region, scale=scale)
    exclude = tuple(k for k in args.exclude.split(",") if k) if args.exclude else ()
    qc = {"exclude": exclude, "max_imbalance": args.max_imbalance,
          "max_flagged": args.max_flagged}
    results, table = states.correlate_frames(
        frames, labels, friction=friction, select=args.frames, states=args.states, qc=qc,
        c=args.c, region=region, region_kind=kind, geometry=args.geometry, taper=args.taper,
        profile=args.profile, fit_qd=args.fit_qd, bootstrap=args.bootstrap,
        boundary_imbalance=args.boundary_imbalance)
    if not results:
        raise InputError(f"{args.input}: no frame left to correlate; " + "; ".join(
            f"frame {r.frame}: {r.reason or r.status}" for r in table.itertuples()))
    states.write_results(args.out, results, table, source=str(args.input), plot=args.plot)
    for row in table[table["status"] == "excluded"].itertuples():
        print(f"excluded frame {row.frame}: {row.reason}")
    for r in results:
        n, fit = r.numbers, r.numbers["isotropic_fit_at_K_gamma"]
        xi = (f"xi/D = {fit['xi'] / n['D']:.3g} ± {fit['xi_err'] / n['D']:.2g}"
              if "xi" in fit else "xi not fitted")
        print(f"state {r.name}: {n['frames']} frame(s), {n['grains_per_frame']:.0f} grains "
              f"each in a {n['region']['kind']} ({n['geometry']}): z = {n['z']:.2f}, "
              f"tau/gamma = {n['tau_over_gamma']:.3f}, c = {n['c']:g}, {xi} "
              f"({fit['status']}{': ' + fit['message'] if fit.get('message') else ''})")
    print(f"wrote {args.out}: frames.csv and, per state, radial.csv, cuts.csv, "
          f"real_space.csv, correlation.json{' and figures' if args.plot else ''}")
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
    run.add_argument(
        "--strict", action="store_true",
        help="exit 1 when any frame fails (default: only when none succeeds), and stop on "
        "an internal error instead of recording it",
    )
    run.add_argument(
        "--no-report", action="store_true",
        help="do not write the QC report OUT/report.html (see `photoforce report`)",
    )
    run.set_defaults(handler=_run)

    rep = sub.add_parser(
        "report", help="write the QC report OUT/report.html of a run output (one HTML file)"
    )
    rep.add_argument("out", help="a `photoforce run` output folder")
    rep.add_argument(
        "--no-presets", action="store_true",
        help="skip re-solving the first frame with truth with each solver preset "
        "(the error-against-run-time table; costs about 3x that frame's solve)",
    )
    rep.set_defaults(handler=_report)

    cal = sub.add_parser(
        "calibrate", help="fringe value from a disk squeezed diametrically at known loads")
    cal.add_argument("folder", help="folder of calibration images (and its scene.toml)")
    cal.add_argument("--loads", help="CSV with columns file, load_N (default: FOLDER/loads.csv)")
    cal.add_argument("--scene", help="scene config (default: FOLDER/scene.toml)")
    cal.add_argument("--axis-deg", type=float, default=90.0,
                     help="load axis, degrees from +x towards +y (y down): 90 = vertical press")
    cal.add_argument("--out", required=True, help="output folder")
    cal.set_defaults(handler=_calibrate)

    sim = sub.add_parser("simulate", help="make a jammed packing from a simulation config")
    sim.add_argument("config", help="simulation TOML (see pipelines/simulate.toml)")
    sim.add_argument("--out", required=True, help="output folder")
    sim.set_defaults(handler=_simulate)

    cor = sub.add_parser(
        "correlate",
        help="S(q)K(γ), cuts, C(r) and theory fits of solved-force frames, state by state",
    )
    cor.add_argument("input", help="a `photoforce run` output, a PeGS output folder or a "
                     "RigidLibrary matrix set (*_ParticleData.dlm, *_NormWeighted…)")
    cor.add_argument("--out", required=True, help="output folder")
    cor.add_argument("--format", default="auto", choices=("auto", "run", "pegs", "rigid"),
                     help="input format (default: what the folder holds)")
    cor.add_argument("--friction", type=float, help="μ (default: the run's scene)")
    cor.add_argument("--c", type=float, default=2.8, help="c in K(γ) (default 2.8, the paper's)")
    cor.add_argument("--meters-per-pixel", type=float,
                     help="PeGS/RigidLibrary input: image scale (m/px)")
    cor.add_argument("--tangential-sign", type=float, default=1.0, choices=(1.0, -1.0),
                     help="PeGS/RigidLibrary input: sign of their tangential force (default +1)")
    cor.add_argument("--frames", help="frame numbers to use, inclusive ranges: 1:10,15")
    cor.add_argument("--states", default="all",
                     help="all (one state), step (each frame), step:K (K consecutive frames) "
                     "or gamma:N (N bins of equal count on the frames' γ)")
    cor.add_argument("--region", default="auto",
                     help="auto (an annulus when the grains fill a ring, else their outline), "
                     "annulus, mask, or in px annulus:cx,cy,r_in,r_out, disk:cx,cy,r, "
                     "rect:x0,y0,x1,y1, polygon:x1,y1,x2,y2,…")
    cor.add_argument("--geometry", default="auto", choices=("auto", "polar", "cartesian"),
                     help="analysis axes: polar (local radial/azimuthal, annulus) or cartesian "
                     "(the state's Σ); default polar for an annulus")
    cor.add_argument("--profile", default="auto", choices=("auto", "radial", "none"),
                     help="radial: remove a fitted Γ(ρ) first (default for polar)")
    cor.add_argument("--taper", type=float,
                     help="taper width in small-grain diameters D (default min(3, width/4D))")
    cor.add_argument("--fit-qd", type=float, default=2.0,
                     help="fit the theory at q_trust < q < FIT_QD/D (default 2, below the peak)")
    cor.add_argument("--exclude", default="",
                     help="leave out grains flagged by QC: nonpositive,coulomb,imbalance")
    cor.add_argument("--max-imbalance", type=float, default=0.5,
                     help="net-force outlier: |Σf|/Σ|f_n| above this (default 0.5)")
    cor.add_argument("--boundary-imbalance", type=float, default=0.2,
                     help="leave out grains within a diameter of the region's boundary whose "
                     "|Σf|/Σ|f_n| exceeds this: their wall forces are unknown (default 0.2)")
    cor.add_argument("--max-flagged", type=float, default=0.25,
                     help="a frame with more flagged grains than this share fails QC (0.25)")
    cor.add_argument("--bootstrap", type=int, default=200,
                     help="bootstrap resamples of a state's frames for error bars (200)")
    cor.add_argument("--plot", action="store_true",
                     help="write the figures too (needs matplotlib: the extra `plot`)")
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
    except InputError as exc:
        print(f"photoforce {args.command}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file the user named: missing, unreadable, not writable
        where = f"{display(exc.filename)}: " if exc.filename else ""
        print(f"photoforce {args.command}: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
