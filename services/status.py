"""`sguide status`: what a running stack is doing, read from its stats and liveliness.

Connects to a Zenoh router as a client, listens to ``sg/<run>/stats/**`` (each service
publishes about once a second) and to the liveliness tokens ``sg/<run>/alive/**`` for
about two seconds, then prints live actors, replay size, rates and transitions per source
(sim actors', robots'), learner step and updates/s, weight version and lag, and two success
figures, labelled apart: the *guided*
success (episodes the actors drove with the switch and heuristics, the learner's rolling
rate) and the *policy* success (the DDPG policy alone on fixed goals, the evaluator's last
evaluation). ``--json`` prints one JSON object instead.

Every service also sends a heartbeat (``sg/<run>/heartbeat/**``, from a thread of its own):
status shows each one's heartbeat age, how long its main loop has not moved, and its
experience fingerprint (common/experience.py), and flags a service silent for more than
SILENT_INTERVALS heartbeat intervals (stopped, or gone without a word), one alive but
stuck (its loop still for as long), and one of other experience than the learner's (the
replay's without a learner; the most common without both). A heartbeat that fails its
checks (an unknown role, a key that names another sender) is dropped, counted and logged.

An actor's weight lag is the learner's latest announced weight version minus the version
the actor acts with, never negative (`weight_lags`): stats arrive about once a second from
each service independently, so an actor's report can be newer than the learner's, and
any version an actor holds was announced by the learner, so the latest announced version
is the newest of the learner's and the actors' reports.

`StackWatch` is the reader behind it; `sguide up` and `sguide bench system` use it too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from sguide.common.config import BusConfig
from sguide.common.transport import keys
from sguide.common.transport.bus import (
    AliveWatch,
    Inbox,
    SessionRefused,
    load_zenoh_file,
    open_bus_session,
    query,
)
from sguide.common.transport.messages import (
    Heartbeat,
    Rejects,
    StatsMessage,
    decode_heartbeat,
    decode_stats,
)
from sguide.services.service_common import add_credentials_arg

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
# Stats older than this no longer count toward the live figures (services publish at ~1 Hz).
STALE_S = 5.0
# A heartbeat this many of its intervals old (or a loop still for as long) is flagged.
SILENT_INTERVALS = 3
DEFAULT_HEARTBEAT_S = 1.0  # what a live service that sent none yet is judged by


@dataclass
class Seen:
    """The newest stats message of one service instance and when it arrived (monotonic)."""

    message: StatsMessage
    received: float


@dataclass
class Beat:
    """The newest heartbeat of one service instance and when it arrived (monotonic)."""

    message: Heartbeat
    received: float

    def age(self, now: float) -> float:
        return now - self.received

    def loop_age(self, now: float) -> float:
        """How long the sender's loop has not moved: what it said, plus the time since."""
        return self.message.loop_age_s + self.age(now)

    def state(self, now: float) -> str:
        """ok | silent (no heartbeat for SILENT_INTERVALS intervals) | stuck (heartbeats
        come, the running loop has not moved for as long) | starting (its loop does not run
        yet, or no longer: not judged)."""
        limit = SILENT_INTERVALS * self.message.every_s
        if self.age(now) > limit:
            return "silent"
        if not self.message.running:
            return "starting"
        return "stuck" if self.loop_age(now) > limit else "ok"


def _num(values: dict[str, float], name: str) -> float | None:
    return values.get(name)


def _int_or_none(value: float | None) -> int | None:
    return None if value is None else int(value)


def weight_lags(
    learner_version: int | None, actor_versions: dict[str, int | None]
) -> tuple[int | None, dict[str, int | None]]:
    """(the latest announced weight version, each actor's lag behind it).

    The latest announced version is the newest of the learner's report and the actors'
    (an actor only holds versions the learner announced; its report may be newer than the
    learner's); each lag is that minus the actor's version, so never negative. None where
    nothing is known: no version anywhere, or an actor that reported none."""
    known = [v for v in (learner_version, *actor_versions.values()) if v is not None and v >= 0]
    latest = max(known) if known else learner_version
    lags = {
        i: None if v is None or latest is None else max(0, latest - v)
        for i, v in actor_versions.items()
    }
    return latest, lags


class StackWatch:
    """Keeps the newest stats of every service of one run and the set of live ones.

    Call `update()` often enough (a few times a second is plenty); `snapshot()` sums it up.
    Close it before closing the session."""

    def __init__(self, session: zenoh.Session, run_id: str) -> None:
        self.run_id = keys.check_chunk(run_id, "run id")
        self._session = session
        # A ring of recent samples: a slow reader never blocks the session, so closing is a
        # plain undeclare (Inbox.close drains from a second thread, which can race and raise).
        self._stats_sub = session.declare_subscriber(
            keys.stats(run_id), zenoh.handlers.RingChannel(512)
        )
        self._inbox = Inbox(self._stats_sub)
        self._beats_sub = session.declare_subscriber(
            keys.heartbeat(run_id), zenoh.handlers.RingChannel(512)
        )
        self._beats = Inbox(self._beats_sub)
        self._alive = AliveWatch(session, keys.alive(run_id))
        self.rejects = Rejects("status")
        self.seen: dict[tuple[str, str], Seen] = {}
        self.beats: dict[tuple[str, str], Beat] = {}
        self.alive: set[tuple[str, str]] = set()
        self.started = time.monotonic()

    def update(self) -> None:
        now = time.monotonic()
        for _key, msg in self._inbox.drain_decoded(decode_stats, self.rejects):
            self.seen[(msg.service, msg.id)] = Seen(msg, now)
        for key, beat in self._beats.drain_decoded(decode_heartbeat, self.rejects):
            if keys.service_and_id(key) != (beat.service, beat.id):
                self.rejects.add(
                    "key", key, f"a heartbeat of {beat.service}/{beat.id} on another's key"
                )
                continue
            self.beats[(beat.service, beat.id)] = Beat(beat, now)
        self.alive = {keys.service_and_id(k) for k in self._alive.update()}

    def ask(self, timeout: float = 1.0) -> None:
        """Query every service's status queryable (each replies with its latest stats), so
        an answer need not wait for the next once-a-second stats message."""
        for reply in query(self._session, keys.status(self.run_id), timeout=timeout):
            msg = (
                self.rejects.decode(decode_stats, reply.payload, sender=reply.key)
                if reply.ok
                else None
            )
            if msg is not None and (msg.service, msg.id) not in self.seen:
                self.seen[(msg.service, msg.id)] = Seen(msg, time.monotonic())

    def answered(self) -> bool:
        """Anything of this run heard: a liveliness token or a stats message."""
        return bool(self.alive or self.seen)

    def complete(self) -> bool:
        """Every live service instance has sent stats and a heartbeat at least once."""
        return bool(self.alive) and all(k in self.seen and k in self.beats for k in self.alive)

    def liveness(self, now: float | None = None) -> dict[str, dict[str, Any]]:
        """Per ``service/id`` (live or heard from): heartbeat age, loop age, pid,
        fingerprint, state (ok | silent | stuck | other-experience) and, for a state other
        than ok, why."""
        now = time.monotonic() if now is None else now
        reference = self.reference_fingerprint()
        out = {}
        for svc, i in sorted(
            set(self.alive) | set(self.beats), key=lambda k: (k[0], _id_order(k[1]))
        ):
            beat = self.beats.get((svc, i))
            entry: dict[str, Any] = {"alive": (svc, i) in self.alive}
            if beat is None:
                watched = now - self.started
                silent = watched > SILENT_INTERVALS * DEFAULT_HEARTBEAT_S
                entry.update(
                    heartbeat_age_s=None,
                    loop_age_s=None,
                    pid=None,
                    fingerprint=None,
                    state="silent" if silent else "ok",
                )
                if silent:
                    entry["why"] = f"no heartbeat in {watched:.0f} s"
                out[f"{svc}/{i}"] = entry
                continue
            msg, state = beat.message, beat.state(now)
            entry.update(
                heartbeat_age_s=round(beat.age(now), 2),
                loop_age_s=round(beat.loop_age(now), 2),
                every_s=msg.every_s,
                pid=msg.pid or None,
                fingerprint=msg.fingerprint or None,
            )
            if state == "silent":
                entry["why"] = f"no heartbeat for {beat.age(now):.0f} s"
            elif state == "stuck":
                entry["why"] = f"its loop has not moved for {beat.loop_age(now):.0f} s"
            elif msg.fingerprint and reference and msg.fingerprint != reference:
                state = "other-experience"
                entry["why"] = f"fingerprint {msg.fingerprint}, the run's {reference}"
            entry["state"] = state
            out[f"{svc}/{i}"] = entry
        return out

    def reference_fingerprint(self) -> str | None:
        """The run's experience: the learner's fingerprint, else the replay's, else the most
        common one heard; None if none."""
        by_service: dict[str, list[str]] = {}
        for (svc, _i), beat in self.beats.items():
            if beat.message.fingerprint:
                by_service.setdefault(svc, []).append(beat.message.fingerprint)
        for svc in ("learner", "replay"):
            if by_service.get(svc):
                return by_service[svc][0]
        every = [fp for fps in by_service.values() for fp in fps]
        return max(set(every), key=every.count) if every else None

    def fresh(self, service: str, now: float | None = None) -> dict[str, Seen]:
        """Instances of `service` whose stats are recent, by id."""
        now = time.monotonic() if now is None else now
        return {
            i: s
            for (svc, i), s in self.seen.items()
            if svc == service and now - s.received < STALE_S
        }

    def wait(self, timeout: float, min_wait: float = 0.3) -> bool:
        """Update until every live instance has reported (after at least `min_wait` s, for the
        liveliness history to arrive) or `timeout`; True if anything of the run was heard."""
        start = time.monotonic()
        self.ask(min(timeout, 1.0))
        while True:
            self.update()
            elapsed = time.monotonic() - start
            if elapsed >= timeout or (elapsed >= min_wait and self.complete()):
                return self.answered()
            time.sleep(0.05)

    def snapshot(self) -> dict[str, Any]:
        """One summary of the run: the fields `sguide status --json` prints."""
        now = time.monotonic()
        alive_by_service: dict[str, list[str]] = {}
        for svc, i in sorted(self.alive):
            alive_by_service.setdefault(svc, []).append(i)
        replay = _newest(self.fresh("replay", now))
        learner = _newest(self.fresh("learner", now))
        evaluator = _newest(self.fresh("evaluator", now))
        rv = replay.message.values if replay else {}
        lv = learner.message.values if learner else {}
        ev = evaluator.message.values if evaluator else {}
        fresh_actors = sorted(self.fresh("actor", now).items(), key=lambda kv: _id_order(kv[0]))
        weight_version, lag_of = weight_lags(
            _int_or_none(_num(lv, "weight_version")),
            {i: _int_or_none(_num(s.message.values, "weight_version")) for i, s in fresh_actors},
        )
        actors = {}
        for i, s in fresh_actors:
            v = s.message.values
            actors[i] = {
                "alive": ("actor", i) in self.alive,
                "env_step": _int_or_none(_num(v, "env_step")),
                "steps_per_s": _num(v, "steps_per_s"),
                "episodes": _int_or_none(_num(v, "episodes")),
                "weight_version": _int_or_none(_num(v, "weight_version")),
                "weight_lag": lag_of[i],
                "guided_success": _num(v, "success_rate"),
                "episode_return": _num(v, "episode_return"),
            }
        live = [a for a in actors.values() if a["alive"]]
        lags = [a["weight_lag"] for a in live if a["weight_lag"] is not None]
        return {
            "run_id": self.run_id,
            "alive": alive_by_service,
            "actors_alive": len(alive_by_service.get("actor", [])),
            "replay_alive": bool(alive_by_service.get("replay")),
            "learner_alive": bool(alive_by_service.get("learner")),
            "env_steps": _sum(a["env_step"] for a in live),
            "env_steps_per_s": _sum(a["steps_per_s"] for a in live),
            "replay_size": _int_or_none(_num(rv, "size")),
            "replay_inserted": _int_or_none(_num(rv, "inserted")),
            "replay_insert_per_s": _num(rv, "insert_per_s"),
            "replay_sample_per_s": _num(rv, "sample_per_s"),
            "replay_rejected": _int_or_none(_num(rv, "rejected")),
            "replay_rate_limited": _int_or_none(_num(rv, "rate_limited")),
            "replay_transitions_by_source": transitions_by_source(rv),
            "learner_step": _int_or_none(_num(lv, "step")),
            "learner_updates_per_s": _num(lv, "updates_per_s"),
            "weight_version": weight_version,
            "weight_lag_mean": _num(lv, "weight_lag_mean"),
            "actor_weight_lag_max": max(lags) if lags else None,
            "episodes": _int_or_none(_num(lv, "episodes")),
            "guided_success": _num(lv, "success_rate")
            if lv
            else _mean(a["guided_success"] for a in live),
            "evaluator_alive": bool(alive_by_service.get("evaluator")),
            "policy_success": _num(ev, "policy_success"),
            "policy_best_success": _num(ev, "policy_best_success"),
            "policy_crash_rate": _num(ev, "policy_crash_rate"),
            "policy_eval_learner_step": _int_or_none(_num(ev, "eval_learner_step")),
            "policy_eval_env_step": _int_or_none(_num(ev, "eval_env_step")),
            "mean_return": _num(lv, "mean_return"),
            "critic_loss": _num(lv, "critic_loss"),
            "actor_loss": _num(lv, "actor_loss"),
            "actors": actors,
            "fingerprint": self.reference_fingerprint(),
            "services": (services := self.liveness(now)),
            "flagged": {
                k: v["state"] for k, v in services.items() if v["state"] not in ("ok", "starting")
            },
            "stats": {
                f"{svc}/{i}": {**s.message.values, "age_s": round(now - s.received, 2)}
                for (svc, i), s in sorted(self.seen.items())
            },
        }

    def close(self) -> None:
        self._stats_sub.undeclare()
        self._beats_sub.undeclare()
        self._alive.close()


def transitions_by_source(replay_values: dict[str, float]) -> dict[str, int]:
    """{source: transitions inserted} from the replay's ``source.<source>.transitions``."""
    out = {}
    for k, v in replay_values.items():
        parts = k.split(".")
        if len(parts) == 3 and parts[0] == "source" and parts[2] == "transitions":
            out[parts[1]] = int(v)
    return dict(sorted(out.items()))


def _newest(items: dict[str, Seen]) -> Seen | None:
    return max(items.values(), key=lambda s: s.received, default=None)


def _id_order(i: str) -> tuple[int, str]:
    return (int(i), i) if i.isdigit() else (1 << 30, i)


def _sum(values: Any) -> float | None:
    present = [v for v in values if v is not None]
    return sum(present) if present else None


def _mean(values: Any) -> float | None:
    present = [v for v in values if v is not None]
    return sum(present) / len(present) if present else None


def _fmt(value: float | None, spec: str = ".0f", none: str = "-") -> str:
    return none if value is None else format(value, spec)


def one_line(s: dict[str, Any]) -> str:
    """The snapshot as one progress line (what `sguide up` prints every few seconds)."""
    lag = s["weight_lag_mean"]
    return (
        f"actors {s['actors_alive']} alive, env {_fmt(s['env_steps'])} ({_fmt(s['env_steps_per_s'])}/s) | "
        f"replay {_fmt(s['replay_size'])} (+{_fmt(s['replay_insert_per_s'])}/s) | "
        f"learner {_fmt(s['learner_step'])} ({_fmt(s['learner_updates_per_s'], '.1f')} upd/s) | "
        f"weights v{_fmt(s['weight_version'])}"
        + (f" lag {lag:.1f}" if lag is not None else "")
        + f" | guided success {_fmt(s['guided_success'], '.2f')}"
        + f" | policy success {_fmt(s['policy_success'], '.2f')}"
        + "".join(f" | {name} {state.upper()}" for name, state in s.get("flagged", {}).items())
    )


def report(s: dict[str, Any], connect: list[str]) -> str:
    """The snapshot as a few human-readable lines."""
    alive = ", ".join(f"{svc} {'/'.join(ids)}" for svc, ids in s["alive"].items()) or "none"
    lines = [
        f"run {s['run_id']} via {', '.join(connect)}",
        f"  alive      {alive}",
        f"  actors     {s['actors_alive']} alive, {_fmt(s['env_steps'])} env steps, "
        f"{_fmt(s['env_steps_per_s'], '.1f')} steps/s",
        f"  replay     size {_fmt(s['replay_size'])}, insert {_fmt(s['replay_insert_per_s'], '.1f')}/s, "
        f"sample {_fmt(s['replay_sample_per_s'], '.1f')}/s, rejected {_fmt(s['replay_rejected'])}, "
        f"rate-limited {_fmt(s['replay_rate_limited'])}, transitions by source "
        + (", ".join(f"{k} {n}" for k, n in s["replay_transitions_by_source"].items()) or "-"),
        f"  learner    step {_fmt(s['learner_step'])}, {_fmt(s['learner_updates_per_s'], '.1f')} updates/s, "
        f"critic loss {_fmt(s['critic_loss'], '.4g')}, actor loss {_fmt(s['actor_loss'], '.4g')}",
        f"  weights    version {_fmt(s['weight_version'])}, experience lag {_fmt(s['weight_lag_mean'], '.2f')}, "
        f"max actor lag {_fmt(s['actor_weight_lag_max'])}",
        f"  episodes   {_fmt(s['episodes'])}, mean return {_fmt(s['mean_return'], '.2f')}",
        f"  success    guided success {_fmt(s['guided_success'], '.2f')} (actors, with guidance), "
        f"policy success {_fmt(s['policy_success'], '.2f')} (DDPG alone, best "
        f"{_fmt(s['policy_best_success'], '.2f')}; weights of learner step "
        f"{_fmt(s['policy_eval_learner_step'])}, env step {_fmt(s['policy_eval_env_step'])})",
    ]
    for i, a in s["actors"].items():
        lines.append(
            f"  actor {i:<4} {'alive' if a['alive'] else 'GONE '} env {_fmt(a['env_step'])}, "
            f"{_fmt(a['steps_per_s'], '.1f')} steps/s, episodes {_fmt(a['episodes'])}, "
            f"weights v{_fmt(a['weight_version'])} (lag {_fmt(a['weight_lag'])}), "
            f"guided success {_fmt(a['guided_success'], '.2f')}"
        )
    lines.append(f"  experience {s['fingerprint'] or '-'} (fingerprint of the run's config)")
    for name, v in s["services"].items():
        flag = {"ok": "", "starting": "  (starting or stopping)"}.get(
            v["state"], f"  {v['state'].upper()}: {v.get('why', '')}"
        )
        lines.append(
            f"  {name:<12} heartbeat {_fmt(v['heartbeat_age_s'], '.1f')} s ago, loop "
            f"{_fmt(v['loop_age_s'], '.1f')} s ago, pid {_fmt(v['pid'])}, experience "
            f"{v['fingerprint'] or '-'}{flag}"
        )
    return "\n".join(lines)


def open_client(connect: list[str], timeout_s: float, credentials: str = "") -> zenoh.Session:
    """A client session to one of `connect` (with a credentials file, if given); raises
    zenoh.ZError if none answers in time (bus.SessionRefused if one refused the session)."""
    return open_bus_session(
        BusConfig(
            mode="client",
            connect=list(connect),
            connect_timeout_ms=max(1, int(timeout_s * 1000)),
            credentials=credentials,
        )
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide status",
        description="Show a running stack: live actors, replay size and rates, learner step and "
        "updates/s, weight version and lag, guided success (actors with the switch) and policy "
        "success (DDPG alone, the evaluator's) (from the services' stats and liveliness over Zenoh).",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh router to ask (repeatable; default {DEFAULT_CONNECT})",
    )
    p.add_argument("--run-id", default="default", help="run id (default: default)")
    p.add_argument(
        "--timeout", type=float, default=2.0, help="seconds to listen for the services (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_credentials_arg(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    connect = args.connect or [DEFAULT_CONNECT]
    if not args.timeout > 0:
        print(f"sguide status: --timeout must be > 0, got {args.timeout}", file=sys.stderr)
        return 2
    try:
        keys.check_chunk(args.run_id, "--run-id")
        if args.credentials:
            load_zenoh_file(args.credentials)  # a missing or bad file is named as such
        session = open_client(connect, args.timeout, args.credentials or "")
    except SessionRefused as e:
        print(f"sguide status: {e}", file=sys.stderr)
        return 1
    except keys.KeyExprError as e:
        print(f"sguide status: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        what = "" if "credentials file" in str(e) else "bad --connect: "
        print(f"sguide status: {what}{e}", file=sys.stderr)
        return 2
    except zenoh.ZError as e:
        reason = str(e).split(" at /", 1)[0]  # zenoh appends its Rust source location
        print(
            f"sguide status: no Zenoh router answered at {', '.join(connect)} within {args.timeout:g} s "
            f"({reason}); is the stack up (`sguide up`)? Otherwise pass --connect.",
            file=sys.stderr,
        )
        return 1
    try:
        watch = StackWatch(session, args.run_id)
        try:
            heard = watch.wait(args.timeout)
            snap = watch.snapshot()
        finally:
            watch.close()
    finally:
        session.close()
    if not heard:
        print(
            f"sguide status: the router at {', '.join(connect)} is up, but no service of run "
            f"{args.run_id!r} answered within {args.timeout:g} s; is the run id right (--run-id)?",
            file=sys.stderr,
        )
        return 1
    print(json.dumps(snap) if args.json else report(snap, connect))
    return 0


if __name__ == "__main__":
    sys.exit(main())
