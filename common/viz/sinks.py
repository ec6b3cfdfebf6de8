"""Where a process's Rerun recording goes: the sink choice behind `common.viz.Viz.open`.

Facts about rerun-sdk 0.41 this module is built around (checked on this machine):
- `connect_grpc` to a URL where nothing listens blocks the caller for about 5 s, and so does
  the flush at interpreter exit; a viewer that goes away *after* connecting does not block
  (the stream is severed, later data is dropped). So `connect` probes the URL's TCP port
  first and, when nothing answers, warns and saves to a file instead.
- `rr.spawn` starts a viewer whose server binds every interface; `spawn` here starts
  `python -m rerun_cli --bind 127.0.0.1` itself and then connects to it.
- A file sink (`save`) never blocks on a reader, and what it flushed survives a SIGKILL.
- `set_sinks(..., default_blueprint=...)` (rerun-sdk 0.46, 0.47) builds the blueprint in a
  new blueprint stream at every call and keeps ~1.35 MB of each stream it ever opened: a
  process that goes on in a new file every few minutes (viz.file_mb) grew by that much at
  each file, without end (BENCHMARKS.md, issue 34). `FileBlueprints` keeps one blueprint
  stream per process and logs the blueprint into it again for each file instead.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from sguide.common.viz.lazy import rr

APPLICATION_ID = "sguide"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
_URL_SCHEMES = {"rerun": 443, "rerun+http": 80, "rerun+https": 443}
_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]+")


class VizSinkWarning(UserWarning):
    """A sink could not be set up; the message says what was used instead."""


def recording_id(run_id: str) -> str:
    """The recording every service of run `run_id` logs into (one viewer shows them all)."""
    if not isinstance(run_id, str) or not run_id:
        raise ValueError(f"viz: run_id must be a non-empty string, got {run_id!r}")
    return f"sguide-{run_id}"


def rrd_path(directory: Path, service: str, instance: int | str) -> Path:
    """`<dir>/<service>-<instance>.rrd`; a numbered sibling when that file exists already
    (a respawned process must not overwrite what its killed predecessor wrote)."""
    stem = _SAFE_NAME.sub("_", f"{service}-{instance}")
    path = directory / f"{stem}.rrd"
    n = 1
    while path.exists():
        path = directory / f"{stem}.{n}.rrd"
        n += 1
    return path


def parse_url(url: str) -> tuple[str, int]:
    """(host, port) of a Rerun gRPC URL; ValueError naming what is wrong."""
    parts = urlsplit(url)
    if parts.scheme not in _URL_SCHEMES:
        raise ValueError(
            f"viz.url {url!r}: scheme must be one of {', '.join(sorted(_URL_SCHEMES))}"
        )
    if parts.path != "/proxy":
        raise ValueError(f"viz.url {url!r}: the path must be /proxy")
    if not parts.hostname:
        raise ValueError(f"viz.url {url!r}: no host")
    try:
        port = parts.port or _URL_SCHEMES[parts.scheme]
    except ValueError:
        raise ValueError(f"viz.url {url!r}: bad port") from None
    return parts.hostname, port


def is_listening(host: str, port: int, timeout_s: float = 0.5) -> bool:
    """Whether something accepts TCP connections at host:port (bounded by `timeout_s`)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def attach_save(rec: rr.RecordingStream, path: Path, blueprint: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path, default_blueprint=blueprint)
    return path


class FileBlueprints:
    """The default blueprint for each next file a recording goes on in, from one blueprint
    stream (made at the first file, kept for the process's life): each file still opens
    with the layout, and nothing is kept per file. This calls what rerun-sdk's own
    `set_sinks` does, on its stream; where those calls are missing (another rerun-sdk),
    `attach_file` falls back to the public `set_sinks` (and its ~1.35 MB per file)."""

    def __init__(self, application_id: str, blueprint: Any) -> None:
        self.application_id, self.blueprint = application_id, blueprint
        self._stream: Any = None

    def _storage(self) -> Any:
        """The blueprint, logged again into the one stream, as a fresh in-memory recording."""
        import rerun_bindings
        from rerun.recording_stream import RecordingStream

        if self._stream is None:
            self._stream = RecordingStream._from_native(
                rerun_bindings.new_blueprint(
                    application_id=self.application_id,
                    make_default=False,
                    make_thread_default=False,
                    default_enabled=True,
                )
            )
        memory = self._stream.memory_recording()  # the sink the next blueprint goes to
        self._stream.set_time("blueprint", sequence=0)
        self.blueprint.to_blueprint()._log_to_stream(self._stream)
        return memory.storage

    def attach_file(self, rec: rr.RecordingStream, path: Path) -> None:
        """Send `rec` on to the file `path` (ending the one before), with the blueprint."""
        try:
            import rerun_bindings

            storage = self._storage()
        except (ImportError, AttributeError, TypeError):  # not this rerun-sdk's internals
            rec.set_sinks(rr.FileSink(str(path)), default_blueprint=self.blueprint)
            return
        rerun_bindings.set_sinks(
            [rr.FileSink(str(path))], default_blueprint=storage, recording=rec.to_native()
        )


def attach_connect(rec: rr.RecordingStream, url: str, blueprint: object) -> None:
    """Connect to a listening viewer; raises ConnectionError if none answers (the caller
    falls back), ValueError for a malformed URL."""
    host, port = parse_url(url)
    if not is_listening(host, port):
        raise ConnectionError(f"no Rerun viewer or server listens at {url}")
    rec.connect_grpc(url, default_blueprint=blueprint)


def attach_spawn(rec: rr.RecordingStream, port: int, blueprint: object) -> subprocess.Popen | None:
    """Start a local viewer bound to 127.0.0.1:`port` unless one already listens there, and
    connect to it. Returns the viewer process we started (None if one was running)."""
    viewer = None
    if not is_listening("127.0.0.1", port, timeout_s=0.2):
        viewer = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rerun_cli",
                "--port",
                str(port),
                "--bind",
                "127.0.0.1",
                "--expect-data-soon",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer outlives the service and ignores its Ctrl-C
        )
        # The viewer needs a moment to listen; rather than block the service, connect now:
        # if it is not up within the probe, `connect_grpc` would block ~5 s, so wait briefly.
        for _ in range(50):
            if is_listening("127.0.0.1", port, timeout_s=0.1) or viewer.poll() is not None:
                break
            time.sleep(0.1)
        if viewer.poll() is not None:
            raise ConnectionError(
                f"the Rerun viewer exited at start (code {viewer.returncode}); no display?"
            )
    attach_connect(rec, f"rerun+http://127.0.0.1:{port}/proxy", blueprint)
    return viewer


def warn_fallback(what: str, error: BaseException, instead: str) -> None:
    warnings.warn(f"viz: {what} failed ({error}); {instead}", VizSinkWarning, stacklevel=3)
