"""The default Rerun layout sent with every recording (see `common.viz` for the paths).

Left: one 2D map of the world with every actor (robots, laser rays, goals, trajectories
coloured by controller, episode-end markers). Right, top: switch usage, episode return,
success (rolling, per actor, and DDPG-alone evaluation). Right, bottom: learner losses and
statistics, replay statistics, depth images. The time panel starts on `log_time`, the
one clock every service shares, so the curves of all processes line up.
"""

from __future__ import annotations

import rerun.blueprint as rrb

LOSS_KEYS = ("critic_loss", "actor_loss", "switch_loss", "baseline_error")


def default_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            # Origin "/" so that the y-up transform logged on /world applies (2D views draw y down).
            rrb.Spatial2DView(name="Map", origin="/", contents=["+ /world/**"]),
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(name="Switch usage", origin="/curves/usage"),
                    rrb.TimeSeriesView(name="Episode return", origin="/curves/episode_return"),
                    rrb.TimeSeriesView(
                        name="Success",
                        origin="/curves",
                        contents=["+ /curves/success_rate/**", "+ /curves/eval/**"],
                    ),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(
                        name="Losses",
                        origin="/learner",
                        contents=[f"+ /learner/{k}" for k in LOSS_KEYS],
                    ),
                    rrb.TimeSeriesView(name="Learner", origin="/learner"),
                    rrb.TimeSeriesView(name="Replay", origin="/replay"),
                    rrb.Spatial2DView(name="Depth", origin="/actors"),
                ),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="log_time"),
        collapse_panels=False,
    )
