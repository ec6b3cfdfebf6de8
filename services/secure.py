"""Per-run credentials and the router's access control of `sguide up --secure`.

`write_secrets` makes ``runs/<run-id>/secrets/`` (mode 0700) holding, each mode 0600:
- ``<role>.json5`` for every role: a Zenoh client config (``zenoh.Config.from_file`` reads
  it, so it works on its own too) with the role's user and a fresh random password. Roles:
  ``replay``, ``learner``, ``evaluator``, ``status`` (``sguide status`` and ``sguide up``'s
  watcher: reads only) and one ``actor-<id>`` per actor, so that an actor may publish under
  its own id only (an ACL key expression cannot say "the sender's own id" for a shared user).
- ``users.txt``: the router's usrpwd dictionary (``user:password`` lines).
- ``router.json5``: the router's usrpwd auth and `access_control` (for ``sguide router
  --zenoh-config``).

The ACL (`access_control`) denies by default. Every user may subscribe, query and receive
on any key; what a user may *send into* the router (put, reply, queryable, liveliness token)
is allowed per role from the key table (common/transport/keys.py):
actors their own transitions, episodes, stats, heartbeat and liveliness; only the learner
the weights (and their cache, ``@adv``) and the priorities; only the replay the sample
replies and the limiter; only the evaluator its eval results. Each service also publishes
its own stats, heartbeat, liveliness and answers its status queries. Passwords are written
to these files only, never logged or printed.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets as random_secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sguide.common.transport import keys

SERVICE_ROLES = ("replay", "learner", "evaluator", "status")
ACTOR_ROLE = "actor"
ROUTER_FILE = "router.json5"
USERS_FILE = "users.txt"
_EVERYWHERE = ["**", "**/@adv/**"]  # `**` does not match verbatim chunks such as @adv
_RECEIVE = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_ALL_MESSAGES = [*_RECEIVE, "put", "delete", "declare_queryable", "reply", "liveliness_token"]


def actor_role(actor_id: int | str) -> str:
    """The role (and Zenoh user) of one actor: ``actor-<id>``."""
    return f"{ACTOR_ROLE}-{keys.check_chunk(actor_id, 'actor id')}"


def role_file(secrets_dir: Path, role: str) -> Path:
    """The credentials file of `role` in a secrets directory."""
    return Path(secrets_dir) / f"{keys.check_chunk(role, 'role')}.json5"


def _latest(key: str) -> dict[str, list[str]]:
    """What a LatestPublisher (zenoh.ext advanced publisher with a cache) sends on `key`."""
    return {
        "put": [key],
        "reply": [key],  # the cache answers late joiners with the cached sample
        "declare_queryable": [f"{key}/@adv/**"],
        "liveliness_token": [f"{key}/@adv/**"],
    }


def _presence(run_id: str, service: str, instance: str | None) -> dict[str, list[str]]:
    """What service_common.Presence sends: stats, heartbeat, liveliness, status replies."""
    status = keys.status(run_id, service)
    return {
        "put": [keys.stats(run_id, service, instance), keys.heartbeat(run_id, service, instance)],
        "liveliness_token": [keys.alive(run_id, service, instance)],
        "declare_queryable": [status],
        "reply": [status],
    }


def _merge(*parts: dict[str, list[str]]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for part in parts:
        for message, exprs in part.items():
            out.setdefault(message, []).extend(exprs)
    return out


def role_sends(run_id: str, role: str) -> dict[str, list[str]]:
    """Per message type, the key expressions `role` may send into the router."""
    if role.startswith(f"{ACTOR_ROLE}-"):
        actor = role.split("-", 1)[1]
        own = {"put": [keys.transitions(run_id, actor), keys.episodes(run_id, actor)]}
        return _merge(own, _presence(run_id, ACTOR_ROLE, actor))
    if role == "learner":
        own = {"put": [keys.replay_priorities(run_id)]}
        return _merge(own, _latest(keys.weights(run_id)), _presence(run_id, role, None))
    if role == "replay":
        sample = keys.replay_sample(run_id)
        own = {
            "put": [keys.replay_limiter(run_id)],
            "declare_queryable": [sample],
            "reply": [sample],
        }
        return _merge(own, _presence(run_id, role, None))
    if role == "evaluator":
        return _merge(_latest(keys.eval_result(run_id)), _presence(run_id, role, None))
    if role == "status":
        return {}
    raise ValueError(f"unknown role {role!r}: one of {', '.join(SERVICE_ROLES)} or actor-<id>")


def access_control(run_id: str, roles: list[str], relays: Sequence[str] = ()) -> dict[str, Any]:
    """The router's `access_control` section for these roles (their usernames = roles).
    `relays` are the users of other routers meshed with this one: they may send anything
    (each router checks its own clients; across routers, users are not told apart)."""
    rules: list[dict[str, Any]] = [
        {
            "id": "receive-anything",
            "permission": "allow",
            "flows": ["egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": _EVERYWHERE,
        },
        {
            "id": "ask-anything",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": _RECEIVE,
            "key_exprs": _EVERYWHERE,
        },
    ]
    if relays:
        rules.append(
            {
                "id": "relay-anything",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": _ALL_MESSAGES,
                "key_exprs": _EVERYWHERE,
            }
        )
    subjects = [{"id": f"user-{role}", "usernames": [role]} for role in roles]
    if relays:
        subjects.append({"id": "routers", "usernames": list(relays)})
    policies: list[dict[str, Any]] = [
        {
            "id": "everyone-receives",
            "rules": ["receive-anything", "ask-anything"],
            "subjects": [s["id"] for s in subjects],
        }
    ]
    if relays:
        policies.append(
            {"id": "routers-relay", "rules": ["relay-anything"], "subjects": ["routers"]}
        )
    for role in roles:
        rule_ids = []
        for message, exprs in role_sends(run_id, role).items():
            rule_id = f"{role}-{message}"
            rules.append(
                {
                    "id": rule_id,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": [message],
                    "key_exprs": exprs,
                }
            )
            rule_ids.append(rule_id)
        if rule_ids:
            policies.append(
                {"id": f"{role}-sends", "rules": rule_ids, "subjects": [f"user-{role}"]}
            )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def client_config(endpoint: str, user: str, password: str) -> dict[str, Any]:
    """A Zenoh client config with usrpwd credentials (what `<role>.json5` holds)."""
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }


def router_config(users_file: Path, password: str, acl: dict[str, Any]) -> dict[str, Any]:
    """The router's auth (usrpwd with a dictionary file) and access control."""
    return {
        "mode": "router",
        "transport": {
            "auth": {
                "usrpwd": {
                    "user": "router",
                    "password": password,
                    "dictionary_file": str(users_file),
                }
            }
        },
        "access_control": acl,
    }


def write_private(path: Path, text: str) -> None:
    """Write `text` to `path` readable by this user only (0600, also if it existed)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def _json5(header: str, value: dict[str, Any]) -> str:
    return f"// {header}\n{json.dumps(value, indent=2)}\n"


@dataclass
class Secrets:
    """Where one run's secrets are."""

    directory: Path
    roles: list[str]

    @property
    def router(self) -> Path:
        return self.directory / ROUTER_FILE

    def credentials(self, role: str) -> Path:
        return role_file(self.directory, role)


def write_secrets(
    run_dir: Path, run_id: str, endpoint: str, actors: int, relays: Sequence[str] = ()
) -> Secrets:
    """Fresh credentials for every role of a run, in `run_dir`/secrets/, and the router
    config that checks them (see the module docstring; `relays`: see `access_control`, each
    also gets a password); returns where they are. Overwrites earlier ones."""
    keys.prefix(run_id)  # a bad run id fails before anything is written
    directory = Path(run_dir).resolve() / "secrets"
    directory.mkdir(parents=True, exist_ok=True)
    directory.chmod(0o700)
    roles = [*SERVICE_ROLES, *(actor_role(i) for i in range(actors))]
    passwords = {user: random_secrets.token_urlsafe(24) for user in [*roles, *relays]}
    for role in roles:
        write_private(
            role_file(directory, role),
            _json5(
                f"sguide run {run_id}: Zenoh credentials of role {role} (keep private)",
                client_config(endpoint, role, passwords[role]),
            ),
        )
    users = directory / USERS_FILE
    write_private(users, "".join(f"{user}:{password}\n" for user, password in passwords.items()))
    acl = access_control(run_id, roles, list(relays))
    router = router_config(users, random_secrets.token_urlsafe(24), acl)
    write_private(
        directory / ROUTER_FILE, _json5(f"sguide run {run_id}: router auth and ACL", router)
    )
    return Secrets(directory, roles)


def main(argv: list[str] | None = None) -> int:
    """``python -m sguide.services.secure``: a run's secrets for machines run by hand or
    by systemd (deploy/README.md, Security); `sguide up --secure` makes its own."""
    p = argparse.ArgumentParser(
        prog="python -m sguide.services.secure",
        description="Write fresh credentials per role (<run-dir>/secrets/<role>.json5), the "
        "router's users.txt and router.json5 (usrpwd auth + access control), all mode 0600.",
    )
    p.add_argument("--run-id", required=True, help="run id the access control is written for")
    p.add_argument("--actors", type=int, required=True, help="actor ids 0..N-1 get a user each")
    p.add_argument(
        "--endpoint", default="tcp/127.0.0.1:7447", help="router endpoint in the role files"
    )
    p.add_argument("--run-dir", type=Path, required=True, help="secrets go to RUN_DIR/secrets/")
    p.add_argument(
        "--relay", action="append", default=[], metavar="USER", help="a meshed router's user"
    )
    args = p.parse_args(argv)
    try:
        if args.actors < 0:
            raise ValueError(f"--actors must be >= 0, got {args.actors}")
        for user in args.relay:
            keys.check_chunk(user, "--relay user")
        found = write_secrets(args.run_dir, args.run_id, args.endpoint, args.actors, args.relay)
    except (ValueError, OSError) as e:
        print(f"sguide secure: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(found.roles)} role files, users.txt and router.json5 in {found.directory}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
