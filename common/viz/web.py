"""The real Rerun web viewer in headless Chromium: serve recordings on loopback, look at them.

    with WebViewer(check_recordings(paths)) as viewer, Browser() as browser:
        page = browser.open(viewer.url)
        image = page.wait_for(lambda im: missing_on_map(im, ["DDPG", "reach"]))
        viewer.send_blueprint(default_blueprint(stats_tab="Learner"), recording_id)

For tests (tests/test_viewer_browser.py) and the docs picture (scripts/record_policy_run.py).
Facts checked with rerun-sdk 0.46 and Debian's Chromium 156 on a machine without a GPU:
- `rerun --web-viewer` also launches a browser (`$BROWSER`, else xdg-open/chromium):
  `BROWSER=true` turns that off. The wrapper `python -m rerun_cli` does not pass a SIGTERM
  on to the binary, so the binary is started directly, in a process group of its own.
- The viewer renders on SwiftShader with `?renderer=webgl` and the ANGLE flags below; the
  WebGPU path fails there. On a busy 2-core machine the first frame with data takes 20-90 s,
  and the viewer takes the recording in from its gRPC proxy at its own pace (minutes for a
  few MB), following the newest data: the last episodes appear last.
- A layout sent to the proxy with the recording's id (`send_blueprint`) replaces the open one.
- Points are drawn as shaded discs: colours are matched by chromaticity, not exactly.
Nothing here listens on anything but 127.0.0.1.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import TracebackType
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun_cli
from PIL import Image

from sguide.common.net import free_port
from sguide.common.viz.blueprint import COLUMN_SHARES, MAP_LEGEND_SHARES
from sguide.common.viz.sinks import APPLICATION_ID, is_listening
from sguide.common.viz.world import LEGEND

RRD_MAGIC = b"RRF2"  # the first bytes of every .rrd file rerun-sdk 0.46 writes
VIEWPORT = (1600, 900)  # CSS pixels of the browser page (and of every screenshot)
SCREENSHOT_MS = 180_000  # Playwright's default of 30 s is too short for a busy SwiftShader
CHROMIUM_FLAGS = (
    "--no-sandbox",  # as root in a container
    "--use-gl=angle",  # WebGL on the SwiftShader software rasteriser
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
INSTALL_HINT = (
    "install Chromium (Debian: `sudo apt-get update && sudo apt-get install -y chromium`) "
    "and Playwright (`pip install playwright`; no `playwright install`: the system Chromium is used)"
)
# The viewer's own chrome around the blueprint's views, in CSS pixels: the top bar, the
# collapsed time panel, and each view's title (or tab) bar.
TOP_BAR_PX = 36
TIME_BAR_PX = 30
TITLE_BAR_PX = 28
LEGEND_COLORS = dict(LEGEND)


class ViewerError(RuntimeError):
    """The viewer or the browser did not show the recording; the message says why."""


def check_recordings(paths: Iterable[str | Path]) -> list[Path]:
    """The paths as Paths if each is an existing Rerun recording; ValueError naming the first
    that is missing, not a file, not named .rrd, or not an .rrd inside."""
    out = []
    for path in map(Path, paths):
        if not path.exists():
            raise ValueError(f"{path}: no such file")
        if not path.is_file():
            raise ValueError(f"{path}: not a file")
        if path.suffix != ".rrd":
            raise ValueError(f"{path}: not a Rerun recording (the name must end in .rrd)")
        with path.open("rb") as f:
            head = f.read(len(RRD_MAGIC))
        if head != RRD_MAGIC:
            raise ValueError(
                f"{path}: not a Rerun recording (it does not start with {RRD_MAGIC!r})"
            )
        out.append(path)
    if not out:
        raise ValueError("no recording given")
    return out


def chromium_path() -> str | None:
    """The system Chromium, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class WebViewer:
    """`rerun --web-viewer --bind 127.0.0.1` serving `recordings` on two free ports."""

    def __init__(self, recordings: Sequence[Path], start_timeout_s: float = 60.0) -> None:
        self.recordings = list(recordings)
        self.http_port = free_port()
        self.grpc_port = free_port()
        self.start_timeout_s = start_timeout_s
        self._proc: subprocess.Popen | None = None
        self._log = tempfile.TemporaryFile()

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The page to open: this server's viewer, fed from its gRPC proxy, drawn with WebGL."""
        return (
            f"http://127.0.0.1:{self.http_port}/?url={quote(self.grpc_url, safe='')}&renderer=webgl"
        )

    def command(self) -> list[str]:
        binary = Path(rerun_cli.__file__).parent / "rerun"
        return [
            str(binary),
            "--web-viewer",
            "--bind",
            "127.0.0.1",
            "--web-viewer-port",
            str(self.http_port),
            "--port",
            str(self.grpc_port),
            *map(str, self.recordings),
        ]

    def log_text(self) -> str:
        self._log.seek(0)
        return self._log.read().decode(errors="replace")

    def __enter__(self) -> WebViewer:
        env = {**os.environ, "BROWSER": "true"}  # serve only: do not launch a browser
        self._proc = subprocess.Popen(
            self.command(),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        deadline = time.monotonic() + self.start_timeout_s
        while not (
            is_listening("127.0.0.1", self.http_port) and is_listening("127.0.0.1", self.grpc_port)
        ):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise ViewerError(f"rerun --web-viewer did not start:\n{self.log_text()[-2000:]}")
            time.sleep(0.2)
        return self

    def send_blueprint(self, blueprint: object, recording_id: str) -> None:
        """Make `blueprint` the viewer's active layout (e.g. another tab open)."""
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        try:
            rec.connect_grpc(self.grpc_url)
            rec.send_blueprint(blueprint, make_active=True, make_default=False)
            rec.flush(timeout_sec=10.0)
        finally:
            rec.disconnect()

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)  # its group: the binary and any child
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

    def __exit__(
        self, kind: type | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
        self._log.close()


class ViewerPage:
    """One browser tab on the viewer; `console` holds every console line and page error."""

    def __init__(self, page: object) -> None:
        self.page = page
        self.console: list[str] = []
        self.last_image: Image.Image | None = None  # what a failed `wait_for` saw last
        page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"))
        page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"))

    def screenshot(self, path: Path | None = None) -> Image.Image:
        """The page as it is drawn now (a busy software rasteriser can take a minute)."""
        from playwright.sync_api import Error as PlaywrightError

        try:
            png = self.page.screenshot(path=str(path) if path else None, timeout=SCREENSHOT_MS)
        except PlaywrightError as e:
            raise ViewerError(f"no screenshot of the viewer: {e}") from None
        return Image.open(io.BytesIO(png)).convert("RGB")

    def panics(self) -> list[str]:
        return [line for line in self.console if "panic" in line.lower()]

    def fatal(self) -> list[str]:
        """Console lines saying the viewer cannot go on: a panic, or a failed start (no WebGL:
        "Failed to start: failed to create wgpu surface ... webgl2 not available")."""
        return self.panics() + [line for line in self.console if "Failed to start" in line]

    def problems(self, most: int = 30) -> str:
        """The console's errors and warnings (not its debug chatter), newest last."""
        lines = [
            line
            for line in self.console
            if line.startswith(("error", "pageerror", "warning")) or "panic" in line.lower()
        ]
        return "\n".join(lines[-most:]) or "(the console reported no error)"

    def wait_for(
        self,
        missing: Callable[[Image.Image], list[str]],
        timeout_s: float = 240.0,
        poll_s: float = 3.0,
    ) -> Image.Image:
        """Screenshots every `poll_s` until `missing(image)` (what the image does not show
        yet) is empty; ViewerError with the console's errors as soon as the viewer fails
        (`fatal`), or at `timeout_s` naming what is still missing (a blank page never passes)."""
        deadline = time.monotonic() + timeout_s
        while True:
            image = self.screenshot()
            if self.fatal():
                self.last_image = image
                raise ViewerError(f"the viewer failed:\n{self.problems()}")
            still = missing(image)
            if not still:
                return image
            if time.monotonic() > deadline:
                self.last_image = image
                raise ViewerError(
                    f"after {timeout_s:.0f} s the viewer does not show {', '.join(still)}; "
                    f"console:\n{self.problems()}"
                )
            time.sleep(poll_s)


class Browser:
    """Headless system Chromium driven by Playwright, with a new empty profile."""

    def __init__(
        self,
        executable: str | None = None,
        viewport: tuple[int, int] = VIEWPORT,
        args: Sequence[str] = CHROMIUM_FLAGS,
    ) -> None:
        self.executable = executable or chromium_path()
        self.viewport = viewport
        self.args = list(args)
        self._profile = tempfile.TemporaryDirectory(prefix="sguide-chromium-")
        self._playwright = None
        self._context = None

    def __enter__(self) -> Browser:
        if self.executable is None:
            raise ViewerError(f"no Chromium found: {INSTALL_HINT}")
        try:
            from playwright.sync_api import sync_playwright
        except ImportError:
            raise ViewerError(f"Playwright is not installed: {INSTALL_HINT}") from None
        self._playwright = sync_playwright().start()
        try:
            self._context = self._playwright.chromium.launch_persistent_context(
                self._profile.name,
                executable_path=self.executable,
                headless=True,
                args=self.args,
                viewport={"width": self.viewport[0], "height": self.viewport[1]},
            )
        except Exception:
            self._playwright.stop()
            raise
        return self

    def open(self, url: str) -> ViewerPage:
        page = self._context.new_page()
        viewer_page = ViewerPage(page)  # listening before the page loads
        page.goto(url)
        return viewer_page

    def __exit__(
        self, kind: type | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if self._context is not None:
                self._context.close()
        finally:
            if self._playwright is not None:
                self._playwright.stop()
            self._profile.cleanup()


# ---------------------------------------------------------------------- reading a screenshot
Box = tuple[int, int, int, int]  # left, top, right, bottom in pixels


def panel_boxes(size: tuple[int, int]) -> dict[str, Box]:
    """Where the default blueprint's views lie on a screenshot of `size` (the drawing area of
    each, below its title bar): "map", "legend", "curves" (the upper tab group on the right)
    and "stats" (the lower one)."""
    width, height = size
    top, bottom = TOP_BAR_PX, height - TIME_BAR_PX
    split_x = round(width * COLUMN_SHARES[0] / sum(COLUMN_SHARES))
    split_legend = round(top + (bottom - top) * MAP_LEGEND_SHARES[0] / sum(MAP_LEGEND_SHARES))
    middle = (top + bottom) // 2
    inset = 4  # keep clear of the separators
    return {
        "map": (inset, top + TITLE_BAR_PX, split_x - inset, split_legend - inset),
        "legend": (inset, split_legend + inset, split_x - inset, bottom - inset),
        "curves": (split_x + inset, top + TITLE_BAR_PX, width - inset, middle - inset),
        "stats": (split_x + inset, middle + TITLE_BAR_PX, width - inset, bottom - inset),
    }


def grid_cells(box: Box, n: int, columns: int = 2) -> list[Box]:
    """The drawing areas of `n` views in a Grid of `columns` filling `box` (the tab's area)."""
    left, top, right, bottom = box
    rows = math.ceil(n / columns)
    w, h = (right - left) / columns, (bottom - top) / rows
    cells = []
    for i in range(n):
        r, c = divmod(i, columns)
        x0, y0 = left + c * w, top + r * h
        cells.append(
            (round(x0 + 4), round(y0 + TITLE_BAR_PX), round(x0 + w - 4), round(y0 + h - 4))
        )
    return cells


def _crop(image: Image.Image, box: Box) -> np.ndarray:
    return np.asarray(image.crop(box), dtype=np.float64).reshape(-1, 3)


def color_pixels(image: Image.Image, box: Box, rgb: tuple[int, int, int], tol: float = 14.0) -> int:
    """How many pixels in `box` have the chromaticity of `rgb` (any shade from 60 % to 110 %
    of its brightness, as shaded discs and antialiased lines are drawn)."""
    px = _crop(image, box)
    target = np.asarray(rgb, dtype=np.float64)
    k = px @ target / (target @ target)
    close = np.abs(px - k[:, None] * target).max(axis=1) <= tol
    return int(np.count_nonzero(close & (k >= 0.6) & (k <= 1.1)))


def saturated_pixels(image: Image.Image, box: Box) -> int:
    """Pixels in `box` with a clear colour (the viewer's own chrome is grey and white)."""
    px = _crop(image, box)
    return int(np.count_nonzero(px.max(axis=1) - px.min(axis=1) >= 60))


def missing_on_map(image: Image.Image, names: Iterable[str], least: int = 40) -> list[str]:
    """The legend entries (`world.LEGEND` names: DDPG, PID, OA, reach, crash, ...) of which
    the map shows fewer than `least` pixels."""
    box = panel_boxes(image.size)["map"]
    return [n for n in names if color_pixels(image, box, LEGEND_COLORS[n]) < least]
