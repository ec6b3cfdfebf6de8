"""The distribution: one import namespace, `sguide`, that works from a wheel outside the checkout.

- The explicit package list of pyproject.toml matches the folders with .py files on disk.
- A wheel built from the checkout's files holds only `sguide` (and its dist-info) at the top,
  every module, and the package data the code reads at run time.
- Installed into a new venv (dependencies borrowed from this venv through a .pth file, so
  torch & co are not installed again) and run from a directory outside the checkout:
  `import common` and `import services` fail, `sguide up --steps 2000` trains with the real
  stack and `sguide eval` runs the policy it left.
- The systemd units and deploy/README.md name the console script and options that exist.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from helpers import end_process, kill_stack

from sguide.common.config import read_toml
from sguide.common.viz.read import read_rrd
from sguide.services.supervisor_conf import socket_path

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = read_toml(REPO / "pyproject.toml", ValueError, "pyproject.toml")
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
PACKAGE_DIRS: dict[str, str] = SETUPTOOLS["package-dir"]  # import name -> folder in the checkout

# Files the code reads at run time, by the contract (folder in the checkout, glob).
PACKAGE_DATA = [
    ("common/sim/worlds", "*.toml"),
    ("common/sim/worlds/heldout", "*.toml"),
    ("common/sim/worlds/heldout-field", "*.toml"),
    ("common/policies", "*.safetensors"),
    ("common/policies", "*.md"),
    ("deploy", "supervisord.conf.template"),
    ("deploy/systemd", "*"),
    ("deploy/zenoh", "*.toml"),
]


def packages_on_disk() -> set[str]:
    """Dotted names of every folder with .py files under the package-dir roots."""
    found = set()
    for name, folder in PACKAGE_DIRS.items():
        root = REPO / folder
        for py in root.rglob("*.py"):
            rel = py.parent.relative_to(root)
            if "__pycache__" not in rel.parts:
                found.add(".".join([name, *rel.parts]))
    return found


def wheel_name(folder: str) -> str:
    """Where a checkout folder lands inside the wheel (`common/sim` -> `sguide/common/sim`)."""
    for name, root in sorted(PACKAGE_DIRS.items(), key=lambda item: -len(item[1])):
        if folder == root or folder.startswith(root + "/"):
            return name.replace(".", "/") + folder[len(root) :]
    raise AssertionError(f"{folder} is under no package-dir root of pyproject.toml")


def test_package_list_matches_the_folders_on_disk() -> None:
    listed = set(SETUPTOOLS["packages"])
    on_disk = packages_on_disk()
    assert on_disk - listed == set(), "sub-packages missing from [tool.setuptools] packages"
    assert listed - on_disk == set(), "listed packages with no .py file on disk"
    assert {name.split(".")[0] for name in listed} == {"sguide"}


# ----------------------------------------------------------------------------- the wheel


@dataclass
class Installed:
    wheel: Path
    venv: Path
    python: Path  # the new venv's interpreter
    workdir: Path  # outside the checkout: where the commands run

    @property
    def site_packages(self) -> Path:
        return Path(
            subprocess.run(
                [self.python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
        )

    def env(self) -> dict[str, str]:
        """The environment of a shell in that venv: nothing points back into the checkout."""
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        env["VIRTUAL_ENV"] = str(self.venv)
        env["PATH"] = f"{self.venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
        return env

    def run(self, *argv: str | Path, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(a) for a in argv],
            cwd=self.workdir,
            env=self.env(),
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    def sguide(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return self.run(self.venv / "bin" / "sguide", *args, timeout=timeout)


def build_wheel(out: Path, scratch: Path) -> Path:
    """A wheel of the checkout, built from a copy of its packaging files so that the build
    leaves nothing (build/, egg-info) in the shared tree. No network: --no-build-isolation
    builds with this venv's setuptools."""
    src = scratch / "src"
    src.mkdir()
    for name in ("pyproject.toml", PYPROJECT["project"]["readme"]):
        shutil.copy2(REPO / name, src / name)
    for folder in set(PACKAGE_DIRS.values()):
        shutil.copytree(
            REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
        )
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation"]
        + ["--no-index", "-q", "-w", str(out), str(src)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    (wheel,) = out.glob("sguide-*.whl")
    return wheel


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    base = tmp_path_factory.mktemp("packaging")
    assert REPO not in base.parents, "the scratch directory must be outside the checkout"
    wheel = build_wheel(base / "dist", base)
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    inst = Installed(wheel=wheel, venv=venv, python=venv / "bin" / "python", workdir=base / "work")
    inst.workdir.mkdir()
    # The dependencies only: a path line in a .pth adds this venv's site-packages, whose own
    # .pth files (the checkout's editable-install hook among them) are not processed.
    deps = sysconfig.get_paths()["purelib"]
    (inst.site_packages / "sguide-dependencies.pth").write_text(deps + "\n")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(inst.python), "install"]
        + ["--no-deps", "--no-index", "-q", str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return inst


@pytest.mark.slow
def test_wheel_holds_only_sguide_every_module_and_the_package_data(installed: Installed) -> None:
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    top = {name.split("/")[0] for name in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert len(dist_info) == 1 and dist_info.pop().startswith("sguide-")
    assert {t for t in top if not t.endswith(".dist-info")} == {"sguide"}

    modules = {
        f"{wheel_name(str(py.parent.relative_to(REPO)))}/{py.name}"
        for folder in set(PACKAGE_DIRS.values())
        for py in (REPO / folder).rglob("*.py")
        if "__pycache__" not in py.parts
    }
    assert modules - names == set(), "modules of the checkout missing from the wheel"

    for folder, pattern in PACKAGE_DATA:
        shipped = sorted(p for p in (REPO / folder).glob(pattern) if p.is_file())
        assert shipped, f"no {pattern} in {folder}/"
        for p in shipped:
            assert f"{wheel_name(folder)}/{p.name}" in names, f"{folder}/{p.name} not in the wheel"


@pytest.mark.slow
def test_installed_wheel_imports_only_sguide_and_from_its_venv(installed: Installed) -> None:
    probe = (
        "import json, gymnasium, sguide, sguide.deploy, sguide.common.sim\n"
        "env = gymnasium.make('sguide/Stage-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "print(json.dumps({'sguide': sguide.__file__, 'deploy': str(sguide.deploy.ROOT),\n"
        "    'env': type(env.unwrapped).__module__, 'obs': list(obs.shape)}))\n"
    )
    done = installed.run(installed.python, "-c", probe)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    site = installed.site_packages
    assert Path(seen["sguide"]).is_relative_to(site), seen
    assert Path(seen["deploy"]).is_relative_to(site), seen
    assert seen["env"] == "sguide.common.sim.env" and seen["obs"] == [124]

    for name in ("common", "services"):
        done = installed.run(installed.python, "-c", f"import {name}")
        assert done.returncode != 0
        assert f"No module named '{name}'" in done.stderr

    # Every benchmark module is found by name (the bench CLI imports it on demand).
    done = installed.sguide("bench", "env", "--help")
    assert done.returncode == 0, done.stderr


def log_tails(run_dir: Path, lines: int = 15) -> str:
    """The last lines of every service log of a run, for a failure message."""
    tails = []
    for log in sorted((run_dir / "logs").glob("*.log")):
        tail = log.read_text(errors="replace").splitlines()[-lines:]
        tails.append(f"--- {log.name}\n" + "\n".join(tail))
    return "\n".join(tails)


@pytest.mark.slow
def test_installed_wheel_trains_with_the_stack_and_evaluates_outside_the_checkout(
    installed: Installed, free_port: int
) -> None:
    run_dir = installed.workdir / "runs" / "w"
    cmd = [installed.venv / "bin" / "sguide", "up", "--steps", "2000", "--run-id", "w"]
    cmd += ["--actors", "1", "--port", str(free_port), "--every", "2"]
    cmd += ["--set", "replay.min_size=200"]  # the learner starts within the 2000 steps
    proc = subprocess.Popen(
        [str(c) for c in cmd],
        cwd=installed.workdir,
        env=installed.env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)  # `sguide up` stops the stack in order
        out, _ = proc.communicate(timeout=60)
        pytest.fail(f"sguide up did not finish within 240 s:\n{out}\n{log_tails(run_dir)}")
    finally:
        end_process(proc)
        kill_stack(str(socket_path(run_dir)))
    assert proc.returncode == 0, f"{out}\n{log_tails(run_dir)}"
    assert "every actor finished its share of 2000 env steps" in out, out
    supervisord_log = (run_dir / "logs" / "supervisord.log").read_text()
    assert "not expected" not in supervisord_log, f"a service crashed:\n{log_tails(run_dir)}"

    conf = (run_dir / "supervisord.conf").read_text()
    services = re.findall(r"^command=(\S+) -m sguide\.cli (\w+)", conf, flags=re.M)
    assert {s for _, s in services} >= {"router", "replay", "learner", "actor"}
    assert {python for python, _ in services} == {str(installed.python)}

    assert "world/static/arena" in read_rrd(run_dir / "viz" / "actor-0.rrd")
    assert "learner/critic_loss" in read_rrd(run_dir / "viz" / "learner-0.rrd")

    policy = run_dir / "policy.safetensors"
    done = installed.sguide("eval", "--policy", str(policy), "--episodes", "3")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 3
    assert 0.0 <= summary["success_rate"] <= 1.0


@pytest.mark.slow
def test_installed_wheel_runs_the_shipped_generalist_by_name(installed: Installed) -> None:
    probe = "from sguide.common.policies import resolve_policy; print(resolve_policy('generalist'))"
    done = installed.run(installed.python, "-c", probe)
    assert done.returncode == 0, done.stderr
    assert Path(done.stdout.strip()).is_relative_to(installed.site_packages)
    done = installed.sguide(
        "eval", "--policy", "generalist", "--world", "heldout-field", "--episodes", "1"
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 60 and len(summary["per_world"]) == 60


# ----------------------------------------------------------------------------- deploy/


def deploy_command_lines() -> list[tuple[str, list[str]]]:
    """(where, words) of every `sguide ...` command the systemd units and deploy/README.md
    tell a user to run; the units' `${VAR}` values are left as words."""
    lines = []
    for unit in sorted((REPO / "deploy" / "systemd").glob("*.service")):
        for line in unit.read_text().splitlines():
            if line.startswith("ExecStart="):
                words = shlex.split(line.removeprefix("ExecStart="))
                assert words[0] == "/opt/sguide/.venv/bin/sguide", f"{unit.name}: {line}"
                lines.append((unit.name, ["sguide", *words[1:]]))
    readme = (REPO / "deploy" / "README.md").read_text()
    for block in re.findall(r"```bash\n(.*?)```", readme, flags=re.S):
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            if line.startswith("sguide "):
                lines.append(("deploy/README.md", line.split()))
    prose = re.sub(r"```.*?```", "", readme, flags=re.S)
    for span in re.findall(r"`(sguide [^`]+)`", prose):
        lines.append(("deploy/README.md", span.split()))
    return lines


@pytest.mark.slow
def test_deploy_units_and_readme_name_commands_and_options_that_exist(
    installed: Installed,
) -> None:
    commands = deploy_command_lines()
    assert {where for where, _ in commands} >= {"deploy/README.md", "sguide-actor@.service"}
    helps: dict[str, str] = {}
    for where, words in commands:
        sub = words[1]
        if sub not in helps:
            done = installed.sguide(sub, "--help")
            assert done.returncode == 0, f"{where}: `sguide {sub}`: {done.stderr}"
            helps[sub] = done.stdout
        for flag in (w.split("=", 1)[0] for w in words[2:] if w.startswith("--")):
            assert re.search(rf"{re.escape(flag)}\b", helps[sub]), f"{where}: sguide {sub} {flag}"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
def test_systemd_units_verify_against_the_installed_console_script(
    installed: Installed, tmp_path: Path
) -> None:
    """systemd's own checker, on copies of the units pointed at the test venv."""
    units = []
    for unit in sorted((REPO / "deploy" / "systemd").glob("sguide*")):
        if unit.suffix not in (".service", ".target"):
            continue
        text = unit.read_text().replace("/opt/sguide/.venv", str(installed.venv))
        text = text.replace("WorkingDirectory=/opt/sguide", f"WorkingDirectory={tmp_path}")
        name = unit.name.replace("@.service", "@0.service")  # an instance of the template
        (tmp_path / name).write_text(text)
        units.append(str(tmp_path / name))
    done = subprocess.run(
        ["systemd-analyze", "verify", *units], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and done.stderr.strip() == "", done.stderr
