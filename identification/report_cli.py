"""``busmap report OUT``: OUT/report.html (self-contained) and OUT/run.json."""
from __future__ import annotations

from pathlib import Path

from acquisition.settings import Settings


def report_command(sub) -> None:
    p = sub.add_parser("report", help="one HTML report and run.json of a run folder",
                       description="Collect every stage's JSON of a run folder into OUT/run.json "
                                   "and a self-contained OUT/report.html (plots embedded): what "
                                   "could not be identified and why, time per stage, figures, "
                                   "plots ([identification.report]).")
    p.add_argument("out", type=Path, help="the run folder (busmap run -o OUT)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.report import build_report

    result = build_report(args.out, Settings.load(args.config))
    for item in result["not_identified"]:
        print(f"not identified ({item['stage']}): {item['what']}: {item['why']}")
    print(f"report -> {args.out / 'report.html'}\nfigures -> {args.out / 'run.json'}")
    return 0
