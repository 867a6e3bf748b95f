"""``busmap decode REC -o DIR``: a recording to one parquet table per J1939 message."""
from __future__ import annotations

import sys
from pathlib import Path

from acquisition.settings import Settings


def decode_command(sub) -> None:
    p = sub.add_parser("decode", help="decode a recording into parquet tables, one per message",
                       description="Decode J1939 frames (MCAP, or any importable log) with "
                                   "busmap's DBC into parquet tables in physical units; "
                                   "not-available and error values become nulls.")
    p.add_argument("recording", type=Path, help="an .mcap file, a folder of rotated .mcap files, "
                                                  "or a log in any format busmap imports")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for the tables")
    p.add_argument("--dbc", type=Path, default=None, help="DBC to decode with (default: "
                                                           "[decode] dbc in pipeline.toml)")
    p.add_argument("--mcap", type=Path, default=None, metavar="FILE.mcap",
                   help="also write the decoded signals as MCAP for Foxglove (one JSON channel "
                        "per message, GPS as foxglove.LocationFix; pipeline.toml [foxglove])")
    p.add_argument("--quiet", action="store_true", help="print no summary table")
    p.set_defaults(func=run)


def run(args) -> int:
    from dataclasses import asdict

    from acquisition.formats import ImportReport, read_frames
    from identification.decode import decode_batches, format_summary, write_summary

    settings = Settings.load(args.config)
    cfg = settings.section("decode")
    if args.mcap is not None:
        from identification.foxglove import settings_for

        settings_for(settings)  # a missing [foxglove] key fails before the decoding
    dbc = args.dbc or settings.resolve(cfg["dbc"])
    progress = _Progress(sys.stderr) if sys.stderr.isatty() else None
    report = ImportReport(str(args.recording), "")
    batches = read_frames(args.recording, report=report)
    summary, _ = decode_batches(batches, dbc, args.output, chunk_frames=cfg["chunk_frames"],
                                compression=cfg["compression"], threads=cfg["threads"],
                                repeat_horizon_s=cfg["repeat_horizon_s"],
                                transport=settings.section("decode.transport"),
                                anomalies=settings.section("decode.anomalies"),
                                progress=progress)
    if progress:
        progress.done()
    summary["input"] = asdict(report)
    summary["dbc"] = str(dbc)
    write_summary(summary, args.output / "summary.json")
    if not args.quiet:
        print(format_summary(summary))
        _print_input_problems(report)
        print(f"\ntables and summary.json in {args.output}")
    if args.mcap is not None:
        from identification.foxglove import export_decoded, format_export

        result = export_decoded(args.output, args.mcap, settings)
        if not args.quiet:
            print(format_export(result))
    return 0


class _Progress:
    """A one-line frame counter on a terminal, at most a few updates a second."""

    def __init__(self, stream) -> None:
        import time

        self.stream = stream
        self.clock = time.monotonic
        self.last = 0.0

    def __call__(self, frames: int) -> None:
        now = self.clock()
        if now - self.last > 0.25:
            self.last = now
            self.stream.write(f"\rdecoding: {frames:,} frames")
            self.stream.flush()

    def done(self) -> None:
        self.stream.write("\r" + " " * 40 + "\r")


def _print_input_problems(report) -> None:
    """What the reader could not read: rejected lines, a file cut off mid-chunk."""
    if report.rejected:
        print(f"\n{report.path}: {report.rejected} lines rejected, e.g.:")
        for line_no, reason, text in report.rejected_examples[:5]:
            print(f"  line {line_no}: {reason}: {text[:60]}")
    for note in report.notes:
        print(f"note: {note}")
