"""``flexmpc replay FILE.mcap``: a recording back onto the ROS 2 graph, or offline through blocks.

Online (default), as ``ros2 bag play``: every message is published again as raw CDR on its
topic, with its recorded QoS and its original timing (``--rate`` scales the speed, ``--topics``
selects, ``--clock`` publishes the recording's time on ``/clock``). The domain is the
environment's ``ROS_DOMAIN_ID`` unless ``--domain-id`` is given.

Offline (``--offline --through {observer,mpc,pid} --out FILE.mcap``): no ROS; the recorded
measurements go through the named block in-process (built from the recording's metadata) and
its outputs are written beside the originals under ``/flexmpc/replay/...``; the summary gives
the largest difference to the recorded outputs.

Exit status: 0 done; 1 unreadable recording or replay failure; 2 bad arguments.
"""
from __future__ import annotations

import sys

from flexmpc_ros.commands._common import emit_json

HELP = "publish a recording back with its timing (as ros2 bag play), or feed it offline " \
       "through observer/mpc/pid"


def add_arguments(p) -> None:
    p.add_argument("file", metavar="FILE.mcap", help="recording to replay")
    p.add_argument("--rate", type=float, default=1.0, metavar="R",
                   help="playback speed factor (default 1)")
    p.add_argument("--topics", nargs="+", default=None, metavar="T",
                   help="replay only these topics")
    p.add_argument("--clock", action="store_true",
                   help="publish the recording's time on /clock (for use_sim_time nodes)")
    p.add_argument("--delay", type=float, default=0.5, metavar="S",
                   help="wait this long after creating the publishers (default 0.5 s)")
    p.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds until every topic has a subscriber")
    p.add_argument("--domain-id", type=int, default=None, metavar="N",
                   help="ROS domain id (default: ROS_DOMAIN_ID)")
    p.add_argument("--offline", action="store_true",
                   help="no ROS: feed the measurements through --through in-process")
    p.add_argument("--through", choices=("observer", "mpc", "pid"), default=None,
                   help="block(s) of --offline")
    p.add_argument("--out", metavar="FILE.mcap", default=None, help="output of --offline")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(_parser=p)


def run(args) -> int:
    from pathlib import Path

    parser = args._parser
    if not args.rate > 0:
        parser.error(f"--rate must be positive, got {args.rate}")
    if args.offline and (args.through is None or args.out is None):
        parser.error("--offline needs --through {observer,mpc,pid} and --out FILE.mcap")
    if not args.offline and (args.through is not None or args.out is not None):
        parser.error("--through and --out go with --offline")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        parser.error(f"--domain-id must be in 0..232, got {args.domain_id}")
    if not Path(args.file).is_file():
        print(f"flexmpc replay: error: no such recording: {args.file}", file=sys.stderr)
        return 2

    from flexmpc_ros.recording.reader import RecordingError
    from flexmpc_ros.ros.replay import ReplayError, replay_offline, replay_online

    try:
        if args.offline:
            if Path(args.out).resolve() == Path(args.file).resolve():
                parser.error("--out must differ from the input recording")
            out = replay_offline(args.file, args.through, args.out)
        else:
            out = replay_online(args.file, rate=args.rate, topics=args.topics,
                                clock=args.clock, delay_s=args.delay, domain_id=args.domain_id,
                                wait_for_subscribers=args.wait_for_subscribers)
    except (ReplayError, RecordingError, OSError, ValueError) as exc:
        print(f"flexmpc replay: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("flexmpc replay: interrupted", file=sys.stderr)
        return 130
    if args.json:
        emit_json(out)
    elif args.offline:
        print(f"fed {out['measurements']} measurements through {out['through']}; wrote "
              f"{', '.join(f'{t} ({n})' for t, n in out['outputs'].items())} to {out['out']}")
        for key in ("max_abs_diff_estimate", "max_abs_diff_command_nm"):
            print(f"  {key}: {out[key]:.3g} (against the recorded values)")
    else:
        print(f"replayed {out['messages']} messages in {out['wall_s']:.2f} s "
              f"(recording span {out['bag_span_s']:.2f} s, rate {out['rate']:g}); "
              f"largest lag {out['max_lag_ms']:.2f} ms")
    return 0
