"""``drhcc replay FILE``: a run rebuilt from its recording (summary, figures, a movie),
served live or republished on Zenoh."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from agents.net.bus import DEFAULT_ENDPOINT
from sim.cli import options, report
from sim.cli.options import EXIT_USAGE


def add_parser(sub: Any) -> None:
    """``drhcc replay``'s options."""
    parser = sub.add_parser("replay", help="rebuild a run (summary, figures) from its recording")
    parser.add_argument("file", help="a run.mcap (a truncated one works too)")
    parser.add_argument("--out", help="output folder (default: replay/ next to the file)")
    parser.add_argument(
        "--republish", action="store_true", help="publish the recorded samples on Zenoh again"
    )
    parser.add_argument("--speed", type=float, default=1.0, help="republish speed factor")
    parser.add_argument("--connect", action="append", help="router endpoint for --republish")
    from sim.record.movie import FPS, MAX_FRAMES

    parser.add_argument(
        "--movie",
        metavar="FILE",
        help="also draw the run frame by frame into FILE: .gif, or .mp4 with ffmpeg on PATH",
    )
    parser.add_argument(
        "--fps", type=int, default=FPS, help=f"movie frames per second [1/s] (default {FPS})"
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=MAX_FRAMES,
        help=f"movie: at most this many frames, updates evenly spaced (default {MAX_FRAMES})",
    )
    options.secure_option(parser)
    options.live_option(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``drhcc replay``: the run rebuilt from the file (or served, or republished); the
    exit code."""
    from sim.record.replay import load_recording, replay, republish

    path = Path(args.file)
    if not path.is_file():
        print(f"drhcc replay: {path} does not exist (give a run.mcap file)", file=sys.stderr)
        return EXIT_USAGE
    if args.movie:  # a bad --movie, --fps or --frames exits 2 before anything is done
        from sim.record.movie import check_movie

        check_movie(args.movie, args.fps, args.frames)
    if args.live:
        from sim.record.live import serve_recording

        if not (args.speed > 0 and args.speed < float("inf")):
            print("drhcc replay: --speed must be a positive number", file=sys.stderr)
            return EXIT_USAGE
        view = options.live_view(args, "drhcc replay")
        assert view is not None
        try:
            sent = serve_recording(path, view, args.speed)
        finally:
            view.close()
        print(f"served {sent} Foxglove messages")
        return 0
    if args.republish:
        if not (args.speed > 0 and args.speed < float("inf")):
            print("drhcc replay: --speed must be a positive number", file=sys.stderr)
            return EXIT_USAGE
        sent = republish(
            path, args.connect or [DEFAULT_ENDPOINT], args.speed, options.secure_dir(args)
        )
        print(f"republished {sent} samples")
        return 0
    out_dir = Path(args.out) if args.out else path.parent / "replay"
    try:
        paths = replay(path, out_dir)
        result, info = load_recording(path)
    except ValueError as err:
        print(f"drhcc replay: {err}", file=sys.stderr)
        return EXIT_USAGE
    from sim.record.outputs import summary_dict

    report.print_summary(summary_dict(result), "drhcc replay")
    if not info.complete:
        print(f"(the file is truncated: {info.updates} complete updates recovered)")
    print(f"outputs in {out_dir}/: " + ", ".join(sorted(p.name for p in paths.values())))
    if args.movie:
        from sim.record.movie import write_movie

        movie = write_movie(result, args.movie, fps=args.fps, max_frames=args.frames)
        print(f"movie in {movie.path} ({len(movie.steps)} frames at {args.fps} frames/s)")
    return 0
