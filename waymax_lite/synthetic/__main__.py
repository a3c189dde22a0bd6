"""`python -m waymax_lite.synthetic {report,write,show}`."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m waymax_lite.synthetic")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("report", help="data checks over generated scenes")
    r.add_argument("--num", type=int, default=1000)
    r.add_argument("--split", default="synthetic-val")
    r.add_argument("--start", type=int, default=0)
    r.add_argument("--json", default=None, help="also write the report as JSON here")
    w = sub.add_parser("write", help="write a split as shards")
    w.add_argument("out")
    w.add_argument("--split", default="synthetic-val")
    w.add_argument("--num", type=int, default=1000)
    w.add_argument("--start", type=int, default=0)
    w.add_argument("--shard-size", type=int, default=100)
    s = sub.add_parser("show", help="render scenes to a PNG")
    s.add_argument("out")
    s.add_argument("--split", default="synthetic-val")
    s.add_argument("--index", type=int, nargs="+", default=[0])
    s.add_argument("--t", type=int, default=10)
    args = ap.parse_args(argv)
    from waymax_lite.synthetic import report

    if args.cmd == "report":
        res = report.run_report(args.num, args.split, start=args.start)
        print(report.format_report(res))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(res, f, indent=2)
    elif args.cmd == "write":
        files = report.write_split(
            args.out,
            args.split,
            range(args.start, args.start + args.num),
            shard_size=args.shard_size,
        )
        print("\n".join(files))
    else:
        import numpy as np

        from waymax_lite import viz
        from waymax_lite.synthetic import generate_scenario

        imgs = []
        for k in args.index:
            st, info = generate_scenario(args.split, k)
            imgs.append(
                viz.render_state(
                    st,
                    args.t,
                    use_log=True,
                    size_px=480,
                    view_radius_m=60,
                    extra_text=f"{info.layout}: {info.intention_name}",
                )
            )
        viz.save_png(np.concatenate(imgs, 1), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
