"""Record a few episodes of the actor loop driven by a trained policy file (for docs/viz.png).

usage: python scripts/record_policy_run.py POLICY.safetensors OUT_DIR [EPISODES]
then:  python -m sguide.common.viz.render OUT_DIR/viz/actor-0.rrd -o docs/viz.png --episodes 12
"""

import sys
from pathlib import Path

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


def main() -> None:
    weights, meta = read_policy_file(Path(sys.argv[1]))
    cfg = config_from_metadata(meta, [], sys.argv[1])
    episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 14
    env = TurtlebotEnv(config=cfg.sim)
    viz = Viz.open(VizConfig(sink="save"), "screenshot", "actor", 0, run_dir=Path(sys.argv[2]))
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
    print(viz.path)


if __name__ == "__main__":
    main()
