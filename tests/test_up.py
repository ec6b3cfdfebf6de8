"""`sguide up`: the real stack under a real supervisord, real Zenoh on 127.0.0.1, a free port.

The long test starts `sguide up --actors 2`, SIGKILLs one actor, checks that supervisord
brings it back and it rejoins (liveliness, fresh stats) while the learner keeps stepping,
then SIGTERMs `sguide up` and checks it exits 0 and leaves no process behind. Every wait
is bounded; processes are cleaned up in `finally` whatever happens.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from helpers import end_process, free_port, kill_stack, wait_until

from sguide.services.stack import stack_pids
from sguide.services.stack_watch import connect_watch
from sguide.services.supervisor_conf import (
    TEMPLATE,
    StackOptions,
    render_config,
    socket_path,
    template_values,
)

# Small enough that the learner starts within seconds; no .rrd files.
FAST = ["--set", "replay.min_size=200", "--set", "viz.sink=off"]


def sguide(*args: str, cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sguide.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def supervisorctl(conf: Path, *args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(conf), *args],
        capture_output=True,
        text=True,
        timeout=30,
    )
    return done.stdout.strip()


class Output:
    """Collects a child's merged stdout/stderr in a thread (a full pipe would block it)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def text(self) -> str:
        return "\n".join(self.lines)


# ----------------------------------------------------------------------------- the config


def test_rendered_config_is_what_supervisord_reads(tmp_path: Path) -> None:
    """The template, filled in, parses in supervisord itself with the contract's settings."""
    from supervisor.options import ServerOptions

    opts = StackOptions(
        run_id="cfg-check",
        run_dir=tmp_path / "run",
        port=7999,
        actors=3,
        overrides=["sim.world=stage", "train.out=50%done"],
        router_listen=["tcp/machine-a:7447"],
        router_connect=["tcp/machine-b:7447"],
    )
    values = template_values(opts)
    (tmp_path / "run" / "logs").mkdir(parents=True)
    conf = tmp_path / "supervisord.conf"
    conf.write_text(render_config(TEMPLATE.read_text(), values))
    so = ServerOptions()
    so.realize(["-c", str(conf)])
    groups = {g.name: g for g in so.process_group_configs}
    assert set(groups) == {"router", "replay", "learner", "evaluator", "actor", "viewer-proxy"}
    actors = groups["actor"].process_configs
    assert [p.name for p in actors] == ["actor_00", "actor_01", "actor_02"]
    for i, p in enumerate(actors):
        words = p.command.split()
        assert words[words.index("--id") + 1] == str(i)
        assert "tcp/127.0.0.1:7999" in words and "--run-id" in words and "cfg-check" in words
        assert "train.out=50%done" in p.command  # a literal % survives supervisord's expansion
        assert p.stdout_logfile == str(tmp_path / "run" / "logs" / f"actor_{i:02d}.log")
    router = groups["router"].process_configs[0].command.split()
    assert router[router.index("router") + 1 : router.index("router") + 7] == [
        "--listen",
        "tcp/127.0.0.1:7999",
        "--listen",
        "tcp/machine-a:7447",
        "--connect",
        "tcp/machine-b:7447",
    ]
    evaluator = groups["evaluator"].process_configs[0].command.split()
    assert evaluator[evaluator.index("sguide.cli") + 1] == "evaluator"
    assert "tcp/127.0.0.1:7999" in evaluator and "cfg-check" in evaluator
    assert str(tmp_path / "run") in evaluator and "train.out=50%done" in evaluator
    prio = {name: g.priority for name, g in groups.items()}
    assert prio["router"] < prio["replay"] < prio["learner"] < prio["evaluator"] < prio["actor"]
    for name in ("router", "replay", "learner", "evaluator", "actor"):
        for p in groups[name].process_configs:
            assert p.autostart and p.autorestart is not False and p.stopasgroup and p.killasgroup
            assert p.startsecs <= 2
    viewer = groups["viewer-proxy"].process_configs[0]
    assert not viewer.autostart and "--bind 127.0.0.1" in viewer.command
    assert so.server_configs[0]["family"] == socket.AF_UNIX
    assert so.server_configs[0]["file"] == str(socket_path(tmp_path / "run"))


def test_step_budget_splits_over_actors_and_keeps_finished_actors_down(tmp_path: Path) -> None:
    values = template_values(StackOptions(run_dir=tmp_path, actors=3, steps=1000))
    assert values["SG_ACTOR_ARGS"] == "--steps 334"
    assert values["SG_ACTOR_AUTORESTART"] == "unexpected"
    assert template_values(StackOptions(run_dir=tmp_path))["SG_ACTOR_AUTORESTART"] == "true"


def test_long_run_dir_gets_a_short_socket(tmp_path: Path) -> None:
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    assert len(str(socket_path(deep))) <= 100
    assert socket_path(deep) != socket_path(tmp_path / ("d" * 60) / ("f" * 60))


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--run-id", "bad id"], "run id"),
        (["--set", "nosuch.key=1"], "unknown section"),
        (["--actors", "-1"], "--actors"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(
    tmp_path: Path, args: list[str], expected: str
) -> None:
    done = sguide("up", "--port", str(free_port()), *args, cwd=tmp_path)
    assert done.returncode == 2
    assert expected in done.stderr
    assert not (tmp_path / "runs").exists() or not list(
        (tmp_path / "runs").rglob("supervisord.pid")
    )


def test_port_in_use_is_refused(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        done = sguide("up", "--port", str(busy.getsockname()[1]), "--run-id", "busy", cwd=tmp_path)
    assert done.returncode == 2 and "in use" in done.stderr


# ----------------------------------------------------------------------------- the stack


@pytest.mark.slow
def test_killed_actor_is_restarted_and_rejoins_then_sigterm_stops_everything(
    tmp_path: Path,
) -> None:
    run_id, port = f"up-{uuid.uuid4().hex[:8]}", free_port()
    run_dir = tmp_path / "runs" / run_id
    conf, mark = run_dir / "supervisord.conf", str(socket_path(run_dir))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sguide.cli",
            "up",
            "--actors",
            "2",
            "--run-id",
            run_id,
            "--port",
            str(port),
            "--every",
            "1",
            *FAST,
        ],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out = Output(proc)
    opened = None
    try:

        def router_up() -> bool:
            nonlocal opened
            assert proc.poll() is None, f"sguide up exited early:\n{out.text()}"
            opened = opened or connect_watch(f"tcp/127.0.0.1:{port}", run_id)
            return opened is not None

        wait_until("the router", router_up, 60)
        watch = opened[1]

        def learning() -> bool:
            s = watch.snapshot()
            return {("actor", "0"), ("actor", "1")} <= watch.alive and (s["learner_step"] or 0) > 0

        wait_until("both actors alive and the learner stepping", learning, 150, watch.update)
        assert conf.is_file() and (run_dir / "logs" / "actor_01.log").is_file()

        old_pid = int(supervisorctl(conf, "pid", "actor:actor_01"))
        service_pids = [
            int(supervisorctl(conf, "pid", name))
            for name in ("router", "replay", "learner", "actor:actor_00")
        ] + [old_pid]
        assert all(service_pids), service_pids
        watch.update()
        step_before = watch.snapshot()["learner_step"]
        assert step_before is not None
        killed_at = time.time()
        os.kill(old_pid, signal.SIGKILL)

        wait_until(
            "actor 1's token to vanish", lambda: ("actor", "1") not in watch.alive, 20, watch.update
        )

        def rejoined() -> bool:
            seen = watch.seen.get(("actor", "1"))
            return (
                ("actor", "1") in watch.alive
                and seen is not None
                and seen.message.time > killed_at + 0.5
            )

        wait_until("actor 1 back (liveliness and fresh stats)", rejoined, 90, watch.update)
        new_pid = int(supervisorctl(conf, "pid", "actor:actor_01"))
        assert new_pid not in (0, old_pid)
        service_pids.append(new_pid)
        wait_until(
            "the learner to keep stepping",
            lambda: (watch.snapshot()["learner_step"] or 0) > step_before,
            60,
            watch.update,
        )
        watch.update()
        assert watch.snapshot()["actors_alive"] == 2
        wait_until(
            "up to report the restart",
            lambda: "actor_01 restarted by supervisord" in out.text(),
            10,
        )
        progress = [line for line in out.lines if line.startswith("[") and "actors 2 alive" in line]
        assert progress, out.text()
        # Two success figures, labelled apart (policy: "-" until the first evaluation).
        assert all(
            # ... and, on a loaded machine, a service's liveness after them ("| actor/1 STUCK").
            re.search(
                r"\| guided success (-|\d\.\d\d) \| policy success (-|\d\.\d\d)"
                r"( \| \w+/\w+ [A-Z-]+)*$",
                line,
            )
            for line in progress
        ), progress

        opened[1].close()
        opened[0].close()
        opened = None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0, out.text()
        assert "stopped" in out.text()
        assert stack_pids(mark) == []
        for pid in service_pids:
            assert (
                not Path(f"/proc/{pid}").exists()
                or "Z" in Path(f"/proc/{pid}/stat").read_text().split()[2]
            )
    except AssertionError as e:
        raise AssertionError(f"{e}\n--- sguide up said ---\n{out.text()}") from None
    finally:
        if opened is not None:
            opened[1].close()
            opened[0].close()
        end_process(proc, signal.SIGTERM, 60)
        kill_stack(mark)
