"""Record a trained policy's episodes, and screenshot the real Rerun viewer (docs/viz.png).

    python scripts/record_policy_run.py record POLICY.safetensors OUT_DIR [--episodes 14]
        [--screenshot PNG]      # the actor loop, driven by the policy and its switch
    python scripts/record_policy_run.py screenshot FILE.rrd [FILE.rrd ...] -o docs/viz.png

`screenshot` serves the recordings with `rerun --web-viewer --bind 127.0.0.1` on free ports,
opens them in headless Chromium (`sguide.common.viz.web`; needs the `chromium` package and
Playwright), waits until the map and the curves are drawn and the picture is steady, and
saves it. docs/viz.png is `screenshot` of a training run's recording
(`sguide train --steps 30000 --out runs/vizrun`, then `runs/vizrun/viz/train-0.rrd`): its
last episodes on the map, its curves and losses beside.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from sguide.common.viz.blueprint import default_blueprint
from sguide.common.viz.read import recording_ids
from sguide.common.viz.web import (
    Browser,
    ViewerError,
    WebViewer,
    check_recordings,
    grid_cells,
    missing_on_map,
    panel_boxes,
    saturated_pixels,
)

STEADY_S = 30.0  # the picture is done when it has not changed for this long
POLL_S = 5.0


def record(policy: Path, out_dir: Path, episodes: int) -> Path:
    from sguide.common.config import VizConfig
    from sguide.common.policy import Policy
    from sguide.common.policy_file import config_from_metadata, read_policy_file
    from sguide.common.sim import TurtlebotEnv
    from sguide.common.viz import Viz
    from sguide.services.actor.loop import ActorLoop
    from sguide.services.local import LatestWeights

    class NullSink:
        """The transitions of a recording run are not needed."""

        def add_transitions(self, batch, version):
            pass

        def add_switch_episode(self, episode, version):
            pass

    weights, meta = read_policy_file(policy)
    cfg = config_from_metadata(meta, [], str(policy))
    env = TurtlebotEnv(config=cfg.sim)
    viz = Viz.open(VizConfig(sink="save"), "screenshot", "actor", 0, run_dir=out_dir)
    viz.log_world(env.world)
    viz.set_laser_angles(0, env.layout.beam_angles())
    source = LatestWeights()
    source.publish(1, weights)
    loop = ActorLoop(
        env,
        env.layout,
        cfg,
        Policy(env.layout, cfg),
        NullSink(),
        source,
        seed=3,
        observer=viz.observe,
    )
    try:
        while loop.episodes < episodes:
            loop.step()
    finally:
        viz.close()
        env.close()
    return viz.path


def _not_drawn(image: Image.Image) -> list[str]:
    """What a docs picture needs and the screenshot does not show yet."""
    boxes = panel_boxes(image.size)
    missing = missing_on_map(image, ["DDPG"])
    if saturated_pixels(image, boxes["curves"]) < 150:
        missing.append("the switch-usage curves")
    if saturated_pixels(image, grid_cells(boxes["stats"], 4)[0]) < 150:
        missing.append("the critic loss")
    return missing


def screenshot(recordings: list[Path], out: Path, timeout_s: float = 900.0) -> Path:
    """The viewer on `recordings` once everything shows and the picture has stopped changing:
    the viewer takes data in at its own pace (minutes for a few MB on a software rasteriser),
    following the newest, so the last episodes appear last."""
    deadline = time.monotonic() + timeout_s
    with WebViewer(recordings) as viewer, Browser() as browser:
        page = browser.open(viewer.url)
        # Today's layout, also for a recording saved with an older one.
        viewer.send_blueprint(default_blueprint(), recording_ids(recordings[0])[0])
        image = page.wait_for(_not_drawn, timeout_s=timeout_s)
        steady_since = time.monotonic()
        while time.monotonic() - steady_since < STEADY_S:
            if time.monotonic() > deadline:
                raise ViewerError(f"the view was still changing after {timeout_s:.0f} s")
            time.sleep(POLL_S)
            newer = page.screenshot()
            if np.mean(np.any(np.asarray(newer) != np.asarray(image), axis=-1)) > 0.001:
                steady_since = time.monotonic()
            image = newer
    out.parent.mkdir(parents=True, exist_ok=True)
    image.save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="scripts/record_policy_run.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = ap.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record a policy's episodes into OUT_DIR/viz/actor-0.rrd")
    rec.add_argument("policy", type=Path, help="policy file (sguide train's policy*.safetensors)")
    rec.add_argument("out_dir", type=Path)
    rec.add_argument("--episodes", type=int, default=14)
    rec.add_argument("--screenshot", type=Path, default=None, help="then screenshot it to this PNG")
    shot = sub.add_parser("screenshot", help="screenshot recordings in the real viewer")
    shot.add_argument("rrd", nargs="+", type=Path, help=".rrd files of one run")
    shot.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    args = ap.parse_args(argv)
    try:
        if args.command == "record":
            if not args.policy.is_file():
                raise ValueError(f"{args.policy}: no such policy file")
            if args.episodes < 1:
                raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
            path = record(args.policy, args.out_dir, args.episodes)
            print(path)
            if args.screenshot:
                print(screenshot([path], args.screenshot))
        else:
            print(screenshot(check_recordings(args.rrd), args.out))
    except (ValueError, ViewerError) as e:
        print(f"record_policy_run.py: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
