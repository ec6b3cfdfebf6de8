"""`sguide up`: the whole stack on this machine under supervisord, in the foreground.

Fills deploy/supervisord.conf.template into runs/<run-id>/supervisord.conf (a router on
127.0.0.1:<port>, replay, learner, the evaluator and N actors, each restarted if it dies;
per-service logs in runs/<run-id>/logs/), runs ``supervisord -n`` on it as a child process
and prints one progress line every few seconds, read from the services' stats over Zenoh:
among its figures ``guided success`` (the actors' rolling success, switch and heuristics
included) and ``policy success`` (the DDPG policy alone, the evaluator's last
evaluation; the best policy so far is runs/<run-id>/policy_best.safetensors). Ctrl-C or
SIGTERM stops supervisord (which stops the services, actors first), checks that no
process of the stack is left, and exits 0.

supervisord restarts a service that exits; one whose process lives while its loop is stuck
(a deadlock, a blocked call, SIGSTOP) it cannot see. `StuckGuard` can: every service's
heartbeat (services/service_common.py) says how long its loop has not moved, and when that
(or the silence since its last heartbeat) passes ``up.stuck_s``, the guard SIGKILLs the
process through supervisord, which starts it again (nothing is lost: outboxes, chunk log,
checkpoints). Each restart is logged; every restart seen (and those of stuck services
apart) goes into the closing books (services/books.py).

The parts, each its own module: the supervisord configuration (services/supervisor_conf.py),
`Stack`, the same thing as a library (services/stack.py: ``sguide bench system`` and the
tests use it), and the watch while it runs (services/stack_watch.py); this module is the
command line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from sguide.common.config import (
    PRESETS,
    ConfigError,
    describe_presets,
    load_config,
    preset_overrides,
    with_preset,
)
from sguide.common.processes import install_shutdown
from sguide.common.rundir import RunDir
from sguide.common.transport import keys
from sguide.services.books import run_books
from sguide.services.stack import Stack
from sguide.services.stack_watch import watch_until_stopped
from sguide.services.supervisor_conf import StackError, StackOptions


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide up",
        description="Train with the whole stack on this machine: a Zenoh router, the replay, the learner,\n"
        "the evaluator and N actors under supervisord (each restarted if it dies). Runs in the\n"
        "foreground with a progress line every few seconds (guided success: the actors' episodes;\n"
        "policy success: the DDPG policy alone); Ctrl-C (or SIGTERM) stops everything and exits 0.\n"
        "Logs and the generated supervisord.conf go to runs/<run-id>/.",
        epilog="Watch from another terminal: sguide status --run-id ID [--connect tcp/127.0.0.1:PORT]\n"
        "Control: supervisorctl -c runs/ID/supervisord.conf status | restart actor:actor_00 | "
        "start viewer-proxy",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--run-id",
        default="default",
        help="run id: keys sg/<run-id>/..., runs/<run-id>/ (default: default)",
    )
    p.add_argument("--run-dir", type=Path, help="run directory (default runs/<run-id>)")
    p.add_argument(
        "--actors", type=int, default=2, help="actor processes (default 2; 0: none here)"
    )
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default 7447)")
    p.add_argument("--config", help="run config TOML, passed to every service")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="named configuration for every service, after --config and before --set "
        "(paper = the paper's method exactly; authors = the authors' published code; "
        "listed below)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override passed to every service (repeatable)",
    )
    p.add_argument(
        "--steps",
        type=int,
        help="total env-step budget, split over the actors; when every actor "
        "has done its share the stack stops (default: run until Ctrl-C). A killed actor comes "
        "back and does its share again",
    )
    p.add_argument(
        "--router-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="extra endpoint for the router, e.g. tcp/<lan-address>:7447 for other machines",
    )
    p.add_argument(
        "--router-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another machine's router to mesh with (repeatable)",
    )
    p.add_argument(
        "--viewer-port",
        type=int,
        default=9876,
        help="port of the (off by default) Rerun viewer proxy",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="authenticate and restrict every service: fresh credentials per role in "
        "runs/<run-id>/secrets/ (mode 0600), router with usrpwd auth and an access-control list "
        "from the key table (see deploy/README.md, Security)",
    )
    p.add_argument(
        "--every", type=float, default=5.0, help="seconds between progress lines (default 5)"
    )
    p.epilog += (
        "\n"
        + describe_presets()
        + (
            "\nA service whose main loop has not moved for up.stuck_s seconds (default 120; "
            "--set up.stuck_s=S, 0: never) is restarted through supervisord; the closing books "
            "count restarts and stuck_restarts."
        )
    )
    return p


def options_from_args(args: argparse.Namespace) -> StackOptions:
    return StackOptions(
        run_id=args.run_id,
        run_dir=args.run_dir,
        port=args.port,
        actors=args.actors,
        config=args.config,
        overrides=preset_overrides(args.preset) + list(args.set),
        steps=args.steps,
        router_listen=list(args.router_listen),
        router_connect=list(args.router_connect),
        viewer_port=args.viewer_port,
        secure=args.secure,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop = install_shutdown()
    try:
        if not args.every > 0:
            raise StackError(f"--every must be > 0, got {args.every}")
        # a bad file or override fails here, not in every service
        cfg = load_config(args.config, with_preset(args.preset, list(args.set), "sguide up"))
        stack = Stack(options_from_args(args))
        opts = stack.opts
        if opts.steps is not None and opts.steps_done >= opts.steps:
            print(
                f"sguide up: run {opts.run_id!r} already has {opts.steps_done} env steps "
                f"(--steps {opts.steps}); nothing to do — give a larger --steps to continue it"
            )
            return 0
        stack.start()
    except (ConfigError, keys.KeyExprError, StackError) as e:
        print(f"sguide up: {e}", file=sys.stderr)
        return 2
    rc = 1
    try:
        rc = watch_until_stopped(stack, stop, args.every, cfg.up.stuck_s)
    finally:
        print("sguide up: stopping (actors, evaluator, learner, replay, router)...", flush=True)
        leftovers = stack.stop()
        if leftovers:
            print(
                f"sguide up: killed {len(leftovers)} process(es) left behind: {leftovers}",
                file=sys.stderr,
            )
        print(f"sguide up: stopped; logs in {os.path.relpath(stack.log_dir)}", flush=True)
        try:  # the run's books, as the last line: what was sent against what was stored
            books = run_books(stack.run_dir)
        except (OSError, ValueError, KeyError) as e:
            books = {"error": f"cannot read the run's books: {e}"}
        run = RunDir(stack.run_dir)
        for what, path in (("policy", run.policy), ("best policy", run.policy_best)):
            if path.is_file():
                rel = os.path.relpath(path)
                print(f"sguide up: {what} {rel} (sguide eval --policy {rel})", flush=True)
        print(json.dumps(books), flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
