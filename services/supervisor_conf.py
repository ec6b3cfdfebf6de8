"""The supervisord configuration of a stack: `StackOptions` (what `sguide up` starts) and
deploy/supervisord.conf.template filled in for them (`template_values`, `render_config`).

Its SG_* placeholders (``%(ENV_SG_x)s``) name the interpreter, the run, its directories and
socket, the router's and the services' arguments, the actors and their step shares and the
credentials of a secure run; supervisord's own ``%(program_name)s`` and the like stay.
"""

from __future__ import annotations

import hashlib
import math
import re
import shlex
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from sguide import deploy
from sguide.services.secure import ACTOR_ROLE, ROUTER_FILE, role_file

TEMPLATE = deploy.ROOT / "supervisord.conf.template"  # package data: works from a wheel too
_PLACEHOLDER = re.compile(r"%\(ENV_(SG_[A-Z0-9_]+)\)s")
_MAX_SOCKET_PATH = 100  # sun_path holds 108 bytes on Linux
# Placeholders whose values are already in supervisord's syntax (they use %(process_num)d).
RAW_VALUES = frozenset({"SG_ACTOR_CREDENTIALS"})


class StackError(RuntimeError):
    """The stack could not be started or controlled; the message says why and where to look."""


@dataclass
class StackOptions:
    """What `sguide up` starts. Paths are resolved against the current directory."""

    run_id: str = "default"
    run_dir: Path | None = None  # default runs/<run-id>
    port: int = 7447
    actors: int = 2
    config: str | None = None
    overrides: list[str] = field(default_factory=list)
    steps: int | None = None  # total env-step budget, split over the actors
    router_listen: list[str] = field(default_factory=list)
    router_connect: list[str] = field(default_factory=list)
    viewer_port: int = 9876
    steps_done: int = 0  # env steps the run already has (a continued run): from its replay books
    secure: bool = False  # per-run credentials, router with auth + ACL (services/secure.py)

    @property
    def secrets_dir(self) -> Path:
        return self.directory / "secrets"

    def credentials(self, role: str) -> str:
        """The credentials file of `role` when the run is secure, else ""."""
        return str(role_file(self.secrets_dir, role)) if self.secure else ""

    @property
    def directory(self) -> Path:
        return (self.run_dir or Path("runs") / self.run_id).resolve()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def steps_per_actor(self) -> int | None:
        """Each actor's share of the env steps still to go."""
        if self.steps is None or self.actors == 0:
            return None
        return math.ceil(max(0, self.steps - self.steps_done) / self.actors)


def socket_path(run_dir: Path) -> Path:
    """supervisord's control socket: in the run directory, or under the temp directory when
    that path would be too long for a unix socket."""
    p = Path(run_dir).resolve() / "supervisor.sock"
    if len(str(p)) <= _MAX_SOCKET_PATH:
        return p
    digest = hashlib.sha1(str(p).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"sguide-{digest}.sock"


def template_values(opts: StackOptions) -> dict[str, str]:
    """The SG_* placeholders of the template for these options."""
    run_dir = opts.directory
    common_args = ["--config", str(Path(opts.config).resolve())] if opts.config else []
    for item in opts.overrides:
        common_args += ["--set", item]
    router_args = [w for ep in opts.router_listen for w in ("--listen", ep)]
    router_args += [w for ep in opts.router_connect for w in ("--connect", ep)]
    if opts.secure:
        router_args += ["--zenoh-config", str(opts.secrets_dir / ROUTER_FILE)]
    per_actor = opts.steps_per_actor()

    def credentials(role: str) -> str:
        return shlex.join(["--credentials", opts.credentials(role)]) if opts.secure else ""

    # actor-<id>.json5 (secure.actor_role), the id filled in by supervisord
    actor_prefix = shlex.quote(str(opts.secrets_dir / f"{ACTOR_ROLE}-"))
    return {
        "SG_PYTHON": shlex.quote(sys.executable),
        "SG_BIN": str(Path(sys.executable).parent),
        "SG_WORKDIR": str(Path.cwd()),
        "SG_RUN_ID": opts.run_id,
        "SG_RUN_DIR": str(run_dir),
        "SG_LOG_DIR": str(run_dir / "logs"),
        "SG_SOCKET": str(socket_path(run_dir)),
        "SG_PORT": str(opts.port),
        "SG_ROUTER_ARGS": shlex.join(router_args + common_args),
        "SG_SERVICE_ARGS": shlex.join(common_args),
        "SG_ACTOR_ARGS": shlex.join(["--steps", str(per_actor)] if per_actor is not None else []),
        "SG_ACTORS": str(max(1, opts.actors)),  # numprocs must be >= 1; 0 actors = none autostarted
        "SG_ACTOR_AUTOSTART": "true" if opts.actors > 0 else "false",
        "SG_ACTOR_AUTORESTART": "unexpected" if per_actor is not None else "true",
        "SG_VIEWER_PORT": str(opts.viewer_port),
        "SG_CREDENTIALS_REPLAY": credentials("replay"),
        "SG_CREDENTIALS_LEARNER": credentials("learner"),
        "SG_CREDENTIALS_EVALUATOR": credentials("evaluator"),
        "SG_ACTOR_CREDENTIALS": (
            f"--credentials {actor_prefix.replace('%', '%%')}%(process_num)d.json5"
            if opts.secure
            else ""
        ),
    }


def render_config(template: str, values: dict[str, str]) -> str:
    """The template with every %(ENV_SG_x)s replaced (values escaped for supervisord's
    own %-expansion); supervisord's %(program_name)s and the like stay."""
    missing: set[str] = set()

    def fill(m: re.Match[str]) -> str:
        if m.group(1) not in values:
            missing.add(m.group(1))
            return m.group(0)
        value = values[m.group(1)]
        return value if m.group(1) in RAW_VALUES else value.replace("%", "%%")

    out = _PLACEHOLDER.sub(fill, template)
    if missing:
        raise StackError(f"no value for template placeholder(s) {', '.join(sorted(missing))}")
    return out
