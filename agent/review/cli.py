"""`ecot-agent review`: summaries, plots, videos, comparisons and crash recovery of MCAP
recordings. `add_commands(subparsers)` registers it.

    ecot-agent review FILE.mcap|DIR [--json] [--plot OUT.png] [--video OUT.mp4]
    ecot-agent review compare A B [--json]
    ecot-agent review recover FILE [-o OUT]
"""

from __future__ import annotations

import json
import sys

USAGE = """ecot-agent review FILE.mcap|DIR [--json] [--plot OUT.png] [--video OUT.mp4]
       ecot-agent review compare A B [--json]
       ecot-agent review recover FILE [-o OUT]"""


def add_commands(sub) -> None:
    p = sub.add_parser("review", help="summarise, plot, compare or recover MCAP recordings",
                       usage=USAGE, description=__doc__.split("\n\n")[0])
    p.add_argument("target", help="a recording, a directory of them, `compare` or `recover`")
    p.add_argument("more", nargs="*", help=argparse_suppress())
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="latency over time, histograms, reasoning")
    p.add_argument("--video", metavar="OUT.mp4", help="camera frames with trace/action/safety")
    p.add_argument("-o", "--out", metavar="OUT", help="recover: the rebuilt file")
    p.set_defaults(func=run)


def argparse_suppress():
    import argparse
    return argparse.SUPPRESS


def _fail(text: str) -> int:
    print(f"ecot-agent review: error: {text}", file=sys.stderr)
    return 2


def run(args) -> int:
    try:
        if args.target == "compare":
            if len(args.more) != 2:
                return _fail("usage: ecot-agent review compare A B")
            return _compare(args)
        if args.target == "recover":
            if len(args.more) != 1:
                return _fail("usage: ecot-agent review recover FILE [-o OUT]")
            return _recover(args)
        if args.more:
            return _fail(f"unexpected arguments {args.more}\n{USAGE}")
        return _review(args)
    except FileNotFoundError as e:
        return _fail(str(e))
    except FileExistsError as e:
        return _fail(f"{e.filename or e} exists; pass -o OUT")


def _review(args) -> int:
    from .reader import recordings, scan
    from .summary import render, summarize_scans
    paths = recordings(args.target)
    if not paths:
        return _fail(f"no .mcap files under {args.target}")
    scans = [scan(p) for p in paths]
    summary = summarize_scans(scans)
    if args.plot:
        from .plots import plot
        plot(scans, args.plot, title=str(args.target))
        summary["plot"] = args.plot
    if args.video:
        from .video import render as render_video
        color = sum(n for t, n in summary["topics"].items() if t.endswith("/color"))
        span = sum(e["recorded_s"] for e in summary["episodes"]) or 1.0
        fps = min(60.0, max(1.0, round(color / span))) if color else 15.0
        summary["video"] = {"path": args.video, "frames": render_video(paths, args.video, fps),
                            "fps": fps}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(render(summary))
        for key in ("plot", "video"):
            if key in summary:
                v = summary[key]
                print(f"{key}: {v if isinstance(v, str) else v['path']}")
    cut = [f for f in summary["files"] if not f["complete"]]
    for f in cut:
        print(f"note: {f['path']} was cut short; `ecot-agent review recover {f['path']}` "
              "rebuilds an indexed copy", file=sys.stderr)
    return 0


def _compare(args) -> int:
    from .compare import compare, render
    from .summary import summarize
    a, b = (summarize(x) for x in args.more)
    rows = compare(a, b)
    if args.json:
        print(json.dumps({"a": args.more[0], "b": args.more[1],
                          "rows": [dict(zip(("metric", "a", "b", "delta"), r)) for r in rows]},
                         indent=2))
    else:
        print(f"A = {args.more[0]}\nB = {args.more[1]}\n")
        print(render(rows, "A", "B"))
    return 0


def _recover(args) -> int:
    from .recover import recover
    r = recover(args.more[0], args.out)
    if args.json:
        print(json.dumps(r.__dict__, indent=2))
    else:
        state = "was complete" if r.complete else f"stopped at: {r.stopped_at or 'end of data'}"
        print(f"recovered {r.messages} messages from {r.source} ({state}) into {r.out}")
    return 0
